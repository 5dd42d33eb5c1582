"""`Accountant`: one Lagrange multiplier per cost channel, each against a budget.

The constrained problem max_pi J_r(pi) s.t. J_ci(pi) <= d_i is relaxed to the saddle point
min_{lambda >= 0} max_pi J_r - sum_i lambda_i (J_ci - d_i) (Altman 1999; Ray, Achiam & Amodei
2019). The learner ascends in pi with the priced advantage

    A = (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i)

(the normalisation keeps the advantage's scale bounded as lambda grows; OmniSafe's PPO-Lag
does the same), and the accountant moves lambda, once per policy update, by one of:

* projected dual ascent:  lambda <- max(0, lambda + eta (J_c - d))  (optionally an Adam step
  on the same gradient, as OmniSafe does), clamped at ``lambda_max``;
* the PID Lagrangian (Stooke, Achiam & Abbeel 2020, ICML, Algorithm 2):

      Delta_t = clip(J_c,t - d, -e, e)                           (e: ``error_clip``)
      P_t = a_p P_{t-1} + (1 - a_p) Delta_t                     (EMA of the error)
      I_t = min(lambda_max, max(0, I_{t-1} + K_i Delta_t))      (integral, anti-windup)
      C_t = a_d C_{t-1} + (1 - a_d) J_c,t                       (EMA of the cost)
      D_t = max(0, C_t - C_{t-delay})                           (only rising cost counts)
      lambda_t = min(lambda_max, max(0, K_p P_t + I_t + K_d D_t))

Two guards keep the price from winding up (``docs/learner.md`` measures both):

* **anti-windup**: the PID integral is clamped to [0, lambda_max], so once lambda sits at its
  cap the integral stops growing, and it never holds more than the cap can use;
* **a symmetric error** (``error_clip``): with costs divided by their budgets (d = 1) the raw
  error J_c / d - 1 lies in [-1, inf): one bad episode at 40 times the budget pushes lambda
  up as much as 40 episodes at zero cost pull it down. Clipping it to [-e, e] (e = 1 for
  budget-normalised costs) makes rising and falling equally fast. Both dual ascent and the
  PID terms see the clipped error (the derivative term reads the cost itself, unclipped,
  but only rises).

``warmup``: the first ``warmup`` updates only record the cost; lambda stays at its start and
no state moves (OmniSafe's TD3Lag waits likewise before its multiplier learns).

A NaN or infinite cost never reaches lambda: by default it raises :class:`CostError` naming
the channel; with ``on_invalid="refuse"`` it is written in the ledger and lambda stays.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np


class CostError(ValueError):
    """A cost handed to the accountant was NaN or infinite (the message names the channel)."""


@dataclass(frozen=True)
class LedgerEntry:
    """One multiplier update of one channel."""

    update: int
    channel: str
    cost: float
    budget: float
    lambda_before: float
    lambda_after: float
    refused: bool = False


@dataclass(frozen=True)
class PIDGains:
    """Gains of the PID Lagrangian (Stooke et al. 2020); defaults follow OmniSafe's CPPOPID."""

    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    p_ema: float = 0.95
    """a_p: EMA factor of the proportional term (0: no smoothing)."""
    d_ema: float = 0.95
    """a_d: EMA factor of the cost the derivative uses."""
    d_delay: int = 10
    """The derivative compares the smoothed cost with its value this many updates ago."""


class Accountant:
    """Dual variables that price cumulative constraints; see the module docstring."""

    def __init__(
        self,
        budgets: Mapping[str, float],
        *,
        method: Literal["dual_ascent", "pid"] = "dual_ascent",
        lr: float = 0.05,
        optimizer: Literal["sgd", "adam"] = "sgd",
        init: float | Mapping[str, float] = 0.0,
        lambda_max: float = 100.0,
        pid: PIDGains | None = None,
        on_invalid: Literal["raise", "refuse"] = "raise",
        error_clip: float | None = None,
        warmup: int = 0,
    ) -> None:
        if not budgets:
            raise ValueError("an accountant needs at least one budget")
        for name, d in budgets.items():
            if not (isinstance(d, int | float) and math.isfinite(d)):
                raise ValueError(f"budgets.{name}: {d!r} is not allowed (allowed: a finite number)")
        if method not in ("dual_ascent", "pid"):
            raise ValueError(
                f"accountant.method: {method!r} is not allowed (allowed: dual_ascent, pid)"
            )
        if optimizer not in ("sgd", "adam"):
            raise ValueError(
                f"accountant.optimizer: {optimizer!r} is not allowed (allowed: sgd, adam)"
            )
        if on_invalid not in ("raise", "refuse"):
            raise ValueError(
                f"accountant.on_invalid: {on_invalid!r} is not allowed (allowed: raise, refuse)"
            )
        if not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"accountant.lr: {lr!r} is not allowed (allowed: a finite number > 0)")
        if not (lambda_max > 0):
            raise ValueError(f"accountant.lambda_max: {lambda_max!r} is not allowed (allowed: > 0)")
        if error_clip is not None and not (
            isinstance(error_clip, int | float) and math.isfinite(error_clip) and error_clip > 0
        ):
            raise ValueError(
                f"accountant.error_clip: {error_clip!r} is not allowed "
                "(allowed: None or a finite number > 0)"
            )
        if not (isinstance(warmup, int) and not isinstance(warmup, bool) and warmup >= 0):
            raise ValueError(
                f"accountant.warmup: {warmup!r} is not allowed (allowed: an integer >= 0)"
            )
        self.names: tuple[str, ...] = tuple(budgets)
        self.error_clip = None if error_clip is None else float(error_clip)
        self.warmup = int(warmup)
        self.budgets = np.array([float(budgets[n]) for n in self.names])
        self.method = method
        self.lr = float(lr)
        self.optimizer = optimizer
        self.lambda_max = float(lambda_max)
        self.pid = pid or PIDGains()
        self.on_invalid = on_invalid
        init_map = init if isinstance(init, Mapping) else dict.fromkeys(self.names, init)
        lam0 = np.array([float(init_map.get(n, 0.0)) for n in self.names])
        if not np.all(np.isfinite(lam0)) or np.any(lam0 < 0):
            raise ValueError("accountant.init: multipliers must start finite and >= 0")
        self._lam = np.minimum(lam0, self.lambda_max)
        k = len(self.names)
        self._adam_m = np.zeros(k)
        self._adam_v = np.zeros(k)
        self._pid_p = np.zeros(k)
        self._pid_i = np.zeros(k)
        self._pid_c = np.zeros(k)
        self._pid_hist: deque[np.ndarray] = deque(maxlen=max(1, self.pid.d_delay))
        self.n_updates = 0
        self.ledger: list[LedgerEntry] = []

    # ---- reading -----------------------------------------------------------------------
    @property
    def multipliers(self) -> dict[str, float]:
        """The current multipliers by channel name."""
        return {n: float(v) for n, v in zip(self.names, self._lam, strict=True)}

    @property
    def lambdas(self) -> np.ndarray:
        """The current multipliers as an array, in :attr:`names` order."""
        return self._lam.copy()

    def combine_advantages(self, adv_reward: Any, adv_costs: Any) -> Any:
        """(A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i).

        ``adv_costs`` has the channels on its last axis (shape ``(..., n_channels)``); works
        for numpy arrays and for torch tensors alike (no torch import here).
        """
        lam = self._lam
        if hasattr(adv_costs, "new_tensor"):  # a torch tensor: keep it on its device
            lam_t = adv_costs.new_tensor(lam)
            return (adv_reward - (adv_costs * lam_t).sum(-1)) / (1.0 + float(lam.sum()))
        return (np.asarray(adv_reward) - np.asarray(adv_costs) @ lam) / (1.0 + lam.sum())

    # ---- the update --------------------------------------------------------------------
    def update(
        self, mean_episode_costs: Mapping[str, float] | Sequence[float] | np.ndarray
    ) -> dict[str, float]:
        """Move every multiplier once from the mean episode cost of each channel."""
        if isinstance(mean_episode_costs, Mapping):
            missing = [n for n in self.names if n not in mean_episode_costs]
            if missing:
                raise CostError(f"no cost given for channel(s) {missing}")
            costs = np.array([float(mean_episode_costs[n]) for n in self.names])
        else:
            costs = np.asarray(mean_episode_costs, dtype=float).reshape(-1)
            if costs.shape != (len(self.names),):
                raise CostError(
                    f"expected {len(self.names)} costs ({list(self.names)}), got {costs.shape}"
                )
        valid = np.isfinite(costs)
        if not valid.all() and self.on_invalid == "raise":
            bad = [f"{n}={c}" for n, c, v in zip(self.names, costs, valid, strict=True) if not v]
            raise CostError(
                f"non-finite episode cost for channel(s) {', '.join(bad)}; multipliers unchanged"
            )
        before = self._lam.copy()
        err = np.where(valid, costs - self.budgets, 0.0)
        if self.error_clip is not None:
            err = np.clip(err, -self.error_clip, self.error_clip)
        if self.n_updates < self.warmup:
            new = before  # warming up: the cost is recorded, the price waits
        elif self.method == "dual_ascent":
            new = self._dual_step(err, valid)
        else:
            new = self._pid_step(err, np.where(valid, costs, 0.0), valid)
        new = np.where(valid, np.clip(new, 0.0, self.lambda_max), before)
        self._lam = new
        self.n_updates += 1
        for i, n in enumerate(self.names):
            self.ledger.append(
                LedgerEntry(
                    update=self.n_updates,
                    channel=n,
                    cost=float(costs[i]),
                    budget=float(self.budgets[i]),
                    lambda_before=float(before[i]),
                    lambda_after=float(new[i]),
                    refused=not bool(valid[i]),
                )
            )
        return self.multipliers

    def _dual_step(self, err: np.ndarray, valid: np.ndarray) -> np.ndarray:
        if self.optimizer == "sgd":
            return self._lam + self.lr * err
        # Adam on the loss -lambda * (J_c - d), whose gradient in lambda is -(J_c - d).
        b1, b2, eps = 0.9, 0.999, 1e-8
        g = -err
        m = np.where(valid, b1 * self._adam_m + (1 - b1) * g, self._adam_m)
        v = np.where(valid, b2 * self._adam_v + (1 - b2) * g * g, self._adam_v)
        self._adam_m, self._adam_v = m, v
        t = self.n_updates + 1 - self.warmup
        step = self.lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
        return self._lam - step

    def _pid_step(self, err: np.ndarray, costs: np.ndarray, valid: np.ndarray) -> np.ndarray:
        g = self.pid
        self._pid_p = np.where(valid, g.p_ema * self._pid_p + (1 - g.p_ema) * err, self._pid_p)
        # Anti-windup: the integral never holds more than the multiplier can use.
        integral = np.clip(self._pid_i + g.ki * err, 0.0, self.lambda_max)
        self._pid_i = np.where(valid, integral, self._pid_i)
        self._pid_c = np.where(valid, g.d_ema * self._pid_c + (1 - g.d_ema) * costs, self._pid_c)
        oldest = self._pid_hist[0] if self._pid_hist else np.zeros_like(self._pid_c)
        d = np.maximum(0.0, self._pid_c - oldest)
        self._pid_hist.append(self._pid_c.copy())
        return g.kp * self._pid_p + self._pid_i + g.kd * d

    # ---- persistence -------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly where this accountant is (plain data)."""
        return {
            "names": list(self.names),
            "budgets": self.budgets.tolist(),
            "lambdas": self._lam.tolist(),
            "adam_m": self._adam_m.tolist(),
            "adam_v": self._adam_v.tolist(),
            "pid_p": self._pid_p.tolist(),
            "pid_i": self._pid_i.tolist(),
            "pid_c": self._pid_c.tolist(),
            "pid_hist": [h.tolist() for h in self._pid_hist],
            "n_updates": self.n_updates,
            "ledger": [asdict(e) for e in self.ledger],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` (channels must match)."""
        if list(state["names"]) != list(self.names):
            raise ValueError(f"accountant channels differ: {state['names']} vs {list(self.names)}")
        self.budgets = np.array(state["budgets"], dtype=float)
        self._lam = np.array(state["lambdas"], dtype=float)
        self._adam_m = np.array(state["adam_m"], dtype=float)
        self._adam_v = np.array(state["adam_v"], dtype=float)
        self._pid_p = np.array(state["pid_p"], dtype=float)
        self._pid_i = np.array(state["pid_i"], dtype=float)
        self._pid_c = np.array(state["pid_c"], dtype=float)
        self._pid_hist = deque(
            (np.array(h, dtype=float) for h in state["pid_hist"]), maxlen=max(1, self.pid.d_delay)
        )
        self.n_updates = int(state["n_updates"])
        self.ledger = [LedgerEntry(**e) for e in state["ledger"]]
