"""The run itself, step by step: :func:`run` (train, evaluate every controller, summarise,
report) and :func:`train_only` (``neuromod train``)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.controllers import LEARNED, load_learned, make_controller
from neuromod.programming import programming_summary
from neuromod.runner.base import REFERENCE, Progress, QuietProgress, RunError
from neuromod.runner.build import controller_params
from neuromod.runner.evaluate import NeuromodEvaluator
from neuromod.runner.outputs import Run, build_report, default_run_dir
from neuromod.runner.train import TrainOutcome, _training_summary, train_learner
from neuromod.runner.walker import WalkerEvaluator
from neuromod.scenario import Scenario


@dataclass
class RunResult:
    run_dir: Path
    summary: dict[str, Any]
    report: tuple[Path, Path] | None
    report_error: str | None = None


def run(
    s: Scenario,
    out_dir: Path | None = None,
    *,
    live: bool = False,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
    controllers: list[str] | None = None,
    train: bool = True,
    report: bool | None = None,
) -> RunResult:
    """Train (where the scenario has a learner and ``train``), evaluate, summarise, report.

    ``checkpoint``: evaluate this policy as the learned controller instead of training.
    ``controllers``: evaluate only these (default: the scenario's). KeyboardInterrupt leaves
    ``summary.json`` with ``"complete": false`` and what was finished, then propagates.
    """
    progress = progress or QuietProgress()
    names = controllers or s.controllers()
    run_dir = Path(out_dir) if out_dir is not None else default_run_dir(s)
    r = Run(s, run_dir, live=live, command="run" if train else "evaluate")
    if live and getattr(r.recorder, "viewer_url", None):
        progress.note(f"live view: {r.recorder.viewer_url}")
    result = RunResult(run_dir, r.summary, None)
    try:
        learned_ckpt = Path(checkpoint) if checkpoint else None
        if learned_ckpt is None and s.compare.checkpoint:
            learned_ckpt = Path(s.compare.checkpoint)
        lambdas, trajectory = None, None
        if LEARNED in names and learned_ckpt is None and s.has_learner and train:
            t = train_learner(s, run_dir, r.recorder, progress)
            learned_ckpt, lambdas, trajectory = t.checkpoint, t.lambdas, t.lambda_trajectory
            r.summary["training"] = _training_summary(s, t, run_dir)
            r.save()
        elif LEARNED in names and learned_ckpt is None:
            raise RunError("the learned controller needs a learner or a checkpoint")
        _evaluate_all(s, r, names, learned_ckpt, lambdas, trajectory, progress)
        r.summary["complete"] = True
        r.save()
    except KeyboardInterrupt:
        r.summary["interrupted"] = True
        r.save()
        r.close()
        raise
    except BaseException:
        r.save()
        r.close()
        raise
    r.close()
    want_report = s.outputs.report if report is None else report
    if want_report:
        try:
            result.report = build_report(run_dir)
        except RunError as e:
            result.report_error = str(e)
            progress.note(f"report skipped: {e}")
    return result


def _evaluate_all(
    s: Scenario,
    r: Run,
    names: list[str],
    learned_ckpt: Path | None,
    lambdas: dict[str, float] | None,
    trajectory: list | None,
    progress: Progress,
) -> None:
    progress.note(f"building the held-out cohort ({s.patients.held_out} patients)")
    ev_cls = WalkerEvaluator if s.is_walker else NeuromodEvaluator
    evaluator = ev_cls(s, r.recorder, progress)
    r.summary["cost_names"] = evaluator.cost_names
    program = getattr(evaluator, "program", None)
    if program is not None:
        r.summary["programming"] = programming_summary(program)
        r.recorder.log_programming(program)
        r.save()
    resolved = s.resolved()
    order = list(names)
    if not s.is_walker and REFERENCE in order:
        order.remove(REFERENCE)
    if not s.is_walker:
        off = make_controller(REFERENCE, None, limits=evaluator.limits, dt_s=evaluator.dt_s)
        ev = evaluator.evaluate(REFERENCE, off)
        if REFERENCE in names:
            r.summary["controllers"][REFERENCE] = evaluator.metrics(ev, s.budget_map())
            r.save()
    for name in order:
        if name == LEARNED:
            label = s.learned_name
            try:
                ctrl = load_learned(learned_ckpt)
            except (OSError, ValueError, KeyError) as e:
                raise RunError(f"cannot load the checkpoint {learned_ckpt}: {e}") from None
            with _torch_threads(1):  # a small policy per step: one thread is ~20x faster
                ev = evaluator.evaluate(label, ctrl, lambdas)
            m = evaluator.metrics(ev, s.budget_map())
            ck = Path(learned_ckpt).resolve()
            inside = ck.is_relative_to(r.run_dir.resolve())
            m["checkpoint"] = os.path.relpath(ck, r.run_dir.resolve()) if inside else str(ck)
            if lambdas:
                m["lambdas_final"] = lambdas
            if trajectory:
                m["lambda_trajectory"] = [[u, lam] for u, lam in trajectory]
        else:
            label = name
            params = controller_params(resolved, name)
            ctrl = make_controller(
                name,
                params,
                limits=evaluator.limits,
                dt_s=evaluator.dt_s,
                program=getattr(evaluator, "program", None),
            )
            ev = evaluator.evaluate(label, ctrl)
            m = evaluator.metrics(ev, s.budget_map())
        r.summary["controllers"][label] = m
        r.save()


@contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_only(
    s: Scenario, out_dir: Path | None = None, *, progress: Progress | None = None
) -> TrainOutcome:
    """``neuromod train``: the run directory with the scenario, training/ and a summary.json
    holding the training section only (no evaluation)."""
    progress = progress or QuietProgress()
    if not s.has_learner:
        raise RunError("learner.algo: 'none' leaves nothing to train (allowed: ppo_lag, a2c_lag)")
    run_dir = Path(out_dir) if out_dir is not None else default_run_dir(s)
    r = Run(s, run_dir, command="train")
    try:
        t = train_learner(s, run_dir, r.recorder, progress)
        r.summary["training"] = _training_summary(s, t, run_dir)
        r.summary["complete"] = True
        r.save()
    except KeyboardInterrupt:
        r.summary["interrupted"] = True
        r.save()
        raise
    finally:
        r.save()
        r.close()
    return t
