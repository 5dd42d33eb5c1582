"""STN-GPe-cortex firing-rate model with transmission delays (Pavlides, Hogan & Bogacz 2015).

Four populations: subthalamic nucleus ``S``, external globus pallidus ``G``, cortical
excitatory ``E`` and inhibitory ``I`` neurons (rates in spk/s). This is the paper's model in
which the STN-GPe circuit feeds back to cortex (PLoS Comput Biol 11(12): e1004609, model
"with cortex", the fit to Tachibana et al. 2011), with ``X(t - T)`` the delayed rate::

    tau_S dS/dt = F_S( w_CS E(t-T_CS) - w_GS G(t-T_GS) ) - S
    tau_G dG/dt = F_G( w_SG S'(t-T_SG) - w_GG G(t-T_GG) - Str ) - G
    tau_E dE/dt = F_E( -w_SC S'(t-T_SC) - w_CC I(t-T_CC) + C + eta(t) + zeta(t) ) - E
    tau_I dI/dt = F_I( w_CC E(t-T_CC) ) - I

    F(x) = M / (1 + ((M - B) / B) exp(-4 x / M))        (F(0) = B, F(inf) = M)

``S'`` is the STN *output* seen by its targets. Without stimulation ``S' = S``. High-frequency
DBS is modelled as an informational lesion (Grill, Snyder & Miocinovic 2004): the pulse train
entrains a fraction ``m(I)`` of the STN's efferent activity, which then carries the pulses
instead of the slow pathological rhythm, so the rhythm's part of the output is scaled down
while its mean is kept::

    S'(t) = S_bar + (1 - m(I)) (S(t) - S_bar),     m(I) = m_max I^h / (I^h + I_50^h)

with ``I`` the total amplitude (mA, summed over channels) of the period and ``S_bar`` the
patient's mean STN rate off stimulation. This lowers the gain of both loops through the STN
(STN-GPe and STN-cortex), so the beta rhythm shrinks with amplitude. ``eta`` (fast, 10 ms)
and ``zeta`` (slow, 300 ms) are Ornstein-Uhlenbeck fluctuations of the cortical drive; the
loop sits near its Hopf point, so ``zeta`` makes the rhythm wax and wane in bursts. With the
paper's values the rhythm is at about 12 Hz (the low edge of beta), which we keep.

Integration: exponential-Euler steps of ``integration_dt_s`` = 0.1 ms (exact for the decay,
with the sigmoid drive held over each step); delays are rounded to that grid and read from a
history buffer. Every delay is at least 2 ms (shorter ones are raised to 2 ms), so the inputs
of a 2 ms block (20 steps) are all in the history already: the four populations decouple
within the block, and the block's linear recursion is solved in closed form with cumulative
sums, vectorized over patients and populations (the only loop is over a period's blocks).

LFP proxy: the STN rate minus its off-stimulation mean, ``S(t) - S_bar`` (spk/s), sampled
at ``lfp_rate_hz``. Biomarker: device-style band power (:class:`features.BandPower`) in a
5 Hz band centred on the patient's spectral peak in 8-30 Hz, found from an unstimulated
calibration run at construction (Welch PSD), as a clinician would configure a sensing
stimulator. Symptom proxy: beta amplitude of the noise-free LFP (band power smoothed over
0.5 s, square-rooted) relative to the patient's mean off-stimulation level (1 = untreated).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from scipy import signal

from patient_models import register
from patient_models.base import PatientModel, apply_overrides, per_patient
from patient_models.features import BandPower

# Nominal values, Pavlides et al. 2015 (fit of the model with cortex to Tachibana et al. 2011).
# name: (nominal, relative sd of cohort variability, low clip, high clip)
_PARAMS: dict[str, tuple[float, float, float, float]] = {
    # time constants (ms)
    "tau_s_ms": (12.8, 0.0, 1.0, 100.0),
    "tau_g_ms": (20.0, 0.0, 1.0, 100.0),
    "tau_e_ms": (11.59, 0.0, 1.0, 100.0),
    "tau_i_ms": (13.02, 0.0, 1.0, 100.0),
    # sigmoid maxima M and baselines B (spk/s)
    "M_s": (300.0, 0.0, 1.0, 1e4),
    "M_g": (400.0, 0.0, 1.0, 1e4),
    "M_e": (75.77, 0.0, 1.0, 1e4),
    "M_i": (205.72, 0.0, 1.0, 1e4),
    "B_s": (10.0, 0.0, 0.1, 1e3),
    "B_g": (20.0, 0.0, 0.1, 1e3),
    "B_e": (17.85, 0.0, 0.1, 1e3),
    "B_i": (9.87, 0.0, 0.1, 1e3),
    # connection weights
    "w_gs": (1.33, 0.10, 0.0, 100.0),
    "w_sg": (4.87, 0.10, 0.0, 100.0),
    "w_gg": (0.53, 0.10, 0.0, 100.0),
    "w_cs": (9.97, 0.10, 0.0, 100.0),
    "w_sc": (8.93, 0.10, 0.0, 100.0),
    "w_cc": (6.17, 0.10, 0.0, 100.0),
    # external drives (spk/s-equivalent input)
    "C": (172.18, 0.10, 0.0, 1e3),
    "Str": (8.46, 0.15, 0.0, 1e3),
    # transmission delays (ms)
    "T_sg_ms": (6.0, 0.10, 2.0, 50.0),
    "T_gs_ms": (6.0, 0.10, 2.0, 50.0),
    "T_gg_ms": (4.0, 0.10, 2.0, 50.0),
    "T_cs_ms": (5.5, 0.10, 2.0, 50.0),
    "T_sc_ms": (21.5, 0.10, 2.0, 100.0),
    "T_cc_ms": (4.65, 0.10, 2.0, 50.0),
    # one factor on every time constant and delay (ours): spreads the peak frequency
    "time_scale": (1.0, 0.15, 0.7, 1.4),
    # cortical input noise (ours): Ornstein-Uhlenbeck sd (input units) and correlation time
    "noise_sd": (20.0, 0.20, 0.0, 1e3),
    "noise_tau_ms": (10.0, 0.0, 0.1, 1e3),
    "drive_sd": (15.0, 0.20, 0.0, 1e3),
    "drive_tau_ms": (300.0, 0.0, 1.0, 1e5),
    # stimulation (ours): masking of the STN output, m(I) = m_max I^h / (I^h + I50^h)
    "dbs_max": (0.25, 0.0, 0.0, 1.0),
    "dbs_half_ma": (3.0, 0.20, 0.5, 10.0),
    "dbs_hill": (2.0, 0.0, 0.5, 10.0),
    # hidden side-effect threshold (mA)
    "side_effect_threshold_ma": (2.2, 0.3 / 2.2, 1.2, 3.5),
}

# Delayed reads: (target population, source history channel, weight, sign, delay).
# Populations and history channels: 0 = S (the history keeps the output S'), 1 = G, 2 = E, 3 = I.
_READS: tuple[tuple[int, int, str, float, str], ...] = (
    (0, 2, "w_cs", +1.0, "T_cs_ms"),  # cortex -> STN (hyperdirect)
    (0, 1, "w_gs", -1.0, "T_gs_ms"),  # GPe -| STN
    (1, 0, "w_sg", +1.0, "T_sg_ms"),  # STN -> GPe
    (1, 1, "w_gg", -1.0, "T_gg_ms"),  # GPe -| GPe
    (2, 0, "w_sc", -1.0, "T_sc_ms"),  # STN -| cortex E (via GPi and thalamus)
    (2, 3, "w_cc", -1.0, "T_cc_ms"),  # I -| E
    (3, 2, "w_cc", +1.0, "T_cc_ms"),  # E -> I
)


@register
class PavlidesModel(PatientModel):
    """Beta oscillations of the STN-GPe-cortex loop (Pavlides et al. 2015), DBS as masking."""

    name: ClassVar[str] = "pavlides"
    biomarker_names: ClassVar[tuple[str, ...]] = ("beta_power",)
    biomarker_unit: ClassVar[str] = "(spk/s)^2"
    lfp_unit: ClassVar[str] = "spk/s"  # the LFP proxy is the STN rate minus its mean
    description: ClassVar[str] = (
        "STN-GPe-cortex rate model with delays (Pavlides, Hogan & Bogacz 2015); DBS masks "
        "the STN output; biomarker = band power in a 5 Hz band around the patient's beta peak"
    )
    reference_amplitude_ma: ClassVar[float] = 2.5  # Fleming et al. 2020, cDBS

    integration_dt_s: ClassVar[float] = 1e-4
    block_steps: ClassVar[int] = 20
    """Integration steps solved together (2 ms); every delay is at least this long."""
    calibration_warmup_s: ClassVar[float] = 1.0
    calibration_s: ClassVar[float] = 4.0
    reset_burn_in_s: ClassVar[float] = 0.5
    peak_search_hz: ClassVar[tuple[float, float]] = (8.0, 30.0)
    band_width_hz: ClassVar[float] = 5.0
    symptom_smoothing_s: ClassVar[float] = 0.5

    # ---- parameters ---------------------------------------------------------------------
    def _draw_params(
        self, rngs: list[np.random.Generator], variability: bool, overrides: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        params = {
            key: per_patient(rngs, nom, sd, variability, lo, hi)
            for key, (nom, sd, lo, hi) in _PARAMS.items()
        }
        return apply_overrides(params, overrides, len(rngs))

    # ---- integration machinery ----------------------------------------------------------
    def _setup(self) -> None:
        """Precompute per-patient coefficients from the parameters (once per model)."""
        p, n, K, h = self.params, self.n_patients, self.block_steps, self.integration_dt_s
        scale = p["time_scale"][:, None]
        tau = np.stack([p["tau_s_ms"], p["tau_g_ms"], p["tau_e_ms"], p["tau_i_ms"]], axis=1)
        tau = tau * scale
        if np.any(tau < 0.5) or np.any(p["noise_tau_ms"] < 0.5):
            raise ValueError("time constants must be at least 0.5 ms")
        steps = self.dt_s / h
        per_sample = 1.0 / (self.lfp_rate_hz * h)
        if abs(steps - round(steps)) > 1e-6 or abs(per_sample - round(per_sample)) > 1e-6:
            raise ValueError(
                f"dt_s and 1/lfp_rate_hz must be whole multiples of {h} s for {self.name!r}"
            )
        self._steps = int(round(steps))
        self._per_sample = int(round(per_sample))
        self._blocks = [
            (i, min(K, self._steps - i)) for i in range(0, self._steps, K)
        ]  # (offset, length) of each block of a period
        # sigmoid F(x) = M / (1 + kappa exp(-c4 x))
        self._M = np.stack([p["M_s"], p["M_g"], p["M_e"], p["M_i"]], axis=1)[:, :, None]
        B = np.stack([p["B_s"], p["B_g"], p["B_e"], p["B_i"]], axis=1)[:, :, None]
        self._kappa = (self._M - B) / B
        self._neg_c4 = -4.0 / self._M
        self._x0 = np.broadcast_to(B[:, :, 0], (n, 4)).copy()  # start at the baseline rates
        # inputs = W @ (delayed rates) + bias
        W = np.zeros((n, 4, len(_READS)))
        for r, (tgt, _src, wname, sign, _d) in enumerate(_READS):
            W[:, tgt, r] = sign * p[wname]
        self._W = W
        self._bias = np.zeros((n, 4, 1))
        self._bias[:, 1, 0] = -p["Str"]
        self._bias[:, 2, 0] = p["C"]
        # delays on the integration grid, at least one block; history as a linear buffer
        # (shifted back when full) so a block's delayed reads are one flat `take`
        delay = np.stack([p[d] for *_, d in _READS], axis=1) * scale
        delay = np.rint(delay * 1e-3 / h)
        self._delay = np.maximum(delay.astype(np.int64), K)  # (n, reads)
        self._keep_len = int(self._delay.max()) + 1
        self._buf_len = self._keep_len + max(2000, self._steps)
        ar = np.arange(K)
        src = np.array([s for _t, s, *_ in _READS])
        self._flat_base = (
            (np.arange(n)[:, None, None] * 4 + src[None, :, None]) * self._buf_len
            - 1
            - self._delay[:, :, None]
            + ar
        )  # (n, reads, K), plus the write index
        # exact exponential step x_{k+1} = a x_k + (1 - a) F_k, summed in closed form:
        # x_k = a^(k+1) x_0 + (1 - a) a^k cumsum_j(a^-j F_j)
        a = np.exp(-h / (tau * 1e-3))[:, :, None]  # (n, 4, 1)
        self._a_pow = a ** (ar + 1)
        self._a_out = (1.0 - a) * a**ar
        self._a_in = a ** (-ar)
        # Ornstein-Uhlenbeck cortical noise eta_{k+1} = rho eta_k + sd sqrt(1 - rho^2) xi_k
        rho = np.exp(-h / (p["noise_tau_ms"] * 1e-3))[:, None]
        self._r_pow = rho ** (ar + 1)
        self._r_out = p["noise_sd"][:, None] * np.sqrt(1.0 - rho**2) * rho**ar
        self._r_in = rho ** (-ar)
        # slow drive fluctuation: one OU step per block, held within the block
        self._z_rho = np.exp(-K * h / (p["drive_tau_ms"] * 1e-3))
        self._z_scale = p["drive_sd"] * np.sqrt(1.0 - self._z_rho**2)

    def _init_dynamics(self) -> None:
        n = self.n_patients
        self._H = np.repeat(self._x0[:, :, None], self._buf_len, axis=2)  # (n, 4, buffer)
        self._w = self._keep_len  # buffer index of the next step
        self._x = self._x0.copy()
        self._eta = np.zeros(n)
        self._zeta = np.zeros(n)

    def _get_state(self) -> tuple:
        w, L = self._w, self._keep_len
        return (
            self._H[:, :, w - L : w].copy(),
            self._x.copy(),
            self._eta.copy(),
            self._zeta.copy(),
        )

    def _set_state(self, state: tuple) -> None:
        hist, x, eta, zeta = state
        L = self._keep_len
        self._H = np.zeros((self.n_patients, 4, self._buf_len))
        self._H[:, :, :L] = hist
        self._w = L
        self._x, self._eta, self._zeta = x.copy(), eta.copy(), zeta.copy()

    def _period(self, keep: np.ndarray) -> np.ndarray:
        """Simulate one control period; return the STN rate at the LFP sample times.

        ``keep`` (n,) is 1 - m(I): the share of the STN rhythm its output still carries.
        """
        H, steps = self._H, self._steps
        if self._w + steps > self._buf_len:  # shift the history back to the start
            L = self._keep_len
            H[:, :, :L] = H[:, :, self._w - L : self._w]
            self._w = L
        xi_all = self.noise.normal("cortical_noise", (steps,))
        drive = self.noise.normal("drive_noise", (len(self._blocks),))
        s_bar = self._s_bar[:, None]
        keep = keep[:, None]
        S = np.empty((self.n_patients, steps))
        x, eta, zeta = self._x, self._eta, self._zeta
        for b, (i, k) in enumerate(self._blocks):
            w = self._w
            # inputs from the delayed history (all older than this block)
            u = self._W @ np.take(H, self._flat_base[:, :, :k] + w) + self._bias  # (n, 4, k)
            xi = xi_all[:, i : i + k]
            eta_k = self._r_pow[:, :k] * eta[:, None] + self._r_out[:, :k] * np.cumsum(
                xi * self._r_in[:, :k], axis=1
            )
            eta = eta_k[:, -1]
            zeta = self._z_rho * zeta + self._z_scale * drive[:, b]
            u[:, 2] += eta_k + zeta[:, None]
            f = self._M / (1.0 + self._kappa * np.exp(np.minimum(self._neg_c4 * u, 700.0)))
            X = self._a_pow[:, :, :k] * x[:, :, None] + self._a_out[:, :, :k] * np.cumsum(
                f * self._a_in[:, :, :k], axis=2
            )
            x = X[:, :, -1]
            H[:, 1:, w : w + k] = X[:, 1:]
            H[:, 0, w : w + k] = s_bar + keep * (X[:, 0] - s_bar)
            S[:, i : i + k] = X[:, 0]
            self._w = w + k
        self._x, self._eta, self._zeta = x, eta, zeta
        return S[:, self._per_sample - 1 :: self._per_sample]

    def _masking(self, total_ma: np.ndarray) -> np.ndarray:
        p = self.params
        u = np.maximum(total_ma, 0.0) ** p["dbs_hill"]
        return p["dbs_max"] * u / (u + p["dbs_half_ma"] ** p["dbs_hill"])

    # ---- calibration: what the clinician does when configuring the device --------------
    def _calibrate(self) -> None:
        """Unstimulated run: peak frequency, sensing band, mean STN rate, reference levels."""
        self._setup()
        n = self.n_patients
        self._s_bar = np.zeros(n)
        self._init_dynamics()
        keep = np.ones(n)
        warm = int(round(self.calibration_warmup_s / self.dt_s))
        rec = int(round(self.calibration_s / self.dt_s))
        for _ in range(warm):
            self._period(keep)
        S = np.concatenate([self._period(keep) for _ in range(rec)], axis=1)  # (n, samples)
        self._s_bar = S.mean(axis=1)
        lfp = S - self._s_bar[:, None]
        fs = self.lfp_rate_hz
        nper = int(min(lfp.shape[1], 2 ** int(np.round(np.log2(fs)))))  # ~1 s segments
        f, psd = signal.welch(lfp, fs=fs, nperseg=nper, axis=1)
        lo, hi = self.peak_search_hz
        sel = np.flatnonzero((f >= lo) & (f <= hi))
        i = sel[np.argmax(psd[:, sel], axis=1)]
        # parabolic interpolation of the log-PSD around the maximum bin
        y0, y1, y2 = (np.log(psd[np.arange(n), j] + 1e-300) for j in (i - 1, i, i + 1))
        den = y0 - 2 * y1 + y2
        off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        peak = f[i] + np.clip(off, -0.5, 0.5) * (f[1] - f[0])
        half = self.band_width_hz / 2
        self.peak_hz = peak
        self._band = np.stack([peak - half, peak + half], axis=1)
        self._ref_rms = np.sqrt(np.mean(lfp**2, axis=1))
        # mean off-stimulation band power, after the band-pass has settled (~1 s)
        y = BandPower(self._band, fs).filter(lfp)
        settle = int(min(lfp.shape[1] // 4, round(fs)))
        self._bp_off = np.mean(y[:, settle:] ** 2, axis=1)
        self._calib_state = self._get_state()

    # ---- hooks --------------------------------------------------------------------------
    def _make_feature(self) -> BandPower:
        if not hasattr(self, "_band"):
            self._calibrate()
        return BandPower(self._band, self.lfp_rate_hz)

    def band_hz(self) -> np.ndarray:
        return self._band.copy()

    def _reset_state(self) -> None:
        self.lfp_ref_rms = self._ref_rms.copy()
        self._set_state(self._calib_state)
        self._symptom_bp = BandPower(
            self._band, self.lfp_rate_hz, smoothing_s=self.symptom_smoothing_s
        )
        self._symptom_bp.power = self._bp_off.copy()  # start from the untreated level
        # A short unstimulated burn-in with this episode's noise. It also settles every
        # band-power filter (symptom, truth and the device's own), so the first period's
        # biomarker is the untreated level, not a filter rising from zero: a device senses
        # continuously before an episode starts.
        keep = np.ones(self.n_patients)
        for _ in range(int(round(self.reset_burn_in_s / self.dt_s))):
            lfp = self._period(keep) - self._s_bar[:, None]
            self._symptom_bp(lfp)
            self.settle_features(lfp)
        self._last_masking = np.zeros(self.n_patients)
        self._last_rate = self._s_bar.copy()

    def _advance(self, amplitude_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_symptom_bp"):
            self._reset_state()
        m = self._masking(np.sum(amplitude_ma, axis=1))
        S = self._period(1.0 - m)
        lfp = S - self._s_bar[:, None]
        symptom = np.sqrt(self._symptom_bp(lfp)[:, 0] / self._bp_off)
        self._last_masking = m
        self._last_rate = S.mean(axis=1)
        return lfp, symptom

    def _truth_extra(self) -> dict[str, np.ndarray]:
        return {"stn_rate_hz": self._last_rate.copy(), "dbs_masking": self._last_masking.copy()}
