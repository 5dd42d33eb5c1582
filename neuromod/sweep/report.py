"""A sweep's aggregate: every controller's metrics across seeds, the effect of each swept
setting, and ``sweep.html`` linking every run's report.

Across seeds. For one settings combination, each finished run contributes one sample per
controller and metric: its cohort mean (``summary.json``'s ``mean``). The aggregate is the mean
of those samples with a Student-t 95 % interval across the runs (seeds), the same
:func:`neuromod.runner.mean_ci95` the runs use across patients: it answers "how much does the
result move when the seed (training patients, held-out patients, learner) changes".

Effects. For each swept setting and each of its values, the same over every finished run with
that value, pooled over the seeds and the other settings' values.
"""

from __future__ import annotations

import base64
import html as _html
from pathlib import Path
from typing import Any

import numpy as np

from neuromod.runner import mean_ci95, write_json

SKIP_METRICS = ("side_effect_rate",)
"""Duplicates under another name (``side_effect_rate`` is ``side_effect``)."""
KEY_METRICS = (
    ("biomarker_pct_of_off", "biomarker % of off"),
    ("teed_pct_of_cdbs", "TEED % of cDBS"),
    ("stimulation_time_pct", "stimulation time %"),
    ("time_in_window_pct", "in window %"),
    ("energy", "energy"),
    ("side_effect", "side effects"),
    ("over_suppression", "over-suppression"),
    ("episode_return", "return"),
    ("velocity", "velocity cost"),
    ("hard_limit_violations", "violations / patient"),
)
"""The columns of the HTML tables, where present (every metric is in ``sweep.json``)."""


def _stats_of(summaries: list[dict[str, Any]]) -> dict[str, Any]:
    """Per controller: each metric's run means summarised across the runs."""
    out: dict[str, Any] = {}
    order: list[str] = []
    for s in summaries:
        for ctrl in s.get("controllers", {}):
            if ctrl not in order:
                order.append(ctrl)
    for ctrl in order:
        entries = [s["controllers"][ctrl] for s in summaries if ctrl in s.get("controllers", {})]
        metrics: dict[str, Any] = {}
        for e in entries:
            for k, v in e.items():
                if k in SKIP_METRICS or k in metrics or not (isinstance(v, dict) and "mean" in v):
                    continue
                vals = [x[k]["mean"] for x in entries if isinstance(x.get(k), dict)]
                metrics[k] = mean_ci95([v for v in vals if v is not None])
        passed = [bool(e.get("budgets_pass")) for e in entries if "budgets_pass" in e]
        out[ctrl] = {
            "n_runs": len(entries),
            "metrics": metrics,
            "budgets_pass": {"passed": sum(passed), "runs": len(passed)},
        }
    return out


CLINICAL = ("cdbs", "single_threshold", "dual_threshold", "pi", "responsive")
"""The clinical controllers a learned one is compared with (off is the reference, not one)."""
PAIRED_METRIC = "biomarker_pct_of_off"


def _mean_of(entry: dict[str, Any] | None, key: str) -> float | None:
    v = (entry or {}).get(key)
    return v.get("mean") if isinstance(v, dict) else None


def learned_name(summary: dict[str, Any]) -> str | None:
    """The learned controller's key in ``controllers`` (its algorithm), if the run has one."""
    algo = (summary.get("training") or {}).get("algo")
    return algo if algo in summary.get("controllers", {}) else None


def paired_metric(summary: dict[str, Any]) -> str:
    """The symptom the comparison is on: the seizure burden relative to off where the model
    has seizures (``symptom_pct_of_off``), else the biomarker (beta) relative to off."""
    ctrls = summary.get("controllers", {})
    seizures = any("seizure_burden_pct" in m for m in ctrls.values())
    return "symptom_pct_of_off" if seizures else PAIRED_METRIC


def paired_comparison(summary: dict[str, Any], metric: str | None = None) -> dict[str, Any]:
    """One run (seed): the learned controller against the best clinical controller inside
    every budget (judged on the upper bound; lowest mean ``metric``), patient by patient.

    The held-out patients and their noise are the same for every controller of a run, so the
    per-patient values pair up; the Wilcoxon signed-rank test (two-sided, scipy's exact
    distribution for small n) asks whether their differences centre on zero.
    Where no clinical controller is inside every budget the comparator is the one that
    suppresses most without more energy (TEED) than the learned controller
    (``comparator_rule`` says which). ``at_least_as_good``: the learned mean is at or below
    the comparator's (None when there is none)."""
    from scipy import stats

    metric = metric or paired_metric(summary)
    ctrls = summary.get("controllers", {})
    learned = learned_name(summary)
    in_budget = [c for c in CLINICAL if c in ctrls and ctrls[c].get("budgets_pass")]
    rule = "inside every budget"
    pool = in_budget
    if not pool and learned is not None:
        # None inside every budget: the fairest remaining comparator is the clinical
        # controller that suppresses most without spending more energy than the learned one.
        rule = "no more energy than the learned (none inside every budget)"
        e = _mean_of(ctrls[learned], "teed_pct_of_cdbs")
        pool = [
            c
            for c in CLINICAL
            if c in ctrls
            and e is not None
            and (_mean_of(ctrls[c], "teed_pct_of_cdbs") or float("inf")) <= e + 1e-9
        ]
    ranked = sorted(
        (c for c in pool if _mean_of(ctrls[c], metric) is not None),
        key=lambda c: _mean_of(ctrls[c], metric),
    )
    best = ranked[0] if ranked else None
    row: dict[str, Any] = {
        "comparator_rule": rule if best else None,
        "seed": summary.get("seed"),
        "metric": metric,
        "learned": learned,
        "learned_budgets_pass": bool(learned and ctrls[learned].get("budgets_pass")),
        "learned_budget_verdicts": (ctrls.get(learned) or {}).get("budget_verdicts"),
        "clinical_in_budget": in_budget,
        "best_clinical": best,
        "learned_mean": _mean_of(ctrls.get(learned), metric),
        "clinical_mean": _mean_of(ctrls.get(best), metric) if best else None,
        "learned_energy_pct": _mean_of(ctrls.get(learned), "teed_pct_of_cdbs"),
        "clinical_energy_pct": _mean_of(ctrls.get(best), "teed_pct_of_cdbs") if best else None,
        "at_least_as_good": None,
        "wilcoxon": None,
    }
    if learned is None or best is None:
        return row
    row["at_least_as_good"] = bool(row["learned_mean"] <= row["clinical_mean"] + 1e-12)
    # The claim: more suppression at no more energy than the comparator.
    le, ce = row["learned_energy_pct"], row["clinical_energy_pct"]
    row["no_more_energy"] = bool(le is not None and ce is not None and le <= ce + 1e-12)
    row["better_at_no_more_energy"] = bool(
        row["no_more_energy"] and row["learned_mean"] < row["clinical_mean"]
    )
    x = ((ctrls[learned].get("per_patient") or {}).get(metric)) or []
    y = ((ctrls[best].get("per_patient") or {}).get(metric)) or []
    if len(x) == len(y) and x:
        d = np.asarray(x, float) - np.asarray(y, float)
        d = d[np.isfinite(d)]
        w: dict[str, Any] = {"n": int(d.size), "median_difference": None}
        if d.size:
            w["median_difference"] = float(np.median(d))
        if d.size and np.any(d != 0):
            res = stats.wilcoxon(d, alternative="two-sided")
            w["statistic"], w["p_value"] = float(res.statistic), float(res.pvalue)
        else:
            w["statistic"], w["p_value"] = None, None
        row["wilcoxon"] = w
    return row


def _paired_of(summaries: list[dict[str, Any]]) -> dict[str, Any] | None:
    rows = [paired_comparison(s) for s in summaries if learned_name(s)]
    if not rows:
        return None
    compared = [
        r
        for r in rows
        if r["at_least_as_good"] is not None and r["comparator_rule"] == "inside every budget"
    ]
    fallback = [
        r
        for r in rows
        if r["at_least_as_good"] is not None and r["comparator_rule"] != "inside every budget"
    ]
    return {
        "rows": rows,
        "at_least_as_good_at_no_more_energy": {
            "yes": sum(bool(r["at_least_as_good"]) for r in fallback),
            "compared": len(fallback),
        },
        "learned_in_budget": {
            "passed": sum(r["learned_budgets_pass"] for r in rows),
            "runs": len(rows),
        },
        "better_at_no_more_energy": {
            "yes": sum(bool(r.get("better_at_no_more_energy")) for r in compared),
            "compared": len(compared),
            "runs": len(rows),
        },
        "at_least_as_good": {
            "yes": sum(bool(r["at_least_as_good"]) for r in compared),
            "compared": len(compared),
            "runs": len(rows),
        },
    }


def _points_of(summaries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per run and controller: the picture's coordinates and each budgeted channel's mean
    and upper bound against its budget."""
    out = []
    for s in summaries:
        budgets = s.get("budgets") or {}
        for ctrl, e in s.get("controllers", {}).items():
            out.append(
                {
                    "seed": s.get("seed"),
                    "controller": ctrl,
                    "x": _mean_of(e, "energy") if "energy" in budgets else None,
                    "teed_pct_of_cdbs": _mean_of(e, "teed_pct_of_cdbs"),
                    "y": _mean_of(e, PAIRED_METRIC),
                    "budgets": {
                        c: {
                            "mean": _mean_of(e, c),
                            "ucb95": (e.get(c) or {}).get("ucb95"),
                            "budget": b,
                        }
                        for c, b in budgets.items()
                    },
                }
            )
    return out


def aggregate(
    specs: list[Any],
    runs: dict[str, dict[str, Any]],
    summaries: dict[str, dict[str, Any]],
    settings: dict[str, list[Any]],
) -> dict[str, Any]:
    """``sweep.json``'s ``aggregate``: ``groups`` (one per settings combination, across
    seeds) and ``effects`` (per setting and value, pooled)."""
    groups: dict[str, dict[str, Any]] = {}
    for sp in specs:
        g = groups.setdefault(
            sp.group, {"group": sp.group, "settings": sp.settings, "runs": [], "seeds": []}
        )
        g["runs"].append(sp.name)
        g["seeds"].append(sp.seed)
    for g in groups.values():
        done = [summaries[n] for n in g["runs"] if n in summaries]
        g["n_complete"] = len(done)
        g["controllers"] = _stats_of(done)
        g["paired"] = _paired_of(done)
        g["points"] = _points_of(done)
    effects: dict[str, list[dict[str, Any]]] = {}
    for path, values in settings.items():
        rows = []
        for v in values:
            names = [
                sp.name
                for sp in specs
                if sp.settings.get(path) == v and type(sp.settings.get(path)) is type(v)
            ]
            done = [summaries[n] for n in names if n in summaries]
            rows.append(
                {"value": v, "runs": names, "n_complete": len(done), "controllers": _stats_of(done)}
            )
        effects[path] = rows
    return {"groups": list(groups.values()), "effects": effects}


# ---- sweep.html ----------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return format(v, ".4g")
    return str(v)


def _cell(m: dict[str, Any] | None) -> str:
    if not m or m.get("mean") is None:
        return "-"
    lo, hi = m["ci95"]
    if m.get("n", 0) < 2 or lo is None:
        return _fmt(m["mean"])
    return f"{_fmt(m['mean'])}<br><small>[{_fmt(lo)}, {_fmt(hi)}]</small>"


def _columns(stats: list[dict[str, Any]]) -> list[tuple[str, str]]:
    present = set()
    for st in stats:
        for c in st.values():
            present |= set(c["metrics"])
    return [(k, label) for k, label in KEY_METRICS if k in present]


def _header(cols: list[tuple[str, str]], lead: list[str]) -> str:
    cells = [*lead, "controller", "runs", *(label for _, label in cols), "budgets met"]
    return "<tr>" + "".join(f"<th>{_html.escape(x)}</th>" for x in cells) + "</tr>"


def _rows(stats: dict[str, Any], cols: list[tuple[str, str]], lead: list[str]) -> str:
    """One row per controller; ``lead`` cells span them all (a setting's value)."""
    out = []
    for i, (ctrl, c) in enumerate(stats.items()):
        cells = ""
        if i == 0:
            cells += "".join(f'<td rowspan="{len(stats)}">{_html.escape(x)}</td>' for x in lead)
        bp = c["budgets_pass"]
        cells += f"<td><b>{_html.escape(ctrl)}</b></td><td>{c['n_runs']}</td>"
        cells += "".join(f"<td>{_cell(c['metrics'].get(k))}</td>" for k, _ in cols)
        cells += f"<td>{bp['passed']} / {bp['runs']}</td>"
        out.append(f"<tr>{cells}</tr>")
    return "".join(out)


def figure_png(group: dict[str, Any]) -> bytes | None:
    """The group's picture: left, suppression (biomarker % of off) against energy (% of the
    reference cDBS), one small point per seed and controller, the across-seed mean with its
    95 % interval both ways, the energy budget as a line; right, every budgeted channel per
    seed as a fraction of its budget (its mean, and its upper bound as the bar's top), the
    budget the line at 1. None when there is nothing to draw."""
    from neuromod.report import plots

    pts = [p for p in group.get("points") or [] if p["y"] is not None]
    if not pts:
        return None
    use_energy = all(p["x"] is not None for p in pts)
    names = list(dict.fromkeys(p["controller"] for p in pts))
    col = plots.colors(names)
    fig = plots._new_figure(10.0, 4.0)
    ax, bx = fig.subplots(1, 2, width_ratios=[1.2, 1.0])

    def xval(p: dict[str, Any]) -> float | None:
        return 100.0 * p["x"] if use_energy else p["teed_pct_of_cdbs"]

    for name in names:
        mine = [p for p in pts if p["controller"] == name and xval(p) is not None]
        if not mine:
            continue
        xs = np.array([xval(p) for p in mine], float)
        ys = np.array([p["y"] for p in mine], float)
        ax.scatter(xs, ys, s=12, color=col[name], alpha=0.45, linewidths=0)
        mx, my = mean_ci95(xs), mean_ci95(ys)
        xerr = [[mx["mean"] - mx["ci95"][0]], [mx["ci95"][1] - mx["mean"]]]
        yerr = [[my["mean"] - my["ci95"][0]], [my["ci95"][1] - my["mean"]]]
        ax.errorbar(
            [mx["mean"]],
            [my["mean"]],
            xerr=xerr,
            yerr=yerr,
            fmt="o",
            ms=6,
            color=col[name],
            capsize=3,
            label=f"{name} ({len(mine)} seeds)",
        )
    budgets = next((p["budgets"] for p in pts if p["budgets"]), {})
    if use_energy and "energy" in budgets:
        e = 100.0 * budgets["energy"]["budget"]
        ax.axvline(e, color="#c62828", ls="--", lw=1)
        ax.annotate(
            f"energy budget {e:.3g} %",
            (e, 1.0),
            xycoords=("data", "axes fraction"),
            ha="left",
            va="top",
            fontsize=8,
            color="#c62828",
        )
    ax.set_xlabel("energy (% of the reference cDBS)" if use_energy else "TEED (% of cDBS)")
    ax.set_ylabel("biomarker (% of off; lower: more suppression)")
    ax.set_title("one small point per seed; mean and 95 % interval over seeds")
    ax.legend(loc="best", fontsize=7)
    channels = list(budgets)
    width = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        for j, ch in enumerate(channels):
            vals = [p["budgets"].get(ch) for p in pts if p["controller"] == name]
            vals = [v for v in vals if v and v["mean"] is not None and v["budget"]]
            if not vals:
                continue
            xpos = j - 0.4 + (i + 0.5) * width
            means = [v["mean"] / v["budget"] for v in vals]
            tops = [
                (v["ucb95"] if v["ucb95"] is not None else v["mean"]) / v["budget"] for v in vals
            ]
            bx.vlines([xpos] * len(vals), means, tops, color=col[name], lw=1, alpha=0.6)
            bx.scatter([xpos] * len(vals), means, s=10, color=col[name])
    bx.axhline(1.0, color="#c62828", ls="--", lw=1)
    bx.set_xticks(range(len(channels)), channels)
    bx.set_yscale("symlog", linthresh=0.1)
    bx.set_ylim(bottom=0.0)
    bx.set_ylabel("cost / budget (dot: mean; bar: up to the upper bound)")
    bx.set_title("each budget per seed: passes at or under the line")
    return plots.png_bytes(fig)


def _paired_html(paired: dict[str, Any] | None) -> str:
    if not paired:
        return ""
    esc = _html.escape
    rows = []
    for r in paired["rows"]:
        w = r.get("wilcoxon") or {}
        p = w.get("p_value")
        rows.append(
            "<tr>"
            f"<td>{esc(str(r['seed']))}</td>"
            f"<td>{'yes' if r['learned_budgets_pass'] else 'no'}</td>"
            f"<td>{esc(r['best_clinical'] or 'none')}"
            f"<br><small>{esc(r.get('comparator_rule') or '')}</small></td>"
            f"<td>{_fmt(r['learned_mean'])}</td><td>{_fmt(r['clinical_mean'])}</td>"
            f"<td>{_fmt(r['learned_energy_pct'])}</td><td>{_fmt(r['clinical_energy_pct'])}</td>"
            f"<td>{_fmt(w.get('median_difference'))}</td>"
            f"<td>{_fmt(w.get('statistic'))}</td><td>{_fmt(p)}</td><td>{_fmt(w.get('n'))}</td>"
            f"<td>{'-' if r['at_least_as_good'] is None else ('yes' if r['at_least_as_good'] else 'no')}</td>"
            "</tr>"
        )
    li, ag = paired["learned_in_budget"], paired["at_least_as_good"]
    return (
        "<h4>Learned against the best clinical controller inside every budget, per seed</h4>"
        "<p><small>Paired over the held-out patients (the same patients and noise for every "
        "controller): the Wilcoxon signed-rank test, two-sided, on the per-patient biomarker "
        "(% of off); median difference = learned − clinical (negative: the learned controller "
        f"suppresses more). Learned inside every budget on {li['passed']} of {li['runs']} "
        f"seeds; at least as good as the best clinical controller inside every budget on "
        f"{ag['yes']} of {ag['compared']} seeds with one. Where none was inside, the "
        "comparator is the clinical controller that suppresses most at no more energy than the "
        "learned one.</small></p><table><tr><th>seed</th><th>learned in budget</th>"
        "<th>best clinical in budget</th><th>learned biomarker %</th><th>clinical biomarker %</th>"
        "<th>learned TEED %</th><th>clinical TEED %</th><th>median diff.</th><th>W</th>"
        "<th>p</th><th>n</th><th>at least as good</th></tr>" + "".join(rows) + "</table>"
    )


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; max-width: 84em; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; vertical-align: top; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
small { color: #666; } .failed { color: #b00; } .pending { color: #a60; } code { font-size: 0.95em; }
"""


def render_html(data: dict[str, Any]) -> str:
    """``sweep.html``: self-contained, links each run's ``report.html`` (relative)."""
    agg = data["aggregate"]
    c = data["counts"]
    esc = _html.escape
    workers = f" ({data['parallelism']} workers)" if data.get("parallelism") else ""
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>sweep: {esc(data['scenario'])}</title><style>{_CSS}</style></head><body>",
        f"<h1>Sweep: {esc(data['scenario'])}</h1>",
        f"<p>{len(data['runs'])} runs ({c['complete']} complete, {c['failed']} failed, "
        f"{c['pending']} pending{', interrupted' if data.get('interrupted') else ''}); seeds "
        f"{esc(', '.join(map(str, data['seeds'])))}; backend {esc(str(data['backend']))}"
        f"{workers}; "
        f"{_fmt(data['timing'].get('wall_s'))} s.</p>",
    ]
    if data.get("cohort"):
        co = data["cohort"]
        parts.append(
            f"<p>Cohort evaluation of <b>{esc(', '.join(co['controllers']))}</b> (and off) on "
            f"{co['n_patients']} "
            f"held-out patients per run, in chunks of {co.get('chunk') or '-'}.</p>"
        )
    stats = [g["controllers"] for g in agg["groups"]]
    stats += [r["controllers"] for rows in agg["effects"].values() for r in rows]
    cols = _columns(stats)
    parts.append("<h2>Across seeds</h2>")
    parts.append(
        "<p>Each run's cohort mean is one sample; mean and Student-t 95 % interval across the "
        "runs (seeds) of each settings combination.</p>"
    )
    for g in agg["groups"]:
        title = g["group"] or "the scenario as written"
        parts.append(
            f"<h3>{esc(title)}</h3><p><small>seeds {esc(', '.join(map(str, g['seeds'])))}; "
            f"{g['n_complete']} of {len(g['runs'])} runs complete</small></p>"
        )
        if g["controllers"]:
            parts.append(f"<table>{_header(cols, [])}{_rows(g['controllers'], cols, [])}</table>")
            png = figure_png(g)
            if png is not None:
                src = "data:image/png;base64," + base64.b64encode(png).decode()
                parts.append(
                    f"<img src='{src}' style='max-width:100%' "
                    "alt='suppression against energy per seed, and each budget per seed'>"
                )
            parts.append(_paired_html(g.get("paired")))
        else:
            parts.append("<p>no results yet</p>")
    if agg["effects"]:
        parts.append("<h2>Effect of each setting</h2>")
        parts.append(
            "<p>Per value: every finished run with that value, pooled over the seeds and the "
            "other settings.</p>"
        )
        for path, rows in agg["effects"].items():
            parts.append(f"<h3><code>{esc(path)}</code></h3>")
            body = "".join(
                _rows(r["controllers"], cols, [_fmt(r["value"])]) for r in rows if r["controllers"]
            )
            parts.append(
                f"<table>{_header(cols, ['value'])}{body}</table>"
                if body
                else "<p>no results yet</p>"
            )
    parts.append("<h2>Runs</h2><table><tr><th>run</th><th>seed</th><th>status</th><th>wall s</th>")
    parts.append("<th>report</th><th>error</th></tr>")
    for r in data["runs"]:
        st = r["status"] + (" (earlier)" if r.get("skipped") else "")
        link = f"<a href='{esc(r['report'])}'>report</a>" if r.get("report") else "-"
        parts.append(
            f"<tr><td><code>{esc(r['name'])}</code></td><td>{r['seed']}</td>"
            f"<td class='{esc(r['status'])}'>{esc(st)}</td><td>{_fmt(r.get('wall_s'))}</td>"
            f"<td>{link}</td><td>{esc(r.get('error') or '')}</td></tr>"
        )
    parts.append("</table>")
    parts.append(
        f"<p><small>neuromod {esc(data['versions'].get('neuromod', ''))}; the numbers are in "
        f"<code>sweep.json</code>; each run's in <code>RUN/{esc(data['result_file'])}</code>."
        "</small></p></body></html>"
    )
    return "\n".join(parts)


def write_html(sweep_dir: Path, data: dict[str, Any]) -> Path:
    """Write ``sweep_dir/sweep.html``; return its path."""
    path = Path(sweep_dir) / "sweep.html"
    tmp = path.with_suffix(".html.tmp")
    tmp.write_text(render_html(data), encoding="utf-8")
    tmp.replace(path)
    return path


__all__ = ["aggregate", "render_html", "write_html", "write_json"]
