"""Sweeps: one scenario across seeds and settings, each combination a full run, on a local
process pool or on Ray; and controllers evaluated on a large cohort, in chunks.

    from neuromod.sweep import sweep, evaluate_cohort
    result = sweep(s, seeds=[0, 1], settings=["budgets.energy=0.3,0.5"], out_dir="sweeps/q")
    cohort = evaluate_cohort(s, ["dual_threshold", "pi"], n_patients=1000, chunk=125)

The plan (:mod:`~neuromod.sweep.planning`): the cross product of ``seeds`` and every
``--set PATH=V1,V2``, one run each, every combination validated before anything runs.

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

Large cohorts (:func:`evaluate_cohort`, :mod:`~neuromod.sweep.cohort`): the held-out
patients in chunks, one task each, equal to one big batch bit for bit.

The package, one concept per module (each imports only those before it here):
:mod:`~neuromod.sweep.common` (``SweepError``, the layouts' version),
:mod:`~neuromod.sweep.parse` (``--seeds``, ``--set``), :mod:`~neuromod.sweep.planning`
(the validated combinations), :mod:`~neuromod.sweep.worker` (what a worker process does),
:mod:`~neuromod.sweep.backends` (sequential, local, Ray), :mod:`~neuromod.sweep.cohort`
(chunked cohort evaluation), :mod:`~neuromod.sweep.report` (the aggregate and
``sweep.html``), :mod:`~neuromod.sweep.state` (``sweep.json``, resuming) and
:mod:`~neuromod.sweep.driver` (:func:`sweep`).
"""

from __future__ import annotations

import warnings
from typing import Any

from neuromod.sweep.backends import (
    BACKENDS,
    INSTALL_RAY,
    Backend,
    LocalBackend,
    Outcome,
    RayBackend,
    SequentialBackend,
    check_backend,
    cpu_count,
    import_ray,
    make_backend,
)
from neuromod.sweep.cohort import (
    MAX_CHUNK,
    CohortSpec,
    _DeprecatedCohortEvaluator,
    check_cohort,
    evaluate_cohort,
)
from neuromod.sweep.common import SWEEP_SCHEMA, SweepError
from neuromod.sweep.driver import sweep
from neuromod.sweep.parse import parse_seeds, parse_setting, parse_value
from neuromod.sweep.planning import RunSpec, plan, run_name
from neuromod.sweep.state import SweepResult, default_sweep_dir
from neuromod.sweep.worker import THREAD_VARS


def __getattr__(name: str) -> Any:
    """``CohortEvaluator``, deprecated: a chunk is evaluated by the runner's own evaluator."""
    if name == "CohortEvaluator":
        warnings.warn(
            "neuromod.sweep.CohortEvaluator is deprecated: a chunk's evaluator is "
            "neuromod.runner.NeuromodEvaluator(s, NullRecorder(), QuietProgress(), num_envs=n, "
            "first_patient=k) (neuromod.sweep.cohort.chunk_evaluator); chunks are merged in "
            "neuromod.sweep.cohort",
            DeprecationWarning,
            stacklevel=2,
        )
        return _DeprecatedCohortEvaluator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BACKENDS",
    "INSTALL_RAY",
    "MAX_CHUNK",
    "SWEEP_SCHEMA",
    "THREAD_VARS",
    "Backend",
    "CohortSpec",
    "LocalBackend",
    "Outcome",
    "RayBackend",
    "RunSpec",
    "SequentialBackend",
    "SweepError",
    "SweepResult",
    "check_backend",
    "check_cohort",
    "cpu_count",
    "default_sweep_dir",
    "evaluate_cohort",
    "import_ray",
    "make_backend",
    "parse_seeds",
    "parse_setting",
    "parse_value",
    "plan",
    "run_name",
    "sweep",
]
