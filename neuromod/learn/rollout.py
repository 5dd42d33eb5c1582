"""Rollout storage and collection: T steps of every env with the current policy.

What is stored per step t and env i (``Rollout``): the observation the policy saw
(normalised), the Gaussian sample ``a``, its log-probability, the raw reward and the raw
cost vector, whether the episode terminated or ended (terminated or truncated) there, and
whether the step is a real transition at all (``valid``).

Episode ends in both autoreset modes of gymnasium vector envs:

* SAME_STEP (the neuromodulation envs; our ``SyncVectorEnv``\\ s): the step that ends an episode
  returns the next episode's first observation; the last one is in ``info["final_obs"]``
  and, for a ``SyncVectorEnv``, the step's own info (with its cost) in ``info["final_info"]``.
  A truncated step's bootstrap value is the value of that final observation
  (``final_index``/``final_obs``).
* NEXT_STEP (gymnasium's default): the step that ends an episode returns its final
  observation; the next ``step`` ignores the action, resets that env and returns reward 0.
  That step is marked ``valid = False`` and left out of every loss and statistic; the
  truncated step's bootstrap is then simply the next stored observation (the final one).

Every step's reward and costs are checked: a NaN or infinite cost raises
:class:`safety.CostError` naming the channel before it can reach a critic or a multiplier.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from neuromod.learn.networks import Actor
from neuromod.learn.normalize import RunningMeanStd
from safety import CostError


@dataclass
class Rollout:
    """One rollout, ``(T, n_envs, ...)`` arrays (see the module docstring)."""

    obs: np.ndarray
    """(T, n, obs_dim) float32: the normalised observation the policy acted on."""
    actions: np.ndarray
    """(T, n, act_dim) float32: the Gaussian samples (before the map onto the box)."""
    logp: np.ndarray
    """(T, n) float32: log pi(a|s) under the rollout policy."""
    rewards: np.ndarray
    """(T, n) float64: raw rewards."""
    costs: np.ndarray
    """(T, n, n_costs) float64: raw costs, every channel of the env."""
    terminated: np.ndarray
    """(T, n) bool."""
    ended: np.ndarray
    """(T, n) bool: terminated or truncated (the recursion of GAE stops there)."""
    valid: np.ndarray
    """(T, n) bool: False on a NEXT_STEP autoreset step (not a transition)."""
    last_obs: np.ndarray
    """(n, obs_dim) float32: the normalised observation after the last step."""
    final_index: np.ndarray
    """(M, 2) int: (t, env) of truncated steps whose final observation is stored apart."""
    final_obs: np.ndarray
    """(M, obs_dim) float32: those final observations, normalised."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    """Episodes that ended in this rollout: ``return``, ``length``, ``cost`` (n_costs,) sums."""
    decision: np.ndarray | None = None
    """(T, n) bool: the periods whose action the env read (``info["decision"]``, an
    event-triggered action such as :class:`~neuromod.envs.neuromod_env.BurstAction`); None:
    every period's action is read."""
    shield_interventions: int | None = None
    """Steps in which the env's shield changed the command (``info["shield"]["intervened"]``,
    valid steps; None: the env reports no shield). With actions feasible by construction
    (:class:`~neuromod.envs.neuromod_env.FeasibleBoxAction`) any is a fault."""

    @property
    def steps(self) -> int:
        """Real env transitions in this rollout."""
        return int(self.valid.sum())


class Collector:
    """Steps a vector env with an :class:`Actor`; keeps what carries across rollouts."""

    def __init__(self, env: VectorEnv, mode: AutoresetMode, cost_names: list[str]) -> None:
        self.env = env
        self.mode = mode
        self.cost_names = list(cost_names)
        n, c = env.num_envs, len(cost_names)
        self.n = n
        self.obs: np.ndarray | None = None  # raw observation the next step acts on
        self.pending = np.zeros(n, dtype=bool)  # NEXT_STEP: the env resets on the next step
        self.ep_return = np.zeros(n)
        self.ep_cost = np.zeros((n, c))
        self.ep_len = np.zeros(n, dtype=np.int64)
        self.noise: torch.Tensor | None = None  # AR(1) exploration noise carried over steps

    def reset(self, seed: int | None) -> None:
        """Start fresh episodes in every env."""
        obs, _ = self.env.reset(seed=seed)
        self.obs = np.asarray(obs, dtype=np.float32).reshape(self.n, -1)
        self.pending[:] = False
        self.ep_return[:] = 0.0
        self.ep_cost[:] = 0.0
        self.ep_len[:] = 0
        self.noise = None

    def collect(
        self,
        actor: Actor,
        steps: int,
        obs_rms: RunningMeanStd | None,
        obs_clip: float,
        generator: torch.Generator,
        device: torch.device,
        noise_correlation: float = 0.0,
    ) -> Rollout:
        """Run ``steps`` steps of every env; ``obs_rms`` (if given) is updated as it goes.
        ``noise_correlation``: the AR(1) coefficient of each env's exploration noise across
        steps (``LearnerConfig.noise_correlation``; 0: independent)."""
        if self.obs is None:
            raise RuntimeError("Collector.reset must come before collect")
        n, c = self.n, len(self.cost_names)
        obs_dim = self.obs.shape[1]
        act_dim = actor.log_std.shape[0]
        r = Rollout(
            obs=np.empty((steps, n, obs_dim), np.float32),
            actions=np.empty((steps, n, act_dim), np.float32),
            logp=np.empty((steps, n), np.float32),
            rewards=np.empty((steps, n)),
            costs=np.empty((steps, n, c)),
            terminated=np.empty((steps, n), bool),
            ended=np.empty((steps, n), bool),
            valid=np.empty((steps, n), bool),
            last_obs=np.empty((n, obs_dim), np.float32),
            final_index=np.zeros((0, 2), np.int64),
            final_obs=np.zeros((0, obs_dim), np.float32),
        )
        final_index: list[tuple[int, int]] = []
        final_obs: list[np.ndarray] = []

        def normalise(x: np.ndarray) -> np.ndarray:
            return x if obs_rms is None else obs_rms.normalize(x, obs_clip)

        for t in range(steps):
            self._check_obs(self.obs, t)
            if obs_rms is not None:
                obs_rms.update(self.obs)
            obs_n = normalise(self.obs)
            noise = torch.randn((n, act_dim), generator=generator)
            if noise_correlation > 0.0:
                rho = float(noise_correlation)
                if self.noise is not None:
                    noise = rho * self.noise + (1.0 - rho * rho) ** 0.5 * noise
                self.noise = noise
            a, logp, u = actor.sample(
                torch.from_numpy(obs_n).to(device), noise.to(device, non_blocking=True)
            )
            next_obs, reward, term, ended, valid, cost, info = self._env_step(u.cpu().numpy(), t)
            if isinstance(info, dict) and "decision" in info:
                if r.decision is None:
                    r.decision = np.ones((steps, n), dtype=bool)
                r.decision[t] = np.asarray(info["decision"], dtype=bool).reshape(n)
            sh = info.get("shield") if isinstance(info, dict) else None
            if isinstance(sh, dict) and "intervened" in sh:
                iv = np.asarray(sh["intervened"], dtype=bool).reshape(-1)
                r.shield_interventions = (r.shield_interventions or 0) + int(
                    np.count_nonzero(iv & valid)
                )

            r.obs[t] = obs_n
            r.actions[t] = a.cpu().numpy()
            r.logp[t] = logp.cpu().numpy()
            r.rewards[t] = np.where(valid, reward, 0.0)
            r.costs[t] = cost
            r.terminated[t] = term
            r.ended[t] = ended
            r.valid[t] = valid

            next_obs = np.asarray(next_obs, dtype=np.float32).reshape(n, -1)
            if self.mode == AutoresetMode.SAME_STEP:
                need = ended & ~term  # truncated: bootstrap from the final observation
                if need.any():
                    fo = info.get("final_obs")
                    if fo is None:
                        raise ValueError("a SAME_STEP env truncated without info['final_obs']")
                    for i in np.flatnonzero(need):
                        final_index.append((t, int(i)))
                        final_obs.append(np.asarray(fo[i], dtype=np.float32).reshape(-1))
            else:
                self.pending = ended.copy()

            self._add_to_episodes(r.rewards[t], cost, valid, ended, r.episodes)
            self.obs = next_obs
            if self.noise is not None and ended.any():  # a new episode, a fresh draw
                fresh = torch.randn((int(ended.sum()), act_dim), generator=generator)
                self.noise[torch.from_numpy(ended)] = fresh

        self._check_obs(self.obs, steps)
        r.last_obs = normalise(self.obs)
        if final_obs:
            r.final_index = np.asarray(final_index, dtype=np.int64)
            r.final_obs = normalise(np.stack(final_obs))
        return r

    # ---- helpers ---------------------------------------------------------------------------
    def _env_step(self, u: np.ndarray, t: int) -> tuple[Any, ...]:
        """Step the env with ``u``; ``(next_obs, reward, terminated, ended, valid, cost, info)``
        with ``valid`` False on a NEXT_STEP reset step (no transition; nothing ends there) and
        the reward checked finite on the valid ones."""
        next_obs, reward, term, trunc, info = self.env.step(u)
        valid = ~self.pending
        term = np.asarray(term, dtype=bool) & valid
        ended = (term | np.asarray(trunc, dtype=bool)) & valid
        reward = np.asarray(reward, dtype=np.float64).reshape(self.n)
        cost = self._costs(info, valid, t)
        if not np.all(np.isfinite(reward[valid])):
            i = int(np.flatnonzero(valid & ~np.isfinite(reward))[0])
            raise ValueError(f"the env returned a non-finite reward {reward[i]} (env {i})")
        return next_obs, reward, term, ended, valid, cost, info

    def _add_to_episodes(
        self,
        reward: np.ndarray,
        cost: np.ndarray,
        valid: np.ndarray,
        ended: np.ndarray,
        episodes: list[dict[str, Any]],
    ) -> None:
        """Add one step (``reward`` already 0 where not ``valid``) to the running episode sums;
        append each ``ended`` episode's return, length and cost to ``episodes``."""
        self.ep_return += reward
        self.ep_cost += cost
        self.ep_len += valid
        for i in np.flatnonzero(ended):
            episodes.append(
                {
                    "return": float(self.ep_return[i]),
                    "length": int(self.ep_len[i]),
                    "cost": self.ep_cost[i].copy(),
                }
            )
            self.ep_return[i] = 0.0
            self.ep_cost[i] = 0.0
            self.ep_len[i] = 0

    def _costs(self, info: dict[str, Any], valid: np.ndarray, t: int) -> np.ndarray:
        """(n, n_costs) raw costs of this step (from ``final_info`` where a SyncVectorEnv
        put the finishing step's own info); 0 on invalid steps. Raises on a missing or
        non-finite cost of a valid step."""
        n, c = self.n, len(self.cost_names)
        cost = np.zeros((n, c))
        have = np.zeros(n, dtype=bool)
        for src in (info, info.get("final_info")):
            if not isinstance(src, dict) or "cost" not in src:
                continue
            values = np.asarray(src["cost"], dtype=np.float64).reshape(n, -1)
            if values.shape[1] != c:
                raise ValueError(
                    f"info['cost'] has {values.shape[1]} channels, metadata['cost_names'] {c}"
                )
            mask = np.asarray(src.get("_cost", np.ones(n, dtype=bool)), dtype=bool)
            cost[mask] = values[mask]
            have |= mask
        missing = valid & ~have
        if missing.any():
            raise ValueError(f"env {int(np.flatnonzero(missing)[0])} reported no info['cost']")
        cost[~valid] = 0.0
        bad = ~np.isfinite(cost)
        if bad.any():
            i, k = (int(x[0]) for x in np.nonzero(bad))
            raise CostError(
                f"the env returned a non-finite cost for channel '{self.cost_names[k]}' "
                f"({cost[i, k]} in env {i}, rollout step {t}); nothing was learned from it"
            )
        return cost

    def _check_obs(self, obs: np.ndarray, t: int) -> None:
        if not np.all(np.isfinite(obs)):
            i = int(np.flatnonzero(~np.isfinite(obs).all(axis=1))[0])
            raise ValueError(f"the env returned a non-finite observation (env {i}, step {t})")

    def state_dict(self) -> dict[str, Any]:
        """What carries across rollouts (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "obs": None if self.obs is None else torch.from_numpy(self.obs.copy()),
            "pending": torch.from_numpy(self.pending.copy()),
            "ep_return": torch.from_numpy(self.ep_return.copy()),
            "ep_cost": torch.from_numpy(self.ep_cost.copy()),
            "ep_len": torch.from_numpy(self.ep_len.copy()),
            "noise": None if self.noise is None else self.noise.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.obs = None if state["obs"] is None else state["obs"].numpy().copy()
        self.pending = state["pending"].numpy().copy()
        self.ep_return = state["ep_return"].numpy().copy()
        self.ep_cost = state["ep_cost"].numpy().copy()
        self.ep_len = state["ep_len"].numpy().copy()
        noise = state.get("noise")
        self.noise = None if noise is None else noise.clone()


@dataclass
class Batch:
    """A rollout's valid transitions, flat and on the training device, ready for an update.

    Channel 0 is the reward, channels 1..K the constrained costs (in the learner's cost units,
    see ``LearnerConfig.cost_scale``).
    """

    obs: torch.Tensor
    """(B, obs_dim) normalised observations."""
    actions: torch.Tensor
    """(B, act_dim) Gaussian samples."""
    logp: torch.Tensor
    """(B,) log pi_old(a|s)."""
    advantages: torch.Tensor
    """(B, 1 + K) GAE advantages per channel, in the channel's own units."""
    targets: torch.Tensor
    """(B, 1 + K) critic targets, TD(lambda) returns standardised by the return statistics."""
    values: torch.Tensor
    """(B, 1 + K) the critics' standardised predictions at collection (for diagnostics)."""
    decision: torch.Tensor | None = None
    """(B,) bool: the transitions whose action the env read (None: all); the policy
    gradient is taken on these only, the critics learn on every transition."""

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])
