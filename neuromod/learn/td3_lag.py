"""TD3-Lag: the networks and one gradient step, top to bottom.

Twin Delayed DDPG (Fujimoto, van Hoof & Meger 2018, "Addressing function approximation error
in actor-critic methods", ICML, Algorithm 1) with the cost critics and the multipliers of the
safety accountant (the Lagrangian form of OmniSafe's TD3Lag; Ray, Achiam & Amodei 2019 for
the Lagrangian method). A deterministic actor mu(s) in [-1, 1]^m (the env gets the affine map
of mu onto its action box); critics Q_1, Q_2 (reward, twins) and Q_ci (one per constrained
cost, in the learner's cost units c_i / d_i); target copies mu', Q'.

For a batch of transitions (s, a, r, c, s', term) from the replay buffer, with eps ~ N(0, I):

    a~' = clip(mu'(s') + clip(sigma eps, -c_eps, c_eps), -1, 1)      target-policy smoothing
    y_r = r + gamma (1 - term) min(Q'_1(s', a~'), Q'_2(s', a~'))     the smaller twin (eq. 10)
    y_ci = c_i + gamma (1 - term) Q'_ci(s', mu'(s'))                  (one critic: no twin)

The cost critics bootstrap on the target actor's own action mu'(s') (``cost_target_action
= "noise_free"``, the default): the smoothing noise guards the reward twins against
overestimation, but a cost critic fed a~' learns the cost of a policy noisier than the one
that acts (``"smoothed"`` keeps TD3's a~' for both).
    L_Q = sum_k E[(Q_k(s, a) - y_k)^2]                                y_1 = y_2 = y_r

Truncated episodes (time limits) bootstrap from s' (``term`` is 0 there); terminated ones
(a walker's fall) do not. Every ``policy_delay``-th step the actor follows the deterministic
policy gradient (Silver et al. 2014) of the Lagrangian,

    L_mu = -E[ (Q_1(s, mu(s)) - sum_i lambda_i Q_ci(s, mu(s))) / (1 + sum_i lambda_i) ]

(without the denominator when ``normalize_lagrangian`` is off), and every target network
takes one Polyak step theta' <- tau theta + (1 - tau) theta'. The multipliers move once per
epoch from the costs of the epoch's experience (``neuromod.learn.offpolicy``), never here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from neuromod.learn.config import TD3LagConfig
from neuromod.learn.ensemble import EnsembleMLP
from neuromod.learn.networks import Critics, _mlp, checked_box, spec_kwargs


# ---- the networks ------------------------------------------------------------------------------
class DeterministicActor(nn.Module):
    """mu(s) = tanh(MLP(s)) in [-1, 1]^m; the env gets ``u = low + (mu + 1) / 2 (high - low)``
    (physical units, mA for the neuromodulation tasks). The shield still stands behind it."""

    def __init__(
        self,
        obs_dim: int,
        low: np.ndarray,
        high: np.ndarray,
        hidden_sizes: tuple[int, ...] = (256, 256),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        low, high = checked_box(low, high)
        self.spec = {
            "kind": "deterministic",
            "obs_dim": int(obs_dim),
            "low": low.tolist(),
            "high": high.tolist(),
            "hidden_sizes": list(hidden_sizes),
            "activation": activation,
        }
        self.net = _mlp([obs_dim, *hidden_sizes, low.size], activation, out_gain=1.0)
        self.register_buffer("low", torch.tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(high, dtype=torch.float32))

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> DeterministicActor:
        """Rebuild from :attr:`spec` (the weights come from a state dict)."""
        return cls(**spec_kwargs(spec))

    @property
    def act_dim(self) -> int:
        return int(self.low.shape[0])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """mu(s) in [-1, 1], ``(batch, act_dim)``."""
        return torch.tanh(self.net(obs))

    def to_box(self, a: torch.Tensor) -> torch.Tensor:
        """Map actions in [-1, 1] onto the action box, in its units."""
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action (no noise), on the box."""
        return self.to_box(self.forward(obs))


class QCritics(Critics):
    """Q_k(s, a) for k = 0..n-1 (0, 1: the reward twins; 2..: the cost channels): the
    parameters and initialisation of :class:`~neuromod.learn.networks.Critics` on [s, a],
    evaluated by :class:`~neuromod.learn.ensemble.EnsembleMLP` (one batched product per
    layer, the backward pass written out)."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_critics: int,
        hidden_sizes: tuple[int, ...] = (256, 256),
        activation: str = "relu",
    ) -> None:
        super().__init__(obs_dim + act_dim, n_critics, hidden_sizes, activation)

    def forward(  # type: ignore[override]
        self, obs: torch.Tensor, act: torch.Tensor, which: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``(batch, n)`` values. ``which``: only those critics, with their weights detached
        (the actor's objective: gradients reach the action, not the critics)."""
        x = torch.cat([obs, act], dim=-1)
        params = [p for wb in zip(self.weights, self.biases, strict=True) for p in wb]
        if which is not None:
            params = [p.detach().index_select(0, which) for p in params]
        return EnsembleMLP.apply(x, self.activation, *params).T


@dataclass
class TD3Nets:
    """Everything that learns, with the target copies and their parameter lists."""

    actor: DeterministicActor
    critics: QCritics
    actor_target: DeterministicActor
    critics_target: QCritics
    actor_opt: torch.optim.Optimizer
    critic_opt: torch.optim.Optimizer

    def __post_init__(self) -> None:
        for p in (*self.actor_target.parameters(), *self.critics_target.parameters()):
            p.requires_grad_(False)
        self._online = [*self.actor.parameters(), *self.critics.parameters()]
        self._target = [*self.actor_target.parameters(), *self.critics_target.parameters()]
        n = self.critics.n_critics
        device = self.actor.low.device
        # The actor's critics: Q_1 and the cost critics (Q_2 only enters the targets).
        self.actor_critics = torch.tensor([0, *range(2, n)], dtype=torch.long, device=device)
        # The target critics at two actions: the twins at a~', the cost critics at mu'(s').
        self.twin_index = torch.tensor([0, 1], dtype=torch.long, device=device)
        self.cost_index = torch.tensor(list(range(2, n)), dtype=torch.long, device=device)

    def polyak(self, tau: float) -> None:
        """theta' <- tau theta + (1 - tau) theta' for every target parameter."""
        polyak_(self._target, self._online, tau)


class LeanAdam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)``: the same state, state dict and arithmetic, stepped by
    one call of the fused kernel once the state exists (the general ``step`` regroups the
    tensors and checks every option on every call, a tenth of a millisecond that a TD3 step,
    which makes 1.5 optimiser steps, would pay every env step). One parameter group, no
    closure; every parameter must have a gradient."""

    def __init__(self, params: Any, lr: float, eps: float = 1e-8) -> None:
        super().__init__(params, lr=lr, eps=eps, fused=True)
        self._lists: tuple[list[torch.Tensor], ...] | None = None

    @torch.no_grad()
    def step(self, closure: None = None) -> None:  # type: ignore[override]
        group = self.param_groups[0]
        params = group["params"]
        if self._lists is None or not hasattr(torch, "_fused_adam_"):
            super().step()
            if len(self.param_groups) == 1 and all(p in self.state for p in params):
                st = [self.state[p] for p in params]
                self._lists = (
                    [s["exp_avg"] for s in st],
                    [s["exp_avg_sq"] for s in st],
                    [s["step"] for s in st],
                )
            return
        exp_avgs, exp_avg_sqs, steps = self._lists
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            [p.grad for p in params],
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._lists = None  # the state tensors are new ones


def adam(params: Any, lr: float, device: torch.device, eps: float = 1e-8) -> torch.optim.Optimizer:
    """Adam (betas 0.9 / 0.999): one fused kernel per step on the CPU (:class:`LeanAdam`),
    ``torch.optim.Adam`` elsewhere. Both learners' optimisers (TD3-Lag: eps 1e-8, as TD3's
    code; PPO-Lag and A2C-Lag: eps 1e-5)."""
    if device.type == "cpu":
        return LeanAdam(params, lr=lr, eps=eps)
    return torch.optim.Adam(params, lr=lr, eps=eps)


def polyak_(targets: list[torch.Tensor], sources: list[torch.Tensor], tau: float) -> None:
    """In place: t <- tau s + (1 - tau) t, as one fused call (``lerp``: t + tau (s - t))."""
    with torch.no_grad():
        torch._foreach_lerp_(targets, sources, tau)


# ---- the step ----------------------------------------------------------------------------------
def smoothed_target_actions(
    actor_target: DeterministicActor,
    next_obs: torch.Tensor,
    noise: torch.Tensor,
    clip: float,
    mu_next: torch.Tensor | None = None,
) -> torch.Tensor:
    """a~' = clip(mu'(s') + clip(noise, -clip, clip), -1, 1); ``noise`` is sigma * eps;
    ``mu_next``: mu'(s') when the caller has it already."""
    mu = actor_target(next_obs) if mu_next is None else mu_next
    return (mu + noise.clamp(-clip, clip)).clamp(-1.0, 1.0)


def td_targets(
    next_q: torch.Tensor,
    rewards: torch.Tensor,
    costs: torch.Tensor,
    terminated: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """``(B, 2 + K)`` targets: both reward twins get r + gamma (1 - term) min(Q'_1, Q'_2), cost
    critic i gets c_i + gamma (1 - term) Q'_ci. ``next_q`` (B, 2 + K) target values at
    (s', a~'); ``rewards``, ``terminated`` (B,); ``costs`` (B, K)."""
    discount = gamma * (1.0 - terminated)
    y_r = rewards + discount * torch.minimum(next_q[:, 0], next_q[:, 1])
    y_c = costs + discount[:, None] * next_q[:, 2:]
    return torch.cat([y_r[:, None], y_r[:, None], y_c], dim=1)


@dataclass
class Batch:
    """Transitions drawn from the replay buffer, on the training device."""

    obs: torch.Tensor
    """(B, obs_dim), as the networks see it (normalised if the run normalises)."""
    actions: torch.Tensor
    """(B, act_dim) in [-1, 1]."""
    rewards: torch.Tensor
    """(B,) raw rewards."""
    costs: torch.Tensor
    """(B, K) constrained costs in the learner's units (divided by the budgets by default)."""
    next_obs: torch.Tensor
    """(B, obs_dim): the observation after the step (a truncated episode's final one)."""
    terminated: torch.Tensor
    """(B,) 1.0 where the episode terminated (no bootstrap), else 0.0."""


def critic_losses(
    nets: TD3Nets, batch: Batch, noise: torch.Tensor, cfg: TD3LagConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(per-critic squared errors ``(2 + K,)`` against the smoothed, clipped double-Q
    targets, the batch's mean Q_1). ``noise``: standard-normal ``(B, act_dim)``."""
    with torch.no_grad():
        mu_next = nets.actor_target(batch.next_obs)
        a_next = smoothed_target_actions(
            nets.actor_target,
            batch.next_obs,
            cfg.target_noise * noise,
            cfg.target_noise_clip,
            mu_next,
        )
        if cfg.cost_target_action == "noise_free" and nets.critics_target.n_critics > 2:
            twins = nets.critics_target(batch.next_obs, a_next, nets.twin_index)
            costs_q = nets.critics_target(batch.next_obs, mu_next, nets.cost_index)
            next_q = torch.cat([twins, costs_q], dim=1)
        else:
            next_q = nets.critics_target(batch.next_obs, a_next)
        y = td_targets(next_q, batch.rewards, batch.costs, batch.terminated, cfg.gamma)
    q = nets.critics(batch.obs, batch.actions)
    return (q - y).square().mean(0), q[:, 0].detach().mean()


def actor_loss(
    nets: TD3Nets, obs: torch.Tensor, lambdas: torch.Tensor, normalize: bool
) -> torch.Tensor:
    """-E[(Q_1(s, mu(s)) - sum_i lambda_i Q_ci(s, mu(s))) / (1 + sum_i lambda_i)] (without the
    denominator if not ``normalize``); the critics' weights are detached (``which``), so
    the gradient reaches the actor only."""
    qa = nets.critics(obs, nets.actor(obs), nets.actor_critics)
    objective = qa[:, 0] - (qa[:, 1:] * lambdas).sum(-1)
    if normalize:
        objective = objective / (1.0 + lambdas.sum())
    return -objective.mean()


def update(
    nets: TD3Nets,
    batch: Batch,
    noise: torch.Tensor,
    lambdas: torch.Tensor,
    cfg: TD3LagConfig,
    update_actor: bool,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """One critic step (and, if ``update_actor``, one actor step and one Polyak step).

    ``noise``: standard-normal draws ``(B, act_dim)`` for the target smoothing (the caller's
    generator); ``lambdas`` (K,): the accountant's multipliers. Returns (per-critic squared
    errors ``(2 + K,)``, the actor loss or None, the mean Q_1 of the batch), as tensors, so
    the loop does not wait on them.
    """
    # Critics: regress on the targets.
    errors, q_mean = critic_losses(nets, batch, noise, cfg)
    nets.critic_opt.zero_grad(set_to_none=True)
    errors.sum().backward()
    if cfg.max_grad_norm is not None:
        nets.critics.clip_grad_norm_(cfg.max_grad_norm)
    nets.critic_opt.step()

    loss = None
    if update_actor:
        # Actor: ascend the priced value of its own action; then the targets follow.
        loss = actor_loss(nets, batch.obs, lambdas, cfg.normalize_lagrangian)
        nets.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(nets.actor.parameters(), cfg.max_grad_norm)
        nets.actor_opt.step()
        nets.polyak(cfg.tau)
        loss = loss.detach()
    return errors.detach(), loss, q_mean
