"""Spatial Kuramoto model of DBS-Gym (Kuzmina et al. 2025, ``env0``), batched over patients.

N = 512 phase oscillators sit on an 8 x 8 x 8 grid (spacing 0.1 distance units). Oscillator
``i`` at position ``x_i`` obeys (Kuramoto 1975, with the spatial kernel of DBS-Gym)::

    d theta_i / dt = omega_i + (K / N) sum_j cos(|x_i - x_j|) sin(theta_j - theta_i) + p_i(t)

with time in DBS-Gym units (100 units = 1 s). Natural frequencies ``omega`` are a broadband
population (DBS-Gym's polynomial density on 0-30 "Hz", peaks near 2.5 and 20 Hz) with a
beta locus (the 27 oscillators within 1/0.55 grid units of the grid centre, uniform in
16-18 "Hz"); "Hz" are turned into radians per time unit with DBS-Gym's factor 0.065.

Stimulation is a square pulse train: each 0.9-unit cycle (9 ms, 111 Hz) the electrode
drives ``p_i = gain * I * g_i`` for 0.15 units and nothing for 0.75 units, where ``I`` is
the amplitude in mA, ``gain = 5/3`` per mA (so 3 mA is DBS-Gym's full action, amplitude 5)
and ``g_i = max(0, 1 - 0.1 |grid_i - electrode|)`` the conductance that falls with distance
from the contact. The pulse clock runs on across control periods.

The LFP is DBS-Gym's "naive" recording: the mean field ``mean_i cos(theta_i)`` (env0 does
not distance-weight it; ``recording_weighting = 1`` records through the conductance of a
contact at ``rec_x, rec_y, rec_z`` instead). The biomarker is the low-beta (12.5-21 Hz)
power of the LFP from the causal device-style :class:`~patient_models.features.BandPower`;
:func:`fft_band_power` is DBS-Gym's offline FFT measure for comparisons.

Numerics: fixed-step classical RK4 whose substeps never straddle a pulse edge (at most
``substep_units`` long); LFP samples between substeps by cubic Hermite interpolation of the
phases. The coupling uses ``sin(theta_j - theta_i) = sin theta_j cos theta_i - cos theta_j
sin theta_i``, i.e. ``(K/N) [cos theta * (W sin theta) - sin theta * (W cos theta)]``, and
``W = cos(d)`` is applied through its eigen-decomposition truncated at eigenvalues below
1e-13 of the largest (rank 52, entrywise error < 2e-12): O(52) work per oscillator.

Sources: Kuzmina, Kriukov, Lebedev, Dylov (2025) DBS-Gym, ``environment/env.py``,
``environment/utils.py``, ``environment/env_configs/env0.py``; Kuramoto (1975).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np

import patient_models
from patient_models.base import PatientModel, apply_overrides
from patient_models.features import BandPower

N_SIDE = 8
N_OSC = N_SIDE**3
GRID_SPACING = 0.1
"""Distance between neighbouring oscillators (DBS-Gym ``coord_modif``)."""
UNITS_PER_S = 100.0
"""DBS-Gym time units per second."""
HZ_TO_RAD_PER_UNIT = 0.065
"""DBS-Gym's conversion of its frequencies to radians per time unit (2 pi / 100 = 0.0628)."""
LOCUS_CENTRE = (4.0, 4.0, 4.0)
LOCUS_SCALE = 0.55
"""Locus membership: 0.55 * grid distance to the centre <= 1 (DBS-Gym ``locus_size``)."""
BETA_BAND_HZ = (12.5, 21.0)
"""DBS-Gym's low-beta band (``calculate_bbpow``)."""
FULL_AMPLITUDE_MA = 3.0
"""Our amplitude that maps to DBS-Gym's full action (+1 -> pulse amplitude 5)."""
DBSGYM_FULL_AMPLITUDE = 5.0

# Knots (frequency "Hz", relative density) of DBS-Gym's broadband frequency density: a
# degree-10 least-squares polynomial through them, clipped at 0, sampled on 0-30 Hz.
_W0_KNOTS = (
    (0.0, 6.0),
    (1.8, 7.7),
    (2.5, 6.0),
    (3.3, 7.7),
    (4.5, 4.0),
    (5.5, 3.5),
    (8.0, 4.0),
    (12.5, 5.0),
    (18.0, 5.7),
    (20.0, 10.0),
    (22.0, 5.7),
    (25.0, 4.9),
    (30.0, 2.3),
    (35.0, 1.2),
    (40.0, 0.8),
    (45.0, 0.75),
    (50.0, 0.7),
    (55.0, 0.7),
    (60.0, 0.68),
)


def grid_positions() -> np.ndarray:
    """(N, 3) integer grid coordinates (x, y, z) of the oscillators, in DBS-Gym's order.

    DBS-Gym's oscillator ``i`` sits at ``x = (i // 8) % 8, y = i % 8, z = i // 64``, so its
    flat index of a contact ``[a, b, c]`` is ``64 a + 8 b + c`` -> position ``(b, c, a)``.
    """
    i = np.arange(N_OSC)
    return np.stack([(i // N_SIDE) % N_SIDE, i % N_SIDE, i // N_SIDE**2], axis=1).astype(float)


@lru_cache(maxsize=1)
def _coupling_factors() -> tuple[np.ndarray, np.ndarray]:
    """``W = cos(d_ij)`` as ``(U * lam, U.T)`` with negligible eigenvalues dropped."""
    pos = grid_positions() * GRID_SPACING
    d = np.sqrt(np.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=-1))
    lam, u = np.linalg.eigh(np.cos(d))
    keep = np.abs(lam) > 1e-13 * np.max(np.abs(lam))
    return np.ascontiguousarray(u[:, keep] * lam[keep]), np.ascontiguousarray(u[:, keep].T)


def coupling_matrix() -> np.ndarray:
    """The dense kernel ``W_ij = cos(|x_i - x_j|)`` (for checks; the model uses its factors)."""
    pos = grid_positions() * GRID_SPACING
    return np.cos(np.sqrt(np.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=-1)))


@lru_cache(maxsize=1)
def _broadband_inverse_cdf() -> tuple[np.ndarray, np.ndarray]:
    knots = np.asarray(_W0_KNOTS)
    coef = np.polyfit(knots[:, 0], knots[:, 1], 10)
    f = np.linspace(0.0, 30.0, 1000)
    cdf = np.cumsum(np.maximum(np.polyval(coef, f), 0.0))
    return cdf / cdf[-1], f


def natural_frequencies(seed: int, locus_hz: float, locus_half_width_hz: float = 1.0) -> np.ndarray:
    """One realization of DBS-Gym's natural frequencies, in radians per time unit, (N,).

    Broadband population by inverse-CDF sampling of the polynomial density; the beta locus
    replaced by ``uniform(locus_hz - w, locus_hz + w)``; non-positive values (only the
    ``f = 0`` edge) replaced by the mean plus ``|N(0, 0.05)|`` as DBS-Gym does.
    """
    rng = np.random.default_rng(int(seed))
    cdf, f = _broadband_inverse_cdf()
    hz = np.interp(rng.random(N_OSC), cdf, f)
    locus = locus_mask()
    hz = np.where(locus, locus_hz + locus_half_width_hz * (2.0 * rng.random(N_OSC) - 1.0), hz)
    w = hz * HZ_TO_RAD_PER_UNIT
    bad = w <= 0
    w[bad] = np.mean(w) + np.abs(0.05 * rng.standard_normal(int(bad.sum())))
    return w


def locus_mask() -> np.ndarray:
    """(N,) bool: the beta-locus oscillators (27, a 3x3x3 block round the grid centre)."""
    d = np.linalg.norm(grid_positions() - np.asarray(LOCUS_CENTRE), axis=1)
    return LOCUS_SCALE * d <= 1.0


def conductance(contact: np.ndarray, modifier: np.ndarray | float = GRID_SPACING) -> np.ndarray:
    """(n, N) conductance ``max(0, 1 - modifier * |grid - contact|)`` of contacts (n, 3)."""
    contact = np.atleast_2d(np.asarray(contact, dtype=float))
    d = np.linalg.norm(grid_positions()[None, :, :] - contact[:, None, :], axis=-1)
    mod = np.asarray(modifier, dtype=float).reshape(-1, 1)
    return np.maximum(1.0 - mod * d, 0.0)


def fft_band_power(
    lfp: np.ndarray, rate_hz: float, band: tuple[float, float] = BETA_BAND_HZ
) -> np.ndarray:
    """DBS-Gym's beta measure of a recorded window: sum of the one-sided FFT power in ``band``.

    ``lfp`` is ``(..., samples)``; returns ``(...)``. DBS-Gym computes
    ``sum |rfft(x)/n|^2 * 2`` over ``lo < f < hi`` (its evaluation also band-passes and
    smooths the spectrum first; ratios to DBS-off are what it reports).
    """
    x = np.asarray(lfp, dtype=float)
    n = x.shape[-1]
    p = np.abs(np.fft.rfft(x, axis=-1) / n) ** 2 * 2.0
    fr = np.fft.rfftfreq(n, 1.0 / rate_hz)
    sel = (fr > band[0]) & (fr < band[1])
    return np.sum(p[..., sel], axis=-1)


DBSGYM_BANDPASS_HZ = (12.0, 30.0)
"""The band-pass DBS-Gym's evaluation applies before its spectrum (Kuzmina et al. 2025)."""
DBSGYM_SMOOTHING_HZ = 1.0
"""Width of the moving average over the power spectrum (our choice where DBS-Gym smooths)."""


def dbsgym_beta_power(lfp: np.ndarray, rate_hz: float) -> np.ndarray:
    """DBS-Gym's evaluation measure of beta over a recorded window, ``(..., samples)`` -> ``(...)``.

    As its evaluation describes it: band-pass 12-30 Hz (here a 4th-order Butterworth run
    forward and backward, zero phase: an offline measure), the one-sided FFT power spectrum
    smoothed over ``DBSGYM_SMOOTHING_HZ``, summed over the low-beta band 12.5-21 Hz. Only
    ratios (stimulated / off, same patient) are meaningful.
    """
    from scipy import signal

    x = np.asarray(lfp, dtype=float)
    x = x - x.mean(axis=-1, keepdims=True)
    sos = signal.butter(4, DBSGYM_BANDPASS_HZ, btype="bandpass", fs=rate_hz, output="sos")
    y = signal.sosfiltfilt(sos, x, axis=-1)
    n = y.shape[-1]
    p = np.abs(np.fft.rfft(y, axis=-1) / n) ** 2 * 2.0
    fr = np.fft.rfftfreq(n, 1.0 / rate_hz)
    width = max(1, int(round(DBSGYM_SMOOTHING_HZ / (fr[1] - fr[0]))))
    if width > 1:
        kernel = np.ones(width) / width
        p = np.apply_along_axis(lambda v: np.convolve(v, kernel, mode="same"), -1, p)
    sel = (fr >= BETA_BAND_HZ[0]) & (fr <= BETA_BAND_HZ[1])
    return np.sum(p[..., sel], axis=-1)


@patient_models.register
class SpatialKuramoto(PatientModel):
    """DBS-Gym env0: 512 spatial Kuramoto oscillators with a beta locus, pulsed stimulation.

    One control period (default 9 ms) is one DBS-Gym step: a 0.15-unit pulse then a
    0.75-unit pause. Any ``dt_s`` works: the pulse train keeps its own 0.9-unit clock and a
    period covers whatever part of it falls inside.
    """

    name: ClassVar[str] = "kuramoto"
    biomarker_names: ClassVar[tuple[str, ...]] = ("beta_power",)
    biomarker_unit: ClassVar[str] = "mean-field^2"
    description: ClassVar[str] = (
        "DBS-Gym env0 spatial Kuramoto model (512 oscillators, beta locus, pulsed DBS)"
    )
    default_dt_s: ClassVar[float] = 0.009
    default_lfp_rate_hz: ClassVar[float] = 1000.0
    reference_amplitude_ma: ClassVar[float] = 3.0

    pulse_units: ClassVar[float] = 0.15
    """Pulse width per cycle (DBS-Gym ``electrode_width``), time units."""
    pause_units: ClassVar[float] = 0.75
    """Pause after each pulse (DBS-Gym ``electrode_pause``), time units."""
    nominal_omega_seed: ClassVar[int] = 2
    """The frequency realization of the nominal patient (see docs: chosen as a typical one)."""

    def __init__(
        self,
        *args: Any,
        substep_units: float = 0.75,
        burn_in_s: float = 3.0,
        pulse_units: float | None = None,
        pause_units: float | None = None,
        **kwargs: Any,
    ) -> None:
        if not (substep_units > 0 and math.isfinite(substep_units)):
            raise ValueError(f"substep_units must be positive, got {substep_units}")
        # The pulse train: DBS-Gym's configured 0.15 + 0.75 units unless given. As DBS-Gym
        # runs, its time grids make about three steps in four 0.10 on of 0.80 and the rest
        # 0.15 of 0.85 (docs/patient_models.md): 0.1125 + 0.70 is that mix's mean.
        for name, v in (("pulse_units", pulse_units), ("pause_units", pause_units)):
            if v is not None:
                if not (math.isfinite(v) and v > 0):
                    raise ValueError(f"{name} must be positive and finite, got {v}")
                setattr(self, name, float(v))
        if not (burn_in_s >= 0 and math.isfinite(burn_in_s)):
            raise ValueError(f"burn_in_s must be >= 0, got {burn_in_s}")
        self.substep_units = float(substep_units)
        self.burn_in_s = float(burn_in_s)
        super().__init__(*args, **kwargs)
        if self.n_channels != 1:
            raise ValueError("the kuramoto model has one stimulating contact (n_channels=1)")
        self._build()
        self._plans: dict[float, dict[str, Any]] = {}
        self._theta = np.zeros((self.n_patients, N_OSC))
        self._cyc = 0.0
        self._cache: tuple[np.ndarray, np.ndarray] | None = None
        self._sym_feature = self._make_feature()
        self.beta_ref = np.ones(self.n_patients)

    # ---- parameters ----------------------------------------------------------------------
    def _draw_params(
        self, rngs: list[np.random.Generator], variability: bool, overrides: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        n = len(rngs)
        nominal = {
            "K": 0.52,
            "locus_hz": 17.0,
            "locus_half_width_hz": 1.0,
            "electrode_x": 3.0,
            "electrode_y": 4.0,
            "electrode_z": 4.0,
            "conduct_modifier": GRID_SPACING,
            "gain_per_ma": DBSGYM_FULL_AMPLITUDE / FULL_AMPLITUDE_MA,
            "recording_weighting": 0.0,
            "rec_x": 1.0,
            "rec_y": 1.0,
            "rec_z": 1.0,
            "omega_seed": float(self.nominal_omega_seed),
            "omega_per_seed": 0.0,
            "side_effect_threshold_ma": 2.2,
        }
        p = {k: np.full(n, v, dtype=float) for k, v in nominal.items()}
        # DBS-Gym draws a new natural-frequency realization for every seed it runs; with
        # omega_per_seed = 1 a nominal patient does too (from (seed, patient) alone, leaving
        # the noise streams as they are), so a cohort of nominal patients is a set of DBS-Gym
        # seeds rather than copies of one realization.
        drawn = np.array(
            [
                np.random.default_rng([self.seed, int(k), 11]).integers(0, 2**31 - 1)
                for k in self.patient_ids
            ],
            dtype=float,
        )
        if variability:
            # One fixed order of draws per patient: K, locus, electrode (3), threshold, seed.
            z = np.array([g.standard_normal(6) for g in rngs])
            seeds = np.array([g.integers(0, 2**31 - 1) for g in rngs], dtype=float)
            p["K"] = np.clip(0.52 * (1.0 + 0.10 * z[:, 0]), 0.1, None)
            p["locus_hz"] = np.clip(17.0 + 1.0 * z[:, 1], 14.0, 20.0)
            for j, ax in enumerate("xyz"):
                p[f"electrode_{ax}"] = np.clip(p[f"electrode_{ax}"] + 0.5 * z[:, 2 + j], 0.0, 7.0)
            p["side_effect_threshold_ma"] = np.clip(2.2 + 0.3 * z[:, 5], 1.2, 3.5)
            p["omega_seed"] = seeds
        p = apply_overrides(p, overrides, n)
        if "omega_seed" not in overrides:
            p["omega_seed"] = np.where(p["omega_per_seed"] > 0, drawn, p["omega_seed"])
        return p

    def _build(self) -> None:
        """Per-patient arrays derived from the parameters."""
        p = self.params
        self.omega = np.stack(
            [
                natural_frequencies(int(s), float(c), float(w))
                for s, c, w in zip(
                    p["omega_seed"], p["locus_hz"], p["locus_half_width_hz"], strict=True
                )
            ]
        )
        elec = np.stack([p["electrode_x"], p["electrode_y"], p["electrode_z"]], axis=1)
        self.stim_conductance = conductance(elec, p["conduct_modifier"])
        rec = np.stack([p["rec_x"], p["rec_y"], p["rec_z"]], axis=1)
        b = p["recording_weighting"][:, None]
        w = (1.0 - b) + b * conductance(rec, p["conduct_modifier"])
        self.lfp_weights = w / np.sum(w, axis=1, keepdims=True)
        self.locus = locus_mask()
        self._k_over_n = (p["K"] / N_OSC)[:, None]
        self._drive_per_ma = p["gain_per_ma"][:, None] * self.stim_conductance
        self._ul, self._ut = _coupling_factors()

    def band_hz(self) -> np.ndarray:
        return np.tile(np.asarray(BETA_BAND_HZ, dtype=float), (self.n_patients, 1))

    def offline_beta(self, lfp: np.ndarray) -> np.ndarray:
        """(n,): DBS-Gym's evaluation beta of an episode's clean LFP ``(n, samples)``."""
        return dbsgym_beta_power(lfp, self.lfp_rate_hz)

    def _make_feature(self) -> BandPower:
        return BandPower(self.band_hz(), self.lfp_rate_hz)

    # ---- dynamics ------------------------------------------------------------------------
    def _coupling(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(K/N) [cos theta (W sin theta) - sin theta (W cos theta)]`` for (n, N) phases.

        Returns the coupling and the ``(n, 2, N)`` stack of ``sin theta, cos theta``. The
        product is a stacked matmul, one ``(2, N) @ (N, r)`` per patient, so a patient's
        numbers do not depend on the batch it is in.
        """
        sc = np.empty((theta.shape[0], 2, theta.shape[1]))
        np.sin(theta, out=sc[:, 0])
        np.cos(theta, out=sc[:, 1])
        w = (sc @ self._ul) @ self._ut
        return self._k_over_n * (sc[:, 1] * w[:, 0] - sc[:, 0] * w[:, 1]), sc

    def _plan(self, cyc: float) -> dict[str, Any]:
        """Substeps and sample interpolation of one period starting at pulse-clock ``cyc``."""
        key = round(cyc, 9)
        if key in self._plans:
            return self._plans[key]
        cycle = self.pulse_units + self.pause_units
        length = self.dt_s * UNITS_PER_S
        edges = [0.0, length]
        k0 = math.floor((cyc - 1e-9) / cycle)
        k = k0
        while True:  # pulse on/off edges inside (0, length)
            for e in (k * cycle - cyc, k * cycle + self.pulse_units - cyc):
                if 1e-9 < e < length - 1e-9:
                    edges.append(e)
            if k * cycle - cyc > length:
                break
            k += 1
        edges = sorted(set(edges))
        h_list, on_list, t_end = [], [], []
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            mid = (cyc + 0.5 * (a + b)) % cycle
            m = max(1, math.ceil((b - a) / self.substep_units - 1e-9))
            for j in range(m):
                h_list.append((b - a) / m)
                on_list.append(mid < self.pulse_units)
                t_end.append(a + (b - a) * (j + 1) / m)
        t_end_arr = np.array(t_end)
        t_end_arr[-1] = length
        t_start = np.concatenate([[0.0], t_end_arr[:-1]])
        ts = (np.arange(self.samples_per_period) + 1) / self.lfp_rate_hz * UNITS_PER_S
        ts[-1] = length
        sub = np.searchsorted(t_end_arr, ts - 1e-9)  # substep whose (start, end] holds t
        sub = np.minimum(sub, len(t_end_arr) - 1)
        h = np.array(h_list)
        s = (ts - t_start[sub]) / h[sub]
        s = np.where(np.abs(s - 1.0) < 1e-9, 1.0, s)
        plan = {
            "h": [float(x) for x in h],
            "on": on_list,
            "samples": [(np.flatnonzero(sub == j), s[sub == j]) for j in range(len(h))],
            "next_cyc": round((cyc + length) % cycle, 9) % cycle,
        }
        self._plans[key] = plan
        return plan

    def _integrate_period(
        self, theta: np.ndarray, amp_ma: np.ndarray, cyc: float, cache: tuple | None
    ) -> tuple[np.ndarray, np.ndarray, tuple, float]:
        """Advance one period from pulse-clock ``cyc``.

        Returns the phases at its end (wrapped to [0, 2 pi)), the LFP ``(n, samples)``, the
        coupling and sin/cos at the end (reused as the next period's first stage) and the
        pulse clock at the end.
        """
        plan = self._plan(cyc)
        drive = self._drive_per_ma * amp_ma[:, :1]
        omega = self.omega
        cpl, sc = self._coupling(theta) if cache is None else cache
        w = self.lfp_weights
        lfp = np.empty((theta.shape[0], self.samples_per_period))
        for j, h in enumerate(plan["h"]):
            base = omega + drive if plan["on"][j] else omega
            k1 = base + cpl
            k2 = base + self._coupling(theta + (0.5 * h) * k1)[0]
            k3 = base + self._coupling(theta + (0.5 * h) * k2)[0]
            k4 = base + self._coupling(theta + h * k3)[0]
            new = theta + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
            cpl, sc = self._coupling(new)
            samples, s = plan["samples"][j]
            if len(samples):
                # Cubic Hermite in the phases: theta(s) = theta_a + h (s c1 + s^2 c2 + s^3 c3).
                kb = base + cpl
                dd = (new - theta) / h
                c2 = 3.0 * dd - 2.0 * k1 - kb
                c3 = k1 + kb - 2.0 * dd
                for i, si in zip(samples, s, strict=True):
                    if si == 1.0:
                        lfp[:, i] = np.sum(sc[:, 1] * w, axis=1)
                    else:
                        th = theta + h * (si * k1 + si * si * c2 + si**3 * c3)
                        lfp[:, i] = np.sum(np.cos(th) * w, axis=1)
            theta = new
        theta = np.mod(theta, 2.0 * np.pi)
        return theta, lfp, (cpl, sc), plan["next_cyc"]

    # ---- protocol hooks --------------------------------------------------------------------
    def _reset_state(self) -> None:
        # DBS-Gym: theta0 ~ N(pi, 0.6) per oscillator, then an unstimulated transient.
        self._theta = np.stack([g.normal(np.pi, 0.6, N_OSC) for g in self._rngs])
        self._cyc = 0.0
        self._cache = None
        self._sym_feature = self._make_feature()
        n_burn = int(math.ceil(self.burn_in_s / self.dt_s - 1e-9))
        n_tail = n_burn - n_burn // 3  # the reference window: the last two thirds
        n_settle = min(n_tail // 2, int(math.ceil(0.2 / self.dt_s - 1e-9)))
        zero = np.zeros((self.n_patients, 1))
        tail, beta = [], []
        for k in range(n_burn):
            self._theta, lfp, self._cache, self._cyc = self._integrate_period(
                self._theta, zero, self._cyc, self._cache
            )
            if k >= n_burn - n_tail:
                # The device filters run on the clean end of the burn-in, so the first
                # biomarker is settled; the symptom's reference is the mean beta power
                # there once the filters have settled (0.2 s).
                tail.append(lfp)
                self.settle_features(lfp)
                beta.append(self._sym_feature(lfp)[:, 0])
        if tail:
            self.lfp_ref_rms = np.sqrt(np.mean(np.concatenate(tail, axis=1) ** 2, axis=1))
            self.beta_ref = np.mean(beta[n_settle:], axis=0)
        else:
            self.lfp_ref_rms = np.ones(self.n_patients)
            self.beta_ref = np.ones(self.n_patients)
        self._cyc = 0.0  # stimulation starts on a pulse edge

    def _advance(self, amplitude_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        self._theta, lfp, self._cache, self._cyc = self._integrate_period(
            self._theta, amplitude_ma, self._cyc, self._cache
        )
        ref = np.where(self.beta_ref > 0, self.beta_ref, 1.0)
        return lfp, self._sym_feature(lfp)[:, 0] / ref

    def _truth_extra(self) -> dict[str, np.ndarray]:
        sc = self._cache[1]
        loc = self.locus
        return {
            "order_parameter": np.hypot(np.mean(sc[:, 0], axis=1), np.mean(sc[:, 1], axis=1)),
            "locus_order_parameter": np.hypot(
                np.mean(sc[:, 0, loc], axis=1), np.mean(sc[:, 1, loc], axis=1)
            ),
        }
