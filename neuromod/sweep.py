"""Sweeps: one scenario across seeds and settings, each combination a full run, on a local
process pool or on Ray; and controllers evaluated on a large cohort, in chunks.

    from neuromod.sweep import sweep, evaluate_cohort
    result = sweep(s, seeds=[0, 1], settings=["budgets.energy=0.3,0.5"], out_dir="sweeps/q")
    cohort = evaluate_cohort(s, ["dual_threshold", "pi"], n_patients=1000, chunk=125)

The plan. The cross product of ``seeds`` and every ``--set PATH=V1,V2`` is one run each, named
``seed0__budgets.energy=0.3`` and run by :func:`neuromod.runner.run` into its own directory
under the sweep directory. A setting's path is a dotted scenario path (``learner.env_steps``,
``learner.config.actor_lr``, ``limits.ramp_up_ma_per_s``); a value is read as TOML
(``0.3``, ``true``, ``"text"``, ``[0, 2]``; a bare word is a string; a whole float such as
``1e5`` becomes the integer 100000 where the field asks for an integer). Every combination is
validated through the scenario model (and the learner's config) before anything runs; the
problems raise :class:`SweepError`, one line each.

Resuming. A run whose ``summary.json`` says ``"complete": true`` and whose ``scenario.toml``
is the planned one is skipped; any other run directory is cleared and run again. A run that
raises is recorded (``RUN/error.txt`` with the traceback, the first line in ``sweep.json``) and
the others go on.

Backends (``docs/scaling.md``): ``local``, a ``ProcessPoolExecutor`` ("spawn") with one worker
per core, each single-threaded (torch, BLAS); ``ray``, one Ray task per run with
``num_cpus=1``: the run is written to the worker's scratch directory and its files come back
to the driver through Ray's object store, so a cluster needs no shared filesystem.
``sequential`` (Python only) runs everything in this process, for benchmarks and debugging.
A run's numbers do not depend on the backend.

Large cohorts (:func:`evaluate_cohort`, ``sweep(..., cohort=CohortSpec(...))``): patients
``k .. k + chunk - 1`` of the held-out seed are one task (a batched simulation of ``chunk`` patients, ``first_patient=k``): each patient's
model, noise and calibration depend only on (seed, k), so the chunks concatenated equal one
big batch, bit for bit (the learned policy's matrix products aside, which may round
differently for another batch size), and the metrics are those
:class:`~neuromod.runner.NeuromodEvaluator` computes for a run.
"""

from __future__ import annotations

import copy
import datetime as _dt
import io
import json
import logging
import math
import multiprocessing as mp
import os
import re
import shutil
import socket
import tarfile
import tempfile
import threading
import time
import tomllib
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.runner import (
    REFERENCE,
    Evaluation,
    NeuromodEvaluator,
    NullRecorder,
    Progress,
    QuietProgress,
    RunError,
    _Acc,
    controller_params,
    learner_config,
    versions,
    write_json,
)
from neuromod.scenario import LEARNED, Scenario, ScenarioError, validate

SWEEP_SCHEMA = 1
"""Version of the ``sweep.json`` and ``cohort.json`` layouts (``docs/scaling.md``)."""
BACKENDS = ("local", "ray", "sequential")
INSTALL_RAY = "pip install 'neuromod[distributed]'"
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""Set to 1 in the workers: every run is single-threaded, the pool is the parallelism."""
MAX_CHUNK = 4096
"""Patients simulated together in one task at most (the envs' batch limit)."""


class SweepError(ValueError):
    """A sweep a user asked for cannot start; ``lines`` says why, one problem per line."""

    def __init__(self, lines: Iterable[str]) -> None:
        self.lines = list(lines)
        super().__init__("\n".join(self.lines))


# ---- parsing the command line's seeds and settings -------------------------------------------
def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"``, ``"0-4,10"``: the seeds, in order, each once."""
    seeds: list[int] = []
    bad = SweepError(
        [f"--seeds: {text!r} is not allowed (allowed: integers and ranges, e.g. 0-9 or 0,2,5)"]
    )
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise bad
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise bad
        if hi > 2**31 - 1:
            raise SweepError(
                [f"--seeds: {hi} is not allowed (allowed: integers from 0 to {2**31 - 1})"]
            )
        seeds += [k for k in range(lo, hi + 1) if k not in seeds]
    return seeds


def parse_value(text: str) -> Any:
    """One ``--set`` value, read as TOML (a bare word is a string)."""
    text = text.strip()
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    if not isinstance(v, str | int | float | bool | list | dict):
        return text  # a TOML date or time: the text as written
    return v


def _split_values(text: str) -> list[str]:
    """Split on commas outside quotes, brackets and braces."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return out


_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$")


def parse_setting(text: str) -> tuple[str, list[Any]]:
    """``"budgets.energy=0.3,0.5"`` -> ``("budgets.energy", [0.3, 0.5])``."""
    path, eq, values = text.partition("=")
    path = path.strip()
    if not eq or not _PATH.match(path):
        raise SweepError(
            [
                f"--set: {text!r} is not allowed (allowed: PATH=VALUE[,VALUE...], e.g. budgets.energy=0.3,0.5)"
            ]
        )
    if path == "seed":
        raise SweepError(["--set seed: not allowed (allowed: --seeds, e.g. --seeds 0-9)"])
    parts = _split_values(values)
    if any(not p.strip() for p in parts):
        raise SweepError([f"--set {path}: {values!r} is not allowed (allowed: non-empty values)"])
    vals = [parse_value(p) for p in parts]
    uniq: list[Any] = []
    for v in vals:
        if not any(v == u and type(v) is type(u) for u in uniq):
            uniq.append(v)
    return path, uniq


def _settings_list(settings: Iterable[str | tuple[str, Sequence[Any]]]) -> list[tuple[str, list]]:
    out: list[tuple[str, list]] = []
    for item in settings:
        path, vals = parse_setting(item) if isinstance(item, str) else (item[0], list(item[1]))
        if any(p == path for p, _ in out):
            raise SweepError([f"--set {path}: given twice (allowed: once, with every value)"])
        out.append((path, vals))
    return out


# ---- the plan ------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: its directory name, seed, settings and validated scenario."""

    name: str
    seed: int
    settings: dict[str, Any]
    scenario: Scenario

    @property
    def group(self) -> str:
        """The settings part of the name (the runs of one combination share it)."""
        return "__".join(f"{k}={_fmt_value(v)}" for k, v in self.settings.items())


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v
    if isinstance(v, int | float):
        return repr(v)
    return json.dumps(v, separators=(",", ""))


def _safe(text: str) -> str:
    """A directory name: letters, digits and ``._=+-``; anything else becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", text)


def run_name(seed: int, settings: dict[str, Any]) -> str:
    """``seed0__learner.env_steps=100000__budgets.energy=0.3``."""
    parts = [f"seed{seed}"] + [f"{k}={_fmt_value(v)}" for k, v in settings.items()]
    name = _safe("__".join(parts))
    if len(name) > 180:  # keep under file-name limits, still unique
        import hashlib

        name = name[:165] + "-" + hashlib.sha1(name.encode()).hexdigest()[:12]
    return name


def _set_path(data: dict[str, Any], path: str, value: Any) -> str | None:
    """Set ``data[a][b][c] = value`` for ``a.b.c``; a problem's text if a parent is no table."""
    parts = path.split(".")
    node = data
    for i, p in enumerate(parts[:-1]):
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        elif not isinstance(nxt, dict):
            return f"{'.'.join(parts[: i + 1])} is not a table (allowed: a path to a field)"
        node = nxt
    node[parts[-1]] = value
    return None


def _attributed(problem_path: str, setting_paths: Iterable[str]) -> str | None:
    for p in setting_paths:
        if (
            problem_path == p
            or problem_path.startswith((p + ".", p + "["))
            or p.startswith(problem_path + ".")
        ):
            return p
    return None


def plan(
    s: Scenario,
    seeds: Sequence[int] | None = None,
    settings: Iterable[str | tuple[str, Sequence[Any]]] = (),
    source: str | None = None,
) -> list[RunSpec]:
    """Every (seed, settings) combination as a validated :class:`RunSpec`, in order (seeds
    outermost); :class:`SweepError` with every problem, one line each, if any is invalid."""
    import itertools

    seeds = list(seeds) if seeds is not None else [s.seed]
    if not seeds:
        raise SweepError(["--seeds: empty (allowed: at least one seed)"])
    sets = _settings_list(settings)
    base = s.model_dump(mode="json", exclude_unset=True)
    src = source or s.name
    specs: list[RunSpec] = []
    lines: list[str] = []
    for seed in seeds:
        for values in itertools.product(*(v for _, v in sets)):
            combo = dict(zip((p for p, _ in sets), values, strict=True))
            sc, problems = _validate_combo(base, seed, combo, src)
            lines += problems
            if sc is not None:
                specs.append(RunSpec(run_name(seed, combo), seed, combo, sc))
    if lines:
        raise SweepError(list(dict.fromkeys(lines)))
    names = [sp.name for sp in specs]
    if len(set(names)) != len(names):  # two values that make the same directory name
        raise SweepError(["--set: two values give the same run directory name (allowed: distinct)"])
    return specs


def _validate_combo(
    base: dict[str, Any], seed: int, combo: dict[str, Any], src: str
) -> tuple[Scenario | None, list[str]]:
    """The scenario for one combination, or the problems (``combo`` is updated where a whole
    float such as ``1e5`` had to become the integer an integer field asks for)."""
    for _attempt in range(2):
        data = copy.deepcopy(base)
        data["seed"] = seed
        bad = [f"--set {p}: {b}" for p, v in combo.items() if (b := _set_path(data, p, v))]
        if bad:
            return None, bad
        label = ", ".join(f"{k}={_fmt_value(v)}" for k, v in combo.items())
        try:
            sc = validate(data, src)
        except ScenarioError as e:
            found = [(pr, _attributed(pr.path, combo)) for pr in e.problems]
            msgs = [(at, str(pr)) for pr, at in found]
        else:
            msgs = _learner_problems(sc, combo)
            if not msgs:
                return sc, []
        if not _to_int(combo, msgs):
            return None, [
                f"--set {m}" if at else f"{src}: {m}" + (f" (with {label})" if label else "")
                for at, m in msgs
            ]
    raise AssertionError("unreachable")


def _to_int(combo: dict[str, Any], msgs: list[tuple[str | None, str]]) -> bool:
    """Turn the whole floats that integer fields refused into integers; True if any was."""
    changed = False
    for at, m in msgs:
        v = combo.get(at) if at else None
        if isinstance(v, float) and v.is_integer() and "integer" in m:
            combo[at] = int(v)
            changed = True
    return changed


def _learner_problems(s: Scenario, combo: dict[str, Any]) -> list[tuple[str | None, str]]:
    """The learner's config values, checked now (the runner checks them when it trains)."""
    if not (s.has_learner and LEARNED in s.controllers() and not s.compare.checkpoint):
        return []
    try:
        learner_config(s)
    except RunError as e:
        msg = str(e)
        for p in combo:
            key = p.removeprefix("learner.config.")
            if p.startswith("learner.config.") and msg.startswith(f"learner.{key}:"):
                return [(p, f"{p}:{msg.split(':', 1)[1]}")]
        return [(None, msg)]
    return []


# ---- workers -------------------------------------------------------------------------------
def _single_threaded() -> None:
    """One torch thread per run: the pool is the parallelism (and small nets run fastest so).
    BLAS reads its thread count when numpy loads: the pool's workers inherit
    ``THREAD_VARS=1`` (:func:`_thread_env`), Ray sets ``OMP_NUM_THREADS`` to a task's CPUs."""
    import torch

    torch.set_num_threads(1)


def _worker_init(parent_pid: int) -> None:
    """A pool worker: single-threaded, and gone within a second when the sweep process dies
    (even by SIGKILL), so a resumed sweep never races an orphan writing a run directory."""
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))  # for what the worker starts itself
    _single_threaded()

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(70)

    threading.Thread(target=watch, name="neuromod-parent-watch", daemon=True).start()


@contextmanager
def _thread_env() -> Iterator[None]:
    """Workers spawned inside inherit one-thread BLAS settings (read when numpy loads)."""
    before = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0]}" if msg else type(e).__name__


def _worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


@dataclass(frozen=True)
class _RunTask:
    name: str
    scenario: Scenario
    run_dir: str | None
    """Where the run writes (None: a scratch directory whose files are returned)."""
    report: bool | None


def _run_task(task: _RunTask) -> dict[str, Any]:
    """Run one combination (in a worker): ``{"status", "error", "wall_s", ...}``."""
    _single_threaded()
    from neuromod.runner import run

    scratch = task.run_dir is None
    run_dir = Path(tempfile.mkdtemp(prefix="neuromod-run-")) if scratch else Path(task.run_dir)
    out: dict[str, Any] = {"name": task.name, "worker": _worker_id(), "error": None}
    t0 = time.perf_counter()
    try:
        if not scratch and run_dir.exists():
            shutil.rmtree(run_dir)  # what an unfinished attempt left
        result = run(task.scenario, run_dir, report=task.report)
        out["status"] = "complete"
        out["report_error"] = result.report_error
    except Exception as e:
        _write_error(run_dir, traceback.format_exc())
        out["status"] = "failed"
        out["error"] = _one_line(e)
    out["wall_s"] = round(time.perf_counter() - t0, 3)
    if scratch:
        out["files"] = _pack(run_dir)
        shutil.rmtree(run_dir, ignore_errors=True)
    return out


def _write_error(run_dir: Path, text: str) -> None:
    """``run_dir/error.txt`` with the traceback, where the directory can be had."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(text)
    except OSError:
        pass  # sweep.json still has the error's first line


def _pack(directory: Path) -> bytes:
    """A directory as an uncompressed tar (the run's files, to travel back to the driver)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(directory, arcname=".")
    return buf.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        try:
            tar.extractall(directory, filter="data")
        except TypeError:  # Python < 3.11.4 has no filters; the tar is our own worker's
            tar.extractall(directory)


# ---- backends ------------------------------------------------------------------------------
def cpu_count() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


Outcome = tuple[int, Any, BaseException | None]
"""(index of the task, its result or None, the exception that lost it or None)."""


class SequentialBackend:
    """Every task in this process, one after another (benchmarks, debugging)."""

    name = "sequential"
    ships_files = False

    def __init__(self) -> None:
        self.parallelism = 1

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        import torch

        threads = torch.get_num_threads()
        try:
            for i, t in enumerate(tasks):
                try:
                    yield i, fn(t), None
                except Exception as e:
                    yield i, None, e
        finally:
            torch.set_num_threads(threads)

    def close(self) -> None:
        pass


class LocalBackend:
    """A process pool ("spawn": fresh interpreters), one single-threaded worker per core."""

    name = "local"
    ships_files = False

    def __init__(self, workers: int | None = None) -> None:
        self.parallelism = int(workers or cpu_count())

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        if not tasks:
            return
        n = min(self.parallelism, len(tasks))
        with _thread_env():  # the workers start as the tasks are submitted
            ex = ProcessPoolExecutor(
                n,
                mp_context=mp.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
            futures = {ex.submit(fn, t): i for i, t in enumerate(tasks)}
        done = False
        try:
            for f in as_completed(futures):
                try:
                    yield futures[f], f.result(), None
                except Exception as e:  # a worker that died (BrokenProcessPool), an unpicklable
                    yield futures[f], None, e
            done = True
        finally:
            if done:
                ex.shutdown(wait=True)
            else:  # interrupted: stop the runs in flight rather than wait for them
                procs = list((getattr(ex, "_processes", None) or {}).values())
                ex.shutdown(wait=False, cancel_futures=True)
                for p in procs:
                    p.terminate()

    def close(self) -> None:
        pass


def import_ray() -> Any:
    """``ray``, or :class:`SweepError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SweepError(
            [f"--backend ray: Ray is not installed (install it with: {INSTALL_RAY})"]
        ) from None
    return ray


class RayBackend:
    """One Ray task per unit of work (``num_cpus=1``), on a local instance started here or on
    the cluster at ``address``; results (a run's files) come back through the object store."""

    name = "ray"
    ships_files = True

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        ray = self.ray = import_ray()
        self.started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
            if address:
                try:
                    ray.init(address=address, **kw)
                except (ConnectionError, TimeoutError, ValueError, RuntimeError) as e:
                    raise SweepError([f"--address: cannot connect to {address!r} ({e})"]) from None
            else:
                ray.init(num_cpus=int(workers or cpu_count()), include_dashboard=False, **kw)
            self.started = True
        self.parallelism = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def imap(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[Outcome]:
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=1)(fn)
        refs = {remote.remote(t): i for i, t in enumerate(tasks)}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for r in ready:
                    try:
                        yield refs[r], ray.get(r), None
                    except Exception as e:  # RayTaskError, WorkerCrashedError, ...
                        yield refs[r], None, e
        finally:
            for r in pending:
                ray.cancel(r, force=True)

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


Backend = SequentialBackend | LocalBackend | RayBackend


def check_backend(
    backend: str | Backend = "local", workers: int | None = None, address: str | None = None
) -> None:
    """SweepError if the backend cannot be had (a bad name or option, Ray not installed);
    starts nothing."""
    if not isinstance(backend, str):
        return
    if backend not in BACKENDS:
        raise SweepError(
            [f"--backend: {backend!r} is not allowed (allowed: {', '.join(BACKENDS[:2])})"]
        )
    if address and backend != "ray":
        raise SweepError(["--address: only with --backend ray"])
    if workers is not None and workers < 1:
        raise SweepError([f"--workers: {workers} is not allowed (allowed: >= 1)"])
    if backend == "ray":
        import_ray()


def make_backend(
    backend: str | Backend = "local", workers: int | None = None, address: str | None = None
) -> Backend:
    """A backend by name (``local``, ``ray``, ``sequential``), or the one given."""
    if not isinstance(backend, str):
        return backend
    check_backend(backend, workers, address)
    if backend == "ray":
        return RayBackend(address, workers)
    if backend == "sequential":
        return SequentialBackend()
    return LocalBackend(workers)


# ---- large cohorts -------------------------------------------------------------------------
class CohortEvaluator(NeuromodEvaluator):
    """:class:`NeuromodEvaluator` on held-out patients ``first_patient .. + n`` (one chunk)."""

    def __init__(self, s: Scenario, first_patient: int, n: int) -> None:
        super().__init__(
            s, NullRecorder(), QuietProgress(), num_envs=int(n), first_patient=int(first_patient)
        )

    @classmethod
    def merged(cls, parts: list[dict[str, Any]]) -> tuple[CohortEvaluator, list[Evaluation]]:
        """An evaluator over the chunks put together (in patient order), for ``metrics``,
        and each controller's evaluation over them."""
        parts = sorted(parts, key=lambda p: p["first_patient"])
        ev = cls.__new__(cls)
        ev.n = sum(p["n"] for p in parts)
        ev.teed_cdbs = parts[0]["teed_cdbs"]
        ev.amplitude_cdbs = parts[0]["amplitude_cdbs"]
        ev.cost_names = parts[0]["cost_names"]
        ev.dt_s = parts[0]["dt_s"]
        ev.off = Evaluation(
            REFERENCE,
            _concat([p["off"] for p in parts]),
            parts[0]["off_params"],
            extra=_concat_extra([p.get("off_extra") or {} for p in parts]),
        )
        evals = [
            Evaluation(
                label,
                _concat([p["evals"][label][0] for p in parts]),
                params,
                extra=_concat_extra([p["evals"][label][2] for p in parts]),
            )
            for label, (_, params, _) in parts[0]["evals"].items()
        ]
        return ev, evals


def _concat_extra(extras: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-patient traces of consecutive chunks (seizures, detection onsets: (n, T) each)
    as one cohort's; a trace is kept only where every chunk has it."""
    import numpy as np

    keys = set(extras[0]).intersection(*extras[1:]) if extras else set()
    return {k: np.concatenate([e[k] for e in extras], axis=0) for k in sorted(keys)}


def _concat(accs: list[_Acc]) -> _Acc:
    """Per-patient sums of consecutive chunks as one cohort's."""
    import numpy as np

    out = _Acc(sum(a.n for a in accs), accs[0].k)
    out.steps = accs[0].steps
    for name, v in vars(accs[0]).items():
        if isinstance(v, np.ndarray):
            setattr(out, name, np.concatenate([getattr(a, name) for a in accs], axis=0))
    kinds: dict[str, int] = {}
    for a in accs:
        for k, v in a.violation_kinds.items():
            kinds[k] = kinds.get(k, 0) + int(v)
    out.violation_kinds = kinds
    seen = {r for a in accs for r in a.reasons}
    out.reasons = {r: np.concatenate([a.reasons.get(r, np.zeros(a.n)) for a in accs]) for r in seen}
    return out


@dataclass(frozen=True)
class _ChunkTask:
    key: str
    scenario: Scenario
    controllers: tuple[str, ...]
    checkpoint: str | None
    first_patient: int
    n: int


def _chunk_task(task: _ChunkTask) -> dict[str, Any]:
    """Evaluate off and the controllers on one chunk of the held-out cohort (in a worker)."""
    _single_threaded()
    from neuromod.controllers import load_learned, make_controller

    t0 = time.perf_counter()
    s = task.scenario
    ev = CohortEvaluator(s, task.first_patient, task.n)
    seconds = {"build": time.perf_counter() - t0}  # the patients, their calibration
    off = ev.evaluate(REFERENCE, make_controller(REFERENCE, None, limits=ev.limits, dt_s=ev.dt_s))
    seconds[REFERENCE] = time.perf_counter() - t0 - sum(seconds.values())
    evals: dict[str, tuple[_Acc, dict[str, Any], dict[str, Any]]] = {}
    for name in task.controllers:
        if name == REFERENCE:
            continue
        t1 = time.perf_counter()
        if name == LEARNED:
            done = ev.evaluate(s.learned_name, load_learned(task.checkpoint))
        else:
            p = controller_params(s.resolved(), name)
            done = ev.evaluate(name, make_controller(name, p, limits=ev.limits, dt_s=ev.dt_s))
        evals[done.name] = (done.acc, done.params, done.extra)
        seconds[done.name] = time.perf_counter() - t1
    return {
        "key": task.key,
        "first_patient": task.first_patient,
        "n": task.n,
        "off": off.acc,
        "off_params": off.params,
        "off_extra": off.extra,
        "evals": evals,
        "teed_cdbs": ev.teed_cdbs,
        "dt_s": ev.dt_s,
        "amplitude_cdbs": ev.amplitude_cdbs,
        "cost_names": ev.cost_names,
        "wall_s": round(time.perf_counter() - t0, 3),
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "worker": _worker_id(),
    }


def _cohort_scenario(s: Scenario) -> Scenario:
    """The scenario without per-step logging (nothing is recorded in a cohort evaluation)."""
    return s.model_copy(update={"outputs": s.outputs.model_copy(update={"log_patients": 0})})


def _controller_list(controllers: str | Sequence[str]) -> list[str]:
    items = controllers.split(",") if isinstance(controllers, str) else list(controllers)
    return [c.strip() for c in items if c.strip()]


def check_cohort(
    s: Scenario,
    controllers: str | Sequence[str],
    n_patients: int,
    chunk: int | None,
    checkpoint: str | Path | None,
    run: str | None = None,
) -> tuple[tuple[str, ...], str | None]:
    """The controllers' names and the policy's checkpoint (``{seed}`` and ``{run}`` in its
    path filled in) for a cohort evaluation; SweepError if unfit."""
    from neuromod.controllers import BASELINES

    if s.is_walker:
        raise SweepError(
            [
                "--cohort-eval: walker tasks have no patient cohort (allowed: a neuromodulation scenario)"
            ]
        )
    names: list[str] = []
    for c in _controller_list(controllers):
        name = LEARNED if c in (LEARNED, "ppo_lag", "a2c_lag", "td3_lag") else c
        if name not in (*BASELINES, LEARNED):
            allowed = ", ".join((*BASELINES, LEARNED))
            raise SweepError([f"--cohort-eval: {c!r} is not allowed (allowed: {allowed})"])
        if name not in names:
            names.append(name)
    if not names:
        raise SweepError(["--cohort-eval: empty (allowed: controller names, comma-separated)"])
    if not 1 <= n_patients <= 10_000_000:
        raise SweepError([f"--patients: {n_patients} is not allowed (allowed: 1 to 10000000)"])
    if chunk is not None and not 1 <= chunk <= MAX_CHUNK:
        raise SweepError([f"--chunk: {chunk} is not allowed (allowed: 1 to {MAX_CHUNK})"])
    ckpt = None
    if LEARNED in names:
        given = checkpoint or s.compare.checkpoint
        if given is None:
            raise SweepError(
                ["--checkpoint: missing (required to evaluate the learned controller)"]
            )
        try:
            ckpt = str(given).format(seed=s.seed, run=run or "")
        except (KeyError, IndexError, ValueError):
            raise SweepError(
                [f"--checkpoint: {given}: only {{seed}} and {{run}} may be filled in"]
            ) from None
        if not Path(ckpt).exists():
            raise SweepError([f"--checkpoint: {ckpt}: no such file"])
        ckpt = str(Path(ckpt).resolve())
    elif checkpoint is not None:
        raise SweepError(["--checkpoint: only with the learned controller in --cohort-eval"])
    return tuple(names), ckpt


def _chunks(n_patients: int, chunk: int) -> list[tuple[int, int]]:
    return [(k, min(chunk, n_patients - k)) for k in range(0, n_patients, chunk)]


def _default_chunk(n_patients: int, parallelism: int) -> int:
    return max(1, min(MAX_CHUNK, math.ceil(n_patients / max(1, parallelism))))


def _cohort_result(
    s: Scenario,
    names: Sequence[str],
    ckpt: str | None,
    parts: list[dict[str, Any]],
    chunk: int,
) -> dict[str, Any]:
    """``cohort.json``: off's and every controller's metrics over the whole cohort."""
    ev, evals = CohortEvaluator.merged(parts)
    budgets = s.budget_map()
    controllers = {REFERENCE: ev.metrics(ev.off, budgets)}
    for e in evals:
        m = ev.metrics(e, budgets)
        if e.name == s.learned_name:
            m["checkpoint"] = ckpt
        controllers[e.name] = m
    parts = sorted(parts, key=lambda p: p["first_patient"])
    return {
        "schema": SWEEP_SCHEMA,
        "command": "cohort",
        "scenario": s.name,
        "seed": s.seed,
        "held_out_seed": s.held_out_seed,
        "env_id": s.env_id,
        "evaluated": list(names),
        "checkpoint": ckpt,
        "complete": True,
        "n_patients": ev.n,
        "chunk": chunk,
        "episodes_per_patient": s.evaluation.episodes,
        "cost_names": ev.cost_names,
        "budgets": budgets,
        "confidence_interval": "95 % Student-t across held-out patients",
        "reference": REFERENCE,
        "controllers": controllers,
        "chunks": [
            {
                "first_patient": p["first_patient"],
                "n": p["n"],
                "wall_s": p["wall_s"],
                "seconds": p["seconds"],
                "worker": p["worker"],
            }
            for p in parts
        ],
        "versions": versions(),
    }


def evaluate_cohort(
    s: Scenario,
    controller: str | Sequence[str],
    n_patients: int,
    chunk: int | None = None,
    backend: str | Backend = "local",
    *,
    checkpoint: str | Path | None = None,
    workers: int | None = None,
    address: str | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Evaluate ``controller`` (a name, or several) and off, the reference, on held-out
    patients ``0 .. n_patients - 1`` of ``s``, ``chunk`` patients per task (default: one chunk
    per worker): ``cohort.json``'s content, every controller's metrics as in ``summary.json``."""
    progress = progress or QuietProgress()
    names, ckpt = check_cohort(s, controller, n_patients, chunk, checkpoint)
    be = make_backend(backend, workers, address)
    try:
        chunk = chunk or _default_chunk(n_patients, be.parallelism)
        sc = _cohort_scenario(s)
        tasks = [_ChunkTask("", sc, names, ckpt, k, n) for k, n in _chunks(n_patients, chunk)]
        progress.start("cohort", f"cohort x {n_patients}", n_patients, "patients")
        parts = []
        for i, res, err in be.imap(_chunk_task, tasks):
            if err is not None:
                t = tasks[i]
                raise RunError(
                    f"patients {t.first_patient}-{t.first_patient + t.n - 1}: {_one_line(err)}"
                ) from err
            parts.append(res)
            progress.advance("cohort", res["n"])
        progress.finish("cohort")
    finally:
        if be is not backend:
            be.close()
    return _cohort_result(s, names, ckpt, parts, chunk)


# ---- the sweep -----------------------------------------------------------------------------
@dataclass
class CohortSpec:
    """A sweep of cohort evaluations instead of full runs (``--cohort-eval``)."""

    controllers: str | Sequence[str]
    """Names, or one comma-separated string (off, the reference, is always evaluated)."""
    n_patients: int
    chunk: int | None = None
    checkpoint: str | Path | None = None
    """The policy for ``learned``; ``{seed}`` and ``{run}`` in the path are filled in per run
    (``sweeps/q/seed{seed}/training/checkpoint.pt``: each seed's own policy)."""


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
        from neuromod.sweep_report import aggregate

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


def _write_html(sweep_dir: Path, data: dict[str, Any], progress: Progress) -> Path | None:
    from neuromod.sweep_report import write_html

    try:
        return write_html(sweep_dir, data)
    except Exception as e:  # the numbers are in sweep.json whatever happens to the page
        progress.note(f"sweep.html skipped: {_one_line(e)}")
        return None


__all__ = [
    "BACKENDS",
    "CohortEvaluator",
    "CohortSpec",
    "LocalBackend",
    "RayBackend",
    "RunSpec",
    "SequentialBackend",
    "SweepError",
    "SweepResult",
    "evaluate_cohort",
    "make_backend",
    "parse_seeds",
    "parse_setting",
    "parse_value",
    "plan",
    "run_name",
    "sweep",
]
