"""Gymnasium wrappers that put a :class:`~safety.shield.Shield` in front of any env's actions.

Each wraps one thing: the env only ever receives the shield's output. The intervention is in
``info["shield"]``; optionally an intervention-cost channel is appended to ``info["cost"]``
(and its name to ``metadata["cost_names"]``) so that a learner feels the boundary instead of
relying on it blindly (the "shield as a cost" idea of Alshiekh et al. 2018, AAAI).
"""

from __future__ import annotations

from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np

from safety.limits import LimitsError
from safety.shield import CONSTRAINTS, REASONS, Fallback, Shield, _as_commands

INTERVENTION_COST_NAME = "shield_intervention"

INPUT_REASONS = (*REASONS, "dtype_hold")
"""The reasons of :data:`safety.shield.REASONS`, and one more at the env's input: the env's
action dtype could not carry the shield's command inside every limit, so the command the
patient last received was held (:func:`deliver`)."""


def deliver(
    applied: np.ndarray,
    dtype: Any,
    lower: np.ndarray,
    upper: np.ndarray,
    total: float,
    previous: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``(command, held)``: the shield's rows ``applied`` (n, C) in the env's action dtype,
    such that the float64 value of what the env receives satisfies ``lower <= v <= upper``
    and ``sum(v) <= total`` exactly; ``held`` (n,) marks rows where no such value was found
    near ``applied`` and ``previous`` (what the env last received, in its dtype) is repeated.

    Casting to float32 rounds to the nearest float32, which may lie one ulp outside a bound
    (2.3 mA is 2.29999995 in float32, but 0.1 is 0.100000001), and the rounded channels may
    sum to more than the cap: entries outside a bound step one ulp inside, and where the sum
    is over, the channels that can step one ulp down do, for a few rounds. ``previous`` is
    always a feasible answer when the shield's bounds came from it (its ramp box holds it, and
    a cap it met is met again), so the guarantee holds at the env's input for every dtype.
    """
    dt = np.dtype(dtype)
    u = np.atleast_2d(np.asarray(applied, dtype=np.float64))
    held = np.zeros(len(u), dtype=bool)
    if dt == np.float64:
        return u.copy(), held
    v = u.astype(dt)
    with np.errstate(over="ignore", invalid="ignore"):
        w = v.astype(np.float64)
        down, up = np.asarray(-np.inf, dtype=dt), np.asarray(np.inf, dtype=dt)
        hi = w > upper
        if hi.any():
            v[hi] = np.nextafter(v[hi], down)
        lo = v.astype(np.float64) < lower
        if lo.any():
            v[lo] = np.nextafter(v[lo], up)
        for _ in range(4):
            over = v.astype(np.float64).sum(axis=1) > total
            if not over.any():
                break
            step = np.nextafter(v, down)
            can = over[:, None] & (step.astype(np.float64) >= lower)
            v[can] = step[can]
        w = v.astype(np.float64)
        ok = (w >= lower).all(axis=1) & (w <= upper).all(axis=1) & (w.sum(axis=1) <= total)
    if not ok.all():
        held = ~ok
        v[held] = np.atleast_2d(np.asarray(previous)).astype(dt)[held]
    return v, held


def _action_dtype(space: Any) -> np.dtype:
    """The env's action dtype (float64 when it declares none); only floats carry amplitudes."""
    dt = np.dtype(getattr(space, "dtype", None) or np.float64)
    if dt.kind != "f":
        raise LimitsError(
            "action_space.dtype", str(dt), "a floating dtype (float16, float32 or float64)"
        )
    return dt


def _initial_delivered(shield: Shield, initial: np.ndarray, dt: np.dtype) -> np.ndarray:
    """The command before the first step, in the env's dtype, or LimitsError at construction
    when the dtype cannot carry any command inside the limits."""
    lim = shield.limits
    lo, hi = np.asarray(lim.lower_ma, float), np.asarray(lim.upper_ma, float)
    for i in range(shield.n_channels):
        x = np.asarray(lo[i]).astype(dt)
        if float(x) < lo[i]:
            x = np.nextafter(x, np.asarray(np.inf, dtype=dt))
        if not float(x) <= hi[i]:
            field = "amplitude_ma" if shield.n_channels == 1 else f"amplitude_ma[{i}]"
            raise LimitsError(
                field,
                [float(lo[i]), float(hi[i])],
                f"a window holding at least one {dt} value, the env's action dtype (or an "
                "env whose action space is float64)",
            )
    v, held = deliver(initial[None], dt, lo, hi, lim.total_ma, np.full((1, len(lo)), np.nan))
    if held[0]:
        raise LimitsError(
            "safe_default_ma",
            initial.tolist(),
            f"a command the env's action dtype {dt} can carry inside every window and under "
            f"the total-current cap {lim.total_ma:g} mA (or an env whose action space is float64)",
        )
    return v[0].astype(np.float64)


def _step_record(rec, i: int, delivered: np.ndarray, held: bool) -> dict[str, Any]:
    fb = Fallback(int(rec.fallback[i]))
    dist = rec.distance
    intervened = bool(rec.intervened[i] or held)
    # Which constraints bind matters only when the shield changed something (saves ~40 us).
    active = rec.active[i].copy() if intervened else np.zeros(len(CONSTRAINTS), dtype=bool)
    reasons = rec.reasons(i) + (["dtype_hold"] if held else []) if intervened else []
    return {
        "intervened": intervened,
        "distance_ma": float(dist[i]),
        "proposed": rec.proposed[i].copy(),
        "applied": delivered.copy(),
        "active": active,
        "fallback": None if fb == Fallback.NONE else fb.name.lower(),
        "reasons": reasons,
    }


def intervention_cost(kind: str, rec, held: np.ndarray | None = None) -> np.ndarray:
    """(n,): the intervention-cost channel. "indicator": 1 where the command departed.
    "distance": the projection distance d, linear up to the window's diagonal D and
    logarithmic beyond (D + log(1 + d - D)), plus 1 on a fallback: monotone in d and finite
    for every proposal (a non-finite proposal costs as much as the largest finite one)."""
    held = np.zeros(len(rec.fallback), bool) if held is None else held
    if kind == "indicator":
        return (rec.intervened | held).astype(float)
    # The window's diagonal, per env where the windows are programmed per env.
    diag = np.sqrt(np.sum(np.atleast_2d(rec.window_upper - rec.window_lower) ** 2, axis=-1))
    d = np.where(np.isfinite(rec.distance), rec.distance, np.finfo(float).max)
    cost = np.where(d <= diag, d, diag + np.log1p(np.maximum(d - diag, 0.0)))
    return cost + ((rec.fallback != 0) | held)


def _initial_command(
    shield: Shield, initial_ma: np.ndarray | None, intervention_cost: str | None
) -> np.ndarray:
    """A shield wrapper's checked arguments: the command before the first step (the safe
    default unless given), ``(n_channels,)``."""
    if intervention_cost not in (None, "indicator", "distance"):
        raise ValueError(
            f"intervention_cost must be None, 'indicator' or 'distance', got {intervention_cost!r}"
        )
    initial = shield.limits.safe_default if initial_ma is None else initial_ma
    return np.asarray(initial, dtype=float).reshape(shield.n_channels)


class ShieldWrapper(gym.Wrapper):
    """Projects every action of a single env into the shield's limits before the env sees it.

    ``intervention_cost``: None (no extra channel), "indicator" (1 when the shield changed the
    action) or "distance" (the projection distance in action units, plus 1 on a fallback).
    """

    def __init__(
        self,
        env: gym.Env,
        shield: Shield,
        *,
        initial_ma: np.ndarray | None = None,
        intervention_cost: Literal["indicator", "distance"] | None = None,
    ) -> None:
        super().__init__(env)
        self.shield, self.intervention_cost = shield, intervention_cost
        self._dtype = _action_dtype(env.action_space)
        self._initial = _initial_delivered(
            shield, _initial_command(shield, initial_ma, intervention_cost), self._dtype
        )
        self.previous_ma = self._initial.copy()
        """What the env last received (float64 of its dtype): ramps are measured from it."""
        if intervention_cost is not None:
            names = list(env.metadata.get("cost_names", []))
            self.metadata = {**env.metadata, "cost_names": [*names, INTERVENTION_COST_NAME]}

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.previous_ma = self._initial.copy()
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        prev = self.previous_ma.reshape(1, -1)
        applied, rec = self.shield.project(_as_commands("action", action).reshape(1, -1), prev)
        sent, held = deliver(
            applied, self._dtype, rec.lower, rec.upper, self.shield.limits.total_ma, prev
        )
        self.previous_ma = sent[0].astype(np.float64)
        obs, reward, terminated, truncated, info = self.env.step(sent[0])
        info = dict(info)
        info["shield"] = _step_record(rec, 0, self.previous_ma, bool(held[0]))
        if self.intervention_cost is not None:
            base = np.asarray(info.get("cost", np.zeros(0)), dtype=float).reshape(-1)
            info["cost"] = np.append(base, intervention_cost(self.intervention_cost, rec, held)[0])
        return obs, reward, terminated, truncated, info


class VectorShieldWrapper(gym.vector.VectorWrapper):
    """The batched twin of :class:`ShieldWrapper` for a ``gymnasium.vector.VectorEnv``.

    ``info["shield"]`` holds arrays over envs (``intervened``, ``distance_ma``, ``fallback``,
    ``active``); ``info["cost"]`` is ``(n_envs, n_costs)``. On autoreset the previous command
    of an env that just finished returns to the initial one.
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        shield: Shield,
        *,
        initial_ma: np.ndarray | None = None,
        intervention_cost: Literal["indicator", "distance"] | None = None,
    ) -> None:
        super().__init__(env)
        self.shield, self.intervention_cost = shield, intervention_cost
        self._dtype = _action_dtype(env.single_action_space)
        self._initial = _initial_delivered(
            shield, _initial_command(shield, initial_ma, intervention_cost), self._dtype
        )
        self.previous_ma = np.tile(self._initial, (self.num_envs, 1))
        """What each env last received (float64 of its dtype): ramps are measured from it."""
        if intervention_cost is not None:
            names = list(env.metadata.get("cost_names", []))
            self.metadata = {**env.metadata, "cost_names": [*names, INTERVENTION_COST_NAME]}

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.previous_ma = np.tile(self._initial, (self.num_envs, 1))
        return self.env.reset(**kwargs)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        acts = _as_commands("actions", actions).reshape(self.num_envs, -1)
        applied, rec = self.shield.project(acts, self.previous_ma)
        sent, held = deliver(
            applied,
            self._dtype,
            rec.lower,
            rec.upper,
            self.shield.limits.total_ma,
            self.previous_ma,
        )
        received = sent.astype(np.float64)
        obs, reward, terminated, truncated, info = self.env.step(sent)
        done = np.asarray(terminated) | np.asarray(truncated)
        self.previous_ma = np.where(done[:, None], self._initial, received)
        info = dict(info)
        intervened = rec.intervened | held
        reasons = np.concatenate([rec.reason_flags, held[:, None]], axis=1)
        info["shield"] = {
            "intervened": intervened,
            "distance_ma": rec.distance,
            "fallback": rec.fallback.copy(),
            "active": rec.active
            if intervened.any()
            else np.zeros((self.num_envs, len(CONSTRAINTS)), bool),
            "reasons": reasons,
            "applied": received,
        }
        if self.intervention_cost is not None:
            base = np.asarray(info.get("cost", np.zeros((self.num_envs, 0))), dtype=float)
            base = base.reshape(self.num_envs, -1)
            extra = intervention_cost(self.intervention_cost, rec, held)[:, None]
            info["cost"] = np.concatenate([base, extra], axis=1)
        return obs, reward, terminated, truncated, info
