"""The safety report: the evidence, per controller, that the limits and budgets held.

    from neuromod.report import build_report
    html_path, md_path = build_report("runs/quickstart")

reads ``summary.json``, ``episodes.mcap``, ``scenario.toml`` and ``training/metrics.jsonl``
(whatever of them exists) and writes ``report.html`` (self-contained) and ``report.md`` (with
``report_files/*.png``). See ``docs/report.md`` for what each section shows.
"""

from __future__ import annotations

from pathlib import Path

from neuromod.report.evidence import FAIL, NO_DATA, PASS, UNCERTAIN, RunEvidence, load_run
from neuromod.report.html import write_reports

__all__ = ["FAIL", "NO_DATA", "PASS", "UNCERTAIN", "RunEvidence", "build_report", "load_run"]


def build_report(run_dir: str | Path) -> tuple[Path, Path]:
    """Write ``run_dir/report.html`` and ``run_dir/report.md``; return their paths."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory not found: {run_dir}")
    return write_reports(load_run(run_dir))
