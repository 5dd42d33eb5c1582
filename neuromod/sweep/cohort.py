"""Large cohorts (:func:`evaluate_cohort`, ``sweep(..., cohort=CohortSpec(...))``): patients
``k .. k + chunk - 1`` of the held-out seed are one task (a batched simulation of ``chunk``
patients, ``first_patient=k``): each patient's
model, noise and calibration depend only on (seed, k), so the chunks concatenated equal one
big batch, bit for bit (the learned policy's matrix products aside, which may round
differently for another batch size), and the metrics are those
:class:`~neuromod.runner.NeuromodEvaluator` computes for a run.

A chunk is evaluated by the runner's own :class:`~neuromod.runner.NeuromodEvaluator`, built
with its public ``first_patient`` (:func:`chunk_evaluator`); the chunks are put together in
:func:`_merged_evaluator` with the runner's public :meth:`Evaluation.concat
<neuromod.runner.Evaluation.concat>` and :meth:`NeuromodEvaluator.for_scoring
<neuromod.runner.NeuromodEvaluator.for_scoring>`."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.runner import (
    REFERENCE,
    Accumulator,
    Evaluation,
    NeuromodEvaluator,
    NullRecorder,
    Progress,
    QuietProgress,
    RunError,
    controller_params,
    versions,
)
from neuromod.scenario import LEARNED, Scenario
from neuromod.sweep.backends import Backend, make_backend
from neuromod.sweep.common import SWEEP_SCHEMA, SweepError, _one_line
from neuromod.sweep.worker import _single_threaded, _worker_id

MAX_CHUNK = 4096
"""Patients simulated together in one task at most (the envs' batch limit)."""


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


def chunk_evaluator(s: Scenario, first_patient: int, n: int) -> NeuromodEvaluator:
    """:class:`NeuromodEvaluator` on held-out patients ``first_patient .. + n`` (one chunk)."""
    return NeuromodEvaluator(
        s, NullRecorder(), QuietProgress(), num_envs=int(n), first_patient=int(first_patient)
    )


# ---- the chunks put together -----------------------------------------------------------------
def _merged_evaluator(parts: list[dict[str, Any]]) -> tuple[NeuromodEvaluator, list[Evaluation]]:
    """An evaluator over the chunks put together (in patient order), for ``metrics``,
    and each controller's evaluation over them."""
    parts = sorted(parts, key=lambda p: p["first_patient"])
    first = parts[0]
    off = Evaluation.concat(
        [
            Evaluation(REFERENCE, p["off"], p["off_params"], extra=p.get("off_extra") or {})
            for p in parts
        ]
    )
    ev = NeuromodEvaluator.for_scoring(
        sum(p["n"] for p in parts),
        off=off,
        teed_cdbs=first["teed_cdbs"],
        amplitude_cdbs=first["amplitude_cdbs"],
        cost_names=first["cost_names"],
        dt_s=first["dt_s"],
    )
    evals = [
        Evaluation.concat(
            [Evaluation(label, *p["evals"][label][:2], extra=p["evals"][label][2]) for p in parts]
        )
        for label in first["evals"]
    ]
    return ev, evals


class _DeprecatedCohortEvaluator:
    """What ``neuromod.sweep.CohortEvaluator`` was: ``CohortEvaluator(s, first_patient, n)``
    (now :func:`chunk_evaluator`, a plain :class:`NeuromodEvaluator`) and
    ``CohortEvaluator.merged(parts)`` (now :func:`_merged_evaluator`). Deprecated: reached
    only through ``neuromod.sweep.CohortEvaluator``, which warns."""

    def __new__(cls, s: Scenario, first_patient: int, n: int) -> NeuromodEvaluator:  # type: ignore[misc]
        return chunk_evaluator(s, first_patient, n)

    merged = staticmethod(_merged_evaluator)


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
    ev = chunk_evaluator(s, task.first_patient, task.n)
    seconds = {"build": time.perf_counter() - t0}  # the patients, their calibration
    off = ev.evaluate(REFERENCE, make_controller(REFERENCE, None, limits=ev.limits, dt_s=ev.dt_s))
    seconds[REFERENCE] = time.perf_counter() - t0 - sum(seconds.values())
    evals: dict[str, tuple[Accumulator, dict[str, Any], dict[str, Any]]] = {}
    for name in task.controllers:
        if name == REFERENCE:
            continue
        t1 = time.perf_counter()
        if name == LEARNED:
            done = ev.evaluate(s.learned_name, load_learned(task.checkpoint))
        else:
            p = controller_params(s.resolved(), name)
            done = ev.evaluate(
                name, make_controller(name, p, limits=ev.limits, dt_s=ev.dt_s, program=ev.program)
            )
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
    ev, evals = _merged_evaluator(parts)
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
