"""``train`` for TD3-Lag: step the envs, store every transition, update from the buffer.

Per vector step (every env steps once):

1. **Act**: uniformly random actions in [-1, 1] for the first ``learning_starts`` env steps,
   then the actor's mu(s) plus Gaussian exploration noise, clipped to [-1, 1]; the env gets
   them mapped onto its action box (and its shield stands behind that).
2. **Store** the valid transitions in the replay buffer (a truncated episode's true final
   observation as ``next_obs``; NaN costs raise ``safety.CostError`` before they are stored).
3. **Update**: each env step earns ``updates_per_step`` gradient steps (``td3_lag.update``:
   critics every step, actor and target networks every ``policy_delay``-th).

Per epoch (``epoch_steps`` vector steps): the accountant moves every multiplier once from
the epoch's costs (mean per-step cost, or mean episode cost for ``cost_mode="per_episode"``),
the epoch's metrics are recorded (``out_dir/metrics.jsonl``), a checkpoint is written when
due, ``progress`` is called.

Resume: a checkpoint holds the four networks, both optimisers, the accountant, the replay
buffer, the normaliser, the learner's generator and the global random states, the episode
sums and the env (pickled, or re-created and reseeded per epoch), so a run interrupted after
epoch k and resumed equals the uninterrupted run bit for bit (same machine, threads and
``matmul_precision``).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from neuromod.learn import td3_lag
from neuromod.learn.config import TD3LagConfig
from neuromod.learn.env import (
    EnvSource,
    action_box,
)
from neuromod.learn.lagrangian import episode_costs
from neuromod.learn.normalize import RunningMeanStd
from neuromod.learn.replay import ReplayBuffer
from neuromod.learn.rollout import Collector
from neuromod.learn.runfolder import (
    RunFolder,
    TrainResult,
    opened_env,
    opened_eval_env,
    resume_state,
    rollout_seed,
    select_device,
)
from neuromod.learn.td3_lag import DeterministicActor, QCritics, TD3Nets


def train(
    config: TD3LagConfig,
    env: EnvSource,
    env_kwargs: dict[str, Any] | None = None,
    *,
    out_dir: str | Path | None = None,
    resume: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Train TD3-Lag (``neuromod.learn.train`` dispatches here); arguments as there, with
    epochs in the place of updates."""
    out, state = resume_state(config, out_dir, resume)
    threads = torch.get_num_threads()
    precision = torch.backends.mkldnn.matmul.fp32_precision
    torch.set_num_threads(config.torch_threads)
    torch.backends.mkldnn.matmul.fp32_precision = (
        "bf16" if config.matmul_precision == "bf16" else "none"
    )
    try:
        with (
            opened_env(state, env, env_kwargs, config.num_envs) as venv,
            opened_eval_env(config, env, env_kwargs) as eval_env,
        ):
            return _learn(config, venv, out, state, progress, eval_env)
    finally:
        torch.set_num_threads(threads)
        torch.backends.mkldnn.matmul.fp32_precision = precision


class StepCollector(Collector):
    """The rollout collector's bookkeeping (episode sums, autoreset modes, cost checks), one
    vector step at a time."""

    def __init__(self, env: VectorEnv, mode: AutoresetMode, cost_names: list[str]) -> None:
        super().__init__(env, mode, cost_names)
        self.episodes: list[dict[str, Any]] = []
        self.t = 0  # vector steps taken (for error messages)

    def step(self, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step every env with ``u`` (box units); returns ``(obs, next_obs, reward, cost,
        terminated, valid)``: ``next_obs`` is the true next observation (a finished episode's
        final one), ``valid`` False on a NEXT_STEP reset step (no transition)."""
        obs = self.obs
        next_obs, reward, term, ended, valid, cost, info = self._env_step(u, self.t)
        next_obs = np.asarray(next_obs, dtype=np.float32).reshape(self.n, -1)
        self._check_obs(next_obs, self.t)
        true_next = next_obs
        if self.mode == AutoresetMode.SAME_STEP:
            if ended.any():
                fo = info.get("final_obs")
                if fo is None and (ended & ~term).any():
                    raise ValueError("a SAME_STEP env truncated without info['final_obs']")
                true_next = next_obs.copy()
                if fo is not None:
                    for i in np.flatnonzero(ended):
                        true_next[i] = np.asarray(fo[i], dtype=np.float32).reshape(-1)
        else:
            self.pending = ended.copy()
        r = np.where(valid, reward, 0.0)
        self._add_to_episodes(r, cost, valid, ended, self.episodes)
        self.obs = next_obs
        self.t += 1
        return obs, true_next, r, cost, term, valid


def _learn(
    cfg: TD3LagConfig,
    env: VectorEnv,
    out: Path | None,
    state: dict[str, Any] | None,
    progress: Callable[[dict[str, Any]], None] | None,
    eval_env: VectorEnv | None = None,
) -> TrainResult:
    device = select_device(cfg.device)
    folder = RunFolder(out, cfg, env, StepCollector, "epoch_steps", eval_env)
    n_envs = env.num_envs
    n_epochs = math.ceil(cfg.total_env_steps / (n_envs * cfg.epoch_steps))

    # Everything that learns, seeded.
    torch.manual_seed(cfg.seed)
    low, high = action_box(env)
    act_dim = low.size
    actor = DeterministicActor(folder.obs_dim, low, high, cfg.hidden_sizes, cfg.activation).to(
        device
    )
    critics = QCritics(
        folder.obs_dim, act_dim, 2 + len(folder.names), cfg.hidden_sizes, cfg.activation
    )
    critics = critics.to(device)
    nets = TD3Nets(
        actor=actor,
        critics=critics,
        actor_target=copy.deepcopy(actor),
        critics_target=copy.deepcopy(critics),
        actor_opt=td3_lag.adam(actor.parameters(), cfg.actor_lr, device),
        critic_opt=td3_lag.adam(critics.parameters(), cfg.critic_lr, device),
    )
    buffer = ReplayBuffer(cfg.buffer_size, folder.obs_dim, act_dim, len(folder.names))
    grad_steps, credit = 0, 0.0

    if state is not None:
        for key, module in (
            ("actor", nets.actor),
            ("critics", nets.critics),
            ("actor_target", nets.actor_target),
            ("critics_target", nets.critics_target),
            ("actor_opt", nets.actor_opt),
            ("critic_opt", nets.critic_opt),
        ):
            module.load_state_dict(state[key])
        buffer.load_state_dict(state["replay"])
        grad_steps, credit = int(state["gradient_steps"]), float(state["update_credit"])
    start, env_steps = folder.begin(state)
    accountant, obs_rms, generator = folder.accountant, folder.obs_rms, folder.generator
    collector: StepCollector = folder.collector  # type: ignore[assignment]

    index_t = folder.index.tolist()
    inv_scale = (1.0 / folder.scale).astype(np.float32)
    offset = folder.offset.astype(np.float32)  # the cost critics' centring (per step)
    sigma = float(cfg.exploration_noise)
    norm = _Normaliser(obs_rms, cfg.obs_clip, device)
    mkldnn = torch.backends.mkldnn.matmul
    precision = mkldnn.fp32_precision  # as train() set it for the run
    for epoch in range(start, n_epochs):
        t0 = time.perf_counter()
        if folder.env_state == "reseed":
            collector.reset(seed=rollout_seed(cfg.seed, epoch))
        collector.episodes = []
        sums = _EpochSums(len(folder.all_costs), 2 + len(folder.names), device)
        lambdas = torch.as_tensor(accountant.lambdas, dtype=torch.float32, device=device)

        for _ in range(cfg.epoch_steps):
            obs = collector.obs
            # 1. Act.
            if env_steps < cfg.learning_starts:
                a = torch.rand((n_envs, act_dim), generator=generator) * 2.0 - 1.0
            else:
                eps = torch.randn((n_envs, act_dim), generator=generator)
                mkldnn.fp32_precision = "none"  # bf16 only pays off on whole batches
                with torch.no_grad():
                    mu = nets.actor(norm.numpy(obs)).cpu()
                mkldnn.fp32_precision = precision
                a = (mu + sigma * eps).clamp_(-1.0, 1.0)
            u = actor.to_box(a.to(device)).cpu().numpy()
            # 2. Store.
            obs, next_obs, reward, cost, term, valid = collector.step(u)
            n_valid = int(valid.sum())
            sums.add_step(reward, cost, n_valid)
            if obs_rms is not None:
                obs_rms.update(obs[valid])
                norm.stale = True
            rows = valid if n_valid < n_envs else slice(None)
            buffer.add(
                obs[rows],
                a.numpy()[rows],
                reward[rows],
                cost[rows][:, index_t] * inv_scale - offset,
                next_obs[rows],
                term[rows],
            )
            env_steps += n_valid
            # 3. Update.
            if env_steps < cfg.learning_starts or len(buffer) < cfg.batch_size:
                continue
            credit += n_valid * cfg.updates_per_step
            while credit >= 1.0:
                credit -= 1.0
                grad_steps += 1
                idx = torch.randint(0, len(buffer), (cfg.batch_size,), generator=generator)
                noise = torch.randn((cfg.batch_size, act_dim), generator=generator)
                batch = norm.batch(buffer.sample(idx))
                losses = td3_lag.update(
                    nets,
                    batch,
                    noise.to(device),
                    lambdas,
                    cfg,
                    update_actor=grad_steps % cfg.policy_delay == 0,
                )
                sums.add_update(*losses)

        # Evaluate the noise-free policy when due (the learning curve; the price, if asked).
        mkldnn.fp32_precision = "none"  # acting: exact float32 products, as in the loop
        try:
            evaluation, eval_episodes = folder.evaluate(epoch, nets.actor)
        finally:
            mkldnn.fp32_precision = precision

        # Price: one multiplier step per epoch (CostError names a NaN channel).
        lambdas_before = accountant.lambdas
        if cfg.price_policy == "deterministic":
            j_raw = episode_costs(cfg, eval_episodes, folder.index, folder.window)
        else:
            j_raw = _constraint_costs(cfg, sums, collector.episodes, folder.index, folder.window)
        if j_raw is not None:
            accountant.update(j_raw / folder.scale)

        # Record, checkpoint, report.
        dt = time.perf_counter() - t0
        m = sums.metrics(epoch, env_steps, dt, collector.episodes, folder.all_costs)
        m.update(
            {
                "constraint_cost": (
                    None if j_raw is None else dict(zip(folder.names, j_raw.tolist(), strict=True))
                ),
                "budget": dict(folder.budgets),
                "lambda": accountant.multipliers,
                "lambda_updated": bool(j_raw is not None),
                "lambda_before": dict(zip(folder.names, lambdas_before.tolist(), strict=True)),
                "gradient_steps_total": grad_steps,
                "lr": {"actor": cfg.actor_lr, "critic": cfg.critic_lr},
                "eval": evaluation,
            }
        )
        folder.record(m)
        if folder.due(epoch + 1, n_epochs):
            folder.save(
                epoch + 1,
                env_steps,
                gradient_steps=grad_steps,
                update_credit=credit,
                actor=nets.actor.state_dict(),
                actor_spec=nets.actor.spec,
                critics=nets.critics.state_dict(),
                actor_target=nets.actor_target.state_dict(),
                critics_target=nets.critics_target.state_dict(),
                actor_opt=nets.actor_opt.state_dict(),
                critic_opt=nets.critic_opt.state_dict(),
                replay=buffer.state_dict(),
            )
        if progress is not None:
            progress(folder.metrics[-1])

    return folder.result(nets.actor, nets.critics, env_steps, max(start, n_epochs))


# ---- pieces of the loop --------------------------------------------------------------------
class _Normaliser:
    """Observations as the networks see them: raw, or normalised by the running statistics
    (refreshed on the device when they have changed)."""

    def __init__(self, rms: RunningMeanStd | None, clip: float, device: torch.device) -> None:
        self.rms, self.clip, self.device = rms, float(clip), device
        self.stale = True
        self._mean = self._inv_std = None

    def numpy(self, obs: np.ndarray) -> torch.Tensor:
        if self.rms is None:
            return torch.from_numpy(obs).to(self.device)
        return torch.from_numpy(self.rms.normalize(obs, self.clip)).to(self.device)

    def _tensor(self, x: torch.Tensor) -> torch.Tensor:
        if self.stale:
            self._mean = torch.as_tensor(self.rms.mean, dtype=torch.float32, device=self.device)
            std = np.sqrt(self.rms.var + 1e-8)
            self._inv_std = torch.as_tensor(1.0 / std, dtype=torch.float32, device=self.device)
            self.stale = False
        return ((x - self._mean) * self._inv_std).clamp_(-self.clip, self.clip)

    def batch(self, b: dict[str, torch.Tensor]) -> td3_lag.Batch:
        b = {k: v.to(self.device, non_blocking=True) for k, v in b.items()}
        obs, next_obs = b["obs"], b["next_obs"]
        if self.rms is not None:
            obs, next_obs = self._tensor(obs), self._tensor(next_obs)
        return td3_lag.Batch(
            obs=obs,
            actions=b["actions"],
            rewards=b["rewards"],
            costs=b["costs"],
            next_obs=next_obs,
            terminated=b["terminated"],
        )


class _EpochSums:
    """What one epoch's metrics are made of, summed as it goes."""

    def __init__(self, n_all_costs: int, n_critics: int, device: torch.device) -> None:
        self.reward = 0.0
        self.cost = np.zeros(n_all_costs)
        self.steps = 0
        self.updates = 0
        self.actor_updates = 0
        self.critic_loss = torch.zeros(n_critics, device=device)
        self.actor_loss = torch.zeros((), device=device)
        self.q = torch.zeros((), device=device)

    def add_step(self, reward: np.ndarray, cost: np.ndarray, n_valid: int) -> None:
        self.reward += float(reward.sum())
        self.cost += cost.sum(axis=0)
        self.steps += n_valid

    def add_update(
        self, critic_loss: torch.Tensor, actor_loss: torch.Tensor | None, q: torch.Tensor
    ) -> None:
        self.updates += 1
        self.critic_loss += critic_loss
        self.q += q
        if actor_loss is not None:
            self.actor_updates += 1
            self.actor_loss += actor_loss

    def per_step_cost(self) -> np.ndarray:
        return self.cost / max(self.steps, 1)

    def metrics(
        self,
        epoch: int,
        env_steps: int,
        dt: float,
        episodes: list[dict[str, Any]],
        all_costs: list[str],
    ) -> dict[str, Any]:
        eps = episodes
        u = max(self.updates, 1)
        return {
            "update": epoch + 1,
            "env_steps": env_steps,
            "steps_per_s": self.steps / dt if dt > 0 else None,
            "reward_per_step": self.reward / max(self.steps, 1),
            "episodes": len(eps),
            "episode_return": float(np.mean([e["return"] for e in eps])) if eps else None,
            "episode_length": float(np.mean([e["length"] for e in eps])) if eps else None,
            "cost_per_step": dict(zip(all_costs, self.per_step_cost().tolist(), strict=True)),
            "episode_cost": (
                dict(
                    zip(all_costs, np.mean([e["cost"] for e in eps], axis=0).tolist(), strict=True)
                )
                if eps
                else None
            ),
            "gradient_steps": self.updates,
            "actor_updates": self.actor_updates,
            "critic_loss": (self.critic_loss / u).tolist() if self.updates else None,
            "actor_loss": (
                float(self.actor_loss / self.actor_updates) if self.actor_updates else None
            ),
            "q_reward": float(self.q / u) if self.updates else None,
        }


def _constraint_costs(
    cfg: TD3LagConfig,
    sums: _EpochSums,
    episodes: list[dict[str, Any]],
    index: np.ndarray,
    window: Any,
) -> np.ndarray | None:
    """J_c per constrained channel in raw units, from one epoch's experience: the mean
    per-step cost ("per_step"), or the mean summed cost of the episodes that ended in it, or
    of the last ``cost_window`` ones ("per_episode"; None when there are none)."""
    if cfg.cost_mode == "per_step":
        return sums.per_step_cost()[index] if sums.steps else None
    return episode_costs(cfg, episodes, index, window)
