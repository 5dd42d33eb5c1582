"""The protocol every simulated patient follows, and the machinery they share.

A model holds a *batch* of patients. One :meth:`PatientModel.step` advances every patient by
one control period ``dt_s`` under the applied stimulation amplitude (mA, shape
``(n_patients, n_channels)``) and returns the *measured* biomarker ``z`` (shape
``(n_patients, n_biomarkers)``, NaN where the sensor dropped out). The sensed LFP samples of
the period are in :attr:`PatientModel.lfp`. The noise-free quantities are in
:attr:`PatientModel.truth`; they are for scoring and plots only and never pass through the
sensor.

Randomness: patient ``k`` of a model built with ``seed=s`` draws its parameters and all of
its noise from ``numpy.random.default_rng([s, k])``, so a patient behaves the same whether it
is simulated alone (``patient_ids=[k]``) or inside a batch, and the same seed gives the same
trajectories bit for bit.

To add a model, subclass :class:`PatientModel` and implement the four hooks
``_draw_params``, ``_reset_state``, ``_advance`` and ``_make_feature``
(see ``docs/patient_models.md`` for a worked example).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from patient_models.noise import NoiseBank
from patient_models.sensor import Sensor


class Feature(Protocol):
    """A causal, stateful biomarker extractor, computed the way a device would."""

    def reset(self) -> None: ...

    def __call__(self, lfp: np.ndarray) -> np.ndarray:
        """One period's LFP samples ``(n, samples)`` -> biomarker ``(n, n_biomarkers)``."""
        ...


@dataclass
class Truth:
    """Ground truth of the last period, for scoring only (the device never sees it)."""

    biomarker: np.ndarray
    """(n_patients, n_biomarkers): the biomarker computed from the noise-free LFP."""
    lfp: np.ndarray
    """(n_patients, samples_per_period): the noise-free LFP samples."""
    symptom: np.ndarray | None = None
    """(n_patients,): the model's symptom proxy, where it has one."""
    dropout: np.ndarray | None = None
    """(n_patients,) bool: the sensor lost this period."""
    artifact: np.ndarray | None = None
    """(n_patients,) bool: the sensor injected a transient artifact this period."""
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Model-specific ground truth (e.g. ``seizure`` for the Epileptor)."""


class PatientModel:
    """A batch of simulated patients under stimulation. Subclass to add a model."""

    name: ClassVar[str] = ""
    biomarker_names: ClassVar[tuple[str, ...]] = ("biomarker",)
    biomarker_unit: ClassVar[str] = ""
    lfp_unit: ClassVar[str] = "a.u."
    """The unit of :attr:`lfp` (``V``, ``mV`` or ``uV`` for a model of a recorded voltage);
    ``a.u.`` where the LFP is in the model's own units, as for every built-in model. Logs
    and exports carry it (an export writes a voltage only where this is one)."""
    description: ClassVar[str] = ""
    default_dt_s: ClassVar[float] = 0.02
    default_lfp_rate_hz: ClassVar[float] = 500.0
    reference_amplitude_ma: ClassVar[float] = 2.5
    """The continuous-stimulation amplitude the docs, tests and benchmarks call "stimulated"."""

    def __init__(
        self,
        n_patients: int = 1,
        seed: int = 0,
        *,
        dt_s: float | None = None,
        lfp_rate_hz: float | None = None,
        n_channels: int = 1,
        sensor: Sensor | None = None,
        variability: bool = False,
        patient_ids: list[int] | np.ndarray | None = None,
        param_scale: dict[str, float | Sequence[float] | np.ndarray] | None = None,
        **overrides: Any,
    ) -> None:
        if patient_ids is None:
            patient_ids = np.arange(n_patients)
        patient_ids = np.asarray(patient_ids, dtype=np.int64)
        if patient_ids.ndim != 1 or len(patient_ids) < 1:
            raise ValueError("patient_ids must be a non-empty 1-D list of integers")
        self.n_patients = len(patient_ids)
        self.patient_ids = patient_ids
        self.seed = int(seed)
        self.dt_s = float(dt_s if dt_s is not None else self.default_dt_s)
        self.lfp_rate_hz = float(
            lfp_rate_hz if lfp_rate_hz is not None else self.default_lfp_rate_hz
        )
        spp = self.dt_s * self.lfp_rate_hz
        if self.dt_s <= 0 or abs(spp - round(spp)) > 1e-9 or round(spp) < 1:
            raise ValueError(
                f"dt_s * lfp_rate_hz must be a positive whole number of samples, got {spp}"
            )
        self.samples_per_period = int(round(spp))
        self.n_channels = int(n_channels)
        self.variability = bool(variability)
        self.sensor = sensor if sensor is not None else Sensor()
        # Patient k's generator: its parameters first, then its noise, in a fixed order.
        self._rngs = [np.random.default_rng([self.seed, int(k)]) for k in patient_ids]
        self.params: dict[str, np.ndarray] = self._draw_params(self._rngs, variability, overrides)
        unknown = (set(overrides) | set(param_scale or {})) - set(self.params)
        if unknown:
            raise ValueError(
                f"unknown parameter(s) for {self.name!r}: {sorted(unknown)}; "
                f"known: {sorted(self.params)}"
            )
        # A population shifted away from the one drawn (robustness checks): each patient's
        # drawn (or overridden) value times the factor, so the cohort's spread is kept. A
        # factor is one number for every patient, or one per patient of the batch, in
        # ``patient_ids`` order (domain randomisation draws one per training patient).
        self.param_scale: dict[str, float | np.ndarray] = {}
        for key, value in (param_scale or {}).items():
            factor = np.array(value, dtype=float)
            if factor.ndim not in (0, 1) or (
                factor.ndim == 1 and factor.shape != (self.n_patients,)
            ):
                raise ValueError(
                    f"param_scale.{key} must be one number or one per patient "
                    f"({self.n_patients}), got shape {factor.shape}"
                )
            if not np.all(np.isfinite(factor) & (factor > 0)):
                bad = factor if factor.ndim == 0 else factor[~(np.isfinite(factor) & (factor > 0))]
                raise ValueError(f"param_scale.{key} must be positive and finite, got {bad}")
            drawn = self.params[key]
            if factor.ndim == 0:
                self.param_scale[key] = float(factor)
                self.params[key] = drawn * float(factor)
            else:
                self.param_scale[key] = factor
                self.params[key] = drawn * factor.reshape((-1,) + (1,) * (drawn.ndim - 1))
        self.side_effect_threshold_ma: np.ndarray = self.params.get(
            "side_effect_threshold_ma", np.full(self.n_patients, np.inf)
        )
        self.noise = NoiseBank(self._rngs)
        self._truth_feature = self._make_feature()
        self._sensed_feature = self._make_feature()
        self.lfp_ref_rms = np.ones(self.n_patients)
        self.t_s = 0.0
        self.lfp = np.zeros((self.n_patients, self.samples_per_period))
        self.truth: Truth | None = None

    # ---- hooks a model implements ------------------------------------------------------
    def _draw_params(
        self, rngs: list[np.random.Generator], variability: bool, overrides: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        """Per-patient parameters, each an array of shape ``(n_patients, ...)``.

        Draw from ``rngs[k]`` for patient ``k`` (nominal values when ``variability`` is
        False); apply ``overrides`` (scalars broadcast to every patient). Include
        ``side_effect_threshold_ma`` where the model has a side-effect threshold.
        """
        raise NotImplementedError

    def _reset_state(self) -> None:
        """Initialise the dynamics (burn in past transients) and set ``lfp_ref_rms``."""
        raise NotImplementedError

    def _advance(self, amplitude_ma: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Advance one period; return the clean LFP ``(n, samples)`` and the symptom or None."""
        raise NotImplementedError

    def _make_feature(self) -> Feature:
        """A fresh device-style biomarker extractor (one serves truth, one the sensor)."""
        raise NotImplementedError

    def _truth_extra(self) -> dict[str, np.ndarray]:
        """Model-specific ground truth for :attr:`Truth.extra` (optional)."""
        return {}

    # ---- the protocol ------------------------------------------------------------------
    @property
    def n_biomarkers(self) -> int:
        return len(self.biomarker_names)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode (same patients); reseed the noise when ``seed`` is given."""
        if seed is not None:
            self._rngs[:] = [
                np.random.default_rng([self.seed, int(k), int(seed)]) for k in self.patient_ids
            ]
            self.noise = NoiseBank(self._rngs)
        self._truth_feature.reset()
        self._sensed_feature.reset()
        self.t_s = 0.0
        self._reset_state()
        return self.step(np.zeros((self.n_patients, self.n_channels)))

    def step(self, amplitude_ma: np.ndarray) -> np.ndarray:
        """Advance one control period under ``amplitude_ma``; return the measured biomarker."""
        amp = np.asarray(amplitude_ma, dtype=float)
        if amp.ndim == 0:
            amp = np.full((self.n_patients, self.n_channels), float(amp))
        elif amp.ndim == 1 and self.n_channels == 1 and amp.shape[0] == self.n_patients:
            amp = amp[:, None]
        if amp.shape != (self.n_patients, self.n_channels):
            raise ValueError(
                f"amplitude_ma must have shape {(self.n_patients, self.n_channels)}, got {amp.shape}"
            )
        if not np.all(np.isfinite(amp)) or np.any(amp < 0):
            raise ValueError("amplitude_ma must be finite and non-negative")
        clean, symptom = self._advance(amp)
        self.t_s += self.dt_s
        sensed, dropout, artifact = self.sensor.measure(
            clean, amp, self.lfp_ref_rms, self.noise, self.lfp_rate_hz, self.t_s
        )
        truth_bm = self._truth_feature(clean)
        # The device's filters keep running through a dropout, fed nothing (zeros).
        z = self._sensed_feature(np.where(dropout[:, None], 0.0, sensed))
        z = np.where(dropout[:, None], np.nan, z)
        self.lfp = sensed
        self.truth = Truth(
            biomarker=truth_bm,
            lfp=clean,
            symptom=symptom,
            dropout=dropout,
            artifact=artifact,
            extra=self._truth_extra(),
        )
        return z

    def settle_features(self, lfp: np.ndarray) -> None:
        """Feed one period of clean LFP ``(n, samples)`` to the device's biomarker filters
        (the truth's and the sensor's) without measuring: the documented warm-up hook. A
        model whose filters need to settle calls it from ``_reset_state`` for a short
        unstimulated burn-in, so the first period's biomarker is the untreated level rather
        than a filter rising from zero (a device senses continuously before an episode)."""
        self._truth_feature(lfp)
        self._sensed_feature(lfp)

    def info(self) -> dict[str, Any]:
        """What the model reports about itself: biomarker names, unit, band, rates."""
        return {
            "name": self.name,
            "description": self.description,
            "biomarker_names": list(self.biomarker_names),
            "biomarker_unit": self.biomarker_unit,
            "dt_s": self.dt_s,
            "lfp_rate_hz": self.lfp_rate_hz,
            "lfp_unit": self.lfp_unit,
            "samples_per_period": self.samples_per_period,
            "n_patients": self.n_patients,
            "n_channels": self.n_channels,
            "band_hz": self.band_hz().tolist(),
        }

    def band_hz(self) -> np.ndarray:
        """(n_patients, 2): each patient's sensing band in Hz (NaN where the model has none)."""
        return np.full((self.n_patients, 2), np.nan)


def per_patient(
    rngs: list[np.random.Generator],
    nominal: float,
    rel_sd: float,
    variability: bool,
    low: float | None = None,
    high: float | None = None,
) -> np.ndarray:
    """One parameter for every patient: nominal, or nominal * (1 + rel_sd * N(0, 1)), clipped."""
    if not variability or rel_sd == 0:
        return np.full(len(rngs), float(nominal))
    v = np.array([nominal * (1.0 + rel_sd * g.standard_normal()) for g in rngs])
    return np.clip(v, low if low is not None else -np.inf, high if high is not None else np.inf)


def apply_overrides(
    params: dict[str, np.ndarray], overrides: dict[str, Any], n_patients: int
) -> dict[str, np.ndarray]:
    """Replace drawn parameters by user overrides (a scalar, or one value per patient)."""
    for key, value in overrides.items():
        if key in params:
            arr = np.asarray(value, dtype=float)
            params[key] = np.broadcast_to(arr, params[key].shape).astype(float).copy()
    return params
