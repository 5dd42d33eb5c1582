"""`Accountant`: one Lagrange multiplier per cost channel, each against a budget.

The constrained problem max_pi J_r(pi) s.t. J_ci(pi) <= d_i is relaxed to the saddle point
min_{lambda >= 0} max_pi J_r - sum_i lambda_i (J_ci - d_i) (Altman 1999; Ray, Achiam & Amodei
2019). The learner ascends in pi with the priced advantage

    A = (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i)

(the normalisation keeps the advantage's scale bounded as lambda grows; OmniSafe's PPO-Lag
does the same), and the accountant moves lambda, once per policy update, by one of:

* projected dual ascent:  lambda <- max(0, lambda + eta (J_c - d))  (optionally an Adam step
  on the same gradient, as OmniSafe does), clamped at ``lambda_max``;
* the PID Lagrangian (Stooke, Achiam & Abbeel 2020, ICML, Algorithm 2, with OmniSafe's EMA
  smoothing of the P and D terms), as this code computes it:

      e_t = clip(J_c,t - d, -c, c)                  (c: ``error_clip``; None: unclipped)
      P_t = a_p P_{t-1} + (1 - a_p) e_t              (EMA of the error, P_0 = 0)
      C_t = a_d C_{t-1} + (1 - a_d) J_c,t            (EMA of the cost, C_0 = J_c,1)
      D_t = max(0, C_t - C_{max(0, t-delay)})        (only a rising cost counts; D_1 = 0)
      R_t = lambda_max - K_p P_t - K_d D_t           (the room P and D leave under the cap)
      I_t = clip(I_{t-1} + K_i e_t, 0, min(lambda_max, max(I_{t-1}, R_t)))   (I_0 = init)
      lambda_t = min(lambda_max, max(0, K_p P_t + I_t + K_d D_t))

  t counts the updates after ``warmup``; C_0, and so D, start per channel at its first valid
  cost.

Three guards keep the price from winding up or kicking (``docs/learner.md`` measures them):

* **anti-windup** (conditional integration): the integral rises only as far as the room P
  and D leave under ``lambda_max``, so it stops growing once lambda is at its cap, and it
  never holds more than the cap can use: lambda leaves the cap as soon as the error turns
  negative (unless P or D are still rising). The bound never pushes the integral down (a spike of P or D that
  takes lambda to the cap leaves the integral as it was), and the integral stays in [0,
  lambda_max]. Stooke et al. and OmniSafe keep their integral only >= 0; this is the usual
  clamping anti-windup of a PID controller (Astrom & Murray 2008, Feedback Systems, ch. 10).
* **a derivative from the first cost**: the cost EMA and its history start at the first cost
  (Stooke et al.'s and OmniSafe's start at 0, so a constant cost reads as rising until its
  EMA has converged and the history has filled, and kicks lambda up by as much as K_d times
  the cost); a constant cost has no derivative from the first update on. The integral starts at the
  initial multiplier (as OmniSafe's ``pid_i = lagrangian_multiplier_init``), so a cost at
  the budget keeps lambda where it started.
* **a symmetric error** (``error_clip``): with costs divided by their budgets (d = 1) the raw
  error J_c / d - 1 lies in [-1, inf): one bad episode at 40 times the budget pushes lambda
  up as much as 40 episodes at zero cost pull it down. Clipping it to [-c, c] (c = 1 for
  budget-normalised costs) makes rising and falling equally fast. Both dual ascent and the
  PID terms see the clipped error (the derivative term reads the cost itself, unclipped,
  but only rises).

**Adam's bounded moments** (``adam_clip``, default 10). Adam divides its first moment m by
the root of its second moment v, an average of g^2 that forgets at b2 = 0.999 per update: one
outlier cost G (say 1e155 against a budget of 1) puts (1 - b2) G^2 into v, and for the next
~ln(G^2 / g^2) / (1 - b2) updates (700 000 here; 46 000 for G = 1e10) every ordinary
gradient g moves lambda by about lr g / sqrt(v), i.e. not at all; beyond G ~ 1e154 the
bias-corrected v overflows (beyond ~4e155 v itself), and lambda never moves again. So the
gradient that feeds Adam's moments is bounded:

    g_i = -clip(J_ci - d_i, -k s_i, k s_i),    s_i = |d_i| (1 where d_i = 0),  k: adam_clip

(after ``error_clip``, if set). Adam is invariant to the scale of its gradients (up to its
eps): while every error exceeds the bound lambda still rises by lr per update, as unclipped,
so the clip does not slow a sustained violation; it bounds how much one outlier weighs
against the typical errors, which are of the budget's size: in v at most as much as k^2 =
100 updates whose error is one budget. After an outlier of any size, 20 updates at twice the
budget each move lambda at least 46 % of the outlier-free rate and raise it half as far in
all (72 % of the rate 100 updates on; ``tests/test_accountant.py`` measures it). For
budget-normalised costs (the learner's default) the bound is k (1 - ``budget_margin``)
budgets; a zero budget keeps the raw unit, as the learner's cost scale does. Errors within
the bound are untouched, so ordinary runs are value-for-value those of plain Adam;
``adam_clip=None`` is plain Adam (OmniSafe's).

**Nothing overflows.** Whatever the (finite) cost, gains or loaded state, the update keeps
every number finite: errors and costs are saturated at +-1e150 before use (Adam's g^2 then
stays finite even with ``adam_clip=None``), every stored moment, EMA and PID term at
+-1e300, so no sum of them overflows and no inf - inf or 0 * inf can make a NaN. Values that
large are far beyond any lambda_max, so the result is the clamped value it always was.

``warmup``: the first ``warmup`` updates only record the cost; lambda stays at its start and
no state moves (OmniSafe's TD3Lag waits likewise before its multiplier learns).

A NaN or infinite cost never reaches lambda: by default it raises :class:`CostError` naming
the channel; with ``on_invalid="refuse"`` it is written in the ledger and lambda stays.

**Validation.** The constructor and :class:`PIDGains` refuse what would not make sense
(booleans are not numbers here; numpy scalars are), each with one line naming the setting,
the value and what is allowed; :meth:`Accountant.load_state_dict` checks every key of a
state before it changes anything, so a bad checkpoint leaves the accountant as it was.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import numpy as np

_ERR_CAP = 1e150
"""Errors and costs are saturated here before any use: g^2 <= 1e300 cannot overflow."""
_STATE_CAP = 1e300
"""Every stored moment, EMA and PID term is saturated here: a sum of a few stays finite."""
_STATE_KEYS = (
    "names",
    "budgets",
    "lambdas",
    "adam_m",
    "adam_v",
    "pid_p",
    "pid_i",
    "pid_c",
    "pid_hist",
    "n_updates",
    "ledger",
)
_OPTIONAL_KEYS = ("pid_started",)
"""State keys a checkpoint written before they existed may lack (defaults on load)."""


class CostError(ValueError):
    """A cost handed to the accountant was NaN or infinite (the message names the channel)."""


def _is_real(x: Any) -> bool:
    """A real number (numpy scalars included), not a boolean."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _is_int(x: Any) -> bool:
    """An integer (numpy integers included), not a boolean."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool | np.bool_)


def _finite(x: Any) -> bool:
    """A finite real number (an integer too large for a float is not)."""
    if not _is_real(x):
        return False
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _num(x: float) -> str:
    """A bound as the messages write it: 100 rather than 100.0, exact where it matters."""
    s = f"{x:g}"
    return s if float(s) == x else repr(float(x))


def _sat(x: np.ndarray) -> np.ndarray:
    return np.clip(x, -_STATE_CAP, _STATE_CAP)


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

    def __post_init__(self) -> None:
        def fail(name: str, allowed: str) -> None:
            raise ValueError(
                f"accountant.pid.{name}: {getattr(self, name)!r} is not allowed "
                f"(allowed: {allowed})"
            )

        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if not (_finite(v) and v >= 0):
                fail(name, "a finite number >= 0")
            object.__setattr__(self, name, float(v))
        for name in ("p_ema", "d_ema"):
            v = getattr(self, name)
            if not (_is_real(v) and 0 <= v < 1):
                fail(name, "a number in [0, 1)")
            object.__setattr__(self, name, float(v))
        if not (_is_int(self.d_delay) and self.d_delay >= 1):
            fail("d_delay", "an integer >= 1")
        object.__setattr__(self, "d_delay", int(self.d_delay))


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
        adam_clip: float | None = 10.0,
    ) -> None:
        if not isinstance(budgets, Mapping) or not budgets:
            raise ValueError("an accountant needs at least one budget")
        for name, d in budgets.items():
            if not _finite(d):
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
        for name, v in (("lr", lr), ("lambda_max", lambda_max)):
            if not (_finite(v) and v > 0):
                raise ValueError(
                    f"accountant.{name}: {v!r} is not allowed (allowed: a finite number > 0)"
                )
        for name, v in (("error_clip", error_clip), ("adam_clip", adam_clip)):
            if v is not None and not (_finite(v) and v > 0):
                raise ValueError(
                    f"accountant.{name}: {v!r} is not allowed "
                    "(allowed: None or a finite number > 0)"
                )
        if not (_is_int(warmup) and warmup >= 0):
            raise ValueError(
                f"accountant.warmup: {warmup!r} is not allowed (allowed: an integer >= 0)"
            )
        if pid is not None and not isinstance(pid, PIDGains):
            raise ValueError(f"accountant.pid: {pid!r} is not allowed (allowed: None or PIDGains)")
        self.names: tuple[str, ...] = tuple(budgets)
        self.lambda_max = float(lambda_max)
        self.budgets = np.array([float(budgets[n]) for n in self.names])
        self._lam = self._initial_lambdas(init)
        self.error_clip = None if error_clip is None else float(error_clip)
        self.adam_clip = None if adam_clip is None else float(adam_clip)
        self.warmup = int(warmup)
        self.method = method
        self.lr = float(lr)
        self.optimizer = optimizer
        self.pid = pid or PIDGains()
        self.on_invalid = on_invalid
        k = len(self.names)
        self._adam_m = np.zeros(k)
        self._adam_v = np.zeros(k)
        self._pid_p = np.zeros(k)
        # The integral holds the price: it starts at the initial multiplier (PID only).
        self._pid_i = self._lam.copy() if method == "pid" else np.zeros(k)
        self._pid_c = np.zeros(k)
        self._pid_started = np.zeros(k, dtype=bool)
        """Per channel: has the PID seen a valid cost (C_0 and its history are set from it)?"""
        self._pid_hist: deque[np.ndarray] = deque(maxlen=self.pid.d_delay)
        self.n_updates = 0
        self.ledger: list[LedgerEntry] = []

    def _initial_lambdas(self, init: Any) -> np.ndarray:
        allowed = f"a finite number in [0, {_num(self.lambda_max)}]"
        if isinstance(init, Mapping):
            unknown = [n for n in init if n not in self.names]
            if unknown:
                raise ValueError(
                    f"accountant.init.{unknown[0]}: no such channel "
                    f"(allowed: {', '.join(self.names)})"
                )
            values = {f"accountant.init.{n}": init.get(n, 0.0) for n in self.names}
        else:
            values = {"accountant.init": init}
        for path, v in values.items():
            if not (_finite(v) and 0 <= v <= self.lambda_max):
                raise ValueError(f"{path}: {v!r} is not allowed (allowed: {allowed})")
        if isinstance(init, Mapping):
            return np.array([float(init.get(n, 0.0)) for n in self.names])
        return np.full(len(self.names), float(init))

    @property
    def _adam_bound(self) -> np.ndarray:
        """The bound k s_i on the error Adam's moments see (module docstring); capped so that
        its square stays finite."""
        if self.adam_clip is None:
            return np.full(len(self.names), _ERR_CAP)
        scale = np.where(self.budgets != 0, np.abs(self.budgets), 1.0)
        with np.errstate(over="ignore"):
            return np.minimum(self.adam_clip * scale, _ERR_CAP)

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
        # Saturated at +-1e150 (module docstring); J_c - d past 1e308 is +-inf, then clipped.
        seen = np.where(valid, costs, 0.0)
        with np.errstate(over="ignore"):
            err = np.where(valid, np.clip(seen - self.budgets, -_ERR_CAP, _ERR_CAP), 0.0)
        seen = np.clip(seen, -_ERR_CAP, _ERR_CAP)
        if self.error_clip is not None:
            err = np.clip(err, -self.error_clip, self.error_clip)
        with np.errstate(over="ignore"):  # a product past 1e308 is inf, then clamped
            if self.n_updates < self.warmup:
                new = before  # warming up: the cost is recorded, the price waits
            elif self.method == "dual_ascent":
                new = self._dual_step(err, valid)
            else:
                new = self._pid_step(err, seen, valid)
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
        # Adam on the loss -lambda * (J_c - d), whose gradient in lambda is -(J_c - d), with
        # the error bounded first (module docstring: one outlier cannot freeze v).
        b1, b2, eps = 0.9, 0.999, 1e-8
        bound = self._adam_bound
        g = -np.clip(err, -bound, bound)
        m = np.where(valid, _sat(b1 * self._adam_m + (1 - b1) * g), self._adam_m)
        v = np.where(
            valid, np.minimum(b2 * self._adam_v + (1 - b2) * g * g, _STATE_CAP), self._adam_v
        )
        self._adam_m, self._adam_v = m, v
        t = self.n_updates + 1 - self.warmup
        step = self.lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
        return self._lam - step

    def _pid_step(self, err: np.ndarray, costs: np.ndarray, valid: np.ndarray) -> np.ndarray:
        g = self.pid
        p = _sat(g.p_ema * self._pid_p + (1 - g.p_ema) * err)
        self._pid_p = np.where(valid, p, self._pid_p)
        # The derivative starts from each channel's first cost (C_0 = J_1, and the history
        # reads C_0 before it): a constant cost never looks like a rising one.
        fresh = valid & ~self._pid_started
        if fresh.any():
            self._pid_c = np.where(fresh, costs, self._pid_c)
            for h in self._pid_hist:
                h[fresh] = costs[fresh]
            self._pid_started = self._pid_started | fresh
        oldest = self._pid_hist[0] if self._pid_hist else self._pid_c.copy()
        # a_d C + (1 - a_d) J written as an increment: a constant cost leaves C exactly as it is
        c = _sat(self._pid_c + (1 - g.d_ema) * (costs - self._pid_c))
        self._pid_c = np.where(valid, c, self._pid_c)
        d = _sat(np.maximum(0.0, self._pid_c - oldest))
        self._pid_hist.append(self._pid_c.copy())
        held = _sat(g.kp * self._pid_p) + _sat(g.kd * d)
        # Anti-windup: the integral rises only into the room P and D leave under the cap, so
        # it stops growing once lambda is there; the bound never lowers it.
        room = np.clip(self.lambda_max - held, 0.0, self.lambda_max)
        top = np.maximum(self._pid_i, room)
        integral = np.clip(self._pid_i + g.ki * err, 0.0, top)
        self._pid_i = np.where(valid, integral, self._pid_i)
        return held + self._pid_i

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
            "pid_started": self._pid_started.tolist(),
            "n_updates": self.n_updates,
            "ledger": [asdict(e) for e in self.ledger],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore from :meth:`state_dict` (channels must match).

        Every key is checked before anything changes: on a :class:`ValueError` (one line
        naming the key, the value and what is allowed) the accountant is as it was.
        """
        if not isinstance(state, Mapping):
            raise ValueError(
                f"accountant state: {type(state).__name__} is not allowed (allowed: a mapping)"
            )
        missing = [k for k in _STATE_KEYS if k not in state]
        if missing:
            raise ValueError(f"accountant state: {missing[0]} is missing")
        allowed_keys = _STATE_KEYS + _OPTIONAL_KEYS
        unknown = [k for k in state if k not in allowed_keys]
        if unknown:
            raise ValueError(
                f"accountant state: unknown key {unknown[0]!r} (allowed: {', '.join(allowed_keys)})"
            )
        names = state["names"]
        if not isinstance(names, Sequence) or isinstance(names, str):
            raise ValueError(f"accountant channels differ: {names!r} vs {list(self.names)}")
        if list(names) != list(self.names):
            raise ValueError(f"accountant channels differ: {state['names']} vs {list(self.names)}")
        k, top = len(self.names), self.lambda_max
        in_cap = f"a finite number in [0, {_num(top)}]"
        vec = {
            "budgets": _vector(state["budgets"], "budgets", k, "a finite number"),
            "lambdas": _vector(state["lambdas"], "lambdas", k, in_cap, 0.0, top),
            "adam_m": _vector(state["adam_m"], "adam_m", k, "a finite number"),
            "adam_v": _vector(state["adam_v"], "adam_v", k, "a finite number >= 0", 0.0),
            "pid_p": _vector(state["pid_p"], "pid_p", k, "a finite number"),
            "pid_i": _vector(state["pid_i"], "pid_i", k, in_cap, 0.0, top),
            "pid_c": _vector(state["pid_c"], "pid_c", k, "a finite number"),
        }
        hist = state["pid_hist"]
        delay = self.pid.d_delay
        if not _is_list(hist):
            raise ValueError(
                f"accountant state: pid_hist = {_short(hist)} is not allowed "
                f"(allowed: a list of at most {delay} (pid.d_delay) lists of {k} numbers)"
            )
        if len(hist) > delay:
            raise ValueError(
                f"accountant state: pid_hist has {len(hist)} entries "
                f"(allowed: at most {delay}, pid.d_delay)"
            )
        rows = [_vector(h, f"pid_hist[{j}]", k, "a finite number") for j, h in enumerate(hist)]
        # A state saved before "pid_started" existed: a PID that has stepped (its history is
        # not empty) carries on from its cost EMA as it was; one that has not starts afresh.
        started = state.get("pid_started", [bool(rows)] * k)
        if not _is_list(started) or len(started) != k:
            raise ValueError(
                f"accountant state: pid_started = {_short(started)} is not allowed "
                f"(allowed: a list of {k} booleans, one per channel)"
            )
        for i, v in enumerate(started):
            if not isinstance(v, bool | np.bool_):
                raise ValueError(
                    f"accountant state: pid_started[{i}] = {v!r} is not allowed "
                    "(allowed: true or false)"
                )
        n = state["n_updates"]
        if not (_is_int(n) and n >= 0):
            raise ValueError(
                f"accountant state: n_updates = {n!r} is not allowed (allowed: an integer >= 0)"
            )
        raw_ledger = state["ledger"]
        if not _is_list(raw_ledger):
            raise ValueError(
                f"accountant state: ledger = {_short(raw_ledger)} is not allowed "
                "(allowed: a list of ledger entries)"
            )
        ledger = [_ledger_entry(e, f"ledger[{j}]", self.names) for j, e in enumerate(raw_ledger)]
        # All checked: only now does anything change.
        self.budgets = vec["budgets"]
        self._lam = vec["lambdas"]
        self._adam_m = vec["adam_m"]
        self._adam_v = vec["adam_v"]
        self._pid_p = vec["pid_p"]
        self._pid_i = vec["pid_i"]
        self._pid_c = vec["pid_c"]
        self._pid_hist = deque(rows, maxlen=delay)
        self._pid_started = np.array([bool(v) for v in started], dtype=bool)
        self.n_updates = int(n)
        self.ledger = ledger


# ---- checking a loaded state ---------------------------------------------------------------
def _is_list(x: Any) -> bool:
    return isinstance(x, Sequence | np.ndarray) and not isinstance(x, str | bytes)


def _short(x: Any) -> str:
    s = repr(x)
    return s if len(s) <= 60 else s[:57] + "..."


def _vector(
    x: Any, key: str, k: int, allowed: str, lo: float = -math.inf, hi: float = math.inf
) -> np.ndarray:
    """``x`` as a float array of ``k`` finite numbers in [lo, hi], else a ValueError."""
    if not _is_list(x) or len(x) != k:
        raise ValueError(
            f"accountant state: {key} = {_short(x)} is not allowed "
            f"(allowed: a list of {k} numbers, one per channel)"
        )
    for i, v in enumerate(x):
        if not (_finite(v) and lo <= v <= hi):
            raise ValueError(
                f"accountant state: {key}[{i}] = {v!r} is not allowed (allowed: {allowed})"
            )
    return np.array([float(v) for v in x])


def _ledger_entry(e: Any, key: str, names: tuple[str, ...]) -> LedgerEntry:
    """One ledger entry from its :func:`dataclasses.asdict` form, else a ValueError."""
    want = [f.name for f in fields(LedgerEntry)]
    if not isinstance(e, Mapping) or set(e) - set(want) or set(want[:-1]) - set(e):
        raise ValueError(
            f"accountant state: {key} = {_short(e)} is not allowed "
            f"(allowed: a mapping with keys {', '.join(want)})"
        )
    checks = {
        "update": (_is_int(e["update"]) and e["update"] >= 1, "an integer >= 1"),
        "channel": (e["channel"] in names, f"one of {', '.join(names)}"),
        "cost": (_is_real(e["cost"]), "a number (NaN or infinite when refused)"),
        "budget": (_finite(e["budget"]), "a finite number"),
        "lambda_before": (_finite(e["lambda_before"]), "a finite number"),
        "lambda_after": (_finite(e["lambda_after"]), "a finite number"),
        "refused": (isinstance(e.get("refused", False), bool | np.bool_), "true or false"),
    }
    for name, (ok, allowed) in checks.items():
        if not ok:
            raise ValueError(
                f"accountant state: {key}.{name} = {e.get(name)!r} is not allowed "
                f"(allowed: {allowed})"
            )
    return LedgerEntry(
        update=int(e["update"]),
        channel=str(e["channel"]),
        cost=float(e["cost"]),
        budget=float(e["budget"]),
        lambda_before=float(e["lambda_before"]),
        lambda_after=float(e["lambda_after"]),
        refused=bool(e.get("refused", False)),
    )
