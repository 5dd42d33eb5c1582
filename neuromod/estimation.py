"""The device's view of the patient: Kalman filters over what a sensing stimulator records.

Two state-space models, both identified from data the device itself could record (measured
biomarker, sensed LFP, applied amplitude), never from the simulator's internals:

1. **Biomarker level** — an ARX(p, q) model of the measured biomarker with the stimulation
   amplitude as input, fitted by least squares and written in state space (companion form),
   plus white measurement noise:

       y_t = c + sum_i a_i y_{t-i} + sum_j b_j u_{t-j} + w_t,    z_t = y_t + v_t.

   State x_t = [y_t, y_{t-1}, ..., y_{t-p+1}]; the constant and the inputs enter through
   B [1, u_t, ..., u_{t-q+1}]. The split of the residual variance into process noise Q and
   measurement noise R is chosen by maximum likelihood (the filter's own innovations) on the
   identification data.

2. **Rhythm** — a damped oscillator over the LFP samples (Wodeyar, Schatza, Widge, Eden &
   Kramer 2021, eLife 10:e69809, "A state space modeling approach to real-time phase
   estimation"): in-phase and quadrature components rotate by w = 2 pi f0 / fs per sample,

       x_{k+1} = a R(w) x_k + eta_k,  eta ~ N(0, s^2 I),    y_k = [1 0] x_k + e_k,  e ~ N(0, r),

   so amplitude |x| and phase atan2(x_2, x_1) are known at the end of every period. f0 is the
   centre of the patient's configured sensing band; a, s^2, r are fitted by maximum
   likelihood.

Missing data (NaN, from dropouts) give a predict-only step. Artifacts are rejected by an
innovation gate: a measurement whose squared Mahalanobis distance nu^2 / S exceeds the
chi-square(1) quantile ``gate_p`` (0.9999 by default for the estimator) is not used (predict only) and counted; after
``max_rejections`` rejections in a row the next measurement is accepted, so a genuine level
change cannot lock the filter out for good.

Both filters are batched over patients (:class:`BatchKalman`, vectorized numpy). Both are
two-state models, and for up to :attr:`BatchKalman.SCALAR_MAX_N` patients
:meth:`BatchKalman.run` evaluates the same equations entry by entry in Python floats (a
tenth of the time of stacked 2x2 products for one patient: the device's rhythm filter runs
once per LFP sample). filterpy's ``KalmanFilter`` (one object per patient) is kept as the
reference (:class:`FilterpyBank`); the tests check both paths agree with it within 1e-9.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from neuromod.device.kalman import filter2


# ---------------------------------------------------------------------------------------
# The filter
# ---------------------------------------------------------------------------------------
class BatchKalman:
    """A linear Kalman filter over a batch of n independent systems with scalar measurements.

    Shapes: x (n, k), P (n, k, k), F (n, k, k), B (n, k, m), H (n, k) (one row), Q (n, k, k),
    R (n,). Equations as in filterpy (Labbe, *Kalman and Bayesian Filters in Python*, ch. 6):
    predict x = F x + B u, P = F P F' + Q; update with the Joseph form
    P = (I - K H) P (I - K H)' + K R K'.
    """

    def __init__(
        self,
        F: np.ndarray,
        H: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        B: np.ndarray | None = None,
        *,
        gate_p: float | None = 0.999,
        max_rejections: int = 5,
        track_likelihood: bool = False,
    ) -> None:
        self.F, self.H, self.Q, self.R = F, H, Q, np.asarray(R, dtype=float)
        self._Ft = F.transpose(0, 2, 1).copy()
        self.track_likelihood = track_likelihood
        self.B = B
        self.n, self.k = F.shape[0], F.shape[1]
        self.gate = None if gate_p is None else float(stats.chi2.ppf(gate_p, df=1))
        self.max_rejections = int(max_rejections)
        self._eye = np.eye(self.k)
        self.x = np.zeros((self.n, self.k))
        self.P = np.tile(np.eye(self.k), (self.n, 1, 1))
        self.rejected = np.zeros(self.n, dtype=np.int64)
        self.missing = np.zeros(self.n, dtype=np.int64)
        self._streak = np.zeros(self.n, dtype=np.int64)
        self.log_likelihood = np.zeros(self.n)
        # The two-state model's constants per system as Python floats, for :meth:`run`.
        self._const2 = None
        if self.k == 2:
            self._const2 = np.concatenate(
                [F.reshape(self.n, 4), Q.reshape(self.n, 4), H.reshape(self.n, 2), self.R[:, None]],
                axis=1,
            ).tolist()

    def initialize(self, x0: np.ndarray, P0: np.ndarray) -> None:
        """Set the state and covariance; reset the counters."""
        self.x = np.array(x0, dtype=float, copy=True)
        self.P = np.array(P0, dtype=float, copy=True)
        self.rejected[:] = 0
        self.missing[:] = 0
        self._streak[:] = 0
        self.log_likelihood[:] = 0.0

    def predict(self, u: np.ndarray | None = None) -> None:
        """x = F x + B u; P = F P F' + Q."""
        x = (self.F @ self.x[:, :, None])[:, :, 0]
        if self.B is not None and u is not None:
            x = x + (self.B @ u[:, :, None])[:, :, 0]
        self.x = x
        self.P = self.F @ self.P @ self._Ft + self.Q

    def update(self, z: np.ndarray) -> np.ndarray:
        """Use the measurements ``z`` (n,) where finite and inside the gate.

        Returns (n,) bool: which measurements were used.
        """
        z = np.asarray(z, dtype=float)
        finite = np.isfinite(z)
        H = self.H
        PHt = (self.P @ H[:, :, None])[:, :, 0]
        S = np.sum(H * PHt, axis=1) + self.R
        nu = np.where(finite, z, 0.0) - np.sum(H * self.x, axis=1)
        d2 = nu * nu / S
        use = finite.copy()
        if self.gate is not None:
            inside = d2 <= self.gate
            forced = finite & ~inside & (self._streak >= self.max_rejections)
            reject = finite & ~inside & ~forced
            use &= inside | forced
            self.rejected += reject
            self._streak = np.where(reject, self._streak + 1, np.where(use, 0, self._streak))
            if forced.any():
                # Re-acquire after a run of rejections: inflate the covariance so the forced
                # measurement sits on the gate (covariance inflation), then update normally.
                scale = np.where(forced, d2 / self.gate, 1.0)
                self.P = self.P * scale[:, None, None]
                PHt = (self.P @ H[:, :, None])[:, :, 0]
                S = np.sum(H * PHt, axis=1) + self.R
                d2 = nu * nu / S
        self.missing += ~finite
        if not use.any():
            return use
        K = PHt / S[:, None]
        x_new = self.x + K * nu[:, None]
        IKH = self._eye - K[:, :, None] * H[:, None, :]
        P_new = IKH @ self.P @ IKH.transpose(0, 2, 1) + self.R[:, None, None] * (
            K[:, :, None] * K[:, None, :]
        )
        self.x = np.where(use[:, None], x_new, self.x)
        self.P = np.where(use[:, None, None], P_new, self.P)
        if self.track_likelihood:
            self.log_likelihood += np.where(use, -0.5 * (np.log(2 * np.pi * S) + d2), 0.0)
        return use

    def run(self, z: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """T steps of ``predict(u)`` then ``update(z[:, t])``: ``z`` (n, T) measurements, ``u``
        (n, m) the input, held over the block (None: no input). Returns (n, T) bool used.

        The same filter as the two calls (gate, counters and likelihood included); for the
        two-state models of this module (k = 2: the ARX(2, q) level, the oscillator) the
        equations are written out per entry (:meth:`_run2`), which for a handful of systems
        is an order of magnitude faster than stacked 2x2 matrix products.
        """
        z = np.asarray(z, dtype=float).reshape(self.n, -1)
        if self.k == 2 and self.n <= self.SCALAR_MAX_N:
            return self._run2(z, u)
        used = np.empty(z.shape, dtype=bool)
        for t in range(z.shape[1]):
            self.predict(u)
            used[:, t] = self.update(z[:, t])
        return used

    SCALAR_MAX_N = 32
    """:meth:`run` takes the per-entry two-state path for batches up to this size (beyond,
    numpy's stacked products over the batch are faster)."""

    def _run2(self, z: np.ndarray, u: np.ndarray | None) -> np.ndarray:
        """:meth:`run` for k = 2 in Python floats, system by system: the same products and
        sums as :meth:`predict` and :meth:`update` (F P F' as (F P) F', the Joseph form),
        entry by entry, so the two paths agree to rounding. The step itself is
        :func:`neuromod.device.kalman.filter2`, which the device runtime runs too."""
        n, T = z.shape
        bu = None
        if self.B is not None and u is not None:
            bu = (self.B @ np.asarray(u, dtype=float)[:, :, None])[:, :, 0].tolist()
        xs, ps = self.x.tolist(), self.P.reshape(n, 4).tolist()
        zs = z.tolist()
        used = np.zeros((n, T), dtype=bool)
        track = self.track_likelihood
        rejected, missing, streaks = self.rejected, self.missing, self._streak
        for i in range(n):
            state = [*xs[i], *ps[i], int(streaks[i])]
            row: list[bool] = []
            n_rej, n_miss, ll = filter2(
                state,
                self._const2[i],
                zs[i],
                None if bu is None else bu[i],
                self.gate,
                self.max_rejections,
                row,
                float(self.log_likelihood[i]) if track else None,
            )
            used[i] = row
            xs[i] = state[0:2]
            ps[i] = state[2:6]
            streaks[i] = state[6]
            rejected[i] += n_rej
            missing[i] += n_miss
            if track:
                self.log_likelihood[i] = ll
        self.x = np.array(xs)
        self.P = np.array(ps).reshape(n, 2, 2)
        return used


class FilterpyBank:
    """The reference: one ``filterpy.kalman.KalmanFilter`` per system, same API as BatchKalman
    (without the gate's forced acceptance, which the tests keep out of the comparison)."""

    def __init__(
        self,
        F: np.ndarray,
        H: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        B: np.ndarray | None = None,
    ) -> None:
        from filterpy.kalman import KalmanFilter

        self.filters = []
        n, k = F.shape[0], F.shape[1]
        for i in range(n):
            kf = KalmanFilter(dim_x=k, dim_z=1, dim_u=0 if B is None else B.shape[2])
            kf.F, kf.H, kf.Q = F[i].copy(), H[i].reshape(1, k).copy(), Q[i].copy()
            kf.R = np.array([[float(np.asarray(R)[i])]])
            if B is not None:
                kf.B = B[i].copy()
            self.filters.append(kf)

    def initialize(self, x0: np.ndarray, P0: np.ndarray) -> None:
        for kf, x, P in zip(self.filters, x0, P0, strict=True):
            kf.x = x.reshape(-1, 1).copy()
            kf.P = P.copy()

    def predict(self, u: np.ndarray | None = None) -> None:
        for i, kf in enumerate(self.filters):
            kf.predict(u=None if u is None else u[i].reshape(-1, 1))

    def update(self, z: np.ndarray) -> None:
        for kf, zi in zip(self.filters, z, strict=True):
            kf.update(None if not np.isfinite(zi) else np.array([[zi]]))

    @property
    def x(self) -> np.ndarray:
        return np.stack([kf.x.reshape(-1) for kf in self.filters])

    @property
    def P(self) -> np.ndarray:
        return np.stack([kf.P for kf in self.filters])


# ---------------------------------------------------------------------------------------
# Biomarker level: ARX identification
# ---------------------------------------------------------------------------------------
@dataclass
class ARXModel:
    """ARX(p, q) biomarker models for a batch, with their state-space form."""

    a: np.ndarray  # (n, p) autoregressive coefficients
    b: np.ndarray  # (n, q) input coefficients (per mA of total amplitude)
    c: np.ndarray  # (n,) constant
    q_var: np.ndarray  # (n,) process noise variance
    r_var: np.ndarray  # (n,) measurement noise variance
    scale: np.ndarray  # (n,) the biomarker's typical level (for normalised observations)

    @property
    def p(self) -> int:
        return self.a.shape[1]

    @property
    def q(self) -> int:
        return self.b.shape[1]

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F, B, H, Q, R): companion-form matrices for :class:`BatchKalman`."""
        n, p, q = self.a.shape[0], self.p, self.q
        F = np.zeros((n, p, p))
        F[:, 0, :] = self.a
        if p > 1:
            F[:, 1:, :-1] = np.eye(p - 1)
        B = np.zeros((n, p, 1 + q))
        B[:, 0, 0] = self.c
        B[:, 0, 1:] = self.b
        H = np.zeros((n, p))
        H[:, 0] = 1.0
        Q = np.zeros((n, p, p))
        Q[:, 0, 0] = self.q_var
        return F, B, H, Q, self.r_var.copy()

    def stationary_covariance(self) -> np.ndarray:
        """(n, p, p): the state covariance of the unforced model in steady state (Lyapunov)."""
        from scipy.linalg import solve_discrete_lyapunov

        F, _, _, Q, _ = self.state_space()
        return np.stack([solve_discrete_lyapunov(F[i], Q[i]) for i in range(len(F))])

    def stationary_level(self, amplitude_ma: float = 0.0) -> np.ndarray:
        """(n,): the steady-state biomarker under constant total amplitude."""
        return (self.c + self.b.sum(axis=1) * amplitude_ma) / (1.0 - self.a.sum(axis=1))


def identify_arx(
    z: np.ndarray, u: np.ndarray, p: int = 2, q: int = 2, iterations: int = 30, refine: int = 2
) -> ARXModel:
    """Fit ARX(p, q) models to recorded data, one per patient.

    ``z`` (n, T): the measured biomarker (NaN where it dropped out); ``u`` (n, T): the total
    applied amplitude in mA during each period (u_t acts on y_t).

    Measurement noise makes plain least squares on ``z`` inconsistent (the lagged regressors
    are noisy: errors in variables), so the coefficients come from bias-compensated least
    squares (Zheng & Feng 1989; Soderstrom 2007, *Automatica* 43:939). With regressor
    phi_t = [z_{t-1..t-p}, u_{t..t-q+1}, 1], E[phi phi'] = E[phi0 phi0'] + r D with D the
    identity on the lagged outputs, so

        theta = (Phi - r D)^{-1} E[phi z_t].

    The equation error is e_t = w_t + v_t - sum_i a_i v_{t-i}, whose autocovariance is
    gamma_e(k) = q [k = 0] + r sum_j c_j c_{j+k} with c = [1, -a_1, ..., -a_p]: a least-squares
    fit over k = 0..p gives (q, r), and the two steps alternate from r = 0 (plain least
    squares). Rows whose residual lies past 6 robust standard deviations (artifacts) are
    dropped with the rows that use them as lags; before that, a Hampel filter removes gross
    outliers, and after each fit the identified filter is run over the data and the
    measurements its innovation gate rejects are removed before refitting (``refine``
    rounds). If the poles come out at or outside 0.999 they are pulled to 0.995 and the
    input and constant terms refitted.
    """
    z = hampel(hampel(np.asarray(z, dtype=float)))
    u = np.asarray(u, dtype=float)
    candidates = []
    for method in ("bcls", "iv"):
        try:
            model = _fit_arx(z, u, p, q, iterations, method)
        except (ValueError, np.linalg.LinAlgError):
            continue
        for _ in range(refine):
            used, _ = _filter_pass(model, z, u, gate_p=0.999)
            try:
                model = _fit_arx(np.where(used, z, np.nan), u, p, q, iterations, method)
            except (ValueError, np.linalg.LinAlgError):  # too little left: keep what we have
                break
        candidates.append(model)
    if not candidates:
        raise ValueError(f"too few complete windows to identify ARX({p},{q}) for some patient")
    return _choose_by_likelihood(candidates, z, u)


def _choose_by_likelihood(candidates: list[ARXModel], z: np.ndarray, u: np.ndarray) -> ARXModel:
    """Per patient, the candidate (coefficients x measurement-noise share of the one-step
    residual) with the highest likelihood of the recorded data under its own gated filter.
    Bias-compensated least squares can settle on a wrong fixed point and instrumental
    variables can be noisy; the likelihood arbitrates, so neither failure survives."""
    best: ARXModel | None = None
    best_ll = None
    for model in candidates:
        coef = np.concatenate([np.ones((len(model.c), 1)), -model.a], axis=1)
        rho0 = np.sum(coef**2, axis=1)
        total = model.q_var + model.r_var * rho0  # gamma_e(0)
        splits = [(model.q_var, model.r_var)]
        for frac in (0.0, 0.1, 0.25, 0.5, 0.75, 0.9):
            r = frac * total / rho0
            splits.append((np.maximum(total - r * rho0, 1e-6 * total), np.maximum(r, 1e-9 * total)))
        for qv, rv in splits:
            cand = ARXModel(model.a, model.b, model.c, qv, rv, model.scale)
            _, ll = _filter_pass(cand, z, u, gate_p=0.9999)
            ll = np.where(np.isfinite(ll), ll, -np.inf)
            if best is None:
                best, best_ll = cand, ll
                continue
            w = ll > best_ll
            best = ARXModel(
                np.where(w[:, None], cand.a, best.a),
                np.where(w[:, None], cand.b, best.b),
                np.where(w, cand.c, best.c),
                np.where(w, cand.q_var, best.q_var),
                np.where(w, cand.r_var, best.r_var),
                best.scale,
            )
            best_ll = np.where(w, ll, best_ll)
    return best


def _filter_pass(
    model: ARXModel, z: np.ndarray, u: np.ndarray, gate_p: float
) -> tuple[np.ndarray, np.ndarray]:
    """The model's gated filter over the data: ((n, T) bool accepted, (n,) log-likelihood)."""
    F, B, H, Q, R = model.state_space()
    kf = BatchKalman(F, H, Q, R, B, gate_p=gate_p, track_likelihood=True)
    kf.initialize(
        np.repeat(model.stationary_level(0.0)[:, None], model.p, axis=1),
        model.stationary_covariance(),
    )
    used = np.zeros(z.shape, dtype=bool)
    hist = np.zeros((z.shape[0], model.q))
    ones = np.ones((z.shape[0], 1))
    for t in range(z.shape[1]):
        hist = np.concatenate([u[:, t : t + 1], hist[:, :-1]], axis=1)
        kf.predict(np.concatenate([ones, hist], axis=1))
        used[:, t] = kf.update(z[:, t])
    return used, kf.log_likelihood


def _fit_arx(
    z: np.ndarray, u: np.ndarray, p: int, q: int, iterations: int, method: str = "bcls"
) -> ARXModel:
    """Bias-compensated least squares (``"bcls"``) or instrumental variables (``"iv"``, outputs
    lagged p+1..2p as instruments) on cleaned data (see :func:`identify_arx`)."""
    u = np.asarray(u, dtype=float)
    n, T = z.shape
    m = max(p, q - 1)
    a = np.zeros((n, p))
    b = np.zeros((n, q))
    c = np.zeros(n)
    q_var = np.zeros(n)
    r_var = np.zeros(n)
    D = np.diag(np.concatenate([np.ones(p), np.zeros(q + 1)]))
    coef_rows = np.zeros((p + 1, 2))
    coef_rows[0, 0] = 1.0
    for i in range(n):  # identification runs once, off the control path
        t = np.arange(m, T)
        lag_y = np.stack([z[i, t - k] for k in range(1, p + 1)], axis=1)
        lag_u = np.stack([u[i, t - k] for k in range(q)], axis=1)
        X = np.concatenate([lag_y, lag_u, np.ones((len(t), 1))], axis=1)
        Y = z[i, t]
        ok = np.isfinite(Y) & np.isfinite(X).all(axis=1)
        if method == "iv":
            inst = np.stack([z[i, np.maximum(t - k, 0)] for k in range(p + 1, 2 * p + 1)], axis=1)
            inst[t < 2 * p] = np.nan
            Zi = np.concatenate([inst, lag_u, np.ones((len(t), 1))], axis=1)
            ok &= np.isfinite(Zi).all(axis=1)
            Zf = np.where(ok[:, None], Zi, 0.0)
        if ok.sum() < 5 * (p + q + 1):
            raise ValueError(
                f"patient {i}: too few complete windows ({int(ok.sum())}) to identify ARX({p},{q})"
            )
        Xf = np.where(ok[:, None], X, 0.0)
        keep = ok.copy()
        r = 0.0
        for it in range(iterations):
            if method == "iv":
                theta = np.linalg.lstsq(Zf[keep].T @ Xf[keep], Zf[keep].T @ Y[keep], rcond=None)[0]
            else:
                Phi = Xf[keep].T @ Xf[keep] / keep.sum()
                g = Xf[keep].T @ Y[keep] / keep.sum()
                theta = np.linalg.solve(Phi - r * D + 1e-12 * np.eye(len(g)), g)
            res = np.where(ok, Y - Xf @ theta, np.nan)
            if it < 2 and keep.sum() > 10 * (p + q + 1):  # drop artifacts and the rows lagging them
                med = np.nanmedian(res[keep])
                mad = 1.4826 * np.nanmedian(np.abs(res[keep] - med))
                bad = ~ok | (np.abs(res - med) > 6 * max(mad, 1e-12))
                spoiled = bad.copy()
                for k in range(1, p + 1):
                    spoiled[k:] |= bad[:-k]
                keep = ok & ~spoiled
            e = np.where(keep, res - np.nanmean(res[keep]), np.nan)
            cc = np.concatenate([[1.0], -theta[:p]])
            rhs = np.full(p + 1, np.nan)
            for k in range(p + 1):
                coef_rows[k, 1] = np.sum(cc[: p + 1 - k] * cc[k:])
                prod = e[k:] * e[: len(e) - k]
                if np.isfinite(prod).sum() >= 10:
                    rhs[k] = np.nanmean(prod)
            have = np.isfinite(rhs)
            if have[0] and have[1:].any():
                (qv, rv), *_ = np.linalg.lstsq(coef_rows[have], rhs[have], rcond=None)
            else:  # too few consecutive samples to split the noise: call it all process noise
                qv, rv = float(np.nanvar(e)), 0.0
            r = min(max(rv, 0.0), 0.95 * float(np.nanvar(Y[keep])))
        a_i = theta[:p]
        if np.any(np.abs(np.roots(np.concatenate([[1.0], -a_i]))) >= 0.999):
            a_i = _shrink_poles(a_i, 0.995)
            # Refit the input and constant terms with the stabilised dynamics.
            lhs = Y[keep] - Xf[keep, :p] @ a_i
            theta[p:] = np.linalg.lstsq(Xf[keep, p:], lhs, rcond=None)[0]
            theta[:p] = a_i
        a[i], b[i], c[i] = theta[:p], theta[p : p + q], theta[-1]
        total = float(np.nanvar(e))
        r_var[i] = max(r, 1e-6 * total, 1e-12)
        q_var[i] = max(qv, 1e-3 * total, 1e-12)
    scale = np.array([np.nanmedian(np.abs(z[i])) for i in range(n)])
    scale = np.where(scale > 0, scale, 1.0)
    return ARXModel(a, b, c, q_var, r_var, scale)


def hampel(z: np.ndarray, half_window: int = 5, threshold: float = 4.0) -> np.ndarray:
    """Outliers (artifacts) set to NaN: points further than ``threshold`` robust standard
    deviations from the median of a centred window (Hampel 1974), per row; NaN-aware."""
    from numpy.lib.stride_tricks import sliding_window_view

    z = np.asarray(z, dtype=float)
    padded = np.pad(z, ((0, 0), (half_window, half_window)), constant_values=np.nan)
    win = sliding_window_view(padded, 2 * half_window + 1, axis=1)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        med = np.nanmedian(win, axis=2)
        mad = 1.4826 * np.nanmedian(np.abs(win - med[..., None]), axis=2)
        scale = np.nanmedian(mad, axis=1, keepdims=True)
    out = z.copy()
    out[np.abs(z - med) > threshold * np.maximum(mad, 0.1 * scale)] = np.nan
    return out


def _shrink_poles(a: np.ndarray, radius: float) -> np.ndarray:
    """AR coefficients whose poles are pulled inside ``radius`` (same angles)."""
    roots = np.roots(np.concatenate([[1.0], -a]))
    mag = np.abs(roots)
    roots = np.where(mag >= radius, roots / np.maximum(mag, 1e-12) * radius, roots)
    return -np.real(np.poly(roots))[1:]


# ---------------------------------------------------------------------------------------
# Rhythm: the state-space oscillator
# ---------------------------------------------------------------------------------------
@dataclass
class OscillatorModel:
    """Damped-rotation oscillators (Wodeyar et al. 2021), one per patient."""

    f0_hz: np.ndarray  # (n,)
    fs_hz: float
    damping: np.ndarray  # (n,) a, per sample
    q_var: np.ndarray  # (n,) s^2
    r_var: np.ndarray  # (n,) r

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(F, H, Q, R) for :class:`BatchKalman`."""
        n = len(self.f0_hz)
        w = 2 * np.pi * self.f0_hz / self.fs_hz
        cw, sw = np.cos(w), np.sin(w)
        F = self.damping[:, None, None] * np.stack(
            [np.stack([cw, -sw], -1), np.stack([sw, cw], -1)], -2
        )
        H = np.zeros((n, 2))
        H[:, 0] = 1.0
        Q = self.q_var[:, None, None] * np.eye(2)
        return F, H, Q, self.r_var.copy()


def fit_oscillator(
    lfp: np.ndarray,
    fs_hz: float,
    f0_hz: np.ndarray,
    dampings: tuple[float, ...] = (0.8, 0.9, 0.95, 0.97, 0.98, 0.99, 0.995),
    noise_fractions: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.4, 0.6),
) -> OscillatorModel:
    """Fit a, s^2, r per patient by maximum likelihood over a grid (all candidates at once).

    ``lfp`` (n, T) is sensed LFP (NaN allowed); ``f0_hz`` (n,) the sensing-band centres. For
    each damping a and measurement-noise fraction rho, s^2 is set so the oscillator's
    stationary variance s^2 / (1 - a^2) is (1 - rho) of the LFP variance.
    """
    lfp = np.asarray(lfp, dtype=float)
    n, T = lfp.shape
    var = np.array([np.nanvar(x) for x in lfp])
    var = np.where(var > 0, var, 1.0)
    grid = [(a, r) for a in dampings for r in noise_fractions]
    g = len(grid)
    A = np.array([a for a, _ in grid])
    RHO = np.array([r for _, r in grid])
    # Candidates as one batch of n * g filters.
    damp = np.repeat(A[None, :], n, 0).reshape(-1)
    rho = np.repeat(RHO[None, :], n, 0).reshape(-1)
    v = np.repeat(var, g)
    model = OscillatorModel(
        np.repeat(f0_hz, g), fs_hz, damp, (1 - rho) * v * (1 - damp**2), rho * v
    )
    F, H, Q, R = model.state_space()
    kf = BatchKalman(F, H, Q, R, gate_p=0.99999, track_likelihood=True)
    kf.initialize(np.zeros((n * g, 2)), np.tile(np.eye(2), (n * g, 1, 1)) * v[:, None, None])
    y = np.repeat(lfp, g, axis=0)
    for t in range(T):
        kf.predict()
        kf.update(y[:, t])
    ll = kf.log_likelihood.reshape(n, g)
    best = np.argmax(ll, axis=1)
    pick = np.arange(n) * g + best
    return OscillatorModel(
        np.asarray(f0_hz, float), fs_hz, damp[pick], model.q_var[pick], model.r_var[pick]
    )


# ---------------------------------------------------------------------------------------
# The estimator a device runs
# ---------------------------------------------------------------------------------------
@dataclass
class Estimate:
    """What the device knows at the end of a period (all arrays over patients)."""

    level: np.ndarray  # (n,) filtered biomarker
    level_var: np.ndarray  # (n,) its variance
    amplitude: np.ndarray  # (n,) rhythm amplitude (LFP units)
    phase: np.ndarray  # (n,) rhythm phase (rad)
    used_biomarker: np.ndarray  # (n,) bool: this period's z passed the gate
    extra: dict[str, np.ndarray] = field(default_factory=dict)


class Estimator:
    """Biomarker-level and rhythm Kalman filters for a batch of patients."""

    def __init__(
        self,
        arx: ARXModel,
        oscillator: OscillatorModel | None = None,
        *,
        gate_p: float = 0.9999,
        max_rejections: int = 5,
        initial_level: np.ndarray | None = None,
        initial_var: np.ndarray | None = None,
    ) -> None:
        self.arx = arx
        self.oscillator = oscillator
        self.initial_level = None if initial_level is None else np.asarray(initial_level, float)
        """(n,): where each episode's level estimate starts, e.g. the calibration's untreated
        measured level; None: the ARX model's stationary level (which a poorly identified
        constant can put far from any level the patient shows)."""
        self.initial_var = None if initial_var is None else np.asarray(initial_var, float)
        """(n,): the prior variance of that level, e.g. the calibration's untreated spread (at
        least ten steps of process noise), so a patient's first measurements pass the gate."""
        F, B, H, Q, R = arx.state_space()
        self.level_kf = BatchKalman(F, H, Q, R, B, gate_p=gate_p, max_rejections=max_rejections)
        self.rhythm_kf = None
        if oscillator is not None:
            Fo, Ho, Qo, Ro = oscillator.state_space()
            self.rhythm_kf = BatchKalman(
                Fo, Ho, Qo, Ro, gate_p=gate_p, max_rejections=max_rejections * 4
            )
        self.n = arx.a.shape[0]
        self.reset()

    def reset(self) -> None:
        """Back to the prior: the initial level (or the stationary one), wide uncertainty."""
        p = self.arx.p
        lvl = self.arx.stationary_level(0.0) if self.initial_level is None else self.initial_level
        var0 = 10.0 * self.arx.q_var  # ten steps of process noise
        if self.initial_var is not None:
            var0 = np.fmax(var0, self.initial_var)
        self.level_kf.initialize(
            np.repeat(lvl[:, None], p, axis=1),
            np.tile(np.eye(p), (self.n, 1, 1)) * var0[:, None, None],
        )
        # The level filter's input [1, u_t, ..., u_{t-q+1}], shifted in place every period.
        self._inputs = np.zeros((self.n, 1 + self.arx.q))
        self._inputs[:, 0] = 1.0
        if self.rhythm_kf is not None:
            o = self.oscillator
            v0 = o.q_var / np.maximum(1 - o.damping**2, 1e-6)
            self.rhythm_kf.initialize(
                np.zeros((self.n, 2)), np.tile(np.eye(2), (self.n, 1, 1)) * v0[:, None, None]
            )

    def update(self, z: np.ndarray, lfp: np.ndarray | None, applied_ma: np.ndarray) -> Estimate:
        """One period: ``z`` (n,) or (n, 1) measured biomarker, ``lfp`` (n, samples) sensed LFP,
        ``applied_ma`` (n, channels) the amplitude applied during the period."""
        z = np.asarray(z, dtype=float).reshape(self.n, -1)[:, 0]
        u_tot = np.sum(np.asarray(applied_ma, dtype=float).reshape(self.n, -1), axis=1)
        inputs = self._inputs
        inputs[:, 2:] = inputs[:, 1:-1]
        inputs[:, 1] = u_tot
        kf = self.level_kf
        used = kf.run(z[:, None], inputs)[:, 0]
        amp = np.zeros(self.n)
        phase = np.zeros(self.n)
        if self.rhythm_kf is not None and lfp is not None:
            r = self.rhythm_kf
            r.run(lfp)  # one predict and update per LFP sample of the period
            amp = np.hypot(r.x[:, 0], r.x[:, 1])
            phase = np.arctan2(r.x[:, 1], r.x[:, 0])
        return Estimate(
            level=kf.x[:, 0].copy(),
            level_var=kf.P[:, 0, 0].copy(),
            amplitude=amp,
            phase=phase,
            used_biomarker=used,
        )

    @property
    def rejected(self) -> np.ndarray:
        """(n,): biomarker measurements rejected by the gate so far."""
        return self.level_kf.rejected.copy()
