"""A Wilson-Cowan excitatory-inhibitory pair as a beta-band patient.

    tau dE/dt = -E + (1 - E) S_e(c1 E - c2 I + P)
    tau dI/dt = -I + (1 - I) S_i(c3 E - c4 I)
    S(x) = 1 / (1 + exp(-a (x - theta))) - 1 / (1 + exp(a theta))

(Wilson & Cowan 1972, Biophys J 12:1, with their limit-cycle constants c1..c4 = 16, 12, 15,
3, a_e = 1.3, theta_e = 4, a_i = 2, theta_i = 3.7.) With tau = 5 ms the pair oscillates near
22 Hz for a drive P of about 1.25 and is quiet below about 1.0: a Hopf bifurcation in the
drive. Stimulation is modelled as lowering the drive, P = P0 - k * amplitude (an
"informational lesion"), so enough current quenches the beta rhythm. The LFP is E minus its
mean plus a little noise; the biomarker is beta band power, computed the device's way.
"""

from __future__ import annotations

import numpy as np

import patient_models
from patient_models import PatientModel, per_patient
from patient_models.features import BandPower

C1, C2, C3, C4 = 16.0, 12.0, 15.0, 3.0
A_E, TH_E, A_I, TH_I = 1.3, 4.0, 2.0, 3.7


def _s(x: np.ndarray, a: float, th: float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-a * (x - th))) - 1.0 / (1.0 + np.exp(a * th))


@patient_models.register
class WilsonCowan(PatientModel):
    """Beta bursts from an E-I pair; stimulation lowers the excitatory drive."""

    name = "wilson_cowan"
    biomarker_names = ("beta_power",)
    biomarker_unit = "a.u.^2"
    description = "Wilson-Cowan E-I pair near a Hopf bifurcation (beta ~22 Hz)"
    default_dt_s = 0.02
    default_lfp_rate_hz = 1000.0
    reference_amplitude_ma = 2.5
    burn_in_s = 0.5

    def _draw_params(self, rngs, variability, overrides):
        params = {
            "tau_s": per_patient(rngs, 0.005, 0.05, variability, 0.004, 0.006),
            "drive": per_patient(rngs, 1.3, 0.03, variability, 1.15, 1.45),
            "stim_gain_per_ma": per_patient(rngs, 0.12, 0.15, variability, 0.05, 0.3),
            "noise_sd": per_patient(rngs, 0.02, 0.1, variability, 0.005, 0.05),
            "side_effect_threshold_ma": per_patient(rngs, 3.2, 0.1, variability, 2.0, 5.0),
        }
        return patient_models.apply_overrides(params, overrides, len(rngs))

    def _make_feature(self):
        return BandPower(np.tile([15.0, 30.0], (self.n_patients, 1)), self.lfp_rate_hz)

    def _reset_state(self) -> None:
        self._e = np.full(self.n_patients, 0.1)
        self._i = np.full(self.n_patients, 0.1)
        self.lfp_ref_rms = np.full(self.n_patients, 0.08)
        # An unstimulated burn-in that also settles the device's filters (the documented
        # warm-up hook), so the first period's biomarker is the untreated level.
        for _ in range(int(round(self.burn_in_s / self.dt_s))):
            self.settle_features(self._period(np.zeros(self.n_patients)))

    def _period(self, amplitude_ma: np.ndarray) -> np.ndarray:
        p = self.params
        dt = 1.0 / self.lfp_rate_hz
        drive = p["drive"] - p["stim_gain_per_ma"] * amplitude_ma
        noise = self.noise.normal("wc", (self.samples_per_period,))  # (n, samples)
        out = np.empty((self.n_patients, self.samples_per_period))
        e, i, tau = self._e, self._i, p["tau_s"]
        for k in range(self.samples_per_period):
            de = (-e + (1 - e) * _s(C1 * e - C2 * i + drive, A_E, TH_E)) / tau
            di = (-i + (1 - i) * _s(C3 * e - C4 * i, A_I, TH_I)) / tau
            e = e + dt * de + np.sqrt(dt) * p["noise_sd"] * noise[:, k]
            i = i + dt * di
            out[:, k] = e
        self._e, self._i = e, i
        return out - 0.3  # about the cycle's mean

    def _advance(self, amplitude_ma: np.ndarray):
        lfp = self._period(np.sum(amplitude_ma, axis=1))
        return lfp, None

    def band_hz(self) -> np.ndarray:
        return np.tile([15.0, 30.0], (self.n_patients, 1))
