"""Render a run's evidence as a self-contained ``report.html`` and a ``report.md``.

Both come from the same context (:func:`context`), so they always agree; the HTML embeds
its figures as base64 PNG, the Markdown links PNG files in ``report_files/``.
"""

from __future__ import annotations

import base64
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jinja2

from neuromod.report import plots
from neuromod.report.evidence import (
    AUDIT_LIMITS,
    FAIL,
    METRICS,
    NO_DATA,
    PASS,
    UNCERTAIN,
    Metric,
    RunEvidence,
    channel_unit,
)

TEMPLATES = Path(__file__).with_name("templates")
FILES_DIR = "report_files"


def generated_at() -> str:
    """Now in UTC, or ``SOURCE_DATE_EPOCH`` when set (reproducible builds)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    when = datetime.fromtimestamp(int(epoch), UTC) if epoch else datetime.now(UTC)
    return when.strftime("%Y-%m-%d %H:%M:%S UTC")


def fmt(v: Any) -> str:
    """A number as the report prints it (4 significant digits), '-' if missing."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return format(float(v), ".4g")


def fmt_metric(m: Metric | None) -> str:
    """``mean [lo, hi]``."""
    if m is None or m.mean is None:
        return "-"
    if m.lo is None or m.hi is None:
        return fmt(m.mean)
    return f"{fmt(m.mean)} [{fmt(m.lo)}, {fmt(m.hi)}]"


def scaled(m: Metric | None, k: float) -> Metric | None:
    """The metric in another unit (``k`` times its values)."""
    if m is None or k == 1.0:
        return m

    def mul(v: float | None) -> float | None:
        return None if v is None else k * v

    return Metric(mul(m.mean), mul(m.lo), mul(m.hi), mul(m.ucb))


def _split(m: Metric | None) -> tuple[str, str]:
    """``(mean, "[lo, hi]")`` for a table cell that prints the interval on a second line."""
    if m is None or m.mean is None:
        return "-", ""
    if m.lo is None or m.hi is None:
        return fmt(m.mean), ""
    return fmt(m.mean), f"[{fmt(m.lo)}, {fmt(m.hi)}]"


def figures(ev: RunEvidence) -> dict[str, bytes]:
    """Every figure of the report as PNG bytes, keyed by file stem, in report order."""
    out: dict[str, bytes] = {}
    names = list(ev.controllers)
    col = plots.colors(names)
    fig = plots.suppression_vs_energy(ev.controllers)
    if fig is not None:
        out["suppression_vs_energy"] = plots.png_bytes(fig)
    for name, c in ev.controllers.items():
        fig = plots.example_episode(c, col[name])
        if fig is not None:
            out[f"episode_{_slug(name)}"] = plots.png_bytes(fig)
    traj = {n: c.lambda_trajectory for n, c in ev.controllers.items() if c.lambda_trajectory}
    fig = plots.training_curves(ev.training, ev.budget_values, traj)
    if fig is not None:
        out["training"] = plots.png_bytes(fig)
    fig = plots.shield_distances(ev.controllers)
    if fig is not None:
        out["shield_distances"] = plots.png_bytes(fig)
    return out


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)


def context(ev: RunEvidence, images: dict[str, str], when: str) -> dict[str, Any]:
    """Everything the templates print; ``images`` maps figure stems to an img src."""
    ctrl = list(ev.controllers.values())
    metric_keys = [k for k, _ in METRICS if any(k in c.metrics for c in ctrl)]
    headings = dict(METRICS)
    for ch in ev.cost_names:
        # Channels with a budget are in the budget table, with their intervals, already.
        if ch in ev.budget_values:
            continue
        if ch not in headings and any(ch in c.metrics for c in ctrl):
            metric_keys.append(ch)
            unit = channel_unit(ch, ev.control_period_s)[1]
            headings[ch] = f"cost: {ch}" + (f" ({unit})" if unit else "")
    scale = {
        k: channel_unit(k, ev.control_period_s)[0] if k in ev.cost_names else 1.0
        for k in metric_keys
    }
    cohort = [
        {
            "name": c.name,
            "n_patients": fmt(c.n_patients),
            "cells": [fmt_metric(scaled(c.metrics.get(k), scale[k])) for k in metric_keys],
            "split": [_split(scaled(c.metrics.get(k), scale[k])) for k in metric_keys],
        }
        for c in ctrl
        if c.in_summary
    ]
    audit_rows = []
    for c in ctrl:
        if c.audit is None:
            continue
        cells = []
        for _label, keys in AUDIT_LIMITS:
            n = sum(c.audit.get(k, 0) for k in keys)
            cells.append({"n": n, "status": PASS if n == 0 else FAIL})
        audit_rows.append({"name": c.name, "steps": c.steps_logged, "cells": cells})
    shield_rows = []
    for c in ctrl:
        if not c.steps_logged:
            continue
        finite = [d for d in c.distances_ma if d == d]
        shield_rows.append(
            {
                "name": c.name,
                "steps": c.steps_logged,
                "patients": len(c.patients_logged),
                "episodes": c.episodes_logged,
                "interventions": c.interventions,
                "pct": fmt(100.0 * c.interventions / c.steps_logged),
                "mean_distance": fmt(sum(finite) / len(finite)) if finite else "-",
                "max_distance": fmt(max(finite)) if finite else "-",
                "reasons": sorted(c.reasons.items(), key=lambda kv: (-kv[1], kv[0])),
            }
        )
    reason_rows = [
        {
            "name": c.name,
            "reasons": sorted(c.reasons_all.items(), key=lambda kv: (-kv[1], kv[0])),
        }
        for c in ctrl
        if c.reasons_all
    ]
    episodes = [
        {
            "name": c.name,
            "image": images.get(f"episode_{_slug(c.name)}"),
            "patient": c.example.patient if c.example else None,
            "episode": c.example.episode if c.example else None,
        }
        for c in ctrl
    ]
    budget_channels = list(ev.budget_values)
    budgets = [{"name": c.name, "cells": c.budgets} for c in ctrl if c.budgets and c.in_summary]
    budget_heads = []
    for ch in budget_channels:
        k, unit = channel_unit(ch, ev.control_period_s)
        budget_heads.append(
            f"{ch} ≤ {fmt(k * ev.budget_values[ch])}" + (f" {unit}" if unit else "")
        )
    return {
        "programming": programming_rows((ev.summary or {}).get("programming")),
        "ev": ev,
        "title": _title(ev),
        "patient_model": _model_line((ev.summary or {}).get("patient_model"))
        or _recording_line((ev.summary or {}).get("recording")),
        "generated_at": when,
        "seed": fmt(ev.seed) if ev.seed is not None else "-",
        "version": ev.neuromod_version or "-",
        "complete": ev.complete,
        "notes": ev.notes,
        "hard_verdict": ev.hard_limits_pass,
        "budget_verdict": ev.budgets_pass,
        "budget_standing": [(k, v) for k, v in ev.budget_standing().items() if v],
        "limit_rows": ev.limit_rows,
        "hard_rows": [c.hard_limits for c in ctrl if c.hard_limits is not None],
        "audit_labels": [label for label, _ in AUDIT_LIMITS],
        "audit_rows": audit_rows,
        "budget_channels": budget_channels,
        "budget_values": [fmt(ev.budget_values[ch]) for ch in budget_channels],
        "budget_heads": budget_heads,
        "budgets": budgets,
        "metric_headings": [headings[k] for k in metric_keys],
        "cohort": cohort,
        "images": images,
        "episodes": episodes,
        "shield_rows": shield_rows,
        "reason_rows": reason_rows,
        "PASS": PASS,
        "FAIL": FAIL,
        "NO_DATA": NO_DATA,
        "UNCERTAIN": UNCERTAIN,
    }


def programming_rows(prog: Any) -> dict[str, Any] | None:
    """The report's "Programming" section from ``summary.json``'s ``programming`` (None:
    the run was not programmed per patient)."""
    if not isinstance(prog, dict) or not prog.get("patients"):
        return None

    def amps(v: Any) -> str:
        vals = v if isinstance(v, list) else [v]
        return ", ".join("none" if x is None else fmt(x) for x in vals)

    rows = []
    for p in prog["patients"]:
        win = p.get("window_ma") or []
        dual = p.get("dual_thresholds") or [None, None]
        rows.append(
            {
                "patient": p.get("patient"),
                "window": "; ".join(f"{fmt(a)}–{fmt(b)}" for a, b in win),
                "cdbs": amps(p.get("cdbs_ma")),
                "side_effect": amps(p.get("side_effect_ma")),
                "single": fmt(p.get("single_threshold")),
                "dual": f"{fmt(dual[0])} / {fmt(dual[1])}",
                "pi": fmt(p.get("pi_setpoint")),
                "best": fmt(
                    None if p.get("best_suppression") is None else 100 * p["best_suppression"]
                ),
                "session_s": fmt(p.get("session_s")),
                "steps": p.get("steps"),
            }
        )
    c = prog.get("cohort") or {}
    cfg = prog.get("config") or {}
    return {
        "rows": rows,
        "cohort": {k: fmt(v) for k, v in c.items()},
        "step_ma": fmt(cfg.get("step_ma")),
        "hold_s": fmt(cfg.get("hold_s")),
        "margin_ma": fmt(cfg.get("margin_ma")),
        "miss": fmt(cfg.get("miss_probability")),
        "rule": cfg.get("amplitude_rule", "-"),
    }


def _env(autoescape: bool) -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(TEMPLATES),
        autoescape=autoescape,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
        keep_trailing_newline=True,
    )


def write_reports(ev: RunEvidence, out_dir: Path | None = None) -> tuple[Path, Path]:
    """Write ``report.html`` and ``report.md`` (with ``report_files/*.png``) into the run dir."""
    out_dir = ev.run_dir if out_dir is None else Path(out_dir)
    pngs = figures(ev)
    when = generated_at()

    embedded = {k: "data:image/png;base64," + base64.b64encode(v).decode() for k, v in pngs.items()}
    html = _env(True).get_template("report.html.j2").render(**context(ev, embedded, when))
    html_path = out_dir / "report.html"
    html_path.write_text(html)

    files = out_dir / FILES_DIR
    files.mkdir(exist_ok=True)
    for old in files.glob("*.png"):
        if old.stem not in pngs:
            old.unlink()  # a figure this run no longer has must not linger from an earlier one
    linked = {}
    for stem, data in pngs.items():
        (files / f"{stem}.png").write_bytes(data)
        linked[stem] = f"{FILES_DIR}/{stem}.png"
    md = _env(False).get_template("report.md.j2").render(**context(ev, linked, when))
    md_path = out_dir / "report.md"
    md_path.write_text(md)
    return html_path, md_path


def _model_line(origin: Any) -> str | None:
    """The patient model a run used, as the report names it: name, class and module,
    distribution and version (summary.json's ``patient_model``)."""
    if not isinstance(origin, dict) or not origin.get("name"):
        return None
    out = str(origin["name"])
    where = ".".join(str(x) for x in (origin.get("module"), origin.get("qualname")) if x)
    if where:
        out += f" ({where}"
        dist, ver = origin.get("distribution"), origin.get("version")
        if dist or ver:
            out += f", {dist or '?'} {ver or ''}".rstrip()
        out += f"; {origin['via']})" if origin.get("via") else ")"
    return out


def _title(ev: Any) -> str:
    """The report's title: a safety report, or a replay's (open loop: nothing observed)."""
    name = ev.scenario or ev.run_dir.name
    if (ev.summary or {}).get("outcome_observed") is False:
        return f"Replay report (open loop, outcome not observed): {name}"
    return f"Safety report: {name}"


def _recording_line(rec: Any) -> str | None:
    """A replay's input in place of a patient model: the recording, its format and channel."""
    if not isinstance(rec, dict) or not rec.get("path"):
        return None
    parts = [str(rec.get("format") or ""), str(rec.get("replayed_channel") or "")]
    extra = ", ".join(p for p in parts if p)
    return f"recording {rec['path']}" + (f" ({extra})" if extra else "")
