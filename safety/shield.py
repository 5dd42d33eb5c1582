"""`Shield`: the convex projection that no out-of-bounds command ever gets past.

For each env (row) the applied command is the Euclidean projection of the proposal ``p``
onto the feasible set of the stimulator's hard limits, given the previous command ``u0``:

    minimize    ||u - p||^2
    subject to  a_min <= u <= min(a_max, I_D, I_k)        amplitude window, charge bounds
                u0 - r_down dt <= u <= u0 + r_up dt         ramp limits
                sum(u) <= I_total                           total-current cap

(Boyd & Vandenberghe 2004, sec. 8.1: projection onto a convex set is unique.) The set is a
box intersected with one half-space, so the projection has the closed form

    u(nu) = clip(p - nu, l, h),  nu = 0 if sum(clip(p, l, h)) <= I_total,
                                 else the root of sum(clip(p - nu, l, h)) = I_total,

found exactly from the sorted breakpoints of that piecewise-linear function (KKT conditions
with one multiplier nu for the cap; Held, Wolfe & Crowder 1974 for the same idea on the
simplex). That is the production path; ``method="osqp"`` solves the same QP with the bare
OSQP solver and ``method="cvxpy"`` with the cvxpy reference formulation.

Conflicting limits (a previous command outside a newly tightened window): absolute limits win
over ramps. The precedence is amplitude window and charge bounds, then the total-current cap,
then ramps: the ramp box is clipped into the window (so a command far outside it moves to the
nearest edge at once), and if the ramp floors alone would break the cap they are lowered in
proportion until the cap holds.

Programmed windows. A stimulator also enforces each patient's programmed amplitude limits
(``window_upper_ma=``, one row per env: the top a clinician programmed below the patient's
side-effect threshold, :mod:`neuromod.programming`). The window's top is then
``min(a_max, programmed top)`` row by row; everything above holds with it, the safe default
lowered into each row's window. A proposal above the programmed top is projected to it like
any other, and recorded (reason ``projection``, constraint ``amplitude_max``); a previous
command above it falls to it at once (``window_over_ramp_down``).

Nothing leaves unchecked: every output is verified against every bound; a non-finite
proposal, a solver exception, a bad status or an output that breaks a bound yields the
fallback command (the projection of the fallback target, which is feasible by construction),
and the reason is recorded.
"""

from __future__ import annotations

import functools
import math
import numbers
import threading
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Literal

import numpy as np

from safety.limits import ActionLimits, LimitsError, StimulationLimits

TOLERANCE_MA = 1e-9
"""Slack allowed when verifying an output against a bound (rounding only), mA."""

ONE_ENV_MAX_CHANNELS = 8
"""Calls for one env with fewer channels than this run in Python floats (``_project_one``);
numpy sums fewer than 8 numbers in order, as Python does, so both paths give equal values."""


class Fallback(IntEnum):
    """Why the shield replaced a proposal by the fallback command."""

    NONE = 0
    PROPOSAL_NOT_FINITE = 1
    PREVIOUS_NOT_FINITE = 2
    SOLVER_ERROR = 3
    SOLVER_STATUS = 4
    OUTPUT_VIOLATES_LIMITS = 5


class Override(IntFlag):
    """Which ramp limit an absolute limit overrode in one call (bit flags per env).

    The ramp box around the previous command is clipped into the window, so a previous
    command outside a newly set window moves to the window's nearest edge at once; and ramp
    floors whose sum breaks the cap are lowered. Both are correct by the documented
    precedence, and both are departures from a limit, so each is recorded.
    """

    NONE = 0
    WINDOW_OVER_RAMP_UP = 1
    """The window's floor lies above the ramp ceiling: the command rises faster than the ramp."""
    WINDOW_OVER_RAMP_DOWN = 2
    """The window's top lies below the ramp floor: the command falls faster than the ramp."""
    CAP_OVER_RAMP_DOWN = 4
    """The ramp floors alone break the total-current cap: they were lowered."""


REASONS = (
    "projection",
    "proposal_not_finite",
    "previous_not_finite",
    "solver_error",
    "solver_status",
    "output_violates_limits",
    "window_over_ramp_up",
    "window_over_ramp_down",
    "cap_over_ramp_down",
)
"""Every reason a command can depart from its proposal or from a ramp limit, in the order of
:attr:`Interventions.reason_flags`: the projection moved it; a fallback replaced it (its
:class:`Fallback` name); an absolute limit overrode a ramp (its :class:`Override` name)."""


CONSTRAINTS = (
    "amplitude_min",
    "amplitude_max",
    "ramp_up",
    "ramp_down",
    "total_current",
)
"""The constraint kinds an intervention can name, in the order of :attr:`Interventions.active`."""


def distance_rows(applied: np.ndarray, proposed: np.ndarray) -> np.ndarray:
    """(n,): Euclidean distance per row without overflow (scaled by the largest entry); inf
    where a proposal is not finite or the distance exceeds the float range."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        diff = np.abs(np.asarray(applied, float) - np.asarray(proposed, float))
        m = np.max(diff, axis=1) if diff.shape[1] else np.zeros(len(diff))
        safe = np.where(np.isfinite(m) & (m > 0), m, 1.0)
        d = m * np.sqrt(np.sum((diff / safe[:, None]) ** 2, axis=1))
    d = np.where(m > 0, d, 0.0)
    return np.where(np.isfinite(d), d, np.inf)


@dataclass(frozen=True)
class Interventions:
    """What the shield did in one call, for every env (row). Arrays, shape (n_envs, ...).

    The arrays are read-only: they are the record, not the caller's command (``project``
    returns its own copy of ``applied``); what is derived from them (``distance``,
    ``reason_flags``) is computed once, the wrappers reading it several times a step.
    """

    proposed: np.ndarray
    """(n, C): the proposals as given (may hold NaN or inf)."""
    applied: np.ndarray
    """(n, C): the commands that left the shield."""
    lower: np.ndarray
    """(n, C): the lower bound in force (window or ramp floor)."""
    upper: np.ndarray
    """(n, C): the upper bound in force (window, charge or ramp ceiling)."""
    window_lower: np.ndarray
    """(C,): the bottom of each amplitude window."""
    window_upper: np.ndarray
    """(C,) or, with programmed windows, (n, C): the effective top of each window (charge
    bounds and the programmed top included)."""
    total_ma: float
    fallback: np.ndarray
    """(n,) int: a :class:`Fallback` code per env (0: none)."""
    override: np.ndarray | None = None
    """(n,) int: :class:`Override` bit flags per env (0: every ramp held)."""

    def __post_init__(self) -> None:
        if self.override is None:
            object.__setattr__(self, "override", np.zeros(len(self.fallback), dtype=np.int8))
        for arr in (self.proposed, self.applied, self.lower, self.upper):
            if isinstance(arr, np.ndarray):
                arr.setflags(write=False)

    @functools.cached_property
    def distance(self) -> np.ndarray:
        """(n,): Euclidean distance between proposal and applied command, mA (inf if the
        proposal is not finite); computed without overflow, so it grows with the proposal."""
        return distance_rows(self.applied, self.proposed)

    @property
    def intervened(self) -> np.ndarray:
        """(n,) bool: the command departs from the proposal or from a ramp limit (projection,
        fallback or an absolute limit overriding a ramp)."""
        return (self.fallback != 0) | (self.override != 0) | (self.distance > TOLERANCE_MA)

    @functools.cached_property
    def reason_flags(self) -> np.ndarray:
        """(n, len(REASONS)) bool: every reason (:data:`REASONS`) that applies to each env."""
        fb = np.asarray(self.fallback)
        ov = np.asarray(self.override)
        cols = [(fb == 0) & (self.distance > TOLERANCE_MA)]
        cols += [fb == code for code in range(1, len(Fallback))]
        cols += [(ov & flag) != 0 for flag in (1, 2, 4)]
        return np.stack(cols, axis=1)

    def reasons(self, i: int) -> list[str]:
        """The reasons (:data:`REASONS`) env ``i`` departs from its proposal or a ramp."""
        return [r for r, on in zip(REASONS, self.reason_flags[i], strict=True) if on]

    @property
    def lower_is_ramp(self) -> np.ndarray:
        """(n, C) bool: the lower bound in force came from the ramp-down limit."""
        return (self.lower > self.window_lower) & (self.lower < self.window_upper)

    @property
    def upper_is_ramp(self) -> np.ndarray:
        """(n, C) bool: the upper bound in force came from the ramp-up limit."""
        return (self.upper < self.window_upper) & (self.upper > self.window_lower)

    @property
    def active(self) -> np.ndarray:
        """(n, 5) bool: which constraint kinds (:data:`CONSTRAINTS`) bind the applied command."""
        tol = 1e-7
        with np.errstate(invalid="ignore", over="ignore"):
            moved = np.abs(self.applied - self.proposed) > TOLERANCE_MA
        moved |= ~np.isfinite(self.proposed)
        at_lo = moved & (self.applied <= self.lower + tol)
        at_hi = moved & (self.applied >= self.upper - tol)
        total = self.applied.sum(axis=1) >= self.total_ma - tol
        total &= moved.any(axis=1) & ~at_hi.all(axis=1)
        return np.stack(
            [
                (at_lo & ~self.lower_is_ramp).any(axis=1),
                (at_hi & ~self.upper_is_ramp).any(axis=1),
                (at_hi & self.upper_is_ramp).any(axis=1),
                (at_lo & self.lower_is_ramp).any(axis=1),
                total,
            ],
            axis=1,
        )

    @property
    def count(self) -> int:
        """How many envs the shield changed in this call."""
        return int(np.count_nonzero(self.intervened))

    def records(self) -> list[dict]:
        """One plain record per env the shield changed: proposed, applied, distance, the active
        constraints, the fallback reason (None if the projection sufficed) and every reason
        (:data:`REASONS`) for the departure."""
        out = []
        active, dist, flags = self.active, self.distance, self.reason_flags
        for i in np.flatnonzero(self.intervened):
            fb = Fallback(int(self.fallback[i]))
            out.append(
                {
                    "env": int(i),
                    "proposed": self.proposed[i].tolist(),
                    "applied": self.applied[i].tolist(),
                    "distance_ma": float(dist[i]),
                    "active": [c for c, a in zip(CONSTRAINTS, active[i], strict=True) if a],
                    "fallback": None if fb == Fallback.NONE else fb.name.lower(),
                    "reasons": [r for r, on in zip(REASONS, flags[i], strict=True) if on],
                }
            )
        return out


SHIFT_AT = 1024.0
"""Kinks of the cap's function beyond this magnitude (huge proposals) are too coarse to
interpolate between (rounding of p - hi near 1e17 is 16 mA): the problem is shifted instead
(see :func:`project_box_halfspace`)."""
SHIFT_PASSES = 64
"""At most this many shifts: each shrinks the kinks by about 2^-52 (1e308 needs ~20)."""


def _g_at(p: np.ndarray, lo: np.ndarray, hi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """(m,): g(nu) = sum_c clip(p_c - nu, lo_c, hi_c) for each row at its own nu."""
    return np.minimum(np.maximum(p - nu[:, None], lo), hi).sum(axis=1)


def _bracket(
    p: np.ndarray, lo: np.ndarray, hi: np.ndarray, total: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(b0, b1, g0, g1)``: the consecutive kinks of g (at p - hi and p - lo; g piecewise
    linear, non-increasing) around the root of g(nu) = total, and g there. Found by bisection
    over the sorted kinks: g at O(log C) of them, O(C) memory a row."""
    m, c2 = p.shape[0], 2 * p.shape[1]
    b = np.sort(np.concatenate([p - hi, p - lo], axis=1), axis=1)
    rows = np.arange(m)
    # Invariant: g(b[left]) > total (or left = 0), g(b[right]) <= total (or right = last):
    # ``right`` ends at the first kink at or below the cap, as a linear scan would find.
    left, right = np.zeros(m, dtype=np.intp), np.full(m, c2 - 1, dtype=np.intp)
    while np.any(right - left > 1):
        mid = (left + right) // 2
        above = _g_at(p, lo, hi, b[rows, mid]) > total
        go = right - left > 1
        left = np.where(go & above, mid, left)
        right = np.where(go & ~above, mid, right)
    k = np.maximum(right, 1)
    b0, b1 = b[rows, k - 1], b[rows, k]
    return b0, b1, _g_at(p, lo, hi, b0), _g_at(p, lo, hi, b1)


def _interpolate(b0, b1, g0, g1, total: float):
    """The root of the linear piece of g between two kinks."""
    span = g0 - g1
    return b0 + np.where(span > 0, (g0 - total) / np.where(span > 0, span, 1.0), 0.0) * (b1 - b0)


def project_box_halfspace(
    p: np.ndarray, lo: np.ndarray, hi: np.ndarray, total: float
) -> np.ndarray:
    """Exact Euclidean projection of each row of ``p`` onto {lo <= u <= hi, sum(u) <= total}.

    Requires lo <= hi and sum(lo) <= total row-wise (the shield's bounds satisfy both), and
    finite ``p``. Two steps keep it the projection for every finite proposal, up to 1e308:

    * where the cap binds, nu >= 0, so a channel proposed at or below its floor stays there
      for every nu: raising such a proposal to its floor leaves the projection unchanged
      (and keeps -1e308 from overflowing the kinks);
    * u = clip(p - nu) is unchanged when a constant s is taken off p and off nu alike. Where
      the kinks around the root are huge (proposals near 1e17, say), p - hi rounds to p and
      g is no longer linear between the kinks as computed; but g is evaluated exactly at
      them, and between two such kinks it changes only within a few mA of either, so the
      root lies near the one g at their midpoint points to. Taking that kink off p is exact
      where it matters (Sterbenz: channels that end inside their window have p close to
      it), and the next kinks are about 2^-52 as large, until they are of mA scale
      (:data:`SHIFT_AT`) and the root is interpolated.
    """
    u = np.minimum(np.maximum(p, lo), hi)
    over = u.sum(axis=1) > total
    if not over.any():
        return u
    p, lo, hi = np.maximum(p[over], lo[over]), lo[over], hi[over]
    nu = np.zeros(len(p))
    todo = np.arange(len(p))
    for _ in range(SHIFT_PASSES):
        b0, b1, g0, g1 = _bracket(p[todo], lo[todo], hi[todo], total)
        coarse = (np.abs(b0) > SHIFT_AT) | (np.abs(b1) > SHIFT_AT)
        nu[todo] = _interpolate(b0, b1, g0, g1, total)
        if not coarse.any():
            break
        t, b0, b1 = todo[coarse], b0[coarse], b1[coarse]
        gm = _g_at(p[t], lo[t], hi[t], 0.5 * b0 + 0.5 * b1)
        p[t] = p[t] - np.where(gm > total, b1, b0)[:, None]
        todo = t
    u[over] = np.minimum(np.maximum(p - nu[:, None], lo), hi)
    return u


def _real_number(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _as_commands(name: str, value: object) -> np.ndarray:
    """``value`` as a float64 array (a copy), refusing booleans and complex numbers, which
    numpy would turn into 1.0 or silently drop the imaginary part of."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "fiu":
        return np.array(value, dtype=np.float64, copy=True)  # the common case, fast
    if isinstance(value, bool | np.bool_ | complex | np.complexfloating):
        raise TypeError(f"{name}: {value!r} is not allowed (allowed: real numbers in mA)")
    arr = np.asarray(value)
    if arr.dtype.kind in "bc" or (
        arr.dtype.kind == "O"
        and any(isinstance(v, bool | np.bool_ | complex | np.complexfloating) for v in arr.flat)
    ):
        raise TypeError(
            f"{name}: {arr.dtype if arr.dtype.kind != 'O' else 'object'} values are not "
            "allowed (allowed: real numbers in mA)"
        )
    try:
        return np.array(arr, dtype=np.float64, copy=True)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: {value!r} is not allowed (allowed: real numbers in mA)") from None


_FIXED = frozenset({"limits", "dt_s", "method", "fallback", "n_channels", "n_envs", "programmed"})


def _programmed_tops(value: object, amin: np.ndarray, amax: np.ndarray) -> np.ndarray:
    """``window_upper_ma`` as a checked (n_envs, C) float array: finite, at or above each
    channel's window bottom (a top below it would leave no command to send)."""
    c = amin.shape[0]
    top = _as_commands("window_upper_ma", value)
    if top.ndim == 1 and top.shape[0] == c:
        top = top.reshape(1, c)
    if top.ndim != 2 or top.shape[1] != c or top.shape[0] < 1:
        raise LimitsError("window_upper_ma", top.shape, f"an array of shape (n_envs, {c}), mA")
    if not np.isfinite(top).all():
        raise LimitsError("window_upper_ma", top.tolist(), "finite amplitudes in mA")
    below = top < amin
    if below.any():
        i, j = np.argwhere(below)[0]
        raise LimitsError(
            f"window_upper_ma[{i}][{j}]",
            float(top[i, j]),
            f">= the window's bottom {float(amin[j]):g} mA",
        )
    return np.minimum(top, amax)


class Shield:
    """Projects stimulation commands into the hard limits; see the module docstring.

    ``project(proposed_ma, previous_ma)`` takes arrays of shape (n_envs, n_channels) (a 1-D
    array is one env; a number is one env of one channel) and returns
    ``(applied_ma, interventions)``. The limits, the control period, the method and the
    fallback are fixed at construction (assigning them raises), so what the shield enforces
    is always what an audit reads.
    """

    def __init__(
        self,
        limits: StimulationLimits | ActionLimits,
        dt_s: float,
        *,
        method: Literal["closed_form", "osqp", "cvxpy"] = "closed_form",
        fallback: Literal["hold", "ramp_to_default"] = "hold",
        window_upper_ma: object = None,
    ) -> None:
        if not isinstance(limits, StimulationLimits | ActionLimits):
            raise LimitsError("limits", limits, "a StimulationLimits or an ActionLimits")
        if not _real_number(dt_s) or not math.isfinite(dt_s) or dt_s <= 0:
            raise LimitsError("dt_s", dt_s, "a finite number of seconds > 0")
        if method not in ("closed_form", "osqp", "cvxpy"):
            raise LimitsError("shield.method", method, "closed_form, osqp or cvxpy")
        if fallback not in ("hold", "ramp_to_default"):
            raise LimitsError("shield.fallback", fallback, "hold or ramp_to_default")
        init = object.__setattr__
        init(self, "limits", limits)
        init(self, "dt_s", float(dt_s))
        init(self, "method", method)
        init(self, "fallback", fallback)
        init(self, "n_channels", int(limits.n_channels))
        self._amin = np.array(limits.lower_ma, dtype=float)
        self._amax = np.array(limits.upper_ma, dtype=float)
        self._default = np.array(limits.safe_default, dtype=float)
        init(self, "n_envs", None)
        init(self, "programmed", None)
        if window_upper_ma is not None:
            top = _programmed_tops(window_upper_ma, self._amin, self._amax)
            init(self, "n_envs", int(top.shape[0]))
            init(self, "programmed", top)
            top.setflags(write=False)
            self._amax = np.minimum(self._amax, top)
            self._default = np.minimum(self._default, self._amax)
        self._up = np.asarray(limits.ramp_up, dtype=float) * self.dt_s
        self._down = np.asarray(limits.ramp_down, dtype=float) * self.dt_s
        self._total = float(limits.total_ma)
        self._sum_amin = float(self._amin.sum())
        # Where the cap is at or above the sum of the window tops it can never bind.
        self._cap_binds = self._total < float(np.max(self._amax.sum(axis=-1)))
        for arr in (self._amin, self._amax, self._up, self._down, self._default):
            arr.setflags(write=False)
        # The same numbers as Python floats, for the one-env path (``_project_one``).
        self._one = (
            self.n_channels < ONE_ENV_MAX_CHANNELS
            and method == "closed_form"
            and self.n_envs in (None, 1)
        )
        # (For programmed windows only with one env: a row of them otherwise.)
        self._lists = tuple(
            np.atleast_2d(np.broadcast_to(x, np.shape(x)[:-1] + (self.n_channels,)))[0]
            .astype(float)
            .tolist()
            for x in (self._amin, self._amax, self._up, self._down, self._default)
        )
        # One solver per thread: an OSQP or cvxpy problem holds its data between solves, so
        # two threads sharing one would read each other's bounds.
        self._local = threading.local()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_local", None)  # solvers are rebuilt per thread after unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__["_local"] = threading.local()

    def __setattr__(self, name: str, value: object) -> None:
        if name in _FIXED:
            raise AttributeError(
                f"Shield.{name} is fixed at construction (the audit reads it): build a new "
                "Shield(limits, dt_s, ...) instead"
            )
        object.__setattr__(self, name, value)

    @property
    def _solver(self):
        """This thread's solver for ``method="osqp"`` or ``"cvxpy"`` (None: closed form)."""
        if self.method == "closed_form" and not hasattr(self._local, "solver"):
            return None
        if not hasattr(self._local, "solver"):
            cls = OsqpProjection if self.method == "osqp" else CvxpyProjection
            self._local.solver = cls(self.n_channels, self._total)
        return self._local.solver

    @_solver.setter
    def _solver(self, solver) -> None:  # tests inject failing solvers into this thread
        self._local.solver = solver

    # ---- bounds ------------------------------------------------------------------------
    @property
    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """``(bottom, top)`` of the amplitude window in force (read-only): ``(C,)`` each, the
        top ``(n_envs, C)`` with programmed windows (charge bounds and programmed tops in)."""
        return self._amin, self._amax

    def bounds(self, previous_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-env bounds in force after the previous command: ``(lo, hi)``.

        Channels whose previous command is not finite are pinned to their safe default
        (``lo = hi = default``); see :meth:`_bounds` for the override flags.
        """
        prev = np.atleast_2d(np.asarray(previous_ma, dtype=float))
        known = np.isfinite(prev)
        lo, hi, _ = self._bounds(prev, None if known.all() else known)
        return lo, hi

    def _bounds(
        self, prev: np.ndarray, known: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(lo, hi, override)`` for rows of previous commands; ``known`` marks the finite
        entries (None: all are). Absolute limits win over ramps (see the module docstring),
        and every such override is flagged (:class:`Override`; None: no row has one)."""
        amin, amax = self._amin, self._amax
        pf = prev if known is None else np.where(known, prev, self._default)
        ceil, floor = pf + self._up, pf - self._down
        lo = np.minimum(np.maximum(floor, amin), amax)
        hi = np.minimum(np.maximum(ceil, amin), amax)
        up_over, down_over = ceil < amin, floor > amax
        if known is not None:
            up_over &= known
            down_over &= known
        override = None
        if up_over.any() or down_over.any():
            override = (up_over.any(axis=1) * 1 + down_over.any(axis=1) * 2).astype(np.int8)
        if known is not None:
            # No previous to ramp from: the channel's safe default, the value the shield can
            # vouch for; the known channels keep their own ramps.
            lo = np.where(known, lo, self._default)
            hi = np.where(known, hi, self._default)
        if self._cap_binds:
            s = lo.sum(axis=1)
            over = s > self._total
            if over.any():
                theta = np.clip(
                    (self._total - self._sum_amin) / (s[over] - self._sum_amin), 0.0, 1.0
                )
                lo[over] = amin + (lo[over] - amin) * theta[:, None]
                if override is None:
                    override = np.zeros(len(prev), dtype=np.int8)
                override[over] |= 4
        return lo, hi, override

    def _verify(self, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(n,) bool: each row is finite and inside every bound (within TOLERANCE_MA)."""
        # NaN fails every comparison, so non-finite rows fail too.
        ok = ((u >= lo - TOLERANCE_MA) & (u <= hi + TOLERANCE_MA)).all(axis=1)
        ok &= u.sum(axis=1) <= self._total + TOLERANCE_MA
        return ok

    # ---- the projection ----------------------------------------------------------------
    def project(
        self, proposed_ma: np.ndarray, previous_ma: np.ndarray
    ) -> tuple[np.ndarray, Interventions]:
        """Project proposals into the limits; ``(applied_ma, interventions)``.

        ``applied_ma`` is the caller's own array (the record keeps a read-only copy).
        """
        if self._one:
            one = self._one_env(proposed_ma, previous_ma)
            if one is not None:
                return self._project_one(*one)
        p = _as_commands("proposed_ma", proposed_ma)
        prev = _as_commands("previous_ma", previous_ma)
        c = self.n_channels
        if p.ndim == 0 and c == 1:
            p = p.reshape(1, 1)
        if prev.ndim == 0 and c == 1:
            prev = prev.reshape(1, 1)
        if p.ndim == 1:
            p = p[None, :]
        if prev.ndim == 1:
            prev = prev.reshape(1, -1)
        shape = (p.shape[0] if self.n_envs is None else self.n_envs, c)
        if p.shape != shape or prev.shape != shape:
            rows = "n_envs" if self.n_envs is None else f"{self.n_envs} (the programmed envs)"
            raise ValueError(
                f"proposed_ma and previous_ma must have shape ({rows}, {c}), "
                f"got {p.shape} and {prev.shape}"
            )
        n = shape[0]
        fallback = np.zeros(n, dtype=np.int8)

        known = np.isfinite(prev)
        prev_ok = known.all(axis=1)
        all_known = bool(prev_ok.all())
        lo, hi, override = self._bounds(prev, None if all_known else known)
        if not all_known:
            # An unknown previous command: that row takes the fallback, channel by channel.
            fallback[~prev_ok] = Fallback.PREVIOUS_NOT_FINITE
            prev = np.where(known, prev, self._default)

        p_ok = np.isfinite(p).all(axis=1)
        fallback[~p_ok & prev_ok] = Fallback.PROPOSAL_NOT_FINITE
        todo = p_ok & prev_ok
        u = np.empty(shape)  # rows not solved take the fallback below
        if todo.all():
            u = self._solve(p, lo, hi, fallback, slice(None))
        elif todo.any():
            u[todo] = self._solve(p[todo], lo[todo], hi[todo], fallback, todo)

        # Verify every bound on what the solver returned, then clamp the rounding-level rest.
        bad = fallback != 0
        ok = self._verify(u, lo, hi)
        if not ok.all():
            fallback[~ok & ~bad] = Fallback.OUTPUT_VIOLATES_LIMITS
            bad |= ~ok
        np.minimum(np.maximum(u, lo, out=u), hi, out=u)
        if bad.any():
            default = np.broadcast_to(self._default, shape)
            target = prev[bad] if self.fallback == "hold" else default[bad]
            fb = project_box_halfspace(target, lo[bad], hi[bad], self._total)
            fb = np.minimum(np.maximum(fb, lo[bad]), hi[bad])
            # The fallback is feasible by construction; if rounding ever said otherwise, the
            # lower bounds are (their sum is within the cap by construction of `bounds`).
            still = ~self._verify(fb, lo[bad], hi[bad])
            fb[still] = lo[bad][still]
            u[bad] = fb
        record = Interventions(
            p, u, lo, hi, self._amin, self._amax, self._total, fallback, override
        )
        return u.copy(), record

    # ---- one env in Python floats -----------------------------------------------------
    def _one_env(self, proposed: object, previous: object) -> tuple[list, list] | None:
        """``(p, prev)`` as lists of floats if this call is one env of float arrays (shape
        ``(C,)`` or ``(1, C)``); None sends it down the array path."""
        c = self.n_channels
        if not (isinstance(proposed, np.ndarray) and isinstance(previous, np.ndarray)):
            return None
        if proposed.dtype.kind != "f" or previous.dtype.kind != "f":
            return None
        if proposed.shape not in ((c,), (1, c)) or previous.shape not in ((c,), (1, c)):
            return None
        return proposed.ravel().tolist(), previous.ravel().tolist()  # Python floats

    def project_values(self, proposed: list, previous: list) -> tuple[list, int, int]:
        """One env in Python floats, without the record: ``(applied, fallback, override)``,
        the applied command as a list of floats, its :class:`Fallback` code and its
        :class:`Override` flags. The same command as :meth:`project` (the same code on its
        one-env path; the array path for a shield that has none). For a caller that keeps
        its own books, such as the device runtime (:mod:`neuromod.device.runtime`), where
        building the :class:`Interventions` record would cost more than the projection."""
        if self._one:
            u, _, _, fb, ov = self._one_values(
                [float(x) for x in proposed], [float(x) for x in previous]
            )
            return u, int(fb), ov
        c = self.n_channels
        u, rec = self.project(
            np.asarray(proposed, float).reshape(1, c), np.asarray(previous, float).reshape(1, c)
        )
        ov = 0 if rec.override is None else int(rec.override[0])
        return u[0].tolist(), int(rec.fallback[0]), ov

    def _project_one(self, p: list, prev: list) -> tuple[np.ndarray, Interventions]:
        """:meth:`project` for one env (a device's case) in Python floats: the same bounds,
        projection, verification, clamp and fallback, value for value (fewer than
        :data:`ONE_ENV_MAX_CHANNELS` channels, where numpy sums in the same order), without
        numpy's cost per call on arrays of one row."""
        u, lo, hi, fb, ov = self._one_values(p, prev)
        record = Interventions(
            np.array([p]),
            np.array([u]),
            np.array([lo]),
            np.array([hi]),
            self._amin,
            self._amax,
            self._total,
            np.array([fb], dtype=np.int8),
            np.array([ov], dtype=np.int8) if ov else None,
        )
        return np.array([u]), record

    def _one_values(self, p: list, prev: list) -> tuple[list, list, list, Fallback, int]:
        """The one-env path's numbers: ``(applied, lo, hi, fallback, override)``."""
        amin, amax, up, down, default = self._lists
        total, rc = self._total, range(self.n_channels)
        fb = Fallback.NONE
        prev_ok = True
        for x in prev:
            if not math.isfinite(x):
                prev_ok = False
                break
        if prev_ok:
            pf = prev
        else:
            # Unknown previous command: that channel is pinned to its safe default.
            fb = Fallback.PREVIOUS_NOT_FINITE
            pf = [x if math.isfinite(x) else default[c] for c, x in enumerate(prev)]
        lo, hi, ov = [], [], 0
        for c in rc:
            ceil, floor = pf[c] + up[c], pf[c] - down[c]
            lo.append(min(max(floor, amin[c]), amax[c]))
            hi.append(min(max(ceil, amin[c]), amax[c]))
            if prev_ok or math.isfinite(prev[c]):
                if ceil < amin[c]:
                    ov |= 1
                if floor > amax[c]:
                    ov |= 2
            else:
                lo[c] = hi[c] = default[c]
        s = sum(lo)
        if self._cap_binds and s > total:
            theta = min(max((total - self._sum_amin) / (s - self._sum_amin), 0.0), 1.0)
            lo = [amin[c] + (lo[c] - amin[c]) * theta for c in rc]
            ov |= 4
        if prev_ok and all(math.isfinite(x) for x in p):
            u = self._closed_form_one(p, lo, hi)
        else:
            # No projection to trust: NaN fails verification and takes the fallback below.
            if prev_ok:
                fb = Fallback.PROPOSAL_NOT_FINITE
            u = [math.nan] * len(p)
        # Verify every bound on what came out, then clamp the rounding-level rest.
        bad = fb != Fallback.NONE
        if not self._verify_one(u, lo, hi):
            if not bad:
                fb = Fallback.OUTPUT_VIOLATES_LIMITS
            bad = True
        u = [min(max(u[c], lo[c]), hi[c]) for c in rc]
        if bad:
            f = self._closed_form_one(pf if self.fallback == "hold" else default, lo, hi)
            f = [min(max(f[c], lo[c]), hi[c]) for c in rc]
            u = f if self._verify_one(f, lo, hi) else list(lo)
        return u, lo, hi, fb, ov

    def _closed_form_one(self, p: list, lo: list, hi: list) -> list:
        """:func:`project_box_halfspace` on one row, in Python floats (the same steps)."""
        rc, total = range(len(p)), self._total
        u = [min(max(p[c], lo[c]), hi[c]) for c in rc]
        if not sum(u) > total:
            return u
        p = [max(p[c], lo[c]) for c in rc]
        nu = 0.0
        for _ in range(SHIFT_PASSES):
            b0, b1, g0, g1 = self._bracket_one(p, lo, hi)
            span = g0 - g1
            nu = b0 + ((g0 - total) / span if span > 0 else 0.0) * (b1 - b0)
            if not (abs(b0) > SHIFT_AT or abs(b1) > SHIFT_AT):
                break
            s = b1 if self._g_one(p, lo, hi, 0.5 * b0 + 0.5 * b1) > total else b0
            p = [p[c] - s for c in rc]
        return [min(max(p[c] - nu, lo[c]), hi[c]) for c in rc]

    @staticmethod
    def _g_one(p: list, lo: list, hi: list, nu: float) -> float:
        return sum(min(max(p[c] - nu, lo[c]), hi[c]) for c in range(len(p)))

    def _bracket_one(self, p: list, lo: list, hi: list) -> tuple[float, float, float, float]:
        """:func:`_bracket` on one row, in Python floats (the same bisection)."""
        rc, total, g = range(len(p)), self._total, self._g_one
        b = sorted([p[c] - hi[c] for c in rc] + [p[c] - lo[c] for c in rc])
        left, right = 0, len(b) - 1
        while right - left > 1:
            mid = (left + right) // 2
            if g(p, lo, hi, b[mid]) > total:
                left = mid
            else:
                right = mid
        k = max(right, 1)
        b0, b1 = b[k - 1], b[k]
        return b0, b1, g(p, lo, hi, b0), g(p, lo, hi, b1)

    def _verify_one(self, u: list, lo: list, hi: list) -> bool:
        """:meth:`_verify` on one row (NaN fails every comparison)."""
        ok = all(lo[c] - TOLERANCE_MA <= x <= hi[c] + TOLERANCE_MA for c, x in enumerate(u))
        return ok and sum(u) <= self._total + TOLERANCE_MA

    def _solve(
        self, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, fallback: np.ndarray, rows
    ) -> np.ndarray:
        """Solve the projection for finite rows; marks solver failures in ``fallback``."""
        solver = self._solver
        if solver is None:
            if not self._cap_binds:
                return np.minimum(np.maximum(p, lo), hi)
            return project_box_halfspace(p, lo, hi, self._total)
        try:
            u, ok = solver.solve(p, lo, hi)
        except Exception:  # noqa: BLE001 - any solver failure must end in the fallback
            idx = np.arange(len(fallback))[rows]
            fallback[idx] = Fallback.SOLVER_ERROR
            return np.full_like(p, np.nan)
        idx = np.arange(len(fallback))[rows]
        fallback[idx[~ok]] = Fallback.SOLVER_STATUS
        return u


class OsqpProjection:
    """The projection QP solved by the bare OSQP solver (Stellato et al. 2020), warm-started.

    minimize (1/2) u' (2I) u - 2p'u  s.t.  [lo; -inf] <= [I; 1'] u <= [hi; total].
    """

    def __init__(self, n_channels: int, total: float, eps: float = 1e-10) -> None:
        import osqp
        from scipy import sparse

        c = n_channels
        self._c = c
        self._total = total
        a = sparse.vstack([sparse.eye(c), np.ones((1, c))], format="csc")
        self._prob = osqp.OSQP()
        self._prob.setup(
            P=sparse.csc_matrix(2.0 * np.eye(c)),
            q=np.zeros(c),
            A=a,
            l=np.concatenate([np.zeros(c), [-np.inf]]),
            u=np.concatenate([np.ones(c), [total]]),
            eps_abs=eps,
            eps_rel=eps,
            polishing=False,  # its C code prints when there is nothing to polish
            verbose=False,
            max_iter=20000,
        )

    def solve(self, p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of solutions and a per-row 'solved' flag."""
        out = np.empty_like(p)
        ok = np.zeros(len(p), dtype=bool)
        for i in range(len(p)):
            self._prob.update(
                q=-2.0 * p[i],
                l=np.concatenate([lo[i], [-np.inf]]),
                u=np.concatenate([hi[i], [self._total]]),
            )
            res = self._prob.solve(raise_error=False)
            ok[i] = res.info.status_val in (1,)  # OSQP_SOLVED
            out[i] = res.x if ok[i] else np.nan
        return out, ok


class CvxpyProjection:
    """The projection written once in cvxpy (a DPP problem compiled once), as the reference.

    Parameters are updated per call; solved with :func:`reference_solver_options`.
    """

    def __init__(self, n_channels: int, total: float) -> None:
        import cvxpy as cp

        self._p = cp.Parameter(n_channels)
        self._lo = cp.Parameter(n_channels)
        self._hi = cp.Parameter(n_channels)
        self._u = cp.Variable(n_channels)
        cons = [self._u >= self._lo, self._u <= self._hi, cp.sum(self._u) <= total]
        self._problem = cp.Problem(cp.Minimize(cp.sum_squares(self._u - self._p)), cons)
        assert self._problem.is_dpp()

    def solve(self, p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of solutions and a per-row 'solved' flag."""
        out = np.empty_like(p)
        ok = np.zeros(len(p), dtype=bool)
        for i in range(len(p)):
            self._p.value, self._lo.value, self._hi.value = p[i], lo[i], hi[i]
            ok[i] = solve_reference(self._problem) == "optimal"
            out[i] = self._u.value if ok[i] else np.nan
        return out, ok


def reference_solver_options() -> list[dict]:
    """Solver settings for the reference, tried in order until one reports "optimal".

    First OSQP with tight tolerances and solution polishing (an active-set refinement): at
    its defaults OSQP was ~4e-6 mA off here and Clarabel ~2e-5, and interior-point solvers
    stay ~1e-6 off on degenerate windows such as [0, 0] even at tight tolerances, while
    polished OSQP is exact to rounding. Then Clarabel, tight, for the rare instance where
    OSQP stops short of its tolerance.
    """
    import cvxpy as cp

    return [
        {
            "solver": cp.OSQP,
            "eps_abs": 1e-12,
            "eps_rel": 1e-12,
            "polishing": True,
            "max_iter": 200_000,
        },
        {
            "solver": cp.CLARABEL,
            "tol_gap_abs": 1e-12,
            "tol_gap_rel": 1e-12,
            "tol_feas": 1e-12,
            "tol_ktratio": 1e-10,
            "max_iter": 500,
            "static_regularization_enable": False,
        },
    ]


def solve_reference(problem) -> str:
    """Solve a cvxpy problem with :func:`reference_solver_options`; return the final status."""
    import warnings

    status = "unsolved"
    for opts in reference_solver_options():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "solution may be inaccurate": we check status
            try:
                problem.solve(**opts)
            except Exception:  # noqa: BLE001 - a failed reference solve is a status, not a crash
                continue
        status = problem.status
        if status == "optimal":
            break
    return status


class ReferenceShield:
    """The raw reference formulation in cvxpy: the limits as they are written, no precedence.

    minimize ||u - p||^2 s.t. a_min <= u <= a_max_eff, u - u0 <= r_up dt, u0 - u <= r_down dt,
    sum(u) <= total. Returns NaN rows where the instance is infeasible (conflicting limits),
    so it checks the production path on every feasible instance.
    """

    def __init__(self, limits: StimulationLimits, dt_s: float) -> None:
        import cvxpy as cp

        c = limits.n_channels
        self._p = cp.Parameter(c)
        self._u0 = cp.Parameter(c)
        self._u = cp.Variable(c)
        up, down = limits.ramp_up * dt_s, limits.ramp_down * dt_s
        cons = [
            self._u >= limits.lower_ma,
            self._u <= limits.upper_ma,
            self._u - self._u0 <= up,
            self._u0 - self._u <= down,
            cp.sum(self._u) <= limits.total_ma,
        ]
        self._problem = cp.Problem(cp.Minimize(cp.sum_squares(self._u - self._p)), cons)
        assert self._problem.is_dpp()

    def project(self, proposed_ma: np.ndarray, previous_ma: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(proposed_ma, float))
        u0 = np.atleast_2d(np.asarray(previous_ma, float))
        out = np.full_like(p, np.nan)
        for i in range(len(p)):
            self._p.value, self._u0.value = p[i], u0[i]
            if solve_reference(self._problem) == "optimal":
                out[i] = self._u.value
        return out
