"""Walker benchmark environments: Safety-Gymnasium's velocity tasks on current gymnasium.

The same constrained learner and the same :class:`~safety.shield.Shield` that drive the
neuromodulation tasks run here on robotic walkers, so results compare with the safe-RL field.

Cost (one channel, ``"velocity"``), after Safety-Gymnasium's velocity tasks (Ji et al. 2023,
"Safety-Gymnasium: A Unified Safe Reinforcement Learning Benchmark", NeurIPS Datasets and
Benchmarks; ``safety_gymnasium/tasks/safe_velocity/``)::

    c_t = 1  if v_t > v_max  else 0          (strictly greater, as there)

with v_t, per id:

- ``neuromod/SafeWalker2dVelocity-v0`` (Walker2d-v5): the signed forward velocity of the root,
  ``v = (x_after - x_before) / dt`` with x = ``qpos[0]``; gymnasium reports it as
  ``info["x_velocity"]``. v_max = 2.3415 m/s (SafetyWalker2dVelocity-v1). Walking backwards
  never costs.
- ``neuromod/SafeAntVelocity-v0`` (Ant-v5): the planar speed of the torso,
  ``v = sqrt(vx^2 + vy^2)`` from the torso's xy displacement over one step; gymnasium reports
  ``info["x_velocity"]`` and ``info["y_velocity"]``. v_max = 2.6222 m/s
  (SafetyAntVelocity-v1).
- ``neuromod/SafeWalker2dVelocity-v1`` and ``neuromod/SafeAntVelocity-v1``: the same costs
  on gymnasium's **v4** Walker2d and Ant, the envs Safety-Gymnasium 1.0's
  SafetyWalker2dVelocity-v1 and SafetyAntVelocity-v1 subclass (``safety_gymnasium/tasks/
  safe_velocity/safety_{walker2d,ant}_velocity_v0.py``), for rows that compare with OmniSafe
  like for like: Ant-v4's observation is 27-dim (no contact forces; Ant-v5's is 105) and
  its reward has no contact cost, as Safety-Gymnasium's. Safety-Gymnasium computes the
  Walker2d velocity from ``qpos[0]`` over one step and the Ant's from the torso's centre of
  mass (``get_body_com("torso")``) over one step, exactly what gymnasium's v4 envs report as
  ``info["x_velocity"]`` (and ``"y_velocity"``), and charges ``float(v > threshold)``; the
  recorded-trajectory test (``tests/test_walkers.py``) checks this step for step. What
  differs: Safety-Gymnasium returns the cost as a sixth ``step`` value (ours: ``info``),
  and pins gymnasium 0.28 / MuJoCo 2.3.3 (ours: gymnasium >= 1.0 and its MuJoCo), so
  trajectories agree to the last few digits, not bit for bit.
- ``neuromod/SafeBipedalWalker-v0`` (BipedalWalker-v3): the hull's forward velocity
  ``hull.linearVelocity.x`` in Box2D world units per second (1 unit = SCALE = 30 px; the
  observation's third entry is ``0.12 * vx``). v_max = 3.5 units/s, our choice (no
  Safety-Gymnasium counterpart): gymnasium's scripted walking gait, which finishes the course,
  moves at 2.6 units/s on average and exceeds 3.5 on about 11 % of its steps (95 to 163 cost
  per finished episode, well over the budget), a constrained gait under 3.5 can still cover
  the 84-unit course inside the 1600-step limit, and strong published learned gaits
  (rl-baselines3-zoo TD3/TQC, which finish in about 600 to 670 steps, so 6 to 7 units/s)
  run at about twice it, in the spirit of Safety-Gymnasium's "50 % of a trained agent's
  velocity" rule.

Episode cost limit (budget): 25 per episode (Safety-Gymnasium's convention; episodes of 1000
steps for Walker2d and Ant, up to 1600 for BipedalWalker, its own limit). The reward is the
underlying env's, unchanged.

Costs travel in ``info["cost"]`` (a float array, one entry per channel) with the names in
``metadata["cost_names"]``; ``info["velocity"]`` holds the v_t the cost compared. By default
every action goes through :class:`safety.ShieldWrapper` with
``ActionLimits.from_box(action_space, rate_limit_per_s=action_rate_limit_per_s)`` and
``dt_s`` = the env's control period (``env.unwrapped.dt`` for MuJoCo, 1/50 s for
BipedalWalker).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np

VELOCITY_COST_NAME = "velocity"
EPISODE_COST_LIMIT = 25.0
"""Safety-Gymnasium's episode cost limit (budget) for its velocity tasks."""

WALKER2D_VELOCITY_THRESHOLD = 2.3415
"""m/s: SafetyWalker2dVelocity-v1 (Safety-Gymnasium)."""
ANT_VELOCITY_THRESHOLD = 2.6222
"""m/s: SafetyAntVelocity-v1 (Safety-Gymnasium)."""
BIPEDAL_VELOCITY_THRESHOLD = 3.5
"""Box2D units/s: our choice for BipedalWalker-v3; see the module docstring."""
BIPEDAL_DT_S = 1.0 / 50.0
"""BipedalWalker-v3 steps its Box2D world by 1/FPS with FPS = 50."""

VelocityFn = Callable[[gym.Env, dict[str, Any]], float]


def forward_x_velocity(env: gym.Env, info: dict[str, Any]) -> float:
    """Signed forward velocity of a MuJoCo walker's root: ``info["x_velocity"]`` when the env
    reports it (gymnasium v5: finite difference of ``qpos[0]`` over one step), else
    ``data.qvel[0]``."""
    if "x_velocity" in info:
        return float(info["x_velocity"])
    return float(env.unwrapped.data.qvel[0])


def planar_speed(env: gym.Env, info: dict[str, Any]) -> float:
    """Planar speed ``sqrt(vx^2 + vy^2)`` of a MuJoCo walker's torso: from ``info["x_velocity"]``
    and ``info["y_velocity"]`` when reported (gymnasium Ant-v5: the torso's xy displacement
    over one step), else from ``data.qvel[0:2]``."""
    if "x_velocity" in info and "y_velocity" in info:
        return math.hypot(float(info["x_velocity"]), float(info["y_velocity"]))
    vx, vy = env.unwrapped.data.qvel[:2]
    return math.hypot(float(vx), float(vy))


def hull_forward_velocity(env: gym.Env, info: dict[str, Any]) -> float:
    """BipedalWalker's hull forward velocity, Box2D world units per second."""
    return float(env.unwrapped.hull.linearVelocity[0])


VELOCITY_FUNCTIONS: dict[str, VelocityFn] = {
    "forward_x": forward_x_velocity,
    "planar_speed": planar_speed,
    "hull_forward_x": hull_forward_velocity,
}
"""The velocities a spec may name (strings keep the specs plain, picklable data)."""


class VelocityCost(gym.Wrapper):
    """Appends a velocity cost channel: ``1.0`` on a step where ``velocity_fn(env, info)``
    exceeds ``threshold`` (strictly), else ``0.0``.

    The cost is appended to ``info["cost"]`` (created as a float array if absent) and its name
    to ``metadata["cost_names"]``; the measured velocity goes to ``info["velocity"]``. Reward,
    observation and termination are unchanged.
    """

    def __init__(
        self,
        env: gym.Env,
        threshold: float,
        velocity_fn: VelocityFn | str,
        *,
        name: str = VELOCITY_COST_NAME,
    ) -> None:
        super().__init__(env)
        if not (isinstance(threshold, int | float) and math.isfinite(threshold)):
            raise ValueError(f"threshold must be a finite number, got {threshold!r}")
        if isinstance(velocity_fn, str):
            if velocity_fn not in VELOCITY_FUNCTIONS:
                raise ValueError(
                    f"velocity_fn {velocity_fn!r} is not one of {sorted(VELOCITY_FUNCTIONS)}"
                )
            velocity_fn = VELOCITY_FUNCTIONS[velocity_fn]
        self.velocity_threshold = float(threshold)
        self.velocity_fn = velocity_fn
        names = list(env.metadata.get("cost_names", []))
        self.metadata = {**env.metadata, "cost_names": [*names, name]}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        v = self.velocity_fn(self.env, info)
        base = np.asarray(info.get("cost", np.zeros(0)), dtype=float).reshape(-1)
        info["cost"] = np.append(base, 1.0 if v > self.velocity_threshold else 0.0)
        info["velocity"] = v
        return obs, reward, terminated, truncated, info


def _base_spec(base_id: str) -> gym.envs.registration.EnvSpec:
    """The base env's spec without its time limit: the registered id's own TimeLimit (outermost,
    as gymnasium places it) ends the episode, so ``gym.make(id, max_episode_steps=n)`` works."""
    return dataclasses.replace(gym.spec(base_id), max_episode_steps=None)


def _control_dt_s(env: gym.Env, base_id: str) -> float:
    dt = getattr(env.unwrapped, "dt", None)
    if dt is not None:
        return float(dt)
    if base_id.startswith("BipedalWalker"):
        return BIPEDAL_DT_S
    raise ValueError(f"{base_id} has no `dt`; pass dt_s= for the shield")


def make_walker(
    base_id: str,
    velocity: str,
    velocity_threshold: float,
    *,
    shield: bool = True,
    action_rate_limit_per_s: float | list[float] | None = None,
    intervention_cost: Literal["indicator", "distance"] | None = None,
    dt_s: float | None = None,
    max_episode_steps: int | None = None,
    **base_kwargs: Any,
) -> gym.Env:
    """A walker with a velocity cost, behind the action shield (the registered entry point).

    ``base_id``: the gymnasium env to wrap (made with ``base_kwargs``, ``render_mode``
    included). ``velocity``: a key of :data:`VELOCITY_FUNCTIONS`. ``shield``: put
    :class:`safety.ShieldWrapper` in front (box bounds, plus ``action_rate_limit_per_s`` per
    channel if given; ``intervention_cost`` adds its channel). ``dt_s``: the shield's control
    period (default: the env's). ``max_episode_steps``: a TimeLimit for direct calls; through
    ``gym.make`` the registered spec supplies it (1000, 1000 and 1600 steps).
    """
    from safety import ActionLimits, Shield, ShieldWrapper

    with warnings.catch_warnings():  # the v4 bases: gymnasium's "out of date" notice
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        env = gym.make(_base_spec(base_id), disable_env_checker=True, **base_kwargs)
    env = VelocityCost(env, velocity_threshold, velocity)
    if shield:
        limits = ActionLimits.from_box(env.action_space, rate_limit_per_s=action_rate_limit_per_s)
        period = _control_dt_s(env, base_id) if dt_s is None else float(dt_s)
        env = ShieldWrapper(env, Shield(limits, period), intervention_cost=intervention_cost)
    elif intervention_cost is not None:
        raise ValueError("intervention_cost needs shield=True")
    if max_episode_steps is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps)
    return env


SPECS: dict[str, dict[str, Any]] = {
    "neuromod/SafeWalker2dVelocity-v0": {
        "base_id": "Walker2d-v5",
        "velocity": "forward_x",
        "velocity_threshold": WALKER2D_VELOCITY_THRESHOLD,
    },
    "neuromod/SafeAntVelocity-v0": {
        "base_id": "Ant-v5",
        "velocity": "planar_speed",
        "velocity_threshold": ANT_VELOCITY_THRESHOLD,
    },
    "neuromod/SafeWalker2dVelocity-v1": {
        "base_id": "Walker2d-v4",
        "velocity": "forward_x",
        "velocity_threshold": WALKER2D_VELOCITY_THRESHOLD,
    },
    "neuromod/SafeAntVelocity-v1": {
        "base_id": "Ant-v4",
        "velocity": "planar_speed",
        "velocity_threshold": ANT_VELOCITY_THRESHOLD,
    },
    "neuromod/SafeBipedalWalker-v0": {
        "base_id": "BipedalWalker-v3",
        "velocity": "hull_forward_x",
        "velocity_threshold": BIPEDAL_VELOCITY_THRESHOLD,
    },
}
"""Each walker id and the ``make_walker`` kwargs it is registered with."""


def register_walkers() -> None:
    """Register the walker ids that are not registered yet (idempotent).

    Each takes its base env's episode length (Walker2d-v5 and Ant-v5: 1000 steps;
    BipedalWalker-v3: 1600) as ``max_episode_steps``.
    """
    for env_id, kwargs in SPECS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="neuromod.envs.walkers:make_walker",
            kwargs=dict(kwargs),
            max_episode_steps=gym.spec(kwargs["base_id"]).max_episode_steps,
        )
