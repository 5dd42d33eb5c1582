"""Identify a virtual patient of the linear model from a recording with stimulation.

``fit_recording`` reads a recording (iEEG-BIDS or NWB, :func:`neuromod.data.read_recording`),
computes the device's biomarker (log beta band power, ln(uV^2), per control period, causally
as :class:`patient_models.features.BandPower` does), and fits the parameters of
:class:`patient_models.linear.LinearModel` by a prediction-error method (docs/fit.md):

- the device's own lag is measured (:func:`feature_response`) and put in the model, so
  neither the AR(2) poles nor ``tau_stim_s`` absorb it;
- the noise part (AR(2) around the stimulation response, seen through that lag, plus white
  noise) by fitting the residual's autocovariance at lags >= 1 (white noise only adds to
  lag 0, so it does not bias the poles; lag 0 then gives its variance);
- ``tau_stim_s`` by a grid (then a golden-section refinement) on the prewhitened one-step
  prediction error, with ``mu`` and ``gain_per_ma`` by linear least squares for each;

iterated a few times. The held-out final segment gives the fit quality: one- and
multi-step prediction RMSE beside persistence. :func:`write_fit` writes the TOML a
scenario names with ``patients.fitted``; :func:`load_fitted` reads it back.
"""

from __future__ import annotations

import datetime as _dt
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from neuromod.tomlio import dumps_toml

SUPPORTED_MODELS = ("linear",)
BETA_SEARCH_HZ = (13.0, 30.0)
"""Where the beta peak is looked for (Welch PSD)."""
BAND_HALF_WIDTH_HZ = 2.5
"""Half width of the sensing band around the peak (the linear model's ``band_width_hz / 2``)."""
SMOOTHING_S = 0.1
"""The band power's low-pass time constant (``BandPower``'s default)."""
HORIZONS_S = (0.5, 2.0)
"""Multi-step prediction horizons of the fit quality."""
FIT_KIND = "neuromod-fit"
"""``[fit] kind`` of a fit file (what :func:`load_fitted` checks)."""
TO_UV = {"v": 1e6, "mv": 1e3, "uv": 1.0, "\u00b5v": 1.0, "\u03bcv": 1.0}


class FitError(ValueError):
    """A recording that cannot be fitted (one line: what is wrong and what is allowed)."""


@dataclass
class FitResult:
    """A fitted linear-model patient and how well it predicts the held-out segment."""

    model: str
    overrides: dict[str, float]
    """LinearModel parameter names -> fitted values (within their documented ranges)."""
    quality: dict[str, float]
    """``rmse_1step``, ``persistence_1step``, ``ratio_1step``, the same for each horizon
    (``..._0.5s``, ``..._2s``), on the held-out segment."""
    meta: dict[str, Any] = field(default_factory=dict)
    """Source, channels, band, dt, holdout, periods, notes."""
    biomarker: np.ndarray | None = None
    """The biomarker per period, ln(uV^2) (the whole recording)."""
    amplitude_ma: np.ndarray | None = None
    """The total amplitude per period, mA."""


# ---- the biomarker --------------------------------------------------------------------------
def beta_peak_hz(x: np.ndarray, sfreq: float) -> float:
    """The frequency of the largest Welch PSD peak in 13-30 Hz (parabolic refinement)."""
    nper = int(min(len(x), round(4.0 * sfreq)))
    f, p = signal.welch(x, fs=sfreq, nperseg=nper)
    inside = np.flatnonzero((f >= BETA_SEARCH_HZ[0]) & (f <= BETA_SEARCH_HZ[1]))
    if inside.size == 0:
        raise FitError(f"sampling rate {sfreq:g} Hz is too low to see 13-30 Hz")
    i = int(inside[np.argmax(p[inside])])
    peak = float(f[i])
    if 0 < i < len(p) - 1:
        la, lb, lc = np.log(p[i - 1 : i + 2] + 1e-300)
        den = la - 2 * lb + lc
        if den < 0:
            peak += 0.5 * (la - lc) / den * (f[1] - f[0])
    return float(np.clip(peak, *BETA_SEARCH_HZ))


def band_power_per_period(
    x_uv: np.ndarray, sfreq: float, band_hz: tuple[float, float], samples_per_period: int
) -> np.ndarray:
    """Log band power, ln(uV^2), at the last sample of each period: the same filters as
    ``BandPower`` (4th-order Butterworth band-pass, squared, first-order low-pass of
    ``SMOOTHING_S``), run causally over the whole signal with scipy (identical results)."""
    from patient_models.features import BandPower

    bp = BandPower(np.asarray([band_hz]), sfreq, smoothing_s=SMOOTHING_S)
    y = signal.sosfilt(bp.sos[0], x_uv)
    p = signal.lfilter([bp.alpha], [1.0, -(1.0 - bp.alpha)], y**2)
    n = len(x_uv) // samples_per_period
    last = p[samples_per_period - 1 : n * samples_per_period : samples_per_period]
    return np.log(np.maximum(last, 1e-300))


def feature_response(
    sfreq: float, band_hz: tuple[float, float], samples_per_period: int, n_periods: int = 50
) -> np.ndarray:
    """Impulse response, per period, of the log band power to the log power of a rhythm at
    the band's centre (linearised, unit sum): the lag the device's filters add. Measured
    like the linear model makes its LFP (log power ramped linearly across each period), as
    the difference of two runs with a small step, averaged over 8 phases (the 2f ripple
    cancels)."""
    spp, eps, k0 = samples_per_period, 1e-3, 20
    n = k0 + n_periods + 1
    f0 = 0.5 * (band_hz[0] + band_hz[1])
    logp = np.where(np.arange(n) >= k0, eps, 0.0)
    prev = np.concatenate([[0.0], logp[:-1]])
    frac = np.arange(1, spp + 1) / spp
    ramp = (prev[:, None] + frac * (logp - prev)[:, None]).ravel()
    t = np.arange(n * spp) / sfreq
    resp = np.zeros(n)
    for ph in np.linspace(0, np.pi, 8, endpoint=False):
        carrier = np.sqrt(2.0) * np.sin(2 * np.pi * f0 * t + ph)
        y1 = band_power_per_period(carrier * np.exp(ramp / 2), sfreq, band_hz, spp)
        y0 = band_power_per_period(carrier, sfreq, band_hz, spp)
        resp += (y1 - y0) / eps / 8
    h = np.diff(np.concatenate([[0.0], resp[k0:]]))
    return h / h.sum()


# ---- the model ------------------------------------------------------------------------------
def _lowpass(u: np.ndarray, alpha: float) -> np.ndarray:
    """``s_t = s_{t-1} + alpha (u_t - s_{t-1})`` started at steady state for ``u_0``."""
    b, a = [alpha], [1.0, -(1.0 - alpha)]
    return signal.lfilter(b, a, u, zi=signal.lfilter_zi(b, a) * u[0])[0]


def _ar_response(s: np.ndarray, a1: float, a2: float) -> np.ndarray:
    """``m_t = a1 m_{t-1} + a2 m_{t-2} + (1 - a1 - a2) s_t`` (unit DC gain), at steady state."""
    b, a = [1.0 - a1 - a2], [1.0, -a1, -a2]
    return signal.lfilter(b, a, s, zi=signal.lfilter_zi(b, a) * s[0])[0]


def _whiten(v: np.ndarray, a1: float, a2: float) -> np.ndarray:
    """``A(q) v = v_t - a1 v_{t-1} - a2 v_{t-2}`` (from t = 2)."""
    return v[2:] - a1 * v[1:-1] - a2 * v[:-2]


def _autocov(r: np.ndarray, max_lag: int) -> np.ndarray:
    r = r - r.mean()
    n = len(r)
    return np.array([r[: n - k] @ r[k:] / n for k in range(max_lag + 1)])


def _ar2_rho(p1: float, p2: float, lags: np.ndarray) -> np.ndarray:
    """Autocorrelation of an AR(2) with real poles ``p1 > p2`` at integer ``lags``."""
    if p1 - p2 < 1e-6:
        p2 = p1 - 1e-6
    k = np.abs(lags)
    num = p1 * (1 - p2 * p2) * p1**k - p2 * (1 - p1 * p1) * p2**k
    return num / ((p1 - p2) * (1 + p1 * p2))


def _fit_noise(
    r: np.ndarray, h: np.ndarray, dt: float, max_lag: int, start: tuple[float, float]
) -> tuple[float, float, float, float]:
    """AR(2) seen through the feature's lag ``h``, plus white noise, fitted to the
    autocovariance of ``r`` at lags 1..max_lag: ``(p1, p2, var_x, var_v)``."""
    from scipy.optimize import minimize

    g = _autocov(r, max_lag)
    L = len(h)
    rh = np.correlate(h, h, mode="full")  # R_h(m), m = -(L-1)..L-1
    m = np.arange(-(L - 1), L)
    ks = np.arange(0, max_lag + 1)

    def shape(lt: np.ndarray) -> np.ndarray:
        t1, t2 = np.exp(lt)
        p1, p2 = sorted((math.exp(-dt / t1), math.exp(-dt / t2)), reverse=True)
        rho = _ar2_rho(p1, p2, ks[:, None] - m[None, :])
        return rho @ rh

    def loss(lt: np.ndarray) -> float:
        s = shape(lt)[1:]
        var = max(float(s @ g[1:]) / float(s @ s), 0.0)
        e = g[1:] - var * s
        return float(e @ e)

    x0 = np.log(np.asarray(start))
    best = minimize(loss, x0, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-14})
    lt = np.clip(best.x, math.log(1e-3), math.log(50.0))
    s = shape(lt)
    var_x = max(float(s[1:] @ g[1:]) / float(s[1:] @ s[1:]), 0.0)
    var_v = float(g[0] - var_x * s[0])
    t1, t2 = sorted(np.exp(lt), reverse=True)
    return math.exp(-dt / t1), math.exp(-dt / t2), var_x, var_v


@dataclass
class _Arx:
    mu: float
    gain: float
    a1: float
    a2: float
    alpha: float
    h: np.ndarray

    def response(self, u: np.ndarray) -> np.ndarray:
        m = _ar_response(_lowpass(u, self.alpha), self.a1, self.a2)
        return signal.lfilter(self.h, [1.0], m, zi=np.cumsum(self.h[::-1])[::-1][1:] * m[0])[0]

    def deterministic(self, u: np.ndarray) -> np.ndarray:
        return self.mu - self.gain * self.response(u)


def _fit_stim(y: np.ndarray, u: np.ndarray, a1: float, a2: float, dt: float, h) -> _Arx:
    """Grid (then golden refinement) over tau_stim; mu, gain by prewhitened least squares."""
    yw = _whiten(y, a1, a2)
    one = np.full(len(yw), 1.0 - a1 - a2)

    def solve(tau: float) -> tuple[float, _Arx]:
        m = _Arx(0.0, -1.0, a1, a2, 1.0 - math.exp(-dt / tau), h)
        mw = _whiten(m.response(u), a1, a2)
        X = np.stack([one, -mw], axis=1)
        coef, *_ = np.linalg.lstsq(X, yw, rcond=None)
        e = yw - X @ coef
        m.mu, m.gain = float(coef[0]), float(coef[1])
        return float(e @ e), m

    grid = np.geomspace(0.01, 10.0, 31)
    sse = [solve(t)[0] for t in grid]
    i = int(np.argmin(sse))
    lo, hi = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, len(grid) - 1)])
    gr = (math.sqrt(5) - 1) / 2
    c, d = hi - gr * (hi - lo), lo + gr * (hi - lo)
    fc, fd = solve(math.exp(c))[0], solve(math.exp(d))[0]
    for _ in range(16):  # golden section in log tau
        if fc < fd:
            hi, d, fd = d, c, fc
            c = hi - gr * (hi - lo)
            fc = solve(math.exp(c))[0]
        else:
            lo, c, fc = c, d, fd
            d = lo + gr * (hi - lo)
            fd = solve(math.exp(d))[0]
    return solve(math.exp((lo + hi) / 2))[1]


def fit_biomarker(
    y: np.ndarray, u: np.ndarray, dt: float, h: np.ndarray | None = None, n_iter: int = 3
) -> tuple[_Arx, dict[str, float], list[str]]:
    """Fit the linear model to biomarker ``y`` (ln uV^2) under total amplitude ``u`` (mA),
    one value per period of ``dt`` s, seen through the feature's impulse response ``h``
    (:func:`feature_response`; None: no lag): ``(model, LinearModel overrides, notes)``."""
    from patient_models.linear import _PARAMS

    h = np.ones(1) if h is None else np.asarray(h, dtype=float)
    max_lag = max(6, int(round(1.5 / dt)))
    taus = (0.4, 0.12)  # the nominal time constants: a start only
    notes: list[str] = []
    for _ in range(n_iter):
        p1, p2 = (math.exp(-dt / t) for t in taus)
        m = _fit_stim(y, u, p1 + p2, -p1 * p2, dt, h)
        p1, p2, var_x, var_v = _fit_noise(y - m.deterministic(u), h, dt, max_lag, taus)
        taus = (-dt / math.log(p1), -dt / math.log(p2))
    m = _fit_stim(y, u, p1 + p2, -p1 * p2, dt, h)
    raw = {
        "mu": m.mu,
        "tau_slow_s": taus[0],
        "tau_fast_s": taus[1],
        "stationary_sd": math.sqrt(var_x),
        "gain_per_ma": m.gain,
        "tau_stim_s": -dt / math.log(1.0 - m.alpha),
        # sd of v at the default sensor.snr_db = 20 (r = (scale * 10^(-snr/20))^2)
        "meas_noise_scale": math.sqrt(max(var_v, 0.0)) * 10.0,
    }
    out = {}
    for k, v in raw.items():
        lo, hi = _PARAMS[k][2], _PARAMS[k][3]
        c = float(np.clip(v, lo, hi))
        if c != v:
            notes.append(f"{k} = {v:.4g} clipped to the model's range [{lo:g}, {hi:g}]")
        out[k] = c
    return m, out, notes


def prediction_quality(
    m: _Arx, y: np.ndarray, u: np.ndarray, start: int, dt: float
) -> dict[str, float]:
    """RMSE of h-step predictions of ``y[k + h]`` from data up to ``k`` (open loop, under the
    recorded ``u``) for ``k >= start``, beside persistence (``y[k]``), for h = 1 and the
    :data:`HORIZONS_S`."""
    det = m.deterministic(u)
    r = y - det
    # the noise predictor: least-squares AR(2) of the residual on the fitting segment (the
    # residual is the AR(2) seen through the feature's lag, so m.a1, m.a2 predict it worse)
    tr = r[:start]
    X = np.stack([tr[1:-1], tr[:-2]], axis=1)
    b1, b2 = np.linalg.lstsq(X, tr[2:], rcond=None)[0]
    out: dict[str, float] = {}
    for name, h in [("1step", 1)] + [(f"{t:g}s", max(1, round(t / dt))) for t in HORIZONS_S]:
        k = np.arange(max(start, 1), len(y) - h)
        if k.size == 0:
            raise FitError(f"the held-out segment is shorter than the {name} horizon")
        cur, prev = r[k].copy(), r[k - 1].copy()
        for _ in range(h):
            cur, prev = b1 * cur + b2 * prev, cur
        pred = det[k + h] + cur
        rmse = float(np.sqrt(np.mean((y[k + h] - pred) ** 2)))
        pers = float(np.sqrt(np.mean((y[k + h] - y[k]) ** 2)))
        out[f"rmse_{name}"] = rmse
        out[f"persistence_{name}"] = pers
        out[f"ratio_{name}"] = rmse / pers if pers > 0 else float("nan")
    return out


# ---- the recording --------------------------------------------------------------------------
def fit_recording(
    path: Any,
    *,
    model: str = "linear",
    lfp_channel: str | None = None,
    stim_channel: str | Sequence[str] | None = None,
    dt: float = 0.02,
    holdout: float = 0.25,
) -> FitResult:
    """Fit a ``model`` patient (only ``"linear"``) to the recording at ``path``: the first
    ``1 - holdout`` of it fits, the rest measures the fit. Raises :class:`FitError` or
    :class:`neuromod.data.RecordingError` (both ValueError, one line)."""
    if model not in SUPPORTED_MODELS:
        raise FitError(f"--model: {model!r}: only linear is supported for now")
    if not (0.0 < holdout < 1.0):
        raise FitError(f"--holdout: {holdout:g} is not allowed (allowed: between 0 and 1)")
    if not (dt > 0 and math.isfinite(dt)):
        raise FitError(f"--dt: {dt:g} is not allowed (allowed: a positive number of seconds)")
    from neuromod.data import read_recording

    rec = read_recording(
        path,
        lfp_channels=[lfp_channel] if lfp_channel else None,
        stim_channel=stim_channel,
        require_stim=True,
    )
    ch = 0
    unit = rec.lfp_units[ch]
    if unit.lower() not in TO_UV:
        raise FitError(
            f"{rec.source}: LFP channel {rec.ch_names[ch]!r} is in {unit}, not a voltage "
            "(allowed: V, mV, uV)"
        )
    spp_f = dt * rec.sfreq
    spp = int(round(spp_f))
    if spp < 1 or abs(spp_f - spp) > 1e-6:
        raise FitError(
            f"--dt: {dt:g} s is not a whole number of samples at {rec.sfreq:g} Hz "
            f"(allowed: a multiple of {1 / rec.sfreq:g} s)"
        )
    x_uv = rec.lfp[ch] * TO_UV[unit.lower()]
    n = len(x_uv) // spp
    amp = np.sum(rec.stimulation_ma(), axis=0)
    if np.any(~np.isfinite(amp)):
        bad = int(np.sum(~np.isfinite(amp)))
        raise FitError(
            f"{rec.source}: the stimulation amplitude is unknown at {bad} samples (before the "
            "channel's first sample, or events without amplitude_ma)"
        )
    if not np.all(np.isfinite(x_uv)):
        raise FitError(f"{rec.source}: the LFP channel {rec.ch_names[ch]!r} has NaN samples")
    u = amp[: n * spp].reshape(n, spp).mean(axis=1)
    n_train = int(round(n * (1.0 - holdout)))
    need_train, need_test = int(math.ceil(30.0 / dt)), int(math.ceil(2 * max(HORIZONS_S) / dt))
    if n_train < need_train or n - n_train < need_test:
        raise FitError(
            f"{rec.source}: {rec.duration_s:g} s is too short for a {holdout:g} holdout "
            f"(allowed: at least 30 s to fit and {2 * max(HORIZONS_S):g} s held out)"
        )
    if np.ptp(u[:n_train]) <= 0:
        raise FitError(
            f"{rec.source}: the amplitude is constant ({u[0]:g} mA) in the fitting segment: "
            "the stimulation effect cannot be identified (allowed: a recording whose "
            "amplitude changes)"
        )
    peak = beta_peak_hz(x_uv[: n_train * spp], rec.sfreq)
    band = (peak - BAND_HALF_WIDTH_HZ, peak + BAND_HALF_WIDTH_HZ)
    y = band_power_per_period(x_uv, rec.sfreq, band, spp)
    settle = min(int(math.ceil(1.0 / dt)), n_train // 10)  # the filters rising from zero
    h = feature_response(rec.sfreq, band, spp)
    m, overrides, notes = fit_biomarker(y[settle:n_train], u[settle:n_train], dt, h)
    overrides["beta_hz"] = float(np.clip(peak, 13.0, 30.0))
    quality = prediction_quality(m, y[settle:], u[settle:], n_train - settle, dt)
    from neuromod import __version__

    meta = {
        "kind": FIT_KIND,
        "model": model,
        "source": str(rec.source),
        "format": rec.format,
        "lfp_channel": rec.ch_names[ch],
        "stim_channels": list(rec.stim_names) or ["events"],
        "sfreq_hz": rec.sfreq,
        "duration_s": rec.duration_s,
        "dt_s": dt,
        "holdout": holdout,
        "n_periods_fit": n_train - settle,
        "n_periods_holdout": n - n_train,
        "band_hz": [float(band[0]), float(band[1])],
        "biomarker": "ln band power, uV^2 (BandPower, smoothing 0.1 s), last sample of each period",
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "neuromod_version": __version__,
        "method": "prediction error with the feature lag modelled: AR(2) from autocovariances, "
        "grid tau_stim, least squares mu and gain (docs/fit.md)",
        "notes": notes,
    }
    return FitResult(model, overrides, quality, meta, biomarker=y, amplitude_ma=u)


# ---- the fit file ---------------------------------------------------------------------------
def fit_toml(result: FitResult) -> str:
    """The fit file: ``[patients]`` (model, overrides) a scenario can name, and ``[fit]``."""
    q = result.quality
    lines = [
        f"# A virtual patient of the {result.model} model, fitted by `neuromod fit`.",
        f"# Source: {result.meta.get('source')}",
        '# Name it in a scenario: [patients] fitted = "<this file>" (docs/fit.md).',
        "# Held-out prediction RMSE of the biomarker (ln uV^2), model vs persistence:",
    ]
    for name in ["1step"] + [f"{t:g}s" for t in HORIZONS_S]:
        lines.append(
            f"#   {name:>6}: {q[f'rmse_{name}']:.4f} vs {q[f'persistence_{name}']:.4f} "
            f"(ratio {q[f'ratio_{name}']:.3f})"
        )
    body = dumps_toml(
        {
            "patients": {"model": result.model, "overrides": dict(result.overrides)},
            "fit": {**result.meta, "quality": dict(result.quality)},
        }
    )
    return "\n".join(lines) + "\n\n" + body


def write_fit(result: FitResult, out: str | Path) -> Path:
    p = Path(out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(fit_toml(result), encoding="utf-8")
    return p


def load_fitted(path: str | Path) -> tuple[str, dict[str, float]]:
    """``(model, overrides)`` of a fit file; ValueError (one line) if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file (allowed: a fit file `neuromod fit` writes)")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{p}: not a fit file ({type(e).__name__})") from None
    pat, fit = data.get("patients"), data.get("fit")
    if (
        not isinstance(pat, dict)
        or not isinstance(fit, dict)
        or fit.get("kind") != FIT_KIND
        or not isinstance(pat.get("model"), str)
        or not isinstance(pat.get("overrides"), dict)
    ):
        raise ValueError(
            f"{p}: not a fit file (allowed: [patients] model, overrides and "
            f"[fit] kind = {FIT_KIND!r}, as `neuromod fit` writes)"
        )
    over = pat["overrides"]
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in over.values()):
        raise ValueError(f"{p}: not a fit file (patients.overrides must be numbers)")
    return pat["model"], {str(k): float(v) for k, v in over.items()}
