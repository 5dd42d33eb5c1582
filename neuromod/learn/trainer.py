"""``train``: the loop PPO-Lag and A2C-Lag share, one rollout per update (a
:class:`~neuromod.learn.config.TD3LagConfig` goes to the off-policy loop,
``neuromod.learn.offpolicy``).

What both loops set up, save and return the same way (``RunFolder``, the env, resume,
``TrainResult``) is in ``neuromod.learn.runfolder``; ``train`` is the one place that picks
the loop by config type.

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

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.vector import VectorEnv

from neuromod.learn import a2c_lag, ppo_lag
from neuromod.learn.config import ConfigError, LearnerConfig, TD3LagConfig
from neuromod.learn.env import EnvSource, action_box
from neuromod.learn.gae import gae
from neuromod.learn.lagrangian import constraint_costs, episode_costs
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.normalize import ReturnStats
from neuromod.learn.rollout import Batch, Collector, Rollout

# The learners' shared set-up lives in ``runfolder`` (both loops import it); re-exported here,
# where it used to be.
from neuromod.learn.runfolder import (
    RESUMABLE_CHANGES,
    RunFolder,
    TrainResult,
    episode_summary,
    noise_free_episodes,
    opened_env,
    opened_eval_env,
    resume_state,
    rollout_seed,
    select_device,
)
from neuromod.learn.td3_lag import adam
from safety import Accountant

__all__ = [
    "RESUMABLE_CHANGES",
    "TRAINING_FIELDS",
    "UPDATES",
    "RunFolder",
    "TrainResult",
    "episode_summary",
    "noise_free_episodes",
    "opened_env",
    "opened_eval_env",
    "resume_state",
    "rollout_seed",
    "select_device",
    "train",
]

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
            actor,
            cfg.rollout_steps,
            obs_rms,
            cfg.obs_clip,
            generator,
            device,
            noise_correlation=cfg.noise_correlation,
        )
        env_steps += rollout.steps

        # 2. Price: one multiplier step per rollout (CostError names a NaN channel).
        lambdas_before = accountant.lambdas
        evaluation = None
        if cfg.price_policy == "deterministic":
            # The deployed policy's cost: noise-free episodes of the rollout's policy.
            evaluation, eval_episodes = folder.evaluate(update, actor)
            j_raw = episode_costs(cfg, eval_episodes, folder.index, folder.window)
        else:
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
        if cfg.price_policy == "deterministic":
            m["eval"] = evaluation  # before this update (the policy that was priced)
        else:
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
        decision=None
        if rollout.decision is None
        else torch.from_numpy(rollout.decision).to(device)[valid],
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
        "decisions": None if rollout.decision is None else int(rollout.decision[valid].sum()),
        "shield_intervention_pct": None
        if rollout.shield_interventions is None
        else 100.0 * rollout.shield_interventions / max(rollout.steps, 1),
    }


def _explained_variance(batch: Batch) -> list[float | None]:
    """1 - Var(target - prediction) / Var(target) per channel (None where Var(target) = 0)."""
    var_t = batch.targets.var(0)
    var_e = (batch.targets - batch.values).var(0)
    return [None if vt == 0 else float(1 - ve / vt) for vt, ve in zip(var_t, var_e, strict=True)]
