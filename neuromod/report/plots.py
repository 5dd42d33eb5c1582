"""The report's figures, drawn with matplotlib's Agg canvas (no pyplot, no display, no state).

Each function returns a :class:`~matplotlib.figure.Figure` or None when there is nothing to
draw; :func:`png_bytes` renders one deterministically (fixed size, dpi and metadata).
"""

from __future__ import annotations

import io
import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from neuromod.report.evidence import ControllerEvidence

DPI = 100
_STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "legend.fontsize": 8,
    "legend.frameon": False,
}


def _new_figure(width_in: float, height_in: float) -> Figure:
    import matplotlib

    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def colors(names: list[str]) -> dict[str, str]:
    """A fixed colour per controller, by its position in the report."""
    palette = [
        "#4d4d4d",
        "#1f77b4",
        "#ff7f0e",
        "#2ca02c",
        "#9467bd",
        "#d62728",
        "#8c564b",
        "#e377c2",
        "#17becf",
        "#bcbd22",
    ]
    return {n: palette[i % len(palette)] for i, n in enumerate(names)}


def png_bytes(fig: Figure) -> bytes:
    """The figure as PNG bytes; the same figure gives the same bytes."""
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context(_STYLE):
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _err(m) -> tuple[float, float]:
    lo = m.mean - m.lo if m.lo is not None else 0.0
    hi = m.hi - m.mean if m.hi is not None else 0.0
    return max(lo, 0.0), max(hi, 0.0)


def suppression_vs_energy(controllers: dict[str, ControllerEvidence]) -> Figure | None:
    """Biomarker (% of off) against energy (TEED % of cDBS), mean and 95 % CI per controller."""
    pts = []
    for name, ev in controllers.items():
        b, e = ev.metrics.get("biomarker_pct_of_off"), ev.metrics.get("teed_pct_of_cdbs")
        if b is not None and e is not None and b.mean is not None and e.mean is not None:
            pts.append((name, e, b))
    if not pts:
        return None
    col = colors(list(controllers))
    import matplotlib

    with matplotlib.rc_context(_STYLE):
        fig = _new_figure(6.4, 4.4)
        ax = fig.add_subplot()
        for name, e, b in pts:
            xe, ye = _err(e), _err(b)
            ax.errorbar(
                e.mean,
                b.mean,
                xerr=[[xe[0]], [xe[1]]],
                yerr=[[ye[0]], [ye[1]]],
                fmt="o",
                ms=6,
                capsize=3,
                color=col[name],
                label=name,
            )
        _label_points(ax, [(name, e.mean, b.mean) for name, e, b in pts])
        ax.axhline(100, color="0.6", lw=0.8, ls="--")
        ax.axvline(100, color="0.6", lw=0.8, ls="--")
        ax.set_xlabel("energy: TEED (% of continuous DBS)")
        ax.set_ylabel("biomarker (% of stimulation off)")
        ax.set_title("Suppression against energy (mean, 95 % CI); lower left is better")
        ax.set_xlim(left=min(-5.0, ax.get_xlim()[0]))
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        ax.legend(loc="best")
    return fig


def _label_points(ax, points: list[tuple[str, float, float]]) -> None:
    """Name each point, moving a label to another corner where it would overlap a neighbour."""
    xs = [x for _, x, _ in points] + [0.0, 100.0]
    ys = [y for _, _, y in points] + [0.0, 100.0]
    sx, sy = (max(xs) - min(xs)) or 1.0, (max(ys) - min(ys)) or 1.0
    placed: list[tuple[float, float, float, float]] = []  # label boxes, in axis fractions
    corners = [(6, 5, "left"), (6, -12, "left"), (-6, 5, "right"), (-6, -12, "right")]
    for name, x, y in sorted(points, key=lambda p: (p[1], p[2])):
        w = len(name) * 0.012  # ~5 pt per character on ~6 in of axes
        for dx, dy, ha in corners:
            x0 = x / sx + dx / 430 - (w if ha == "right" else 0.0)
            y0 = y / sy + dy / 300
            box = (x0, x0 + w, y0, y0 + 0.035)
            if not any(
                box[0] < b[1] and b[0] < box[1] and box[2] < b[3] and b[2] < box[3] for b in placed
            ):
                break
        placed.append(box)
        ax.annotate(name, (x, y), xytext=(dx, dy), textcoords="offset points", fontsize=8, ha=ha)


def example_episode(ev: ControllerEvidence, color: str = "#d62728") -> Figure | None:
    """One logged episode: true biomarker, measurement and estimate; proposed and applied mA."""
    ex = ev.example
    if ex is None or ex.t_s.size == 0:
        return None
    import matplotlib

    with matplotlib.rc_context(_STYLE):
        fig = _new_figure(9.0, 3.6)
        top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[3, 2])
        top.plot(ex.t_s, ex.measured, color="#9ecae1", lw=0.7, label="measured")
        top.plot(ex.t_s, ex.biomarker_true, color="0.25", lw=1.0, label="true (scoring only)")
        top.plot(ex.t_s, ex.estimate, color="#ff7f0e", lw=1.0, label="estimate")
        dropped = np.isnan(ex.measured)
        if dropped.any():
            y = np.nanmin(ex.biomarker_true) if np.isfinite(ex.biomarker_true).any() else 0.0
            top.plot(
                ex.t_s[dropped],
                np.full(dropped.sum(), y),
                "|",
                color="#6baed6",
                ms=4,
                label="dropout",
            )
        top.set_ylabel("biomarker")
        top.legend(loc="upper right", ncols=4)
        top.set_title(f"{ev.name}: patient {ex.patient}, episode {ex.episode}")
        n_ch = ex.applied_ma.shape[1] if ex.applied_ma.ndim == 2 else 1
        for c in range(n_ch):
            suffix = "" if n_ch == 1 else f" ch{c}"
            ch_color = color if n_ch == 1 else f"C{c}"
            if ex.proposed_ma.ndim == 2 and ex.proposed_ma.shape[1] > c:
                bottom.plot(
                    ex.t_s,
                    ex.proposed_ma[:, c],
                    color=ch_color,
                    lw=0.8,
                    alpha=0.45,
                    ls="--",
                    label=f"proposed{suffix}",
                )
            bottom.plot(
                ex.t_s, ex.applied_ma[:, c], color=ch_color, lw=1.2, label=f"applied{suffix}"
            )
        bottom.set_ylabel("amplitude (mA)")
        bottom.set_xlabel("time in episode (s)")
        bottom.legend(loc="upper right", ncols=2)
    return fig


def training_curves(
    rows: list[dict],
    budgets: dict[str, float],
    trajectories: dict[str, list[tuple[int, dict[str, float]]]],
) -> Figure | None:
    """Lambda and the priced cost per channel over training (from metrics.jsonl), and the
    training episodes' return: the learner's own fields, ``lambda``, ``constraint_cost``
    (``cost_per_step`` where a line has none) and ``episode_return``
    (``neuromod.learn.TRAINING_FIELDS``).

    Without metrics.jsonl, the summary's lambda trajectories alone.
    """
    import matplotlib

    if rows:
        use_steps = all("env_steps" in r for r in rows)
        x = np.array([r["env_steps"] if use_steps else r["update"] for r in rows], dtype=float)
        xlabel = "environment steps" if use_steps else "learner update"
        lam = _series(rows, "lambda")
        cost = _series(
            [{"c": r.get("constraint_cost") or r.get("cost_per_step")} for r in rows], "c"
        )
        ret = np.array([_num(r.get("episode_return")) for r in rows], dtype=float)
        with matplotlib.rc_context(_STYLE):
            fig = _new_figure(9.0, 3.2)
            a1, a2, a3 = fig.subplots(1, 3)
            for i, (ch, y) in enumerate(lam.items()):
                a1.plot(x, y, color=f"C{i}", label=ch)
            a1.set_title("multiplier lambda per channel")
            for i, (ch, y) in enumerate(cost.items()):
                a2.plot(x, y, color=f"C{i}", label=ch)
                if ch in budgets:
                    a2.axhline(budgets[ch], color=f"C{i}", ls="--", lw=0.8)
            a2.set_title("priced cost per channel (dashed: budget)")
            a3.plot(x, ret, color="0.2")
            a3.set_title("training episodes' return")
            for a in (a1, a2, a3):
                a.set_xlabel(xlabel)
            if lam:
                a1.legend()
            if cost:
                a2.legend()
        return fig
    if not any(trajectories.values()):
        return None
    with matplotlib.rc_context(_STYLE):
        fig = _new_figure(6.4, 3.2)
        ax = fig.add_subplot()
        for name, traj in trajectories.items():
            channels = sorted({ch for _u, lam in traj for ch in lam})
            for i, ch in enumerate(channels):
                ax.plot(
                    [u for u, _ in traj],
                    [_num(lam.get(ch)) for _u, lam in traj],
                    color=f"C{i}",
                    label=f"{name}: {ch}",
                )
        ax.set_xlabel("learner update")
        ax.set_title("multiplier lambda per channel (from summary.json)")
        ax.legend()
    return fig


def _num(v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def _series(rows: list[dict], key: str) -> dict[str, np.ndarray]:
    channels: list[str] = []
    for r in rows:
        for ch in r.get(key) or {}:
            if ch not in channels:
                channels.append(ch)
    return {
        ch: np.array([_num((r.get(key) or {}).get(ch)) for r in rows], dtype=float)
        for ch in channels
    }


def shield_distances(controllers: dict[str, ControllerEvidence]) -> Figure | None:
    """Histogram of the distance |u* - u| of every logged intervention, per controller."""
    data = {
        n: np.asarray([d for d in ev.distances_ma if math.isfinite(d)])
        for n, ev in controllers.items()
        if ev.steps_logged
    }
    data = {n: d for n, d in data.items() if d.size}
    if not data:
        return None
    col = colors(list(controllers))
    import matplotlib

    top = max(float(d.max()) for d in data.values())
    bins = np.linspace(0.0, top if top > 0 else 1.0, 31)
    with matplotlib.rc_context(_STYLE):
        fig = _new_figure(6.4, 3.4)
        ax = fig.add_subplot()
        for name, d in data.items():
            ax.hist(d, bins=bins, histtype="step", lw=1.4, color=col[name], label=name)
        ax.set_yscale("log")
        ax.set_xlabel("distance between proposed and applied command (mA)")
        ax.set_ylabel("interventions")
        ax.set_title("Shield interventions in the logged steps")
        ax.legend()
    return fig
