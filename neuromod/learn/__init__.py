"""The constrained actor-critic learners (torch): PPO-Lag and A2C-Lag (on-policy), TD3-Lag
(off-policy).

    >>> from neuromod.learn import PPOLagConfig, train
    >>> result = train(PPOLagConfig(total_env_steps=200_000), "neuromod/ParkinsonBeta-v0",
    ...                {"calibration_s": 10}, out_dir="runs/ppo")              # doctest: +SKIP
    >>> result.controller.act(obs)                                          # doctest: +SKIP

Read in this order: ``config`` (every hyperparameter), ``trainer`` (the loop, ``train``), ``ppo_lag`` /
``a2c_lag`` (each algorithm's update, top to bottom), then the shared parts: ``rollout``
(storage and collection), ``gae``, ``networks``, ``lagrangian`` (channels, cost units, the
accountant), ``normalize``, ``checkpoint``, ``env``, ``runfolder`` (what both loops set up,
save and return the same way). TD3-Lag: ``offpolicy`` (its loop),
``td3_lag`` (its networks and update), ``replay`` (the buffer). ``docs/learner.md`` has the
equations.
"""

from neuromod.learn.config import (
    CONFIGS,
    NEUROMOD_BUDGETS,
    WALKER_BUDGETS,
    A2CLagConfig,
    ConfigError,
    LearnerConfig,
    PPOLagConfig,
    TD3LagConfig,
)
from neuromod.learn.gae import gae
from neuromod.learn.runfolder import TrainResult
from neuromod.learn.trainer import TRAINING_FIELDS, train

__all__ = [
    "CONFIGS",
    "NEUROMOD_BUDGETS",
    "TRAINING_FIELDS",
    "WALKER_BUDGETS",
    "A2CLagConfig",
    "ConfigError",
    "LearnerConfig",
    "PPOLagConfig",
    "TD3LagConfig",
    "TrainResult",
    "gae",
    "train",
]
