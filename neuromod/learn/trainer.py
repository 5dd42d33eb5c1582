"""``train``: the loop PPO-Lag and A2C-Lag share, one rollout per update (a
:class:`~neuromod.learn.config.TD3LagConfig` goes to the off-policy loop,
``neuromod.learn.offpolicy``).

Per update (``docs/learner.md`` has the equations):

1. **Collect** T steps of every env with the current policy (``rollout.Collector``); every
   step's costs are checked for NaN.
2. **Price**: the safety accountant moves each multiplier once, from the rollout's cost
   against its budget (``lagrangian``): the slowest timescale.
3. **Evaluate**: the critics value every stored state (and the final states of truncated
   episodes); GAE(lambda) gives an advantage and a target for the reward and for each cost.
4. **Improve**: the algorithm's own update (``ppo_lag.update`` or ``a2c_lag.update``)
   combines the advantages with lambda and steps the actor and the (faster) critics.
5. **Record** the update's metrics (``out_dir/metrics.jsonl``), checkpoint when due
   (atomically, at this rollout boundary), call ``progress``.

Resume: a checkpoint holds the networks, optimisers, accountant, normalisers, every random
state and the env (pickled, or re-created and reseeded per rollout: ``env_state``), so a run
interrupted after update k and resumed equals the uninterrupted run bit for bit (same
machine, same thread count).
"""

from __future__ import annotations

import json
import math
import os
import pickle
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv

from neuromod.learn import a2c_lag, ppo_lag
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
    action_box,
    autoreset_mode,
    cost_names,
    episode_limit,
    make_vector_env,
    observation_dim,
    resolve_env_state,
)
from neuromod.learn.gae import gae
from neuromod.learn.lagrangian import (
    CostWindow,
    constrained_channels,
    constraint_costs,
    cost_offsets,
    cost_scales,
    make_accountant,
)
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.normalize import ReturnStats, RunningMeanStd
from neuromod.learn.rollout import Batch, Collector, Rollout
from neuromod.learn.td3_lag import adam
from safety import Accountant, LedgerEntry

UPDATES: dict[str, Callable[..., dict[str, Any]]] = {
    "ppo_lag": ppo_lag.update,
    "a2c_lag": a2c_lag.update,
}
"""The algorithm name -> its update function (the one file to read for that algorithm)."""

TRAINING_FIELDS = (
    "update",
    "env_steps",
    "steps_per_s",
    "reward_per_step",
    "episodes",
    "episode_return",
    "episode_length",
    "cost_per_step",
    "episode_cost",
    "constraint_cost",
    "budget",
    "lambda",
    "lambda_before",
    "lambda_updated",
    "eval",
)
"""The fields every learner writes on each line of ``metrics.jsonl`` (PPO-Lag and A2C-Lag per
update, TD3-Lag per epoch; each adds its own losses). The report's training section, the
MCAP ``/training`` schema and the Rerun ``update`` timeline read these names, and no others:
``lambda`` and ``constraint_cost`` (J_c in raw units, what the multipliers moved on) per
constrained channel, ``cost_per_step`` per channel, ``episode_return`` of the training
episodes, ``eval`` the noise-free evaluation (None when none ran)."""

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


def train(
    config: LearnerConfig | TD3LagConfig,
    env: EnvSource,
    env_kwargs: dict[str, Any] | None = None,
    *,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train ``config``'s algorithm on ``env`` (an id, a factory called with ``env_kwargs``,
    an env or a vector env reporting ``info["cost"]``).

    ``out_dir``: where ``checkpoint.pt``, ``config.json`` and ``metrics.jsonl`` go.
    ``resume``: continue from ``out_dir/checkpoint.pt`` if there is one (else start fresh);
    with a pickled env the checkpoint's env is used and ``env`` is not called.
    ``progress``: called with each update's metrics after its checkpoint is written (an
    exception there stops the run; the checkpoint stays).
    """
    if isinstance(config, TD3LagConfig):  # the off-policy loop is its own
        from neuromod.learn import offpolicy

        return offpolicy.train(
            config, env, env_kwargs, out_dir=out_dir, resume=resume, progress=progress
        )
    if not isinstance(config, LearnerConfig) or config.algo not in UPDATES:
        raise ConfigError(
            "learner: config must be a PPOLagConfig, an A2CLagConfig or a TD3LagConfig"
        )
    out, state = resume_state(config, out_dir, resume)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.torch_threads)
    try:
        with (
            opened_env(state, env, env_kwargs, config.num_envs) as venv,
            opened_eval_env(config, env, env_kwargs) as eval_env,
        ):
            return _learn(config, venv, out, state, progress, eval_env)
    finally:
        torch.set_num_threads(threads)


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


def _learn(
    cfg: LearnerConfig,
    env: VectorEnv,
    out: Path | None,
    state: dict[str, Any] | None,
    progress: Callable[[dict[str, Any]], None] | None,
    eval_env: VectorEnv | None = None,
) -> TrainResult:
    device = select_device(cfg.device)
    folder = RunFolder(out, cfg, env, Collector, "rollout_steps", eval_env)
    n_envs = env.num_envs
    n_updates = math.ceil(cfg.total_env_steps / (n_envs * cfg.rollout_steps))
    gamma = 1.0 if cfg.average_reward else cfg.gamma

    # Everything that learns, seeded.
    torch.manual_seed(cfg.seed)
    low, high = action_box(env)
    actor = Actor(
        folder.obs_dim,
        low,
        high,
        cfg.hidden_sizes,
        cfg.activation,
        cfg.init_log_std,
        cfg.action_squash,
    ).to(device)
    critics = Critics(folder.obs_dim, 1 + len(folder.names), cfg.hidden_sizes, cfg.activation).to(
        device
    )
    actor_opt = adam(actor.parameters(), cfg.actor_lr, device, eps=1e-5)
    critic_opt = adam(critics.parameters(), cfg.critic_lr, device, eps=1e-5)
    returns = ReturnStats(n_envs, 1 + len(folder.names), cfg.gamma, center=not cfg.average_reward)
    rho = np.zeros(1 + len(folder.names))  # average reward (and cost) per step, if used

    if state is not None:
        actor.load_state_dict(state["actor"])
        critics.load_state_dict(state["critics"])
        actor_opt.load_state_dict(state["actor_opt"])
        critic_opt.load_state_dict(state["critic_opt"])
        returns.load_state_dict(state["returns"])
        rho = state["rho"].numpy().copy()
    start, env_steps = folder.begin(state)
    accountant, obs_rms, generator, collector = (
        folder.accountant,
        folder.obs_rms,
        folder.generator,
        folder.collector,
    )

    run_update = UPDATES[cfg.algo]
    for update in range(start, n_updates):
        t0 = time.perf_counter()
        if cfg.anneal_lr:
            frac = 1.0 - update / n_updates
            actor_opt.param_groups[0]["lr"] = frac * cfg.actor_lr
            critic_opt.param_groups[0]["lr"] = frac * cfg.critic_lr
        if folder.env_state == "reseed":
            collector.reset(seed=rollout_seed(cfg.seed, update))
            returns.new_episodes()

        # 1. Collect.
        rollout = collector.collect(
            actor, cfg.rollout_steps, obs_rms, cfg.obs_clip, generator, device
        )
        env_steps += rollout.steps

        # 2. Price: one multiplier step per rollout (CostError names a NaN channel).
        lambdas_before = accountant.lambdas
        j_raw = constraint_costs(rollout, folder.index, cfg, folder.window)
        if j_raw is not None:
            accountant.update(j_raw / folder.scale)

        # 3. Evaluate: GAE for the reward and every constrained cost (centred, if asked).
        costs = rollout.costs[..., folder.index] / folder.scale - folder.offset
        channels = np.concatenate([rollout.rewards[..., None], costs], axis=-1)
        if cfg.average_reward:
            mean = channels[rollout.valid].mean(axis=0)
            rho = mean if update == 0 else rho + cfg.average_reward_rate * (mean - rho)
            channels = channels - rho
        returns.update(channels, rollout.ended, rollout.valid)
        batch = _batch(rollout, channels, critics, returns, gamma, cfg.gae_lambda, device)

        # 4. Improve.
        losses = run_update(
            actor, critics, actor_opt, critic_opt, batch, accountant, cfg, generator
        )

        # 5. Record, checkpoint, report.
        dt = time.perf_counter() - t0
        m = _metrics(
            update,
            env_steps,
            dt,
            rollout,
            folder.all_costs,
            folder.names,
            folder.budgets,
            j_raw,
            folder.scale,
            accountant,
        )
        m["lambda_updated"] = bool(j_raw is not None)
        m["lambda_before"] = dict(zip(folder.names, lambdas_before.tolist(), strict=True))
        if cfg.average_reward:
            m["rho"] = rho.tolist()
        m["lr"] = {
            "actor": actor_opt.param_groups[0]["lr"],
            "critic": critic_opt.param_groups[0]["lr"],
        }
        m.update(losses)
        m["explained_variance"] = _explained_variance(batch)
        m["eval"] = folder.evaluate(update, actor)[0]
        folder.record(m)
        if folder.due(update + 1, n_updates):
            folder.save(
                update + 1,
                env_steps,
                actor=actor.state_dict(),
                actor_spec=actor.spec,
                critics=critics.state_dict(),
                actor_opt=actor_opt.state_dict(),
                critic_opt=critic_opt.state_dict(),
                returns=returns.state_dict(),
                rho=torch.from_numpy(np.asarray(rho, dtype=np.float64).copy()),
            )
        if progress is not None:
            progress(folder.metrics[-1])

    return folder.result(actor, critics, env_steps, max(start, n_updates))


# ---- pieces of the loop --------------------------------------------------------------------
def _batch(
    rollout: Rollout,
    channels: np.ndarray,
    critics: Critics,
    returns: ReturnStats,
    gamma: float,
    lam: float,
    device: torch.device,
) -> Batch:
    """Values of every stored state, GAE per channel, flattened to the valid transitions."""
    T, n, obs_dim = rollout.obs.shape
    mu, sigma = (torch.as_tensor(x, dtype=torch.float32, device=device) for x in returns.mean_std())
    obs = torch.from_numpy(rollout.obs).to(device)
    with torch.no_grad():
        std_values = critics(obs.reshape(T * n, obs_dim)).reshape(T, n, -1)
        values = mu + sigma * std_values
        last = mu + sigma * critics(torch.from_numpy(rollout.last_obs).to(device))
        next_values = torch.cat([values[1:], last[None]], dim=0)
        if len(rollout.final_index):
            t_idx = torch.from_numpy(rollout.final_index[:, 0]).to(device)
            e_idx = torch.from_numpy(rollout.final_index[:, 1]).to(device)
            final = mu + sigma * critics(torch.from_numpy(rollout.final_obs).to(device))
            next_values[t_idx, e_idx] = final
    rewards = torch.as_tensor(channels, dtype=torch.float32, device=device)
    terminated = torch.from_numpy(rollout.terminated).to(device)
    ended = torch.from_numpy(rollout.ended).to(device)
    adv, ret = gae(rewards, values, next_values, terminated, ended, gamma, lam)
    valid = torch.from_numpy(rollout.valid).to(device)
    return Batch(
        obs=obs[valid],
        actions=torch.from_numpy(rollout.actions).to(device)[valid],
        logp=torch.from_numpy(rollout.logp).to(device)[valid],
        advantages=adv[valid],
        targets=((ret - mu) / sigma)[valid],
        values=std_values[valid],
    )


def _metrics(
    update: int,
    env_steps: int,
    dt: float,
    rollout: Rollout,
    all_costs: list[str],
    names: list[str],
    budgets: dict[str, float],
    j_raw: np.ndarray | None,
    scale: np.ndarray,
    accountant: Accountant,
) -> dict[str, Any]:
    valid = rollout.valid
    per_step = rollout.costs[valid].mean(axis=0)
    eps = rollout.episodes
    return {
        "update": update + 1,
        "env_steps": env_steps,
        "steps_per_s": rollout.steps / dt if dt > 0 else None,
        "reward_per_step": float(rollout.rewards[valid].mean()),
        "episodes": len(eps),
        "episode_return": float(np.mean([e["return"] for e in eps])) if eps else None,
        "episode_length": float(np.mean([e["length"] for e in eps])) if eps else None,
        "cost_per_step": dict(zip(all_costs, per_step.tolist(), strict=True)),
        "episode_cost": (
            dict(zip(all_costs, np.mean([e["cost"] for e in eps], axis=0).tolist(), strict=True))
            if eps
            else None
        ),
        "constraint_cost": (
            None if j_raw is None else dict(zip(names, j_raw.tolist(), strict=True))
        ),
        "budget": dict(budgets),
        "lambda": accountant.multipliers,
    }


def _explained_variance(batch: Batch) -> list[float | None]:
    """1 - Var(target - prediction) / Var(target) per channel (None where Var(target) = 0)."""
    var_t = batch.targets.var(0)
    var_e = (batch.targets - batch.values).var(0)
    return [None if vt == 0 else float(1 - ve / vt) for vt, ve in zip(var_t, var_e, strict=True)]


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
        return LearnedController(actor, mean, var, self.cfg.obs_clip)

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
