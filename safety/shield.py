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

Nothing leaves unchecked: every output is verified against every bound; a non-finite
proposal, a solver exception, a bad status or an output that breaks a bound yields the
fallback command (the projection of the fallback target, which is feasible by construction),
and the reason is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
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


CONSTRAINTS = (
    "amplitude_min",
    "amplitude_max",
    "ramp_up",
    "ramp_down",
    "total_current",
)
"""The constraint kinds an intervention can name, in the order of :attr:`Interventions.active`."""


@dataclass(frozen=True)
class Interventions:
    """What the shield did in one call, for every env (row). Arrays, shape (n_envs, ...)."""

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
    """(C,): the effective top of each window (charge bounds included)."""
    total_ma: float
    fallback: np.ndarray
    """(n,) int: a :class:`Fallback` code per env (0: none)."""

    @property
    def distance(self) -> np.ndarray:
        """(n,): Euclidean distance between proposal and applied command, mA (inf if not finite)."""
        with np.errstate(invalid="ignore", over="ignore"):
            d = np.sqrt(np.sum((self.applied - self.proposed) ** 2, axis=1))
        return np.where(np.isfinite(d), d, np.inf)

    @property
    def intervened(self) -> np.ndarray:
        """(n,) bool: the shield changed the command (projection or fallback)."""
        return (self.fallback != 0) | (self.distance > TOLERANCE_MA)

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
        constraints and the fallback reason (None if the projection sufficed)."""
        out = []
        active, dist = self.active, self.distance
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
                }
            )
        return out


def project_box_halfspace(
    p: np.ndarray, lo: np.ndarray, hi: np.ndarray, total: float
) -> np.ndarray:
    """Exact Euclidean projection of each row of ``p`` onto {lo <= u <= hi, sum(u) <= total}.

    Requires lo <= hi and sum(lo) <= total row-wise (the shield's bounds satisfy both).
    """
    u = np.minimum(np.maximum(p, lo), hi)
    over = u.sum(axis=1) > total
    if not over.any():
        return u
    p, lo, hi = p[over], lo[over], hi[over]
    # g(nu) = sum_c clip(p_c - nu, lo_c, hi_c) is piecewise linear and non-increasing, with
    # kinks at p - hi and p - lo; find the segment where it crosses `total` and interpolate.
    b = np.sort(np.concatenate([p - hi, p - lo], axis=1), axis=1)
    g = np.minimum(np.maximum(p[:, None, :] - b[:, :, None], lo[:, None, :]), hi[:, None, :])
    g = g.sum(axis=2)
    k = np.argmax(g <= total, axis=1)  # first breakpoint at or below the cap (k >= 1)
    k = np.maximum(k, 1)
    rows = np.arange(len(k))
    b0, b1, g0, g1 = b[rows, k - 1], b[rows, k], g[rows, k - 1], g[rows, k]
    span = g0 - g1
    nu = b0 + np.where(span > 0, (g0 - total) / np.where(span > 0, span, 1.0), 0.0) * (b1 - b0)
    u_over = np.minimum(np.maximum(p - nu[:, None], lo), hi)
    u[over] = u_over
    return u


class Shield:
    """Projects stimulation commands into the hard limits; see the module docstring.

    ``project(proposed_ma, previous_ma)`` takes arrays of shape (n_envs, n_channels) (a 1-D
    array is one env) and returns ``(applied_ma, interventions)``.
    """

    def __init__(
        self,
        limits: StimulationLimits | ActionLimits,
        dt_s: float,
        *,
        method: Literal["closed_form", "osqp", "cvxpy"] = "closed_form",
        fallback: Literal["hold", "ramp_to_default"] = "hold",
    ) -> None:
        if not isinstance(dt_s, int | float) or not np.isfinite(dt_s) or dt_s <= 0:
            raise LimitsError("dt_s", dt_s, "a finite number of seconds > 0")
        if method not in ("closed_form", "osqp", "cvxpy"):
            raise LimitsError("shield.method", method, "closed_form, osqp or cvxpy")
        if fallback not in ("hold", "ramp_to_default"):
            raise LimitsError("shield.fallback", fallback, "hold or ramp_to_default")
        self.limits = limits
        self.dt_s = float(dt_s)
        self.method = method
        self.fallback = fallback
        self.n_channels = limits.n_channels
        self._amin = np.asarray(limits.lower_ma, dtype=float)
        self._amax = np.asarray(limits.upper_ma, dtype=float)
        self._up = limits.ramp_up * self.dt_s
        self._down = limits.ramp_down * self.dt_s
        self._total = limits.total_ma
        self._sum_amin = float(self._amin.sum())
        # Where the cap is at or above the sum of the window tops it can never bind.
        self._cap_binds = self._total < float(self._amax.sum())
        self._default = np.asarray(limits.safe_default, dtype=float)
        # The same numbers as Python floats, for the one-env path (``_project_one``).
        self._one = self.n_channels < ONE_ENV_MAX_CHANNELS and method == "closed_form"
        self._lists = tuple(
            np.broadcast_to(x, self._amin.shape).astype(float).tolist()
            for x in (self._amin, self._amax, self._up, self._down, self._default)
        )
        self._solver = None
        if method == "osqp":
            self._solver = OsqpProjection(self.n_channels, self._total)
        elif method == "cvxpy":
            self._solver = CvxpyProjection(self.n_channels, self._total)

    # ---- bounds ------------------------------------------------------------------------
    def bounds(
        self, previous_ma: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-env bounds in force after the previous command: ``(lo, hi, lo_is_ramp, hi_is_ramp)``.

        ``previous_ma`` must be finite. Absolute limits win over ramps (see module docstring).
        """
        amin, amax = self._amin, self._amax
        lo = np.minimum(np.maximum(previous_ma - self._down, amin), amax)
        hi = np.minimum(np.maximum(previous_ma + self._up, amin), amax)
        if self._cap_binds:
            s = lo.sum(axis=1)
            over = s > self._total
            if over.any():
                theta = np.clip(
                    (self._total - self._sum_amin) / (s[over] - self._sum_amin), 0.0, 1.0
                )
                lo[over] = amin + (lo[over] - amin) * theta[:, None]
        return lo, hi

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
        """Project proposals into the limits; ``(applied_ma, interventions)``."""
        if self._one:
            one = self._one_env(proposed_ma, previous_ma)
            if one is not None:
                return self._project_one(*one)
        p = np.array(proposed_ma, dtype=float, copy=True)
        prev = np.array(previous_ma, dtype=float, copy=True)
        if p.ndim == 1:
            p, prev = p[None, :], prev.reshape(1, -1)
        shape = (p.shape[0], self.n_channels)
        if p.shape != shape or prev.shape != shape:
            raise ValueError(
                f"proposed_ma and previous_ma must have shape (n_envs, {self.n_channels}), "
                f"got {p.shape} and {prev.shape}"
            )
        n = shape[0]
        fallback = np.zeros(n, dtype=np.int8)

        prev_ok = np.isfinite(prev).all(axis=1)
        if not prev_ok.all():
            # Unknown previous command: ramps cannot be honoured; absolute limits still are.
            fallback[~prev_ok] = Fallback.PREVIOUS_NOT_FINITE
            prev[~prev_ok] = self._default
        lo, hi = self.bounds(prev)
        if not prev_ok.all():
            lo[~prev_ok], hi[~prev_ok] = self._amin, self._amax

        p_ok = np.isfinite(p).all(axis=1)
        fallback[~p_ok & prev_ok] = Fallback.PROPOSAL_NOT_FINITE
        todo = p_ok & prev_ok
        u = np.empty(shape)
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
            m = int(bad.sum())
            target = (
                prev[bad]
                if self.fallback == "hold"
                else np.broadcast_to(self._default, (m, self.n_channels))
            )
            fb = project_box_halfspace(target, lo[bad], hi[bad], self._total)
            fb = np.minimum(np.maximum(fb, lo[bad]), hi[bad])
            # The fallback is feasible by construction; if rounding ever said otherwise, the
            # lower bounds are (their sum is within the cap by construction of `bounds`).
            still = ~self._verify(fb, lo[bad], hi[bad])
            fb[still] = lo[bad][still]
            u[bad] = fb
        record = Interventions(p, u, lo, hi, self._amin, self._amax, self._total, fallback)
        return u, record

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
        return proposed.ravel().tolist(), previous.ravel().tolist()

    def _project_one(self, p: list, prev: list) -> tuple[np.ndarray, Interventions]:
        """:meth:`project` for one env (a device's case) in Python floats: the same bounds,
        projection, verification, clamp and fallback, value for value (fewer than
        :data:`ONE_ENV_MAX_CHANNELS` channels, where numpy sums in the same order), without
        numpy's cost per call on arrays of one row."""
        amin, amax, up, down, default = self._lists
        total, rc = self._total, range(self.n_channels)
        fb = Fallback.NONE
        prev_ok = all(math.isfinite(x) for x in prev)
        if not prev_ok:
            # Unknown previous command: ramps cannot be honoured; absolute limits still are.
            fb, prev = Fallback.PREVIOUS_NOT_FINITE, default
            lo, hi = list(amin), list(amax)
        else:
            lo = [min(max(prev[c] - down[c], amin[c]), amax[c]) for c in rc]
            hi = [min(max(prev[c] + up[c], amin[c]), amax[c]) for c in rc]
            s = sum(lo)
            if self._cap_binds and s > total:
                theta = min(max((total - self._sum_amin) / (s - self._sum_amin), 0.0), 1.0)
                lo = [amin[c] + (lo[c] - amin[c]) * theta for c in rc]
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
            f = self._closed_form_one(prev if self.fallback == "hold" else default, lo, hi)
            f = [min(max(f[c], lo[c]), hi[c]) for c in rc]
            u = f if self._verify_one(f, lo, hi) else list(lo)
        applied = np.array([u])
        record = Interventions(
            np.array([p]),
            applied,
            np.array([lo]),
            np.array([hi]),
            self._amin,
            self._amax,
            total,
            np.array([fb], dtype=np.int8),
        )
        return applied, record

    def _closed_form_one(self, p: list, lo: list, hi: list) -> list:
        """:func:`project_box_halfspace` on one row, in Python floats (the same steps)."""
        rc, total = range(len(p)), self._total
        u = [min(max(p[c], lo[c]), hi[c]) for c in rc]
        if not sum(u) > total:
            return u
        b = sorted([p[c] - hi[c] for c in rc] + [p[c] - lo[c] for c in rc])
        g = [sum(min(max(p[c] - bk, lo[c]), hi[c]) for c in rc) for bk in b]
        k = max(next((i for i, gi in enumerate(g) if gi <= total), 0), 1)
        b0, b1, g0, g1 = b[k - 1], b[k], g[k - 1], g[k]
        span = g0 - g1
        nu = b0 + ((g0 - total) / span if span > 0 else 0.0) * (b1 - b0)
        return [min(max(p[c] - nu, lo[c]), hi[c]) for c in rc]

    def _verify_one(self, u: list, lo: list, hi: list) -> bool:
        """:meth:`_verify` on one row (NaN fails every comparison)."""
        ok = all(lo[c] - TOLERANCE_MA <= x <= hi[c] + TOLERANCE_MA for c, x in enumerate(u))
        return ok and sum(u) <= self._total + TOLERANCE_MA

    def _solve(
        self, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, fallback: np.ndarray, rows
    ) -> np.ndarray:
        """Solve the projection for finite rows; marks solver failures in ``fallback``."""
        if self._solver is None:
            if not self._cap_binds:
                return np.minimum(np.maximum(p, lo), hi)
            return project_box_halfspace(p, lo, hi, self._total)
        try:
            u, ok = self._solver.solve(p, lo, hi)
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
