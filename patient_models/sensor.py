"""The sensing front end every model shares: noise, stimulation artifact, dropout, saturation.

It acts on the LFP the electrode records; the device computes its biomarker from what comes
out. The ground truth never passes through it.

Per period and patient, with ``s`` the clean LFP samples, ``r`` the patient's reference RMS
(unstimulated LFP), ``I`` the total stimulation amplitude (mA) and ``t`` the sample times:

    y = clip(s + n + a_cont + a_trans, -sat * r, +sat * r)
    n ~ N(0, (r * 10^(-snr_db/20))^2)                       white measurement noise
    a_cont = artifact_gain * r * I * sin(2 pi f_stim t)      stimulation artifact (aliased)
    a_trans = e * artifact_size * r * (1 + I) * exp(-t'/tau)  transient, e ~ Bernoulli(artifact_rate)

with ``snr_db`` plus the patient's ``snr_offset_db`` where one is set (a randomised
training cohort), and with probability ``dropout`` the whole period is lost (NaN).
Transients (movement, a lead touching, amplifier recovery after a change of amplitude) are
what a Kalman filter's innovation gate must reject; their size grows with amplitude like
real stimulation artifacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from patient_models.noise import NoiseBank


@dataclass(frozen=True)
class Sensor:
    """Sensor settings. Defaults give a clean, reliable sensor; scenarios make it worse."""

    snr_db: float = 20.0
    """Reference LFP power over measurement-noise power, in dB."""
    dropout: float = 0.0
    """Probability that a period's data is lost (NaN), in [0, 1]."""
    artifact_rate: float = 0.0
    """Probability per period of a transient artifact, in [0, 1]."""
    artifact_gain: float = 0.0
    """Continuous stimulation artifact, in reference RMS per mA of total amplitude."""
    artifact_size: float = 10.0
    """Transient artifact peak, in reference RMS at zero amplitude (scales with 1 + I)."""
    artifact_tau_s: float = 0.005
    """Decay time constant of a transient artifact (s)."""
    saturation: float = 50.0
    """Amplifier range, in reference RMS (samples are clipped to +-saturation * r)."""
    stim_frequency_hz: float = 130.0
    """Stimulation frequency, for the continuous artifact."""
    snr_offset_db: tuple[float, ...] = ()
    """Per-patient offsets (dB) added to ``snr_db``, one per patient of the batch in
    ``patient_ids`` order (empty: every patient at ``snr_db``). Domain randomisation of a
    training cohort sets it; the noise is then ``r * 10^(-(snr_db + offset)/20)``."""

    def __post_init__(self) -> None:
        for name in ("dropout", "artifact_rate"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"sensor.{name} must be in [0, 1], got {v}")
        for name in ("artifact_gain", "artifact_size", "artifact_tau_s", "saturation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"sensor.{name} must be finite and >= 0, got {v}")
        if not np.isfinite(self.snr_db):
            raise ValueError(f"sensor.snr_db must be finite, got {self.snr_db}")
        offsets = np.array(self.snr_offset_db, dtype=float).reshape(-1)
        if not np.all(np.isfinite(offsets)):
            raise ValueError(f"sensor.snr_offset_db must be finite, got {offsets.tolist()}")
        object.__setattr__(self, "snr_offset_db", tuple(float(x) for x in offsets))

    def patient_snr_db(self, n_patients: int) -> np.ndarray:
        """(n_patients,): each patient's SNR in dB, ``snr_db`` plus its offset."""
        if not self.snr_offset_db:
            return np.full(n_patients, float(self.snr_db))
        if len(self.snr_offset_db) != n_patients:
            raise ValueError(
                f"sensor.snr_offset_db has {len(self.snr_offset_db)} values, one per patient "
                f"expected ({n_patients})"
            )
        return float(self.snr_db) + np.asarray(self.snr_offset_db)

    def measure(
        self,
        clean: np.ndarray,
        amplitude_ma: np.ndarray,
        ref_rms: np.ndarray,
        noise: NoiseBank,
        rate_hz: float,
        t_end_s: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sense one period: ``(lfp (n, samples), dropout (n,), artifact (n,))``.

        The returned LFP is NaN for patients whose period dropped out.
        """
        n, spp = clean.shape
        r = np.asarray(ref_rms, dtype=float)[:, None]
        total = np.sum(amplitude_ma, axis=1)[:, None]
        t = t_end_s - (spp - 1 - np.arange(spp)) / rate_hz
        if self.snr_offset_db:
            noise_rms = 10.0 ** (-self.patient_snr_db(n) / 20.0)[:, None]
        else:
            noise_rms = 10.0 ** (-self.snr_db / 20.0)  # (the same number, bit for bit)
        y = clean + noise.normal("sensor_noise", (spp,)) * (r * noise_rms)
        if self.artifact_gain > 0:
            y = y + self.artifact_gain * r * total * np.sin(2 * np.pi * self.stim_frequency_hz * t)
        u = noise.uniform("sensor_events", (3,))
        artifact = u[:, 0] < self.artifact_rate
        if np.any(artifact):
            onset = u[:, 1] * spp / rate_hz  # where in the period it starts (s)
            tt = np.arange(spp)[None, :] / rate_hz - onset[:, None]
            sign = np.where(u[:, 2] < 0.5, -1.0, 1.0)[:, None]
            shape = np.where(tt >= 0, np.exp(-np.maximum(tt, 0) / self.artifact_tau_s), 0.0)
            y = y + artifact[:, None] * sign * self.artifact_size * r * (1 + total) * shape
        y = np.clip(y, -self.saturation * r, self.saturation * r)
        dropout = noise.uniform("sensor_dropout") < self.dropout
        y = np.where(dropout[:, None], np.nan, y)
        return y, dropout, artifact
