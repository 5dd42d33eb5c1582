"""The Lagrangian parts PPO-Lag and A2C-Lag share: which channels are constrained, in what
units the learner sees them, the accountant that prices them and the cost it is fed.

Cost units (``LearnerConfig.cost_scale="budget"``, the default): every constrained cost is
divided by its budget before a critic or the accountant sees it, so the accountant holds
J_c / d <= 1 for every channel. The Lagrangian is then

    L(pi, lambda) = J_r(pi) - sum_i lambda_i (J_ci(pi) / d_i - 1),

the cost critics learn c / d, and ``Accountant.combine_advantages`` prices those advantages
with the same lambda: consistent, and one multiplier rate (``lambda_lr``, the PID gains)
fits channels as different as an energy fraction (budget 0.5), a side-effect rate (0.02) and
a walker's velocity count (25 per episode). A budget of 0 keeps its raw units (scale 1).

Cost centring (``cost_centering``): the cost critics learn c_t / s - b with b the budget's
per-step rate in the same units (d / s for per-step budgets, d / (s T) for a per-episode
budget over a time limit of T steps). Costs are non-negative and a terminated episode has
no cost after it, so with b = 0 a walker that falls escapes every future cost: under a high
price ending the episode looks cheaper than walking. With b subtracted, a gait that spends
exactly its budget and a fall are worth the same, a gait inside its budget is worth more
than falling, and for continuing tasks the shift changes no advantage (it is a constant).

The price itself (J_c against d) is always measured on the uncentred cost, by episode
windows where asked (:class:`CostWindow`).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from neuromod.learn.config import NEUROMOD_BUDGETS, ConfigError, LearnerConfig, centering
from neuromod.learn.rollout import Rollout
from safety import Accountant, PIDGains


def constrained_channels(
    cfg: LearnerConfig, env_cost_names: list[str]
) -> tuple[list[str], np.ndarray, dict[str, float]]:
    """(names, their indices in the env's cost vector, budgets in raw units)."""
    if cfg.budgets is None:
        budgets = {n: d for n, d in NEUROMOD_BUDGETS.items() if n in env_cost_names}
        if not budgets:
            raise ConfigError(
                f"learner.budgets: None is not allowed for an env with costs {env_cost_names} "
                "(allowed: a budget for at least one of them)"
            )
    else:
        unknown = [n for n in cfg.budgets if n not in env_cost_names]
        if unknown:
            raise ConfigError(
                f"learner.budgets.{unknown[0]}: no such cost channel "
                f"(allowed: {', '.join(env_cost_names)})"
            )
        budgets = dict(cfg.budgets)
    names = [n for n in env_cost_names if n in budgets]  # the env's order
    index = np.array([env_cost_names.index(n) for n in names], dtype=np.int64)
    return names, index, {n: float(budgets[n]) for n in names}


def cost_scales(cfg: LearnerConfig, budgets: dict[str, float]) -> np.ndarray:
    """Divisor per constrained channel: its budget ("budget" scale, non-zero budgets) or 1."""
    d = np.array(list(budgets.values()), dtype=np.float64)
    if cfg.cost_scale == "none":
        return np.ones_like(d)
    return np.where(d > 0, d, 1.0)


def make_accountant(cfg: LearnerConfig, budgets: dict[str, float]) -> Accountant:
    """The safety accountant, in the learner's cost units (see the module docstring)."""
    scale = cost_scales(cfg, budgets)
    aim = 1.0 - float(cfg.budget_margin)
    scaled = {n: aim * d / s for (n, d), s in zip(budgets.items(), scale, strict=True)}
    return Accountant(
        scaled,
        method=cfg.accountant,
        lr=cfg.lambda_lr,
        optimizer=cfg.lambda_optimizer,
        init=cfg.lambda_init,
        lambda_max=cfg.lambda_max,
        error_clip=cfg.lambda_error_clip,
        adam_clip=cfg.lambda_adam_clip,
        warmup=cfg.lambda_warmup,
        pid=PIDGains(
            kp=cfg.pid_kp,
            ki=cfg.pid_ki,
            kd=cfg.pid_kd,
            p_ema=cfg.pid_p_ema,
            d_ema=cfg.pid_d_ema,
            d_delay=cfg.pid_d_delay,
        ),
    )


def decision_advantage(accountant: Accountant, batch: Any, normalize: bool) -> tuple[Any, Any]:
    """``(advantage (B,), weight (B,) or None)`` for the actor: :func:`priced_advantage` over
    the batch, or, where the env marks its decisions (``batch.decision``, an event-triggered
    action), over the decisions only (standardised among them), 0 elsewhere, with the
    decisions' 0/1 weight for the losses' means (the other transitions carry no policy
    gradient)."""
    import torch

    mask = batch.decision
    if mask is None:
        return priced_advantage(accountant, batch.advantages, normalize), None
    adv = torch.zeros(batch.size, device=batch.advantages.device)
    if int(mask.sum()) > 1:
        adv[mask] = priced_advantage(accountant, batch.advantages[mask], normalize)
    return adv, mask.float()


def priced_advantage(accountant: Accountant, advantages: Any, normalize: bool) -> Any:
    """The advantage the actor ascends: (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i).

    ``advantages`` (B, 1 + K), reward first (torch or numpy). With ``normalize`` (as
    OmniSafe's on-policy Lagrangian learners: ``standardized_rew_adv``,
    ``standardized_cost_adv``) A_r is standardised over the batch and each A_ci centred
    *before* they are combined, so lambda trades one standard deviation of reward
    advantage against the cost advantage in its own units, and the 1 + sum lambda divisor
    does shrink the step as the price rises. (Standardising after combining, as this
    learner did before, cancels that divisor and lets the price set only a direction.)
    """
    a_r, a_c = advantages[:, 0], advantages[:, 1:]
    if normalize:
        a_r = (a_r - a_r.mean()) / (a_r.std() + 1e-8)
        a_c = a_c - a_c.mean(0)
    return accountant.combine_advantages(a_r, a_c)


def cost_offsets(
    cfg: Any, budgets: dict[str, float], scale: np.ndarray, episode_limit: int | None
) -> np.ndarray:
    """b per constrained channel, in the learner's cost units (see the module docstring): what
    the cost critics' per-step cost is centred by; zeros when ``cost_centering`` is "none"."""
    d = (1.0 - float(cfg.budget_margin)) * np.array(list(budgets.values()), np.float64) / scale
    if centering(cfg) == "none":
        return np.zeros_like(d)
    if cfg.cost_mode == "per_step":
        return d
    if not episode_limit:
        raise ConfigError(
            'learner.cost_centering: "budget" is not allowed for per-episode budgets on an env '
            'without a time limit (allowed: "none", or an env with max_episode_steps)'
        )
    return d / float(episode_limit)


class CostWindow:
    """The most recent ``size`` priced episodes' costs (constrained channels, raw units):
    J_c is their mean, so one epoch's one or two episodes do not swing the price."""

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self.costs: deque[np.ndarray] = deque(maxlen=self.size)

    def add(self, costs: list[np.ndarray]) -> np.ndarray | None:
        """Add this update's episodes; the window's mean (None while it is empty)."""
        self.costs.extend(np.asarray(c, dtype=np.float64) for c in costs)
        return np.mean(np.stack(self.costs), axis=0) if self.costs else None

    def state_dict(self) -> list[list[float]]:
        return [c.tolist() for c in self.costs]

    def load_state_dict(self, state: list[list[float]]) -> None:
        self.costs = deque((np.asarray(c, dtype=np.float64) for c in state), maxlen=self.size)


def episode_costs(
    cfg: Any,
    episodes: list[dict[str, Any]],
    index: np.ndarray,
    window: CostWindow | None,
) -> np.ndarray | None:
    """J_c per constrained channel in raw units from finished episodes: the mean summed cost
    ("per_episode"; over the last ``cost_window`` episodes when there is a window) or the
    mean per-step cost of those episodes ("per_step"); None when there is none to price (the
    multipliers then wait)."""
    if cfg.cost_mode == "per_step":
        if not episodes:
            return None
        steps = sum(ep["length"] for ep in episodes)
        return np.sum([ep["cost"][index] for ep in episodes], axis=0) / max(steps, 1)
    costs = [ep["cost"][index] for ep in episodes]
    if window is not None:
        return window.add(costs)
    return np.mean(costs, axis=0) if costs else None


def constraint_costs(
    rollout: Rollout, index: np.ndarray, cfg: LearnerConfig, window: CostWindow | None = None
) -> np.ndarray | None:
    """J_c per constrained channel in raw units, as its budget means it, from one rollout.

    "per_step": the mean per-step cost over the rollout's valid steps. "per_episode": the
    mean summed cost of the episodes that ended in the rollout (or of the last
    ``cost_window`` episodes); None when there are none (the multipliers then wait).
    """
    if cfg.cost_mode == "per_step":
        valid = rollout.valid
        return rollout.costs[valid][:, index].mean(axis=0)
    return episode_costs(cfg, rollout.episodes, index, window)
