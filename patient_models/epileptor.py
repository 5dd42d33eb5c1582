"""The Epileptor (Jirsa et al. 2014): recurring focal seizures, made rarer by stimulation.

Jirsa VK, Stacey WC, Quilichini PP, Ivanov AI, Bernard C (2014) "On the nature of seizure
dynamics", Brain 137:2210-2230 (model time ``t'``, dimensionless)::

    dx1/dt' = y1 - f1(x1, x2, z) - z + I_ext1                            + sigma1 xi_1
    dy1/dt' = y0 - 5 x1^2 - y1                                            + sigma1 xi_2
    dz/dt'  = r (s (x1 - x0) - z)  +  k_stim S(I) max(x1 - x1c, 0)          (stimulus: ours)
    dx2/dt' = -y2 + x2 - x2^3 + I_ext2 + 2 g - 0.3 (z - 3.5)              + sigma2 xi_3
    dy2/dt' = (-y2 + f2(x2)) / tau2                                       + sigma2 xi_4
    dg/dt'  = -gamma (g - 0.1 x1)

    f1 = x1^3 - 3 x1^2                    if x1 < 0
         (x2 - 0.6 (z - 4)^2) x1          if x1 >= 0
    f2 = 0                                if x2 < -0.25
         6 (x2 + 0.25)                    if x2 >= -0.25

``g`` is the paper's low-pass of x1, ``g = int exp(-gamma (t - tau)) x1(tau) dtau``, written
as its equivalent ODE; ``tau0 = 1 / r ~ 2857``. Population 1 (x1, y1) makes the fast ictal
discharges, population 2 (x2, y2) the spike-and-wave events; the slow permittivity variable z
moves the system between rest and seizure (onset: saddle-node, offset: homoclinic bifurcation
of population 1). The LFP proxy is ``x2 - x1`` (Jirsa 2014). The biomarker is its line length
(:class:`~patient_models.features.LineLength`), the feature responsive neurostimulators detect
onsets on, computed after a 1-40 Hz band-pass as a device's ECoG front end would
(:class:`BandLimitedLineLength`). Integration: stochastic Heun (additive noise), one step per
LFP sample (0.08 model units at the defaults; at most ``H_MAX``), vectorized over patients.

Time scaling: model time runs ``time_scale`` units per second (default 40). At the defaults a
seizure lasts ~960 units (~24 s) and one seizure cycle ~1940 units (~49 s). Real
inter-seizure intervals are hours to days; the cycle is compressed so a few simulated minutes
hold several seizures. ``time_scale`` is a parameter; ``r`` sets the cycle in model units.

Stimulation (our modelling choice, phenomenological; calibrated against responsive and
continuous stimulation outcomes in docs/patient_models.md) has two effects on z.
*Acute:* the stimulated tissue acts on z the way a neighbouring region does through the
permittivity coupling of Proix et al. 2014 (J Neurosci 34:15009: ``-K sum_j (x1_j - x1_i)``
inside dz_i/dt): as if the focus were coupled, with a strength growing with the amplitude,
to a population held at ``x1c = -4/3``, the saddle-node of population 1's resting branch.
The drive is the recruited current ``S(I) = I_sat tanh(max(I - I_th, 0) / I_sat)`` of the
total amplitude ``I`` (mA): nothing below a per-patient threshold ``I_th``, linear above it,
saturating at ``I_sat``. The term is rectified (it vanishes on the resting branch) and weak:
during a seizure it speeds the climb of z toward offset, shortening seizures by about a
fifth under continuous stimulation, never aborting them at once. *Chronic:* the recent dose
``u`` (the fraction of the last ``chronic_dose_window_s`` stimulated above threshold) drives
a plasticity ``P`` in [0, 1] with time constant ``chronic_tau_s`` toward the saturating
``u (1 + u50) / (u + u50)``, and the excitability is ``x0 - chronic_x0_shift * P``: seizures
come less often and end sooner as therapy goes on, as seizure frequency falls over months
to years in patients; the time course is compressed with the seizure cycle.

Ground truth: ``truth.extra["seizure"]`` (bool: x1 > ``X1_ICTAL`` at the end of the period;
the resting branch has x1 < -4/3, the ictal cycle x1 > -0.95), ``truth.extra["z"]``,
``truth.extra["plasticity"]`` (P), ``truth.extra["excitability"]`` (x0 - shift P), and
``truth.symptom`` = the seizure indicator (0 or 1; its mean is the seizure burden).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy import signal

import patient_models
from patient_models.base import PatientModel, apply_overrides, per_patient
from patient_models.features import LineLength

X1_ICTAL = -1.0
"""x1 above this is the ictal limit cycle (its minimum is ~-0.92); below, the rest branch."""
X1_CLAMP = -4.0 / 3.0
"""x1c: where dz/dx1 = 0 on population 1's rest branch (its saddle-node), the stimulus's clamp."""
REF_RMS = 0.95
"""RMS of x2 - x1 over one nominal unstimulated seizure cycle (the sensor's reference)."""
FRONT_END_BAND_HZ = (1.0, 40.0)
"""The device's ECoG band-pass ahead of the line length (AC coupling and anti-aliasing)."""
H_MAX = 0.1
"""Largest integration step (model time units); Heun at 0.08 matches a 0.01 reference cycle."""
STIM_GAIN = 0.0005
"""Nominal k_stim (per mA of recruited current per model unit): the acute effect on z."""
CHRONIC_X0_SHIFT = 0.43
"""Nominal fall of x0 at the full chronic effect (x0 -1.6 -> -2.03; seizures stop below -2.06)."""
"""Largest integration step (model time units); Heun at 0.08 matches a 0.01 reference cycle."""


@patient_models.register
class Epileptor(PatientModel):
    """Jirsa et al. 2014 Epileptor: recurring seizures; stimulation shortens them and lowers x0."""

    name = "epileptor"
    biomarker_names = ("line_length",)
    biomarker_unit = "LFP units / s"
    description = (
        "Epileptor (Jirsa et al. 2014): recurring seizures; LFP x2 - x1; line-length biomarker; "
        "stimulation shortens seizures (acute) and lowers the excitability x0 (chronic)"
    )
    default_dt_s = 0.02
    default_lfp_rate_hz = 500.0
    reference_amplitude_ma = 2.0
    _state: np.ndarray | None = None

    def _draw_params(
        self, rngs: list[np.random.Generator], variability: bool, overrides: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        v = variability
        params = {
            # Jirsa et al. 2014: the model's published parameter values.
            "x0": per_patient(rngs, -1.6, 0.05 / 1.6, v, -1.8, -1.4),
            "r": per_patient(rngs, 0.00035, 0.15, v, 0.00025, 0.00045),
            "I_ext1": np.full(len(rngs), 3.1),
            "I_ext2": np.full(len(rngs), 0.45),
            "y0": np.full(len(rngs), 1.0),
            "tau2": np.full(len(rngs), 10.0),
            "gamma": np.full(len(rngs), 0.01),
            "s": np.full(len(rngs), 4.0),
            # Noise (per sqrt model time unit): mostly on population 2, a little on 1.
            "sigma1": per_patient(rngs, 0.0025, 0.2, v, 0.0, 0.005),
            "sigma2": per_patient(rngs, 0.025, 0.2, v, 0.0, 0.05),
            # Ours: model time units per second; stimulus gain on z (per mA per model unit).
            "time_scale": np.full(len(rngs), 40.0),
            "stim_gain": per_patient(rngs, STIM_GAIN, 0.2, v, STIM_GAIN / 3, 2 * STIM_GAIN),
            "stim_threshold_ma": per_patient(rngs, 1.0, 0.2, v, 0.5, 1.8),
            "stim_saturation_ma": np.full(len(rngs), 5.0),
            # Ours, calibrated against RNS and ANT-DBS outcomes (docs/patient_models.md): the
            # chronic effect, a slow fall of the excitability x0 with the stimulation dose.
            "chronic_x0_shift": per_patient(rngs, CHRONIC_X0_SHIFT, 0.2, v, 0.0, 0.6),
            "chronic_tau_s": np.full(len(rngs), 40.0),
            "chronic_dose_window_s": np.full(len(rngs), 10.0),
            "chronic_half_dose": np.full(len(rngs), 0.01),
            "chronic_dose_ma": np.full(len(rngs), 0.5),
            "side_effect_threshold_ma": per_patient(rngs, 2.2, 0.3 / 2.2, v, 1.2, 3.5),
        }
        return apply_overrides(params, overrides, len(rngs))

    # ---- dynamics -----------------------------------------------------------------------
    def _setup_steps(self) -> None:
        """Integration substeps per LFP sample and their length (model units, per patient)."""
        unit_per_sample = self.params["time_scale"] / self.lfp_rate_hz
        self._sub = max(1, math.ceil(float(np.max(unit_per_sample)) / H_MAX - 1e-9))
        self._h = unit_per_sample / self._sub
        p = self.params
        self._c = {  # the drift's per-patient constants, folded once
            "r": p["r"],
            "rs": p["r"] * p["s"],
            "rsx0": p["r"] * p["s"] * p["x0"],
            "I_ext1": p["I_ext1"],
            "y0": p["y0"],
            "I2": p["I_ext2"] + 0.3 * 3.5,
            "inv_tau2": 1.0 / p["tau2"],
            "gamma": p["gamma"],
            "gamma_10": 0.1 * p["gamma"],
        }

    def _rest_state(self, z: np.ndarray) -> np.ndarray:
        """The interictal fixed point of the fast subsystems at permittivity ``z`` (6, n)."""
        p = self.params
        # Population 1 rest branch: z = y0 + I_ext1 - 2 x1^2 - x1^3, with x1 < -4/3.
        x1 = np.full(self.n_patients, -1.8)
        for _ in range(30):
            fx = p["y0"] + p["I_ext1"] - 2 * x1**2 - x1**3 - z
            x1 = np.minimum(x1 - fx / (-4 * x1 - 3 * x1**2), X1_CLAMP - 1e-3)
        y1 = p["y0"] - 5 * x1**2
        g = 0.1 * x1
        # Population 2 rest (y2 = 0, x2 < -0.25): x2 - x2^3 + I_ext2 + 2 g - 0.3 (z - 3.5) = 0.
        c = p["I_ext2"] + 2 * g - 0.3 * (z - 3.5)
        x2 = np.full(self.n_patients, -1.2)
        for _ in range(30):
            x2 = x2 - (x2 - x2**3 + c) / (1 - 3 * x2**2)
        return np.stack([x1, y1, z, x2, np.zeros_like(z), g])

    def _reset_state(self) -> None:
        self._setup_steps()
        # Each patient starts at rest at a random point of its interictal descent of z.
        u = self.noise.uniform("initial_phase")
        z0 = 2.95 + 0.9 * u
        self._state = self._rest_state(z0)
        self.lfp_ref_rms = np.full(self.n_patients, REF_RMS)
        self._dose = np.zeros(self.n_patients)  # recent stimulation dose (0..1)
        self._plasticity = np.zeros(self.n_patients)  # chronic effect reached (0..1)
        zero = np.zeros(self.n_patients)
        for _ in range(int(round(1.0 / self.dt_s))):  # 1 s to let the noise settle
            self._integrate(zero)

    def _integrate(self, stim_ma: np.ndarray) -> np.ndarray:
        """One control period of stochastic Heun steps; returns the clean LFP (n, samples).

        Additive noise, so Heun's predictor and corrector share the increment ``dW``
        (the scheme of TVB's ``HeunStochastic``).
        """
        p = self.params
        h = self._h
        half = 0.5 * h
        n_steps = self.samples_per_period * self._sub
        sd = np.stack([p["sigma1"], p["sigma1"], p["sigma2"], p["sigma2"]], axis=1)
        xi = self.noise.normal("dynamics", (n_steps, 4)) * (sd * np.sqrt(h)[:, None])[:, None]
        dw = np.zeros((n_steps, 6, self.n_patients))
        dw[:, [0, 1, 3, 4], :] = xi.transpose(1, 2, 0)  # no noise on z and g
        recruited = self.recruitment_ma(stim_ma)
        kick = p["stim_gain"] * recruited if np.any(recruited > 0) else None
        self._chronic(recruited)
        s = self._state
        lfp = np.empty((self.n_patients, self.samples_per_period))
        for k in range(n_steps):
            d = self._drift(s, kick)
            e = self._drift(s + h * d + dw[k], kick)
            s = s + half * (d + e) + dw[k]
            if (k + 1) % self._sub == 0:
                lfp[:, (k + 1) // self._sub - 1] = s[3] - s[0]
        self._state = s
        return lfp

    def _chronic(self, recruited_ma: np.ndarray) -> None:
        """Advance the chronic effect by one period and set the excitability it leaves.

        The dose ``d = 1 - exp(-S(I) / I_dose)`` is averaged over the dose window into ``u``;
        the plasticity ``P`` relaxes with ``chronic_tau_s`` toward the saturating
        ``u (1 + u50) / (u + u50)``, and the excitability is ``x0 - dx0 P``.
        """
        p = self.params
        dose = 1.0 - np.exp(-recruited_ma / p["chronic_dose_ma"])
        self._dose += (dose - self._dose) * (self.dt_s / p["chronic_dose_window_s"])
        half = p["chronic_half_dose"]
        target = self._dose * (1.0 + half) / (self._dose + half)
        self._plasticity += (target - self._plasticity) * (self.dt_s / p["chronic_tau_s"])
        self._c["rsx0"] = self._c["rs"] * self.excitability()

    def excitability(self) -> np.ndarray:
        """The effective x0 (n,): the patient's own, lowered by the chronic effect reached."""
        return self.params["x0"] - self.params["chronic_x0_shift"] * self._plasticity

    def recruitment_ma(self, amplitude_ma: np.ndarray) -> np.ndarray:
        """S(I) (mA): the effective drive of total amplitude ``I`` (n,), zero below threshold."""
        p = self.params
        sat = p["stim_saturation_ma"]
        return sat * np.tanh(np.maximum(amplitude_ma - p["stim_threshold_ma"], 0.0) / sat)

    def _drift(self, s: np.ndarray, kick: np.ndarray | None) -> np.ndarray:
        """Drift (6, n) of the Jirsa 2014 equations at state ``s`` (6, n), plus the stimulus on z."""
        c = self._c
        x1, y1, z, x2, y2, g = s
        x1sq = x1 * x1
        f1 = np.where(x1 < 0, x1sq * (x1 - 3.0), x1 * (x2 - 0.6 * (z - 4.0) ** 2))
        out = np.empty_like(s)
        out[0] = y1 - f1 - z + c["I_ext1"]
        out[1] = c["y0"] - 5.0 * x1sq - y1
        out[2] = c["rs"] * x1 - c["r"] * z - c["rsx0"]
        if kick is not None:
            out[2] += kick * np.maximum(x1 - X1_CLAMP, 0.0)
        out[3] = x2 - x2 * x2 * x2 - y2 + 2.0 * g - 0.3 * z + c["I2"]
        out[4] = (6.0 * np.maximum(x2 + 0.25, 0.0) - y2) * c["inv_tau2"]
        out[5] = c["gamma_10"] * x1 - c["gamma"] * g
        return out

    def _advance(self, amplitude_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        lfp = self._integrate(np.sum(amplitude_ma, axis=1))
        return lfp, self._seizure().astype(float)

    def _seizure(self) -> np.ndarray:
        return self._state[0] > X1_ICTAL

    def _make_feature(self) -> BandLimitedLineLength:
        return BandLimitedLineLength(self.n_patients, self.lfp_rate_hz, FRONT_END_BAND_HZ)

    def _truth_extra(self) -> dict[str, np.ndarray]:
        return {
            "seizure": self._seizure(),
            "z": self._state[2].copy(),
            "plasticity": self._plasticity.copy(),
            "excitability": self.excitability(),
        }


class BandLimitedLineLength:
    """Line length of the band-passed LFP, as a device computes it on its filtered ECoG.

    A causal Butterworth band-pass (2nd-order design, 4 poles) removes the Epileptor's slow
    DC shifts (AC coupling) and the broadband measurement noise above the model's discharges,
    then :class:`~patient_models.features.LineLength` sums ``|x[k] - x[k-1]|`` per second.
    The filter starts in its steady state for the first sample, so a reset adds no transient.

    The filter is linear, so one period of ``m`` samples is two matrix products on the
    filter state ``w`` (4 delays): ``y = w A + x B`` and ``w' = w C + x D``; the matrices are
    the responses of ``scipy.signal.sosfilt`` to unit states and unit samples.
    """

    def __init__(self, n: int, rate_hz: float, band_hz: tuple[float, float]) -> None:
        self.sos = signal.butter(2, band_hz, btype="bandpass", fs=rate_hz, output="sos")
        self.n_states = 2 * self.sos.shape[0]
        self.line_length = LineLength(n, rate_hz)
        self._blocks: dict[int, tuple[np.ndarray, ...]] = {}
        self.reset()

    def _block(self, m: int) -> tuple[np.ndarray, ...]:
        if m not in self._blocks:
            q = self.n_states
            zi = np.eye(q).reshape(q, -1, 2).transpose(1, 0, 2)  # (sections, q, 2)
            ya, wa = signal.sosfilt(self.sos, np.zeros((q, m)), axis=1, zi=zi)
            yb, wb = signal.sosfilt(self.sos, np.eye(m), axis=1, zi=np.zeros((len(self.sos), m, 2)))
            flat = lambda w: w.transpose(1, 0, 2).reshape(w.shape[1], q)  # noqa: E731
            self._blocks[m] = (ya, yb, flat(wa), flat(wb))
        return self._blocks[m]

    def reset(self) -> None:
        self.w: np.ndarray | None = None
        self.line_length.reset()

    def __call__(self, lfp: np.ndarray) -> np.ndarray:
        a, b, c, d = self._block(lfp.shape[1])
        if self.w is None:  # steady state for a constant input equal to the first sample
            zi = signal.sosfilt_zi(self.sos)  # (sections, 2)
            self.w = lfp[:, :1] * zi.reshape(1, -1)
        y = self.w @ a + lfp @ b
        self.w = self.w @ c + lfp @ d
        return self.line_length(y)
