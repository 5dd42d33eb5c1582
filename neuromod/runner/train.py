"""Training the scenario's learner on the training cohort (``neuromod.learn``)."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuromod.runner.base import Progress, RunError
from neuromod.runner.build import env_kwargs, learner_config, make_env
from neuromod.scenario import Scenario


@dataclass
class TrainOutcome:
    """What training left: the checkpoint to evaluate, final multipliers and their history."""

    checkpoint: Path
    lambdas: dict[str, float]
    lambda_trajectory: list[tuple[int, dict[str, float]]]
    """(update, multipliers after it) for every update."""
    updates: int
    env_steps: int
    wall_s: float


def train_learner(s: Scenario, run_dir: Path, recorder: Any, progress: Progress) -> TrainOutcome:
    """Train the scenario's learner on the training cohort; checkpoints go to run_dir/training."""
    try:
        from neuromod.learn import train
    except ImportError as e:
        raise RunError(
            f"learner.algo = {s.learner.algo!r} needs neuromod.learn.train, which is not "
            f"available ({e})"
        ) from None
    cfg = learner_config(s)
    out = run_dir / "training"
    out.mkdir(parents=True, exist_ok=True)
    total = int(math.ceil(cfg.total_env_steps / cfg.steps_per_update) * cfg.steps_per_update)
    progress.note(f"building the training cohort ({cfg.num_envs} envs)")
    env = make_env(s, "train", cfg.num_envs) if not s.is_walker else s.env_id
    kwargs = {} if not s.is_walker else env_kwargs(s, "train")
    progress.start("train", f"train {s.learner.algo}", total, "env-steps")

    def on_update(metrics: dict[str, Any]) -> None:
        progress.update("train", float(metrics.get("env_steps", 0)))
        recorder.log_training(int(metrics.get("update", 0)), metrics)

    t0 = time.perf_counter()
    try:
        result = train(cfg, env, kwargs, out_dir=out, progress=on_update)
    except ValueError as e:  # ConfigError (a ValueError) names the learner field
        raise RunError(str(e)) from None
    wall = time.perf_counter() - t0
    progress.finish("train")
    ckpt = result.checkpoint_path
    if ckpt is None:
        raise RunError(f"training wrote no checkpoint under {out}")
    traj = [(int(m["update"]), dict(m["lambda"])) for m in result.metrics]
    return TrainOutcome(
        checkpoint=Path(ckpt),
        lambdas=dict(result.accountant.multipliers),
        lambda_trajectory=traj,
        updates=int(result.updates),
        env_steps=int(result.env_steps),
        wall_s=wall,
    )


def _training_summary(s: Scenario, t: TrainOutcome, run_dir: Path) -> dict[str, Any]:
    return {
        "algo": s.learner.algo,
        "accountant": s.learner.accountant,
        "env_steps": t.env_steps,
        "updates": t.updates,
        "wall_s": round(t.wall_s, 3),
        "checkpoint": os.path.relpath(t.checkpoint, run_dir),
        "lambdas_final": t.lambdas,
    }
