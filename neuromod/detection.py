"""Device-style seizure detection on the sensed LFP: line length, area and band power.

A responsive neurostimulator (e.g. the NeuroPace RNS System) decides "seizure onset" from a
few cheap features of the ECoG it records, each compared with a patient-specific threshold,
and fires when the decision holds for a few consecutive analysis windows. This module does
the same, causally and vectorised over patients (the loops are over features and periods,
never over samples or patients).

Per analysis window of ``N`` samples ``x_1..x_N`` at ``fs`` Hz, ending at a control-period
boundary:

    line_length  LL = fs / (N - 1) * sum_{i=2..N} |x_i - x_{i-1}|     (LFP units / s)
    area         A  = (1 / N) * sum_{i=1..N} |x_i|                      (LFP units)
    band_power   P  = (1 / N) * sum_{i=1..N} y_i^2                      (LFP units^2)

with ``y`` the output of a causal 4-pole Butterworth band-pass run continuously across
periods (a dropout's samples are fed to it as the last valid sample, held). Thresholds are set from a calibration recording alone (median + k robust standard
deviations of each feature per patient); ground truth is never read here except by the
scoring functions :func:`detection_quality` and :func:`quality_summary`. See
``docs/detection.md`` for the definitions and the sources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import signal

from neuromod.stats import mean_ci95

FEATURES = ("line_length", "area", "band_power")
"""The feature names, in the order :class:`DetectionStep.features` columns follow."""
FEATURE_UNITS = {"line_length": "LFP units / s", "area": "LFP units", "band_power": "LFP units^2"}
MAD_TO_SD = 1.4826
"""Median absolute deviation to standard deviation, for Gaussian data."""
MIN_CALIBRATION_WINDOWS = 20
"""Fewest valid (full, dropout-free) calibration windows per patient to set a threshold."""


@dataclass(frozen=True)
class DetectorConfig:
    """Detector settings (all times in seconds, frequencies in Hz)."""

    window_s: float = 0.256
    """Analysis window length, in [0.02, 4.0] s; must hold at least 2 samples."""
    features: tuple[str, ...] = FEATURES
    """Features used, a non-empty subset of :data:`FEATURES` (kept in that order)."""
    band_hz: tuple[float, float] = (8.0, 20.0)
    """Band-pass of the band-power feature: the Epileptor's ictal rhythm (docs/detection.md)."""
    threshold_k: float = 4.0
    """Threshold = calibration median + threshold_k * 1.4826 * MAD, per patient and feature."""
    rule: str = "any"
    """A window is positive when ``"any"`` or ``"all"`` selected features exceed their threshold."""
    consecutive: int = 2
    """Consecutive positive windows before a detection fires, an int in [1, 50]."""
    hop_s: float | None = None
    """Window advance (s), a whole number of control periods; None: one control period."""

    def __post_init__(self) -> None:
        w = self.window_s
        if not (isinstance(w, int | float) and math.isfinite(w) and 0.02 <= w <= 4.0):
            raise ValueError(f"window_s must be in [0.02, 4.0] s, got {w!r}")
        feats = tuple(self.features) if isinstance(self.features, list | tuple) else None
        if not feats or any(f not in FEATURES for f in feats) or len(set(feats)) != len(feats):
            raise ValueError(
                f"features must be a non-empty tuple of distinct names from {FEATURES}, "
                f"got {self.features!r}"
            )
        object.__setattr__(self, "features", tuple(f for f in FEATURES if f in feats))
        b = self.band_hz
        try:
            lo, hi = (float(v) for v in b)
            ok = math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"band_hz must be (lo, hi) with 0 < lo < hi (Hz), got {b!r}")
        object.__setattr__(self, "band_hz", (lo, hi))
        k = self.threshold_k
        if not (isinstance(k, int | float) and math.isfinite(k) and k > 0):
            raise ValueError(f"threshold_k must be finite and > 0, got {k!r}")
        if self.rule not in ("any", "all"):
            raise ValueError(f"rule must be 'any' or 'all', got {self.rule!r}")
        c = self.consecutive
        if not (isinstance(c, int) and not isinstance(c, bool) and 1 <= c <= 50):
            raise ValueError(f"consecutive must be an int in [1, 50], got {c!r}")
        h = self.hop_s
        if h is not None and not (isinstance(h, int | float) and math.isfinite(h) and 0 < h <= 4.0):
            raise ValueError(f"hop_s must be None or in (0, 4.0] s, got {h!r}")


@dataclass(frozen=True)
class DetectionStep:
    """The detector's output for one control period (``n`` patients, ``F`` features)."""

    features: np.ndarray
    """(n, F) features of the window ending at this period (units: :data:`FEATURE_UNITS`);
    NaN while the window is not yet full, when it holds a dropout, or when no window ends on
    this period (``hop_s`` longer than the period)."""
    above: np.ndarray
    """(n, F) bool: feature > its threshold (False where the feature is NaN)."""
    positive: np.ndarray
    """(n,) bool: the window is valid and satisfies the rule (``any`` / ``all`` of ``above``)."""
    detected: np.ndarray
    """(n,) bool: the last ``consecutive`` windows were all positive (held between windows)."""
    onset: np.ndarray
    """(n,) bool: first period of each detection run (``detected`` now, not the period before)."""
    valid: np.ndarray
    """(n,) bool: a window ended on this period, full and free of dropouts."""
    window_end: bool
    """Whether a window ended on this period (every period at the default ``hop_s``)."""


class SeizureDetector:
    """Streaming, causal seizure detector over a batch of patients.

    ``calibrate(lfp)`` sets per-patient thresholds from a calibration recording; ``step``
    consumes one control period of sensed LFP ``(n_patients, samples_per_period)`` (NaN rows
    for dropped periods) and returns a :class:`DetectionStep`.
    """

    def __init__(self, config: DetectorConfig, n_patients: int, rate_hz: float, dt_s: float):
        if not (isinstance(n_patients, int | np.integer) and n_patients >= 1):
            raise ValueError(f"n_patients must be an int >= 1, got {n_patients!r}")
        if not (math.isfinite(rate_hz) and rate_hz > 0 and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"rate_hz and dt_s must be > 0, got {rate_hz!r}, {dt_s!r}")
        spp = rate_hz * dt_s
        if abs(spp - round(spp)) > 1e-6 or round(spp) < 1:
            raise ValueError(f"dt_s * rate_hz must be a whole number of samples, got {spp}")
        self.config = config
        self.n_patients = int(n_patients)
        self.rate_hz = float(rate_hz)
        self.dt_s = float(dt_s)
        self.samples_per_period = int(round(spp))
        self.window_samples = int(round(config.window_s * rate_hz))
        if self.window_samples < 2:
            raise ValueError(
                f"window_s must hold at least 2 samples at {rate_hz} Hz, got {config.window_s}"
            )
        hop = config.hop_s if config.hop_s is not None else dt_s
        hp = hop / dt_s
        if abs(hp - round(hp)) > 1e-6 or round(hp) < 1:
            raise ValueError(f"hop_s must be a whole number of periods of {dt_s} s, got {hop}")
        self.hop_periods = int(round(hp))
        self.hop_samples = self.hop_periods * self.samples_per_period
        lo, hi = config.band_hz
        if hi >= rate_hz / 2:
            raise ValueError(f"band_hz must lie below Nyquist ({rate_hz / 2} Hz), got {(lo, hi)}")
        self.feature_names: tuple[str, ...] = config.features
        self.sos = signal.butter(2, (lo, hi), btype="bandpass", fs=rate_hz, output="sos")
        self._zi_unit = signal.sosfilt_zi(self.sos)  # (sections, 2): steady state for input 1
        self.thresholds: dict[str, np.ndarray] | None = None
        self.reset()

    # ---- streaming state -------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the streaming state (window, filter, counts); the thresholds are kept."""
        n, m = self.n_patients, self.window_samples
        self._raw = np.full((n, m), np.nan)  # the last m sensed samples (NaN: none / dropout)
        self._filt = np.zeros((n, m))  # their band-passed values
        self._zi: np.ndarray | None = None  # (sections, n, 2) filter state
        self._last = np.full(n, np.nan)  # last valid sample (held through dropouts)
        self._count = np.zeros(n, dtype=int)  # positive windows in a row
        self._detected = np.zeros(n, dtype=bool)
        self._periods = 0

    def _bandpass(
        self, x: np.ndarray, zi: np.ndarray | None, last: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Band-pass ``x`` (n, m) from state ``zi`` (sections, n, 2); returns (y, state, last).

        A NaN sample (dropout) is fed to the filter as the last valid sample before it
        (``last`` carries it across calls; sample-and-hold), so a dropout adds no step
        transient of the LFP's DC level. Until a patient's first valid sample its filter is
        held at the steady state of that sample (leading NaNs take its value), so a start
        adds no transient either; ``zi=None`` means no state yet.
        """
        n, m = x.shape
        ok = ~np.isnan(x)
        idx = np.maximum.accumulate(np.where(ok, np.arange(m), -1), axis=1)
        held = np.take_along_axis(x, np.maximum(idx, 0), axis=1)
        held = np.where(idx >= 0, held, last[:, None])  # before any valid sample here: last
        first = np.argmax(ok, axis=1)
        ahead = np.where(ok.any(axis=1), x[np.arange(n), first], 0.0)
        fresh = np.isnan(last)  # no valid sample yet: back-fill, restart at steady state
        held = np.where(np.isnan(held), ahead[:, None], held)
        zi = np.zeros((self.sos.shape[0], n, 2)) if zi is None else zi.copy()
        zi[:, fresh, :] = self._zi_unit[:, None, :] * held[fresh, 0][None, :, None]
        y, zf = signal.sosfilt(self.sos, held, axis=1, zi=zi)
        new_last = np.where(idx[:, -1] >= 0, held[:, -1], last)
        return y, zf, new_last

    def _window_features(self, raw: np.ndarray, filt: np.ndarray) -> np.ndarray:
        """Features (..., F) of windows ``raw`` / ``filt`` (..., N); NaN for any NaN sample."""
        fs, m = self.rate_hz, raw.shape[-1]
        out = []
        for name in self.feature_names:
            if name == "line_length":
                out.append(np.sum(np.abs(np.diff(raw, axis=-1)), axis=-1) * fs / (m - 1))
            elif name == "area":
                out.append(np.mean(np.abs(raw), axis=-1))
            else:
                out.append(np.mean(filt * filt, axis=-1))
        f = np.stack(out, axis=-1)
        bad = np.any(np.isnan(raw), axis=-1)
        f[bad] = np.nan
        return f

    def step(self, lfp_period: np.ndarray) -> DetectionStep:
        """Consume one control period ``(n_patients, samples_per_period)`` of sensed LFP."""
        if self.thresholds is None:
            raise RuntimeError("call calibrate() before step()")
        x = np.asarray(lfp_period, dtype=float)
        shape = (self.n_patients, self.samples_per_period)
        if x.shape != shape:
            raise ValueError(f"lfp_period must have shape {shape}, got {x.shape}")
        y, self._zi, self._last = self._bandpass(x, self._zi, self._last)
        m = self.window_samples
        self._raw = np.concatenate([self._raw, x], axis=1)[:, -m:]
        self._filt = np.concatenate([self._filt, y], axis=1)[:, -m:]
        self._periods += 1
        n, nf = self.n_patients, len(self.feature_names)
        window_end = self._periods % self.hop_periods == 0
        if not window_end:
            nan = np.full((n, nf), np.nan)
            no = np.zeros(n, dtype=bool)
            return DetectionStep(
                nan, np.zeros((n, nf), dtype=bool), no, self._detected.copy(), no, no, False
            )
        f = self._window_features(self._raw, self._filt)
        valid = ~np.isnan(f[:, 0])
        thr = np.stack([self.thresholds[k] for k in self.feature_names], axis=1)
        with np.errstate(invalid="ignore"):
            above = f > thr  # NaN compares False
        positive = valid & (above.all(axis=1) if self.config.rule == "all" else above.any(axis=1))
        self._count = np.where(positive, self._count + 1, 0)
        detected = self._count >= self.config.consecutive
        onset = detected & ~self._detected
        self._detected = detected
        return DetectionStep(f, above, positive, detected.copy(), onset, valid, True)

    # ---- calibration -----------------------------------------------------------------------
    def window_features(self, lfp: np.ndarray) -> np.ndarray:
        """Features ``(n_patients, n_windows, F)`` of a whole recording ``(n_patients, samples)``,
        from a fresh state: windows end every ``hop_s`` at the period boundaries, the first at
        the first boundary where the window is full (the windows ``step`` would see after a
        reset; NaN where a window holds a NaN sample). Does not touch the streaming state."""
        x = np.asarray(lfp, dtype=float)
        if x.ndim != 2 or x.shape[0] != self.n_patients:
            raise ValueError(f"lfp must have shape ({self.n_patients}, n_samples), got {x.shape}")
        m, hop = self.window_samples, self.hop_samples
        first = -(-m // hop) * hop  # first window end: a hop boundary with a full window
        if x.shape[1] < first:
            return np.full((self.n_patients, 0, len(self.feature_names)), np.nan)
        y, _, _ = self._bandpass(x, None, np.full(self.n_patients, np.nan))
        ends = np.arange(first, x.shape[1] + 1, hop)
        idx = ends[:, None] - m + np.arange(m)[None, :]  # (windows, m)
        return self._window_features(x[:, idx], y[:, idx])

    def calibrate(self, lfp: np.ndarray) -> dict[str, np.ndarray]:
        """Set per-patient thresholds from a calibration recording ``(n_patients, samples)``.

        Threshold = median + ``threshold_k`` * 1.4826 * MAD of each feature over the
        recording's valid windows (windows with a NaN sample are skipped). Depends on this
        recording alone; the streaming state is untouched. Raises ``ValueError`` when a
        patient has fewer than :data:`MIN_CALIBRATION_WINDOWS` valid windows.
        """
        f = self.window_features(lfp)  # (n, w, F)
        n_valid = np.sum(~np.isnan(f[:, :, 0]), axis=1) if f.shape[1] else np.zeros(len(f), int)
        short = np.flatnonzero(n_valid < MIN_CALIBRATION_WINDOWS)
        if short.size:
            raise ValueError(
                f"calibration needs >= {MIN_CALIBRATION_WINDOWS} valid windows per patient; "
                f"patients {short.tolist()} have {n_valid[short].tolist()}"
            )
        med = np.nanmedian(f, axis=1)  # (n, F)
        mad = np.nanmedian(np.abs(f - med[:, None, :]), axis=1)
        thr = med + self.config.threshold_k * MAD_TO_SD * mad
        self.thresholds = {k: thr[:, j].copy() for j, k in enumerate(self.feature_names)}
        return {k: v.copy() for k, v in self.thresholds.items()}


# ---- scoring against ground truth (never used by the detector) --------------------------------
def true_runs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and (exclusive) ends of the runs of True in a 1-D bool array (detections,
    seizures, stimulation on: every run-finder of neuromod uses this one)."""
    d = np.diff(np.r_[0, x.astype(np.int8), 0])
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


EARLY_S = 2.0
"""Seconds before a seizure's truth onset in which a detection counts as early, not false."""


def detection_quality(
    detected_onsets: np.ndarray,
    seizure: np.ndarray,
    dt_s: float,
    tolerance_s: float = 1.0,
    max_latency_s: float | None = None,
    early_s: float = EARLY_S,
) -> dict[str, np.ndarray]:
    """Event-level detection quality per patient against ground truth.

    ``detected_onsets`` and ``seizure`` are ``(n_patients, n_periods)`` bool (the detector's
    :attr:`DetectionStep.onset` flags and the true seizure periods, e.g. the Epileptor's
    ``truth.extra["seizure"]``). A seizure (a run of True in ``seizure``) starting at period
    ``a`` and ending before period ``b`` owns the periods ``[a, min(b + tol, next onset))``
    (``tol`` = ``tolerance_s`` in periods), further cut at ``a + max_latency_s`` when that is
    given; it is detected when a detection onset falls in the periods it owns. A seizure
    already in progress at the first period has no observed onset: its periods are excused
    (a detection there is not false) but it is not counted.

    Returns arrays of shape (n_patients,): ``n_seizures``, ``n_detected``, ``sensitivity``
    (n_detected / n_seizures; NaN with no seizure), ``n_early`` (detected seizures whose first
    owned detection came before the onset), ``latency_s`` (median over detected seizures of
    the first owned detection onset minus the seizure onset, negative if early; NaN if none),
    ``n_false`` (detection onsets in periods no seizure owns), ``interictal_h`` (hours of
    those periods) and ``false_per_hour`` (n_false / interictal_h; NaN if that is 0).
    """
    det = np.asarray(detected_onsets, dtype=bool)
    sz = np.asarray(seizure, dtype=bool)
    if det.shape != sz.shape or det.ndim != 2:
        raise ValueError(
            f"detected_onsets and seizure must have the same shape (n, periods), got "
            f"{det.shape} and {sz.shape}"
        )
    if not (
        dt_s > 0
        and tolerance_s >= 0
        and early_s >= 0
        and (max_latency_s is None or max_latency_s >= 0)
    ):
        raise ValueError(
            "need dt_s > 0, tolerance_s >= 0, early_s >= 0 and max_latency_s None or >= 0"
        )
    n, t = sz.shape
    tol = int(round(tolerance_s / dt_s))
    early = int(round(early_s / dt_s))
    cap = None if max_latency_s is None else int(round(max_latency_s / dt_s)) + 1
    keys = ("n_seizures", "n_detected", "n_early", "n_false")
    out: dict[str, np.ndarray] = {k: np.zeros(n, dtype=int) for k in keys}
    for k in ("sensitivity", "latency_s", "interictal_h", "false_per_hour"):
        out[k] = np.full(n, np.nan)
    for p in range(n):
        starts, ends = true_runs(sz[p])
        owned = np.zeros(t, dtype=bool)
        latencies = []
        prev_stop = 0
        for j, (a, b) in enumerate(zip(starts, ends, strict=True)):
            stop = min(b + tol, starts[j + 1] if j + 1 < len(starts) else t, t)
            if a == 0:  # onset not observed: excuse it, do not score it
                owned[a:stop] = True
                prev_stop = stop
                continue
            first = max(a - early, prev_stop)
            owned[first:stop] = True
            prev_stop = stop
            if cap is not None:
                stop = min(stop, a + cap)
            out["n_seizures"][p] += 1
            hits = np.flatnonzero(det[p, first:stop])
            if hits.size:
                out["n_detected"][p] += 1
                out["n_early"][p] += int(first + hits[0] < a)
                latencies.append((first + hits[0] - a) * dt_s)
        out["n_false"][p] = int(np.sum(det[p] & ~owned))
        hours = float(np.sum(~owned)) * dt_s / 3600.0
        out["interictal_h"][p] = hours
        if hours > 0:
            out["false_per_hour"][p] = out["n_false"][p] / hours
        if out["n_seizures"][p]:
            out["sensitivity"][p] = out["n_detected"][p] / out["n_seizures"][p]
        if latencies:
            out["latency_s"][p] = float(np.median(latencies))
    return out


def quality_summary(quality: dict[str, np.ndarray]) -> dict[str, Any]:
    """Cohort summary of :func:`detection_quality`: for ``sensitivity``, ``false_per_hour``
    and ``latency_s``, the mean across patients with its two-sided Student-t 95 % interval
    (:func:`neuromod.stats.mean_ci95`; patients where the metric is NaN are left out), and
    the cohort totals of ``n_seizures``, ``n_detected``, ``n_early`` and ``n_false``."""
    out: dict[str, Any] = {
        k: mean_ci95(quality[k]) for k in ("sensitivity", "false_per_hour", "latency_s")
    }
    for k in ("n_seizures", "n_detected", "n_early", "n_false"):
        out[k] = int(np.sum(quality[k]))
    return out
