"""One device step, shared by the environments, the runner and the live view.

A :class:`PatientLoop` holds a batch of simulated patients and the device-side estimator.
Given the amplitude the shield let out, one :meth:`PatientLoop.step` advances the patients
one control period, updates the estimator from what the device measured (biomarker, LFP,
applied amplitude) and scores the period from the ground truth:

    reward_t = -s_t - w_E e_t
    e_t      = TEED(u*_t) / TEED(u_ref)          energy, as a fraction of continuous DBS
    side_t   = 1[any channel of u*_t > the patient's hidden side-effect threshold]
    over_t   = 1[s_t < floor]                    over-suppression (dyskinesia proxy)

with s_t the model's symptom proxy relative to its untreated level (its true biomarker where
it has no symptom; for the beta models a smoothed beta amplitude or power, so a brief dip
between bursts is not over-suppression) and TEED = I^2 R f pw (Koss et al. 2005). Observations are built from the estimator only; the ground truth is used for the
reward and the costs, never for what the controller sees.

Calibration (at construction): the device records ``calibration_s`` of measured biomarker and
LFP under a probing stimulation sequence (amplitude steps held 0.2-2 s, like a clinician's
titration), identifies its Kalman models from that recording (``neuromod.estimation``) and
takes its normalisation (the untreated measured level) from the unstimulated parts.

A seizure detector (``detector=``, :mod:`neuromod.detection`) runs on the sensed LFP behind
the same sensor. Its thresholds come from the calibration recording's unstimulated parts;
it is blanked (sees NaN) in every period with stimulation on, as a responsive
neurostimulator's amplifier is during therapy, and its flag and features (relative to their
thresholds) extend the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import patient_models
from neuromod.detection import DetectorConfig, SeizureDetector
from neuromod.estimation import Estimate, Estimator, fit_oscillator, identify_arx
from neuromod.memory import (
    MEMORY_DETECT_TAU_S,
    MEMORY_DOSE_TAU_S,
    MEMORY_SINCE_CAP_PERIODS,
    memory_rate,
    since_entry,
)
from safety import StimulationLimits

COST_NAMES = ("energy", "side_effect", "over_suppression")
STIMULATION_COST = "stimulation"
"""The optional fourth cost channel (``stimulation_on_ma=``): 1 in a period in which
stimulation comes on (some channel above the on-threshold after a period with none), so
its per-step mean times 3600 / dt is the stimulations per hour."""


@dataclass(frozen=True)
class Scoring:
    """Reward weights and cost settings."""

    energy_weight: float = 0.1
    """w_E: reward paid per unit of energy (fraction of continuous DBS's TEED)."""
    over_suppression_floor: float = 0.2
    """The symptom proxy below this fraction of its untreated level is over-suppression (0: off)."""


def probe_sequence(
    rng: np.random.Generator, steps: int, dt_s: float, limits: StimulationLimits
) -> np.ndarray:
    """A titration-like probe: levels drawn in the window, each held 0.2-2 s. (steps, C)."""
    c = limits.n_channels
    u = np.zeros((steps, c))
    t = 0
    while t < steps:
        hold = int(rng.integers(max(1, int(0.2 / dt_s)), max(2, int(2.0 / dt_s))))
        # Half the time off, so the untreated level is well measured.
        level = 0.0 if rng.random() < 0.4 else rng.uniform(limits.lower_ma, limits.upper_ma)
        u[t : t + hold] = np.maximum(level, limits.lower_ma)
        t += hold
    return u


class PatientLoop:
    """Patients + estimator + scoring for a batch; see the module docstring."""

    detector: SeizureDetector | None = None
    """The device's seizure detector (None: none)."""
    detection = None
    """Its last :class:`~neuromod.detection.DetectionStep` (None before the first period)."""
    stimulation_on_ma: float | None = None
    """The on-threshold of the ``stimulation`` cost channel (None: no such channel)."""
    cost_names: tuple[str, ...] = COST_NAMES
    """The cost channels, in ``cost``'s column order."""
    memory = False
    """Whether the observation ends with the device's memory of its own delivery
    (:attr:`memory_obs_dim`, :mod:`neuromod.memory`)."""
    program = None
    """Each patient's :class:`~neuromod.programming.Program` (None: cohort programming, one
    setting for all). Set by :meth:`set_program`; the observation then ends with each
    patient's programmed window (lower and upper limit per channel, mA)."""

    def __init__(
        self,
        model: str,
        *,
        n_patients: int = 1,
        seed: int = 0,
        patient_ids: list[int] | None = None,
        cohort: bool = False,
        sensor: patient_models.Sensor | None = None,
        limits: StimulationLimits | None = None,
        dt_s: float | None = None,
        scoring: Scoring | None = None,
        calibration_s: float = 40.0,
        model_overrides: dict | None = None,
        detector: DetectorConfig | dict | None = None,
        stimulation_on_ma: float | None = None,
        memory: bool = False,
    ) -> None:
        ids = list(range(n_patients)) if patient_ids is None else list(patient_ids)
        self.memory = bool(memory)
        if stimulation_on_ma is not None and not (
            math.isfinite(float(stimulation_on_ma)) and float(stimulation_on_ma) >= 0
        ):
            raise ValueError(
                f"stimulation_on_ma must be finite and >= 0, got {stimulation_on_ma!r}"
            )
        self.stimulation_on_ma = None if stimulation_on_ma is None else float(stimulation_on_ma)
        self.cost_names = COST_NAMES + (() if stimulation_on_ma is None else (STIMULATION_COST,))
        if isinstance(detector, dict):
            detector = DetectorConfig(**detector)
        kw = dict(model_overrides or {})
        if dt_s is not None:
            kw["dt_s"] = dt_s
        self.patients = patient_models.make(
            model,
            n_patients=len(ids),
            seed=seed,
            patient_ids=ids,
            sensor=sensor,
            variability=cohort,
            n_channels=(limits.n_channels if limits is not None else 1),
            **kw,
        )
        self.n = len(ids)
        self.ids = ids
        self.seed = seed
        self.limits = limits or StimulationLimits()
        if self.limits.n_channels != self.patients.n_channels:
            raise ValueError("limits.n_channels must match the patient model's channels")
        self.dt_s = self.patients.dt_s
        self.scoring = scoring or Scoring()
        ref = np.clip(
            np.full(self.limits.n_channels, self.patients.reference_amplitude_ma),
            self.limits.lower_ma,
            self.limits.upper_ma,
        )
        self.teed_ref = float(self.limits.teed_uj_per_s(ref))
        self.reference_ma = ref
        self.detector: SeizureDetector | None = None
        if detector is not None:
            self.detector = SeizureDetector(
                detector, self.n, self.patients.lfp_rate_hz, self.patients.dt_s
            )
        self._calibrate(calibration_s)
        self.applied = np.zeros((self.n, self.limits.n_channels))
        self._was_on = np.zeros(self.n, dtype=bool)  # stimulation on last period (the channel)
        self._top_sum = max(float(np.sum(self.limits.upper_ma)), 1e-9)
        self._memory_reset()
        self.estimate: Estimate | None = None
        self.measured: np.ndarray | None = None
        """(n,): the measured biomarker of the last period (NaN: dropout), the device's input
        with :attr:`patients`' ``lfp``; None before the first :meth:`reset`."""

    # ---- calibration -------------------------------------------------------------------
    def _calibrate(self, calibration_s: float) -> None:
        m = self.patients
        steps = max(200, int(round(calibration_s / self.dt_s)))
        # Patient k's probe depends only on (seed, k), so batches equal single patients.
        probes = np.stack(
            [
                probe_sequence(
                    np.random.default_rng([self.seed, k, 7]), steps, self.dt_s, self.limits
                )
                for k in self.ids
            ],
            axis=1,
        )  # (steps, n, C)
        m.reset(seed=1_000_003)
        z = np.empty((self.n, steps))
        truth = np.empty((self.n, steps))
        symptom = np.empty((self.n, steps))
        lfp = np.empty((self.n, steps, m.samples_per_period))
        for t in range(steps):
            z[:, t] = m.step(probes[t])[:, 0]
            truth[:, t] = m.truth.biomarker[:, 0]
            symptom[:, t] = (
                m.truth.symptom if m.truth.symptom is not None else m.truth.biomarker[:, 0]
            )
            lfp[:, t] = m.lfp
        u_tot = probes.sum(axis=2).T  # (n, steps)
        off = (u_tot == 0) & (np.arange(steps) > int(0.5 / self.dt_s))
        # Device side: identified models and the untreated measured level.
        self.arx = identify_arx(z, u_tot)
        zoff = np.where(off, z, np.nan)
        self.level_off = np.nanmedian(zoff, axis=1)
        self.level_off = np.where(
            np.isfinite(self.level_off) & (np.abs(self.level_off) > 0), self.level_off, 1.0
        )
        bands = m.band_hz()
        f0 = bands.mean(axis=1)  # NaN where the model has no band
        flat = lfp.reshape(self.n, -1)
        f0 = np.where(np.isfinite(f0), f0, _spectral_peak(flat, m.lfp_rate_hz))
        n_fit = min(flat.shape[1], int(6.0 * m.lfp_rate_hz))
        self.oscillator = fit_oscillator(flat[:, -n_fit:], m.lfp_rate_hz, f0)
        ampl_off = np.sqrt(self.oscillator.q_var / np.maximum(1 - self.oscillator.damping**2, 1e-9))
        self.rhythm_off = np.where(ampl_off > 0, ampl_off, 1.0)
        # Episodes start where the calibration found the patient untreated: the device has been
        # sensing before the episode, so nothing reacts to a start-up transient.
        self.level_off_var = np.nan_to_num(np.nanvar(zoff, axis=1), nan=0.0)
        zcal = z[:, int(0.5 / self.dt_s) + 1 :]
        with np.errstate(invalid="ignore"):
            self.calibration_range = np.stack(
                [np.nanmin(zcal, axis=1), np.nanmax(zcal, axis=1)], axis=1
            ) / np.abs(self.level_off[:, None])
        """(n, 2): the measured biomarker's range over the calibration (its first 0.5 s left
        out), in units of ``level_off``: where an episode's first estimates must lie."""
        self.estimator = Estimator(
            self.arx, self.oscillator, initial_level=self.level_off, initial_var=self.level_off_var
        )
        self._calibrate_detector(lfp, off)
        # Scoring side (ground truth, never shown to the controller).
        toff = np.where(off, truth, np.nan)
        self.truth_off = np.nanmean(toff, axis=1)
        soff = np.nanmean(np.where(off, symptom, np.nan), axis=1)
        self.symptom_off = np.where(np.isfinite(soff) & (soff > 0), soff, 1.0)

    def _calibrate_detector(self, lfp: np.ndarray, off: np.ndarray) -> None:
        """The detector's thresholds from the calibration's sensed LFP ``(n, steps, spp)``
        in its unstimulated periods ``off`` ``(n, steps)``, as a clinician sets them from
        baseline recordings; never from the truth."""
        if self.detector is not None:
            quiet = off[:, :, None] & np.isfinite(lfp)
            thr = self.detector.calibrate(np.where(quiet, lfp, np.nan).reshape(self.n, -1))
            t = np.stack([thr[f] for f in self.detector.feature_names], axis=1)
            self._det_thresholds = np.where(t > 0, t, np.nan)  # (n, F); the observation's unit

    # ---- the loop ----------------------------------------------------------------------
    @property
    def obs_dim(self) -> int:
        return (
            6
            + self.limits.n_channels
            + self.detector_obs_dim
            + self.program_obs_dim
            + self.memory_obs_dim
        )

    @property
    def memory_obs_dim(self) -> int:
        """Observation entries the device's memory of its own delivery adds (``memory``):
        the dose over two horizons and the time since stimulation was last on, and with a
        detector its detection rate and the time since its last onset."""
        if not self.memory:
            return 0
        return len(MEMORY_DOSE_TAU_S) + 1 + (0 if self.detector is None else 2)

    # ---- memory of the device's own delivery (device-side quantities only) --------------
    def _memory_reset(self) -> None:
        n = self.n
        self._dose = np.zeros((n, len(MEMORY_DOSE_TAU_S)))
        self._since_on = np.full(n, MEMORY_SINCE_CAP_PERIODS)
        self._det_rate = np.zeros(n)
        self._since_onset = np.full(n, MEMORY_SINCE_CAP_PERIODS)
        self._was_detected = np.zeros(n, dtype=bool)
        self._memory_obs = np.zeros((n, self.memory_obs_dim if self.memory else 0))

    def _memory_step(self, u: np.ndarray) -> None:
        """One period of the memory after command ``u`` was applied (and, with a detector,
        after the detector ran on this period): exponential averages
        ``m <- m + a (x - m)``, ``a = 1 - exp(-dt / tau)``, of the applied total over the
        window's top total, and of the detection flag; period counters since stimulation was
        last on and since the last detection onset, saturating at ``MEMORY_SINCE_CAP_S``."""
        if not self.memory:
            return
        x = np.sum(u, axis=1) / self._top_sum
        for k, tau in enumerate(MEMORY_DOSE_TAU_S):
            a = memory_rate(self.dt_s, tau)
            self._dose[:, k] = self._dose[:, k] + a * (x - self._dose[:, k])
        on = np.sum(u, axis=1) > 0
        self._since_on = np.where(
            on, 0.0, np.minimum(self._since_on + 1.0, MEMORY_SINCE_CAP_PERIODS)
        )
        cols = [self._dose, since_entry(self._since_on, self.dt_s)[:, None]]
        if self.detector is not None:
            det = np.asarray(self.detection.detected, dtype=bool)
            a = memory_rate(self.dt_s, MEMORY_DETECT_TAU_S)
            self._det_rate = self._det_rate + a * (det.astype(float) - self._det_rate)
            onset = det & ~self._was_detected
            self._was_detected = det.copy()
            self._since_onset = np.where(
                onset, 0.0, np.minimum(self._since_onset + 1.0, MEMORY_SINCE_CAP_PERIODS)
            )
            cols += [self._det_rate[:, None], since_entry(self._since_onset, self.dt_s)[:, None]]
        self._memory_obs = np.concatenate(cols, axis=1)

    @property
    def program_obs_dim(self) -> int:
        """Observation entries the program adds: its lower and upper limit per channel."""
        return 0 if self.program is None else 2 * self.limits.n_channels

    @property
    def program_obs_index(self) -> int | None:
        """Where the programmed window starts in the observation (None: no program): the
        lower limits at ``[i, i + C)``, the upper limits at ``[i + C, i + 2C)``, in mA."""
        return None if self.program is None else 6 + self.limits.n_channels + self.detector_obs_dim

    def set_program(self, program) -> None:
        """Give the patients their programs (a :class:`~neuromod.programming.Program` with
        one row per patient, in this loop's order; None: none)."""
        if program is not None:
            if list(program.patient_ids) != list(self.ids):
                raise ValueError(
                    f"the program is for patients {program.patient_ids}, the loop holds {self.ids}"
                )
            if program.upper_ma.shape != (self.n, self.limits.n_channels):
                raise ValueError(
                    f"the program's window has shape {program.upper_ma.shape}, "
                    f"expected {(self.n, self.limits.n_channels)}"
                )
            self._program_obs = np.concatenate(
                [np.asarray(program.lower_ma, float), np.asarray(program.upper_ma, float)], axis=1
            )
        self.program = program

    @property
    def detector_obs_dim(self) -> int:
        """Observation entries the detector adds: its flag, valid, and each feature."""
        return 0 if self.detector is None else 2 + len(self.detector.feature_names)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """New episode for every patient; the first observation ``(n, obs_dim)``."""
        z = self.patients.reset(seed=seed)
        self.estimator.reset()
        self.applied = np.zeros((self.n, self.limits.n_channels))
        self._was_on = np.zeros(self.n, dtype=bool)
        self.measured = np.asarray(z, dtype=float)[:, 0].copy()
        self.estimate = self.estimator.update(z, self.patients.lfp, self.applied)
        if self.detector is not None:
            self.detector.reset()
            self._detect(self.applied)
        self._memory_reset()
        self._memory_step(self.applied)
        return self.observation()

    def _detect(self, u: np.ndarray) -> None:
        """Run the detector on this period's sensed LFP, blanked where stimulation was on."""
        on = np.sum(u, axis=1) > 0
        lfp = self.patients.lfp
        self.detection = self.detector.step(np.where(on[:, None], np.nan, lfp))
        d = self.detection
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = d.features / self._det_thresholds
        self._det_obs = np.concatenate(
            [d.detected.astype(float)[:, None], d.valid.astype(float)[:, None], rel], axis=1
        )

    def step(self, applied_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance one period under the shielded amplitude; ``(obs, reward, cost, info)``."""
        u = np.asarray(applied_ma, dtype=float).reshape(self.n, self.limits.n_channels)
        u = np.clip(np.nan_to_num(u, nan=0.0), self.limits.lower_ma, self.limits.upper_ma)
        z = self.patients.step(u)
        self.applied = u
        self.measured = np.asarray(z, dtype=float)[:, 0].copy()
        self.estimate = self.estimator.update(z, self.patients.lfp, u)
        if self.detector is not None:
            self._detect(u)
        self._memory_step(u)
        truth = self.patients.truth
        symptom = truth.symptom if truth.symptom is not None else truth.biomarker[:, 0]
        s = symptom / self.symptom_off
        energy = self.limits.teed_uj_per_s(u) / self.teed_ref
        side = np.any(u > self.patients.side_effect_threshold_ma[:, None], axis=1).astype(float)
        floor = self.scoring.over_suppression_floor
        over = (s < floor).astype(float) if floor > 0 else np.zeros(self.n)
        reward = -s - self.scoring.energy_weight * energy
        channels = [energy, side, over]
        if self.stimulation_on_ma is not None:
            on = np.any(u > self.stimulation_on_ma, axis=1)
            channels.append((on & ~self._was_on).astype(float))
            self._was_on = on
        cost = np.stack(channels, axis=1)
        info = {
            "biomarker_norm": truth.biomarker[:, 0] / self.truth_off,
            "symptom_norm": s,
            "measured": z[:, 0],
            "teed_uj_per_s": self.limits.teed_uj_per_s(u),
        }
        if "seizure" in truth.extra:  # scoring side (ground truth)
            info["seizure"] = np.asarray(truth.extra["seizure"], dtype=bool)
        if self.detection is not None:  # device side
            info["detected"] = self.detection.detected.copy()
            info["detection_onset"] = self.detection.onset.copy()
        return self.observation(), reward, cost, info

    def observation(self) -> np.ndarray:
        """What the device knows, normalised, float32, never NaN: ``(n, obs_dim)``."""
        e = self.estimate
        return self._observation_one(e) if self.n == 1 else self._observation_rows(e)

    def _observation_rows(self, e: Estimate) -> np.ndarray:
        """:meth:`observation` for any number of patients, as array expressions."""
        obs = np.concatenate(
            [
                (e.level / self.level_off)[:, None],
                (np.sqrt(np.maximum(e.level_var, 0.0)) / np.abs(self.level_off))[:, None],
                (e.amplitude / self.rhythm_off)[:, None],
                np.cos(e.phase)[:, None],
                np.sin(e.phase)[:, None],
                self.applied / np.maximum(self.limits.upper_ma, 1e-9),
                e.used_biomarker.astype(float)[:, None],
                *([] if self.detector is None else [self._det_obs]),
                *([] if self.program is None else [self._program_obs]),
                *([self._memory_obs] if self.memory else []),
            ],
            axis=1,
        )
        return np.clip(
            np.nan_to_num(obs, nan=0.0, posinf=OBS_BOUND, neginf=-OBS_BOUND), -OBS_BOUND, OBS_BOUND
        ).astype(np.float32)

    def _observation_one(self, e: Estimate) -> np.ndarray:
        """:meth:`observation` for one patient (a device's case) in Python floats: the same
        values bit for bit (IEEE division and square root, numpy's cos and sin), in a quarter
        of the time of the array expression on one row."""
        off = float(self.level_off[0])
        c, s = float(np.cos(e.phase)[0]), float(np.sin(e.phase)[0])
        upper = self.limits.upper_ma
        vals = [
            float(e.level[0]) / off,
            math.sqrt(max(float(e.level_var[0]), 0.0)) / abs(off),
            float(e.amplitude[0]) / float(self.rhythm_off[0]),
            c,
            s,
            *(float(a) / max(float(h), 1e-9) for a, h in zip(self.applied[0], upper, strict=True)),
            1.0 if e.used_biomarker[0] else 0.0,
        ]
        if self.detector is not None:
            vals.extend(float(v) for v in self._det_obs[0])
        if self.program is not None:
            vals.extend(float(v) for v in self._program_obs[0])
        if self.memory:
            vals.extend(float(v) for v in self._memory_obs[0])
        return np.array([[_bounded(v) for v in vals]], dtype=np.float32)


def _bounded(v: float) -> float:
    """One observation entry as ``observation`` makes it: NaN -> 0, then clipped to
    +-OBS_BOUND (which also takes +-inf to the bound)."""
    if v != v:
        return 0.0
    return min(max(v, -OBS_BOUND), OBS_BOUND)


OBS_BOUND = 100.0
"""Observations are clipped to +-OBS_BOUND (a guard; normalised values sit near 0-3)."""


def _spectral_peak(lfp: np.ndarray, fs: float, lo: float = 2.0, hi: float = 30.0) -> np.ndarray:
    """(n,): the frequency of the largest Welch-spectrum peak in [lo, hi] Hz, per row."""
    from scipy.signal import welch

    x = np.nan_to_num(lfp - np.nanmean(lfp, axis=1, keepdims=True))
    f, p = welch(x, fs=fs, nperseg=min(x.shape[1], int(4 * fs)), axis=1)
    band = (f >= lo) & (f <= hi)
    return f[band][np.argmax(p[:, band], axis=1)]
