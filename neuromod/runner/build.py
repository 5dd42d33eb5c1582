"""What a run builds from its scenario: the training and held-out envs (with the scenario's
estimator), a controller's parameters and the learner's config."""

from __future__ import annotations

from typing import Any

import numpy as np

from neuromod.runner.base import STIM_ON_FRACTION, RunError
from neuromod.scenario import Scenario


# ---- environments ---------------------------------------------------------------------------
def env_kwargs(s: Scenario, role: str) -> dict[str, Any]:
    """``gymnasium.make_vec`` keyword arguments for the training or the held-out cohort."""
    if s.is_walker:
        kw: dict[str, Any] = dict(s.walker.env_kwargs) if s.walker else {}
        if s.walker and s.walker.action_rate_limit_per_s is not None:
            kw["action_rate_limit_per_s"] = s.walker.action_rate_limit_per_s
        return kw
    from neuromod.loop import Scoring

    r = s.resolved()
    episode_s = r.learner.episode_s if role == "train" else r.evaluation.episode_s
    kw = {
        "seed": s.seed if role == "train" else s.held_out_seed,
        "first_patient": 0,
        "cohort": s.patients.variability,
        "sensor": r.sensor.model_dump(),
        "limits": dict(r.limits),
        "episode_s": float(episode_s),
        "calibration_s": float(s.estimator.calibration_s),
        "scoring": Scoring(
            energy_weight=float(r.objective.energy_weight),
            over_suppression_floor=float(r.objective.over_suppression_floor),
        ),
        "model_overrides": dict(s.patients.overrides),
    }
    if s.detector is not None:
        kw["detector"] = s.detector.model_dump()
    if s.programming.per_patient:
        kw["programming"] = s.programming.model_dump()
    if s.budgets.stimulations_per_hour is not None:
        kw["stimulation_on_ma"] = stimulation_on_ma(r)
    if s.is_outside_model:  # the generic id: model= names it
        kw["model"] = s.patients.model
    if s.patients.scale:
        kw["model_overrides"]["param_scale"] = dict(s.patients.scale)
    if s.patients.dt_s is not None:
        kw["dt_s"] = s.patients.dt_s
    if learner_memory(s):
        kw["memory"] = True
    if role == "train" and s.patients.randomise is not None:
        from neuromod.randomise import randomise_training_kwargs

        randomise_training_kwargs(kw, s)  # the held-out cohort is never randomised
    return kw


LEARNER_MEMORY_DEFAULT = False
"""Whether the observation carries the device's memory where ``learner.memory`` is not set
(docs/learner.md: the measurement behind it)."""


def learner_memory(s: Scenario) -> bool:
    """The scenario's ``learner.memory``, its default written out."""
    return LEARNER_MEMORY_DEFAULT if s.learner.memory is None else bool(s.learner.memory)


def stimulation_on_ma(resolved: Scenario) -> float:
    """The amplitude above which stimulation counts as on (``STIM_ON_FRACTION`` of the
    cDBS amplitude, clipped to the window): for ``stimulation_time_pct``, the stimulations
    per hour and the ``stimulation`` cost channel alike."""
    lim = resolved.stimulation_limits()
    cd = float(resolved.baselines.cdbs.amplitude_ma)
    ref = np.clip(np.full(lim.n_channels, cd), lim.lower_ma, lim.upper_ma)
    return STIM_ON_FRACTION * float(np.max(ref))


def make_env(s: Scenario, role: str, num_envs: int | None = None, first_patient: int = 0):
    """The vector env for ``role`` ("train" or "eval"): a neuromod cohort behind its batched
    shield (with the scenario's estimator settings), or walker copies (SAME_STEP autoreset).
    ``first_patient`` picks which patients of the role's cohort (chunks of a large cohort)."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    import neuromod.envs  # noqa: F401  (registers the ids)

    if num_envs is None:
        num_envs = s.resolved().learner.n_envs if role == "train" else s.patients.held_out
    kw = env_kwargs(s, role)
    if s.is_walker:
        return gym.make_vec(
            s.env_id,
            num_envs=num_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            **kw,
        )
    if first_patient:
        kw["first_patient"] = int(first_patient)
    env = gym.make_vec(s.env_id, num_envs=num_envs, **kw)
    _apply_estimator(env, s)
    if role == "train":
        env = learner_action_wrapper(env, s)
    return env


LEARNER_ACTION_DEFAULT = "feasible_box"
"""What a learner's action means where ``learner.action`` is not set (docs/learner.md: the
measurement behind it)."""


def learner_action(s: Scenario) -> str:
    """The scenario's ``learner.action``, its default written out."""
    return s.learner.action or LEARNER_ACTION_DEFAULT


def learner_action_wrapper(env: Any, s: Scenario) -> Any:
    """The training env as the learner acts on it: into the shield's box this period
    (``feasible_box``), on fractions of each programmed window (``window_fraction``) or in
    mA (``ma``)."""
    from neuromod.envs.neuromod_env import BurstAction, FeasibleBoxAction, WindowFractionAction

    kind = learner_action(s)
    if kind == "feasible_box":
        return FeasibleBoxAction(env, s.learner.box_centre)
    if kind == "burst":
        from neuromod.scenario.validation import burst_config

        return BurstAction(env, burst_config(s))  # a burst decided at each detection
    if kind == "window_fraction":
        return WindowFractionAction(env)  # the learner acts on fractions of each window
    return env


def _apply_estimator(env: Any, s: Scenario) -> None:
    """Rebuild the device's estimator with the scenario's gate where it differs from the
    default one (the env builds ``Estimator(arx, oscillator)`` with the defaults)."""
    from neuromod.estimation import Estimator

    e = s.estimator
    default = Estimator.__init__.__kwdefaults__
    if e.gate_p == default["gate_p"] and e.max_rejections == default["max_rejections"]:
        return
    apply_estimator_settings(env.unwrapped.loop, s)


def apply_estimator_settings(loop: Any, s: Scenario) -> None:
    """Give a patient loop the scenario's estimator (its innovation gate), started at the
    loop's calibrated off level."""
    from neuromod.estimation import Estimator

    e = s.estimator
    loop.estimator = Estimator(
        loop.arx,
        loop.oscillator,
        gate_p=e.gate_p,
        max_rejections=e.max_rejections,
        initial_level=loop.level_off,
        initial_var=loop.level_off_var,
    )


# ---- controllers and the learner ----------------------------------------------------------
def controller_params(resolved: Scenario, name: str) -> Any:
    """A controller's parameters: the baseline's table, or an outside controller's
    ``compare.params`` entry."""
    from neuromod.controllers import is_plugin

    if is_plugin(name):
        return resolved.compare.params.get(name, {})
    return getattr(resolved.baselines, name)


def learner_config(s: Scenario) -> Any:
    """The learner's config for this scenario (``neuromod.learn``), or RunError if absent."""
    try:
        from neuromod.learn import CONFIGS
    except ImportError as e:
        raise RunError(
            f"learner.algo = {s.learner.algo!r} needs neuromod.learn, which is not available "
            f"({e}); set learner.algo = 'none' or use a checkpoint"
        ) from None
    r = s.resolved()
    cls = CONFIGS[s.learner.algo]
    kw: dict[str, Any] = {
        "total_env_steps": int(s.learner.env_steps),
        "num_envs": int(r.learner.n_envs),
        "seed": int(s.seed),
        "accountant": s.learner.accountant,
        "budgets": s.budget_map(),
    }
    if s.is_walker:
        kw["cost_mode"] = "per_episode"
    kw.update(s.learner.config)
    if "hidden_sizes" in kw:
        kw["hidden_sizes"] = tuple(kw["hidden_sizes"])
    try:
        return cls(**kw)
    except TypeError as e:
        raise RunError(f"learner.config: {e}") from None
    except ValueError as e:  # ConfigError names the field
        raise RunError(str(e)) from None
