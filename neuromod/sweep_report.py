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

import html as _html
from pathlib import Path
from typing import Any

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
