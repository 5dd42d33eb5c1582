"""What every learner's loop sets up, saves and returns the same way: the run folder
(:class:`RunFolder`: channels, budgets, accountant, normaliser, collector, ``config.json``,
``metrics.jsonl``, checkpoints, the noise-free evaluations), the env (:func:`opened_env`,
:func:`opened_eval_env`), resuming (:func:`resume_state`) and :class:`TrainResult`.

Both loops import it (PPO-Lag and A2C-Lag: ``neuromod.learn.trainer``; TD3-Lag:
``neuromod.learn.offpolicy``); it imports neither.
"""

from __future__ import annotations

import json
import math
import os
import pickle
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv

from neuromod.learn.checkpoint import (
    CHECKPOINT_NAME,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from neuromod.learn.config import ConfigError, LearnerConfig, TD3LagConfig
from neuromod.learn.env import (
    EnvSource,
    autoreset_mode,
    cost_names,
    episode_limit,
    make_vector_env,
    observation_dim,
    resolve_env_state,
)
from neuromod.learn.lagrangian import (
    CostWindow,
    constrained_channels,
    cost_offsets,
    cost_scales,
    make_accountant,
)
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.normalize import RunningMeanStd
from neuromod.learn.rollout import Collector
from safety import Accountant, LedgerEntry

RESUMABLE_CHANGES = ("total_env_steps", "checkpoint_every")
"""Config fields a resumed run may change (to train longer, or checkpoint more often)."""


@dataclass
class TrainResult:
    """What ``train`` returns."""

    config: LearnerConfig | TD3LagConfig
    controller: Any
    """A :class:`neuromod.controllers.learned.LearnedController`: the final policy as a controller (deterministic, normalising its observations)."""
    actor: Actor | Any
    """The Gaussian :class:`~neuromod.learn.networks.Actor`, or TD3-Lag's
    :class:`~neuromod.learn.td3_lag.DeterministicActor`."""
    critics: Critics | Any
    """Critic 0 values the reward, critic k the k-th entry of ``cost_names`` (TD3-Lag's
    :class:`~neuromod.learn.td3_lag.QCritics`: 0 and 1 the reward twins, 1 + k cost k)."""
    accountant: Accountant
    cost_names: list[str]
    """The constrained channels, in the critics' and multipliers' order."""
    budgets: dict[str, float]
    """Their budgets, in the env's units."""
    metrics: list[dict[str, Any]]
    """One entry per update (the lines of ``metrics.jsonl``)."""
    env_steps: int
    updates: int
    checkpoint_path: Path | None

    @property
    def ledger(self) -> list[LedgerEntry]:
        """The accountant's ledger (costs and budgets in the learner's cost units)."""
        return self.accountant.ledger

    @property
    def lambdas(self) -> list[dict[str, float]]:
        """The multipliers after each update (TD3-Lag: each epoch)."""
        return [m["lambda"] for m in self.metrics]


def resume_state(
    config: LearnerConfig | TD3LagConfig, out_dir: str | Path | None, resume: bool
) -> tuple[Path | None, dict[str, Any] | None]:
    """``(out, checkpoint state or None)``; with ``resume``, the checkpoint in ``out_dir``
    if there is one, refused (``ConfigError``) if it was made by another configuration."""
    out = Path(out_dir) if out_dir is not None else None
    state = None
    if resume:
        if out is None:
            raise ConfigError("learner.resume: True is not allowed without out_dir")
        if (out / CHECKPOINT_NAME).exists():
            state = load_checkpoint(out / CHECKPOINT_NAME)
            _check_same_run(config, state["config"])
    return out, state


@contextmanager
def opened_eval_env(
    cfg: LearnerConfig | TD3LagConfig, env_source: EnvSource, env_kwargs: dict[str, Any] | None
) -> Iterator[VectorEnv | None]:
    """A one-env copy of the task for the noise-free evaluations (``eval_every``), or None
    when the run has none; closed afterwards."""
    if not cfg.eval_every:
        yield None
        return
    if isinstance(env_source, gym.Env | VectorEnv):
        raise ConfigError(
            f"learner.eval_every: {cfg.eval_every!r} is not allowed for an env instance "
            "(allowed: 0, or pass an env id or a factory, so a separate env can be made)"
        )
    env = make_vector_env(env_source, env_kwargs, 1)
    try:
        yield env
    finally:
        env.close()


@contextmanager
def opened_env(
    state: dict[str, Any] | None,
    env_source: EnvSource,
    env_kwargs: dict[str, Any] | None,
    num_envs: int,
) -> Iterator[VectorEnv]:
    """The run's vector env: the checkpoint's pickled one, or one made from ``env_source``;
    closed afterwards unless it is a vector env the caller handed in (that stays open)."""
    if state is not None and state["env_pickle"] is not None:
        env, owned = pickle.loads(state["env_pickle"]), True
    else:
        env = make_vector_env(env_source, env_kwargs, num_envs)
        owned = env is not env_source
    try:
        yield env
    finally:
        if owned:
            env.close()


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _pickle_env(env: Any) -> bytes:
    try:
        return pickle.dumps(env)
    except Exception as e:  # a lambda, a MuJoCo handle, an open file, ...
        raise ConfigError(
            f'learner.env_state: "pickle" is not allowed for this env ({e}); (allowed: "reseed")'
        ) from e


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _check_same_run(cfg: LearnerConfig, saved: dict[str, Any]) -> None:
    now = cfg.to_dict()
    diff = [
        k
        for k in sorted(set(now) | set(saved))
        if k not in RESUMABLE_CHANGES and now.get(k) != saved.get(k)
    ]
    if diff:
        k = diff[0]
        raise ConfigError(
            f"learner.{k}: {now.get(k)!r} is not allowed when resuming "
            f"(allowed: the checkpoint's {saved.get(k)!r}; only {', '.join(RESUMABLE_CHANGES)} may change)"
        )


class RunFolder:
    """What every learner sets up, saves and returns the same way; both learners' loops go
    through it, so their folders and checkpoints read the same.

    Built before the learner seeds and builds its networks (it draws no random numbers): the
    env-state mode, the constrained channels, their budgets and cost scales, the accountant,
    the observation normaliser, the learner's generator and the collector
    (``collector_type``). :meth:`begin`, after the networks, restores a checkpoint's shared
    state (or starts the env) and opens ``out_dir``: ``config.json``; one ``metrics.jsonl``
    line per update; the checkpoint every ``checkpoint_every`` updates and after the last:
    the shared state plus the learner's own parts.
    """

    def __init__(
        self,
        out: Path | None,
        cfg: LearnerConfig | TD3LagConfig,
        env: VectorEnv,
        collector_type: type[Collector],
        steps_field: str,
        eval_env: VectorEnv | None = None,
    ) -> None:
        self.out, self.cfg, self.env = out, cfg, env
        # (TD3LagConfig carries every field these read; they are typed on LearnerConfig.)
        self.env_state = resolve_env_state(
            cfg.env_state, cfg.cost_mode, env, steps_field, getattr(cfg, steps_field)
        )
        self.all_costs = cost_names(env)
        self.names, self.index, self.budgets = constrained_channels(cfg, self.all_costs)  # type: ignore[arg-type]
        self.scale = cost_scales(cfg, self.budgets)  # type: ignore[arg-type]
        self.obs_dim = observation_dim(env)
        self.accountant = make_accountant(cfg, self.budgets)  # type: ignore[arg-type]
        self.obs_rms = RunningMeanStd((self.obs_dim,)) if cfg.normalize_obs else None
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.collector = collector_type(env, autoreset_mode(env), self.all_costs)
        self.offset = cost_offsets(cfg, self.budgets, self.scale, episode_limit(env))
        # (the config allows a window only with per-episode budgets)
        self.window = CostWindow(cfg.cost_window) if cfg.cost_window else None
        self.eval_collector = (
            None
            if eval_env is None
            else Collector(eval_env, autoreset_mode(eval_env), self.all_costs)
        )
        self.eval_limit = None if eval_env is None else episode_limit(eval_env)
        self.metrics: list[dict[str, Any]] = []
        self.checkpoint = None if out is None else out / CHECKPOINT_NAME

    def begin(self, state: dict[str, Any] | None) -> tuple[int, int]:
        """Restore what :meth:`save` saved for every learner from ``state`` (None: a fresh
        run, whose env is reset with the run's seed in "pickle" mode), write ``config.json``
        and ``metrics.jsonl``; ``(update, env_steps)`` to go on from. Call it after the
        learner has built its networks (it sets the global random states)."""
        start, env_steps = 0, 0
        if state is not None:
            self.accountant.load_state_dict(state["accountant"])
            if self.obs_rms is not None:
                self.obs_rms.load_state_dict(state["obs_rms"])
            self.generator.set_state(state["generator"])
            set_rng_state(state["rng"])
            self.collector.load_state_dict(state["collector"])
            if self.window is not None:
                self.window.load_state_dict(state["cost_window"])
            start, env_steps = int(state["update"]), int(state["env_steps"])
            self.metrics = list(state["metrics"])
        elif self.env_state == "pickle":
            self.collector.reset(seed=self.cfg.seed)
        out = self.out
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            _write_atomic(out / "config.json", json.dumps(self.cfg.to_dict(), indent=2) + "\n")
            # A resumed run drops whatever an interrupted one logged after its checkpoint.
            _write_atomic(
                out / "metrics.jsonl", "".join(json.dumps(m) + "\n" for m in self.metrics)
            )
        return start, env_steps

    def evaluate(
        self, update: int, actor: Any
    ) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
        """After update ``update`` (0-based), when an evaluation is due (``eval_every``):
        ``eval_episodes`` noise-free episodes of ``actor`` as the deployable controller
        (:meth:`controller`, with the current observation statistics) on the evaluation
        env, each reset with its own seed from (run seed, update, episode), so a resumed run
        repeats them; ``(summary for the metrics, the episodes)``, or ``(None, [])`` when
        none is due."""
        every = self.cfg.eval_every
        if self.eval_collector is None or (update + 1) % every:
            return None, []
        seeds = [
            int(np.random.SeedSequence([self.cfg.seed, update, k, 0xE7A1]).generate_state(1)[0])
            for k in range(self.cfg.eval_episodes)
        ]
        act = self.controller(actor).act
        episodes = noise_free_episodes(self.eval_collector, act, seeds, self.eval_limit)
        return episode_summary(episodes, self.all_costs), episodes

    def record(self, m: dict[str, Any]) -> None:
        """Append one update's metrics (to the list and to ``metrics.jsonl``)."""
        self.metrics.append(_jsonable(m))
        if self.out is not None:
            with open(self.out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(self.metrics[-1]) + "\n")

    def due(self, done: int, total: int) -> bool:
        """Whether to checkpoint after update ``done`` of ``total``."""
        every = self.cfg.checkpoint_every
        return self.out is not None and (done == total or (every > 0 and done % every == 0))

    def save(self, done: int, env_steps: int, **learner: Any) -> None:
        """Checkpoint (atomically) after update ``done``: the shared state and ``learner``'s
        parts (networks, optimisers, buffers, ...)."""
        obs_rms, env_state = self.obs_rms, self.env_state
        state = {
            "algo": self.cfg.algo,
            "config": self.cfg.to_dict(),
            "update": done,
            "env_steps": env_steps,
            **learner,
            "accountant": self.accountant.state_dict(),
            "cost_names": self.names,
            "budgets": self.budgets,
            "cost_scale": self.scale.tolist(),
            "obs_rms": None if obs_rms is None else obs_rms.state_dict(),
            "obs_clip": self.cfg.obs_clip,
            "action_map": self.env.metadata.get("action_map"),
            "generator": self.generator.get_state(),
            "rng": rng_state(),
            "collector": self.collector.state_dict(),
            "cost_window": None if self.window is None else self.window.state_dict(),
            "env_state": env_state,
            "env_pickle": _pickle_env(self.env) if env_state == "pickle" else None,
            "metrics": self.metrics,
        }
        save_checkpoint(self.checkpoint, state)

    def controller(self, actor: Any) -> Any:
        """``actor`` as a :class:`~neuromod.controllers.learned.LearnedController` behind the
        current observation statistics (deterministic: what is deployed and evaluated)."""
        from neuromod.controllers.learned import LearnedController  # (it imports neuromod.learn)

        rms = self.obs_rms
        mean, var = (rms.mean, rms.var) if rms is not None else (None, None)
        return LearnedController(
            actor, mean, var, self.cfg.obs_clip, action_map=self.env.metadata.get("action_map")
        )

    def result(self, actor: Any, critics: Any, env_steps: int, updates: int) -> TrainResult:
        """The run's :class:`TrainResult`, with the deployable controller."""
        ckpt = self.checkpoint
        return TrainResult(
            config=self.cfg,  # type: ignore[arg-type]
            controller=self.controller(actor),
            actor=actor,
            critics=critics,
            accountant=self.accountant,
            cost_names=self.names,
            budgets=self.budgets,
            metrics=self.metrics,
            env_steps=env_steps,
            updates=updates,
            checkpoint_path=ckpt if ckpt is not None and ckpt.exists() else None,
        )


def noise_free_episodes(
    collector: Collector,
    act: Callable[[np.ndarray], np.ndarray],
    seeds: list[int],
    limit: int | None,
) -> list[dict[str, Any]]:
    """One episode per seed of the deterministic policy ``act`` (raw observations in, box
    actions out) on ``collector``'s vector env (one env, or the envs a factory's vector env
    holds: each env's episode that ends on the first step any does, all of them counted):
    ``return``, ``length`` and ``cost`` (every channel, summed) of each. An env without a
    time limit is cut at 100 000 steps."""
    cap = limit or 100_000
    episodes: list[dict[str, Any]] = []
    for seed in seeds:
        collector.reset(seed=seed)
        done: list[dict[str, Any]] = []
        for t in range(cap):
            next_obs, reward, term, ended, valid, cost, _ = collector._env_step(
                act(collector.obs), t
            )
            ended = ended if t + 1 < cap else np.ones_like(ended)
            collector._add_to_episodes(np.where(valid, reward, 0.0), cost, valid, ended, done)
            collector.obs = np.asarray(next_obs, dtype=np.float32).reshape(collector.n, -1)
            if done:
                break
        episodes.extend(done)  # a vector env's envs that ended on that step, all of them
    return episodes


def episode_summary(episodes: list[dict[str, Any]], all_costs: list[str]) -> dict[str, Any]:
    """Mean and standard deviation of return, length and every cost over ``episodes``."""
    ret = np.array([e["return"] for e in episodes])
    length = np.array([e["length"] for e in episodes], dtype=float)
    cost = np.stack([e["cost"] for e in episodes])
    return {
        "episodes": len(episodes),
        "return_mean": float(ret.mean()),
        "return_std": float(ret.std()),
        "length_mean": float(length.mean()),
        "length_std": float(length.std()),
        "cost_mean": dict(zip(all_costs, cost.mean(0).tolist(), strict=True)),
        "cost_std": dict(zip(all_costs, cost.std(0).tolist(), strict=True)),
    }


def rollout_seed(seed: int, update: int) -> int:
    """The env seed of rollout ``update`` in "reseed" mode (independent streams per rollout)."""
    return int(np.random.SeedSequence([seed, update]).generate_state(1)[0])


def select_device(device: str) -> torch.device:
    """ "auto": CUDA when present, else CPU."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)
