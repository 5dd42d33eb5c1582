"""The resumable state: ``sweep.json`` as the sweep goes (rewritten after every finished run),
which runs finished before (skipped on resuming), ``sweep.html`` beside it, and what a sweep
returns.

Resuming. A run whose ``summary.json`` says ``"complete": true`` and whose ``scenario.toml``
is the planned one is skipped; any other run directory is cleared and run again."""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.runner import Progress, write_json
from neuromod.scenario import Scenario
from neuromod.sweep.cohort import CohortSpec, _controller_list
from neuromod.sweep.common import _one_line
from neuromod.sweep.planning import RunSpec, _safe
from neuromod.sweep.report import aggregate, write_html


@dataclass
class SweepResult:
    """What a sweep left: its directory, ``sweep.json``'s content and ``sweep.html``."""

    sweep_dir: Path
    data: dict[str, Any]
    html: Path | None

    @property
    def failed(self) -> list[str]:
        return [r["name"] for r in self.data["runs"] if r["status"] == "failed"]

    @property
    def complete(self) -> bool:
        return all(r["status"] == "complete" for r in self.data["runs"])


def default_sweep_dir(
    s: Scenario, cohort: CohortSpec | None = None, root: Path | None = None
) -> Path:
    """``sweeps/<name>`` (``sweeps/<name>-cohort-<controllers>-<n>``): the same command
    resumes."""
    base = root or Path("sweeps")
    if cohort is None:
        return base / s.name
    names = "+".join(_controller_list(cohort.controllers))
    return base / _safe(f"{s.name}-cohort-{names}-{cohort.n_patients}")


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _result_file(cohort: CohortSpec | None) -> str:
    return "summary.json" if cohort is None else "cohort.json"


def _finished(
    run_dir: Path, spec: RunSpec, cohort: CohortSpec | None, ckpt: str | None
) -> dict[str, Any] | None:
    """The finished run's summary (or cohort.json) if it ran the planned scenario, else None."""
    data = _read_json(run_dir / _result_file(cohort))
    if not data or data.get("complete") is not True:
        return None
    try:
        written = (run_dir / "scenario.toml").read_text()
    except OSError:
        return None
    if written != spec.scenario.resolved().to_toml():
        return None
    if cohort is not None and (
        data.get("n_patients") != cohort.n_patients
        or data.get("checkpoint") != ckpt
        or data.get("evaluated") != list(cohort.controllers)
    ):
        return None
    return data


class _State:
    """``sweep.json`` as the sweep goes: rewritten (atomically) after every finished run."""

    def __init__(self, sweep_dir: Path, meta: dict[str, Any], specs: list[RunSpec]) -> None:
        self.path = sweep_dir / "sweep.json"
        self.meta = meta
        self.specs = specs
        self.t0 = time.perf_counter()
        self.summaries: dict[str, dict[str, Any]] = {}
        self.runs: dict[str, dict[str, Any]] = {
            sp.name: {
                "name": sp.name,
                "seed": sp.seed,
                "settings": sp.settings,
                "status": "pending",
                "skipped": False,
                "error": None,
                "wall_s": None,
                "worker": None,
                "report": None,
            }
            for sp in specs
        }
        self.interrupted = False
        self._aggregate: dict[str, Any] | None = None
        self._aggregated_at = -math.inf

    def data(self, final: bool = True) -> dict[str, Any]:
        """``sweep.json``'s content; the aggregate is recomputed at most every few seconds
        while the sweep goes (``final``: now)."""
        now = time.perf_counter()
        if final or self._aggregate is None or now - self._aggregated_at > 5.0:
            self._aggregate = aggregate(
                self.specs, self.runs, self.summaries, self.meta["settings"]
            )
            self._aggregated_at = now
        runs = list(self.runs.values())
        counts = {k: sum(r["status"] == k for r in runs) for k in ("complete", "failed", "pending")}
        return _jsonable(
            {
                **self.meta,
                "complete": counts["complete"] == len(runs),
                "interrupted": self.interrupted,
                "counts": counts,
                "runs": runs,
                "aggregate": self._aggregate,
                "timing": {**self.meta["timing"], "wall_s": round(now - self.t0, 3)},
            }
        )

    def save(self, final: bool = False) -> dict[str, Any]:
        d = self.data(final)
        write_json(self.path, d)
        return d


def _jsonable(v: Any) -> Any:
    """Strict JSON: a setting's ``inf`` or ``nan`` is written as its text."""
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    return v


def _write_html(sweep_dir: Path, data: dict[str, Any], progress: Progress) -> Path | None:
    try:
        return write_html(sweep_dir, data)
    except Exception as e:  # the numbers are in sweep.json whatever happens to the page
        progress.note(f"sweep.html skipped: {_one_line(e)}")
        return None
