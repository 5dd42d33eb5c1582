"""The sweep itself (:func:`sweep`): plan every combination, skip the runs that finished
before, hand the rest to a backend (full runs, or cohort evaluations in chunks) and keep
``sweep.json`` current as they finish. A run that raises is recorded (``RUN/error.txt`` with
the traceback, the first line in ``sweep.json``) and the others go on."""

from __future__ import annotations

import datetime as _dt
import shutil
import time
import traceback
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from neuromod.runner import Progress, QuietProgress, RunError, versions, write_json
from neuromod.scenario import Scenario
from neuromod.sweep.backends import Backend, check_backend, make_backend
from neuromod.sweep.cohort import (
    CohortSpec,
    _chunk_task,
    _chunks,
    _ChunkTask,
    _cohort_result,
    _cohort_scenario,
    _default_chunk,
    check_cohort,
)
from neuromod.sweep.common import SWEEP_SCHEMA, _one_line
from neuromod.sweep.parse import _settings_list
from neuromod.sweep.planning import RunSpec, plan
from neuromod.sweep.state import (
    SweepResult,
    _finished,
    _read_json,
    _result_file,
    _State,
    _write_html,
    default_sweep_dir,
)
from neuromod.sweep.worker import _run_task, _RunTask, _unpack, _write_error


def sweep(
    s: Scenario,
    seeds: Sequence[int] | None = None,
    settings: Iterable[str | tuple[str, Sequence[Any]]] = (),
    out_dir: str | Path | None = None,
    *,
    backend: str | Backend = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: Progress | None = None,
    report: bool | None = None,
    cohort: CohortSpec | None = None,
    source: str | None = None,
) -> SweepResult:
    """Run every (seed, settings) combination of ``s`` (a full run each, or with ``cohort`` a
    cohort evaluation) into ``out_dir/<run name>``; skip the runs that finished before; write
    ``sweep.json`` and ``sweep.html``. ``report``: build each run's report (default: the
    scenario's ``outputs.report``). KeyboardInterrupt leaves ``sweep.json`` current, then
    propagates."""
    progress = progress or QuietProgress()
    specs = plan(s, seeds, settings, source)
    ckpts: dict[str, str | None] = {}
    if cohort is not None:
        names: tuple[str, ...] = ()
        for sp in specs:
            names, ckpts[sp.name] = check_cohort(
                sp.scenario,
                cohort.controllers,
                cohort.n_patients,
                cohort.chunk,
                cohort.checkpoint,
                run=sp.name,
            )
        cohort = CohortSpec(names, cohort.n_patients, cohort.chunk, cohort.checkpoint)
    check_backend(backend, workers, address)
    sweep_dir = Path(out_dir) if out_dir is not None else default_sweep_dir(s, cohort)
    sets = _settings_list(settings)
    meta = {
        "schema": SWEEP_SCHEMA,
        "scenario": s.name,
        "source": source,
        "kind": "runs" if cohort is None else "cohort",
        "cohort": None
        if cohort is None
        else {
            "controllers": list(cohort.controllers),
            "n_patients": cohort.n_patients,
            "checkpoint": None if cohort.checkpoint is None else str(cohort.checkpoint),
        },
        "seeds": list(dict.fromkeys(sp.seed for sp in specs)),
        "settings": {p: v for p, v in sets},
        "backend": backend if isinstance(backend, str) else backend.name,
        "parallelism": None,
        "result_file": _result_file(cohort),
        "versions": versions(),
        "timing": {"started": _dt.datetime.now().isoformat(timespec="seconds")},
    }
    state = _State(sweep_dir, meta, specs)
    before = {r.get("name"): r for r in (_read_json(state.path) or {}).get("runs", [])}
    todo: list[RunSpec] = []
    for sp in specs:
        done = _finished(sweep_dir / sp.name, sp, cohort, ckpts.get(sp.name))
        if done is None:
            todo.append(sp)
            continue
        rec = state.runs[sp.name]
        old = before.get(sp.name) or {}
        wall = old.get("wall_s") or (done.get("timing") or {}).get("wall_s")
        rec.update(status="complete", skipped=True, wall_s=wall, worker=old.get("worker"))
        state.summaries[sp.name] = done
        _link_report(sweep_dir, sp, rec, cohort, report, progress)
    be = make_backend(backend, workers, address) if todo else None  # SweepError: nothing written
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
        progress.note(f"sweep directory: {sweep_dir}")
        progress.start("sweep", f"sweep {s.name}", len(specs), "runs")
        progress.update("sweep", len(specs) - len(todo))
        if len(todo) < len(specs):
            progress.note(f"{len(specs) - len(todo)} of {len(specs)} runs finished before: skipped")
        state.meta["parallelism"] = be.parallelism if be is not None else None
        state.save()
        if be is not None:
            if cohort is None:
                _do_runs(be, sweep_dir, todo, state, report, progress)
            else:
                _do_cohorts(be, sweep_dir, todo, state, cohort, ckpts, progress)
    except KeyboardInterrupt:
        state.interrupted = True
        data = state.save(final=True)
        _write_html(sweep_dir, data, progress)
        raise
    finally:
        if be is not None and be is not backend:
            be.close()
    progress.finish("sweep")
    data = state.save(final=True)
    html = _write_html(sweep_dir, data, progress)
    return SweepResult(sweep_dir, data, html)


def _link_report(
    sweep_dir: Path,
    sp: RunSpec,
    rec: dict[str, Any],
    cohort: CohortSpec | None,
    report: bool | None,
    progress: Progress,
) -> None:
    """Point the record at the run's report; rebuild a report a finished run is missing."""
    if cohort is not None:
        return
    run_dir = sweep_dir / sp.name
    want = sp.scenario.outputs.report if report is None else report
    if want and not (run_dir / "report.html").exists():
        from neuromod.runner import build_report

        try:
            build_report(run_dir)
        except (RunError, OSError, ValueError) as e:
            progress.note(f"{sp.name}: report skipped: {e}")
    if (run_dir / "report.html").exists():
        rec["report"] = f"{sp.name}/report.html"


def _do_runs(
    be: Backend,
    sweep_dir: Path,
    todo: list[RunSpec],
    state: _State,
    report: bool | None,
    progress: Progress,
) -> None:
    tasks = [
        _RunTask(sp.name, sp.scenario, None if be.ships_files else str(sweep_dir / sp.name), report)
        for sp in todo
    ]
    for sp in todo:
        state.runs[sp.name]["status"] = "pending"
    for i, res, err in be.imap(_run_task, tasks):
        sp = todo[i]
        rec = state.runs[sp.name]
        run_dir = sweep_dir / sp.name
        if err is not None:  # the worker itself was lost
            _write_error(run_dir, "".join(traceback.format_exception(err)))
            rec.update(status="failed", error=_one_line(err))
        else:
            files = res.pop("files", None)
            if files is not None:
                _unpack(files, run_dir)
            rec.update(
                status=res["status"], error=res["error"], wall_s=res["wall_s"], worker=res["worker"]
            )
            if res["status"] == "complete":
                summary = _read_json(run_dir / "summary.json")
                if summary is not None:
                    state.summaries[sp.name] = summary
                if (run_dir / "report.html").exists():
                    rec["report"] = f"{sp.name}/report.html"
        if rec["status"] == "failed":
            progress.note(f"failed: {sp.name}: {rec['error']} (see {run_dir / 'error.txt'})")
        progress.advance("sweep", 1)
        state.save()


def _do_cohorts(
    be: Backend,
    sweep_dir: Path,
    todo: list[RunSpec],
    state: _State,
    cohort: CohortSpec,
    ckpts: dict[str, str | None],
    progress: Progress,
) -> None:
    chunk = cohort.chunk or _default_chunk(cohort.n_patients, be.parallelism)
    state.meta["cohort"]["chunk"] = chunk
    tasks: list[_ChunkTask] = []
    for sp in todo:
        run_dir = sweep_dir / sp.name
        if run_dir.exists():
            shutil.rmtree(run_dir)
        run_dir.mkdir(parents=True)
        (run_dir / "scenario.toml").write_text(sp.scenario.resolved().to_toml())
        sc = _cohort_scenario(sp.scenario)
        for k, n in _chunks(cohort.n_patients, chunk):
            tasks.append(_ChunkTask(sp.name, sc, tuple(cohort.controllers), ckpts[sp.name], k, n))
    by_name = {sp.name: sp for sp in todo}
    left = {sp.name: len(_chunks(cohort.n_patients, chunk)) for sp in todo}
    parts: dict[str, list[dict[str, Any]]] = {sp.name: [] for sp in todo}
    t0 = {sp.name: time.perf_counter() for sp in todo}
    progress.start("patients", "patients", cohort.n_patients * len(todo), "patients")
    for i, res, err in be.imap(_chunk_task, tasks):
        key = tasks[i].key
        rec = state.runs[key]
        progress.advance("patients", tasks[i].n)
        if rec["status"] == "failed":
            continue
        if err is not None:
            t = tasks[i]
            _write_error(sweep_dir / key, "".join(traceback.format_exception(err)))
            rec.update(
                status="failed",
                error=f"patients {t.first_patient}-{t.first_patient + t.n - 1}: {_one_line(err)}",
            )
            progress.note(f"failed: {key}: {rec['error']}")
            progress.advance("sweep", 1)
            state.save()
            continue
        parts[key].append(res)
        left[key] -= 1
        if left[key]:
            continue
        sp = by_name[key]
        data = _cohort_result(sp.scenario, cohort.controllers, ckpts[key], parts.pop(key), chunk)
        wall = round(time.perf_counter() - t0[key], 3)
        data["timing"] = {
            "wall_s": wall,
            "task_s": round(sum(c["wall_s"] for c in data["chunks"]), 3),
        }
        write_json(sweep_dir / key / "cohort.json", data)
        state.summaries[key] = data
        rec.update(status="complete", wall_s=data["timing"]["task_s"])
        progress.advance("sweep", 1)
        state.save()
    progress.finish("patients")
