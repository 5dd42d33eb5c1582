"""Turning what the caller hands ``train`` into a vector env the collector can step.

The neuromodulation ids have a native batched entry point (``gymnasium.make_vec`` gives one
``NeuromodVectorEnv`` behind its batched shield); any other id, a single-env factory or a
single env is vectorised with gymnasium's ``SyncVectorEnv`` in SAME_STEP autoreset mode, so
a truncated step carries its final observation in ``info["final_obs"]``. A ``VectorEnv``
handed in is used as it is, in whichever autoreset mode it has (the collector handles
SAME_STEP and NEXT_STEP).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv

EnvSource = str | Callable[..., gym.Env | VectorEnv] | gym.Env | VectorEnv
"""An env id, a factory (called with ``env_kwargs``), an env or a vector env."""


def make_vector_env(
    source: EnvSource, env_kwargs: dict[str, Any] | None, num_envs: int
) -> VectorEnv:
    """A ``VectorEnv`` with ``num_envs`` copies (unless ``source`` already is a vector env)."""
    kwargs = dict(env_kwargs or {})
    if isinstance(source, VectorEnv):
        return source
    if isinstance(source, gym.Env):
        if num_envs != 1:
            raise ValueError("a single env instance gives one env; pass a factory for more")
        return gym.vector.SyncVectorEnv([lambda: source], autoreset_mode=AutoresetMode.SAME_STEP)
    if isinstance(source, str):
        import neuromod.envs  # noqa: F401  (registers the neuromod ids)

        spec = gym.spec(source)
        if spec.vector_entry_point is not None:
            return gym.make_vec(source, num_envs=num_envs, **kwargs)
        return gym.make_vec(
            source,
            num_envs=num_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            **kwargs,
        )
    if callable(source):
        made = source(**kwargs)
        if isinstance(made, VectorEnv):
            return made
        if not isinstance(made, gym.Env):
            raise TypeError(f"the env factory returned {type(made).__name__}, not a gymnasium env")
        fns = [lambda made=made: made] + [lambda: source(**kwargs)] * (num_envs - 1)
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    raise TypeError(f"cannot make an env from {type(source).__name__}")


def episode_limit(env: VectorEnv) -> int | None:
    """The env's time limit in steps (``spec.max_episode_steps``), None when it has none."""
    spec = getattr(env, "spec", None)
    limit = getattr(spec, "max_episode_steps", None)
    if limit is None and hasattr(env, "envs") and env.envs:
        limit = getattr(getattr(env.envs[0], "spec", None), "max_episode_steps", None)
    return int(limit) if limit else None


def resolve_env_state(
    env_state: str, cost_mode: str, env: VectorEnv, field: str, steps: int
) -> str:
    """The run's env-state mode ("auto": "pickle" where the env pickles whole, else
    "reseed"), refusing per-episode budgets that a "reseed" run could not price.

    "reseed" restarts every env at each rollout (epoch); a per-episode cost is counted when
    an episode ends. With rollouts shorter than the time limit an episode that survives is
    cut before it ends and never counted, so the price sees only the episodes that failed
    early, and a policy that survives runs unpriced. Raises :class:`ConfigError` naming
    ``field`` (the rollout or epoch length, ``steps``).
    """
    from neuromod.learn.config import ConfigError

    if env_state == "auto":
        env_state = "pickle" if pickles_whole_state(env) else "reseed"
    limit = episode_limit(env)
    if cost_mode == "per_episode" and env_state == "reseed" and limit and steps < limit:
        raise ConfigError(
            f"learner.{field}: {steps!r} is not allowed with per-episode budgets on an env "
            f'reseeded every rollout (env_state "reseed"); (allowed: >= {limit}, the '
            "episode's time limit, so that every episode that survives is counted)"
        )
    return env_state


def autoreset_mode(env: VectorEnv) -> AutoresetMode:
    """The env's autoreset mode (gymnasium's default, NEXT_STEP, when it does not say)."""
    mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    mode = AutoresetMode(mode) if not isinstance(mode, AutoresetMode) else mode
    if mode == AutoresetMode.DISABLED:
        raise ValueError("the learner needs an autoresetting vector env (SAME_STEP or NEXT_STEP)")
    return mode


def pickles_whole_state(env: VectorEnv) -> bool:
    """True for envs known to pickle with their whole state (the neuromodulation envs)."""
    from neuromod.envs.neuromod_env import NeuromodVectorEnv

    return isinstance(env.unwrapped, NeuromodVectorEnv)


def action_box(env: VectorEnv) -> tuple[np.ndarray, np.ndarray]:
    """The single env's action bounds, float64."""
    space = env.single_action_space
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"the learner needs a Box action space, got {space}")
    return np.asarray(space.low, np.float64).reshape(-1), np.asarray(
        space.high, np.float64
    ).reshape(-1)


def observation_dim(env: VectorEnv) -> int:
    space = env.single_observation_space
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"the learner needs a Box observation space, got {space}")
    return int(np.prod(space.shape))


def cost_names(env: VectorEnv) -> list[str]:
    names = env.metadata.get("cost_names")
    if not names:
        raise ValueError(
            'the env reports no metadata["cost_names"]; the constrained learner needs costs '
            'in info["cost"] with their names there'
        )
    return [str(n) for n in names]
