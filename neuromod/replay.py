"""Replay a recorded LFP through the device side, open loop: what each controller would have
commanded. ``neuromod replay RECORDING --scenario S`` calls :func:`replay`.

**The outcome under stimulation is NOT observed.** The recording does not respond to the
commands: every controller sees the same recorded samples whatever it commands, so a replay
shows what a controller *would have commanded* on this signal (amplitude over time, stim-on
periods, energy, shield interventions, the hard-limit audit) and nothing about what the
stimulation would have done to the signal or to the patient. See ``docs/replay.md``.

Pipeline (every step is the device's own code, unchanged):

1. :func:`neuromod.data.read_recording` reads the file (iEEG-BIDS or NWB); one LFP channel
   is replayed (``lfp_channel``; default the first), converted from volts to microvolts.
2. Sensing: :class:`RecordedPatient` (a :class:`patient_models.PatientModel`) returns the
   next control period of recorded samples whatever the amplitude, and computes the device's
   biomarker from them with :class:`patient_models.features.BandPower` in a band of
   +-:data:`HALF_WIDTH_HZ` around the recording's beta peak (Welch, :data:`BETA_BAND_HZ`), the
   way the simulated beta models' sensors do. No sensor model is applied: the recording
   already carries its own noise, artifacts and dropouts.
3. Calibration: :class:`neuromod.loop.PatientLoop`'s calibration (:class:`ReplayLoop`)
   consumes the first ``estimator.calibration_s`` of the recording (at least 200 control
   periods) and identifies the device's models from it, with one change: the input is the
   stimulation the recording says was delivered (0 mA for a recording without any), not a
   titration probe the recording never received. Without recorded stimulation the identified
   stimulation gain is therefore 0: the estimator tracks the recording with its ARX model of
   the *unstimulated* dynamics, and its normalisation (the "untreated level" the thresholds
   are fractions of) is the recording's median feature over that stretch.
4. Replay: every controller of the scenario's ``[compare]`` (``learned`` only with a
   checkpoint) starts at the same period after the calibration, with the device's filters
   warmed on the recording before that point, and runs to the end of the recording: the
   observation (:meth:`PatientLoop.observation`), the controller's proposal, then
   :class:`safety.Shield` with the scenario's limits, ramping from the previous applied
   command (the safe default at the start). The applied commands are audited with
   :func:`safety.audit.count_violations`.

There is no ground truth: the summary has no field that needs one (biomarker % of off,
symptom, time in window, side effects, over-suppression, reward, budgets): they are absent,
not zero.
"""

from __future__ import annotations

import csv
import datetime as _dt
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from neuromod.detection import DetectorConfig, SeizureDetector, true_runs
from neuromod.estimation import Estimator, fit_oscillator, identify_arx
from neuromod.loop import PatientLoop, Scoring
from patient_models.base import PatientModel, Truth
from patient_models.features import BandPower
from safety import StimulationLimits

BETA_BAND_HZ = (13.0, 30.0)
"""Where the beta peak is looked for (Welch spectrum of the whole channel)."""
HALF_WIDTH_HZ = 2.5
"""The sensing band is the peak +- this (a Percept-style ~5 Hz band)."""
UV_PER_V = 1e6
"""Volt channels are replayed in microvolts (the feature is then in uV^2)."""
WARMUP_S = 2.0
"""The device's filters are fed up to this much recording before the replay's first period."""
STIM_ON_FRACTION = 0.1
"""A period is stim-on when an applied amplitude exceeds this x the cDBS amplitude (as the
runner's ``stimulation_time_pct``)."""
MAX_ONSETS = 500
"""At most this many stim-on onsets are listed per controller in summary.json."""
SUMMARY_NAME = "summary.json"
COMMANDS_NAME = "commands.csv"
MARKDOWN_NAME = "replay.md"

OUTCOME_NOT_OBSERVED = (
    "The outcome under stimulation is NOT observed: the recording does not respond to the "
    "commands. These numbers say what each controller would have commanded on this recorded "
    "signal (open loop), not what the stimulation would have done."
)
"""The statement every replay output carries (summary.json, replay.md, the CLI)."""


class ReplayError(ValueError):
    """A recording or scenario that cannot be replayed (one line: what, and what is allowed)."""


# ---- the recorded patient ------------------------------------------------------------------
def beta_peak_hz(x: np.ndarray, sfreq: float, band: tuple[float, float] = BETA_BAND_HZ) -> float:
    """The frequency of the largest Welch-spectrum value of ``x`` in ``band`` Hz."""
    from scipy.signal import welch

    x = np.asarray(x, dtype=float)
    x = np.nan_to_num(x - np.nanmean(x))
    f, p = welch(x, fs=sfreq, nperseg=min(len(x), int(round(4 * sfreq))))
    sel = (f >= band[0]) & (f <= band[1])
    if not np.any(sel):
        raise ReplayError(
            f"the recording's spectrum has no bin in {band[0]:g}-{band[1]:g} Hz "
            f"(sampling rate {sfreq:g} Hz)"
        )
    return float(f[sel][np.argmax(p[sel])])


class RecordedPatient(PatientModel):
    """One "patient" that is a recorded LFP channel: :meth:`step` returns the next control
    period of recorded samples whatever the amplitude (the recording does not respond).

    The device's biomarker is :class:`BandPower` in ``band_hz``; the sensor is bypassed (the
    recording carries its own noise). ``truth.biomarker`` is NaN: there is no ground truth.
    ``start_period`` is where :meth:`reset` rewinds to; the filters are first fed up to
    :data:`WARMUP_S` of the recording before it.
    """

    name: ClassVar[str] = "recorded"
    biomarker_names: ClassVar[tuple[str, ...]] = ("beta_power",)
    biomarker_unit: ClassVar[str] = "uV^2"
    description: ClassVar[str] = "A recorded LFP channel, replayed; it ignores the stimulation"

    def __init__(
        self,
        samples: np.ndarray,
        sfreq: float,
        band_hz: tuple[float, float],
        *,
        dt_s: float,
        n_channels: int = 1,
        lfp_unit: str = "uV",
    ) -> None:
        self.lfp_unit = str(lfp_unit)  # the recording's, as replayed (volts become uV)
        self._samples = np.asarray(samples, dtype=float).reshape(-1)
        self._band = np.asarray(band_hz, dtype=float).reshape(2)
        self.start_period = 0
        self._cursor = 0
        super().__init__(n_patients=1, seed=0, dt_s=dt_s, lfp_rate_hz=sfreq, n_channels=n_channels)
        self.n_periods = len(self._samples) // self.samples_per_period

    def _draw_params(self, rngs, variability, overrides) -> dict[str, np.ndarray]:
        return {}

    def _make_feature(self) -> BandPower:
        return BandPower(self._band[None, :], self.lfp_rate_hz)

    def band_hz(self) -> np.ndarray:
        return self._band[None, :].copy()

    def _period(self, k: int) -> np.ndarray:
        spp = self.samples_per_period
        if not 0 <= k < self.n_periods:
            raise ReplayError(f"period {k} is outside the recording ({self.n_periods} periods)")
        return self._samples[k * spp : (k + 1) * spp][None, :]

    def _reset_state(self) -> None:
        self._cursor = self.start_period
        warm = min(self.start_period, int(round(WARMUP_S / self.dt_s)))
        for k in range(self.start_period - warm, self.start_period):
            x = self._period(k)
            self.settle_features(np.where(np.isfinite(x), x, 0.0))  # a dropout feeds zeros
        finite = self._samples[np.isfinite(self._samples)]
        rms = float(np.sqrt(np.mean(finite**2))) if finite.size else 1.0
        self.lfp_ref_rms = np.array([rms if rms > 0 else 1.0])

    def _advance(self, amplitude_ma: np.ndarray) -> tuple[np.ndarray, None]:
        x = self._period(self._cursor)
        self._cursor += 1
        return x, None

    def step(self, amplitude_ma: np.ndarray) -> np.ndarray:
        """The next recorded period (the amplitude is checked, then ignored); the device's
        biomarker from it, NaN where the recording has NaN samples (a dropout)."""
        amp = np.asarray(amplitude_ma, dtype=float).reshape(1, self.n_channels)
        if not np.all(np.isfinite(amp)) or np.any(amp < 0):
            raise ValueError("amplitude_ma must be finite and non-negative")
        x, _ = self._advance(amp)
        self.t_s += self.dt_s
        lost = ~np.isfinite(x).all(axis=1)
        z = self._sensed_feature(np.where(np.isfinite(x), x, 0.0))
        z = np.where(lost[:, None], np.nan, z)
        self.lfp = x.copy()
        self.truth = Truth(
            biomarker=np.full((1, 1), np.nan),
            lfp=x.copy(),
            symptom=None,
            dropout=lost,
            artifact=np.zeros(1, dtype=bool),
        )
        return z


class ReplayLoop(PatientLoop):
    """:class:`PatientLoop` around a :class:`RecordedPatient`: its estimator, observation and
    step unchanged. The calibration is PatientLoop's on the first ``calibration_s`` of the
    recording, with one difference: the input the models are identified against is the
    stimulation the recording says was *delivered* (``delivered_ma``, total mA per period;
    zeros for a recording without stimulation) instead of a titration probe, which the
    recording never received (fitting against a probe would identify a spurious gain from
    chance correlation between the probe and the recorded beta)."""

    def __init__(
        self,
        patients: RecordedPatient,
        *,
        limits: StimulationLimits,
        calibration_s: float,
        scoring: Scoring | None = None,
        delivered_ma: np.ndarray | None = None,
        detector: DetectorConfig | None = None,
    ) -> None:
        self.delivered_ma = delivered_ma
        if detector is not None:
            self.detector = SeizureDetector(detector, 1, patients.lfp_rate_hz, patients.dt_s)
        self.patients = patients
        self.n = 1
        self.ids = [0]
        self.seed = 0
        self.limits = limits
        if self.limits.n_channels != patients.n_channels:
            raise ValueError("limits.n_channels must match the patient model's channels")
        self.dt_s = patients.dt_s
        self.scoring = scoring or Scoring()
        ref = np.clip(
            np.full(limits.n_channels, patients.reference_amplitude_ma),
            limits.lower_ma,
            limits.upper_ma,
        )
        self.teed_ref = float(limits.teed_uj_per_s(ref))
        self.reference_ma = ref
        with warnings.catch_warnings():  # an all-NaN stretch (a long dropout): empty means
            warnings.simplefilter("ignore", RuntimeWarning)
            self._calibrate(calibration_s)
        self.applied = np.zeros((1, limits.n_channels))
        self.estimate = None

    def _calibrate(self, calibration_s: float) -> None:
        m = self.patients
        dt = self.dt_s
        steps = calibration_periods(calibration_s, dt) - 1
        m.start_period = 0
        m.reset(seed=0)  # consumes period 0, as PatientLoop's calibration does
        z = np.empty((1, steps))
        lfp = np.empty((1, steps, m.samples_per_period))
        for t in range(steps):
            z[:, t] = m.step(np.zeros((1, self.limits.n_channels)))[:, 0]
            lfp[:, t] = m.lfp
        u = np.zeros((1, steps))
        if self.delivered_ma is not None:
            u[0] = np.nan_to_num(np.asarray(self.delivered_ma, float)[1 : steps + 1], nan=0.0)
        off = (u == 0) & (np.arange(steps) > int(0.5 / dt))
        self.arx = identify_arx(z, u)
        zoff = np.where(off, z, np.nan)
        self.level_off = np.nanmedian(zoff, axis=1)
        self.level_off = np.where(
            np.isfinite(self.level_off) & (np.abs(self.level_off) > 0), self.level_off, 1.0
        )
        f0 = m.band_hz().mean(axis=1)
        flat = lfp.reshape(1, -1)
        n_fit = min(flat.shape[1], int(6.0 * m.lfp_rate_hz))
        self.oscillator = fit_oscillator(flat[:, -n_fit:], m.lfp_rate_hz, f0)
        ampl_off = np.sqrt(self.oscillator.q_var / np.maximum(1 - self.oscillator.damping**2, 1e-9))
        self.rhythm_off = np.where(ampl_off > 0, ampl_off, 1.0)
        self.level_off_var = np.nan_to_num(np.nanvar(zoff, axis=1), nan=0.0)
        zcal = z[:, int(0.5 / dt) + 1 :]
        with np.errstate(invalid="ignore"):
            self.calibration_range = np.stack(
                [np.nanmin(zcal, axis=1), np.nanmax(zcal, axis=1)], axis=1
            ) / np.abs(self.level_off[:, None])
        self.estimator = Estimator(
            self.arx, self.oscillator, initial_level=self.level_off, initial_var=self.level_off_var
        )
        self._calibrate_detector(lfp, off)
        # No ground truth: the scoring side's levels are unknown.
        self.truth_off = np.full(1, np.nan)
        self.symptom_off = np.ones(1)


def calibration_periods(calibration_s: float, dt_s: float) -> int:
    """Periods the calibration consumes: PatientLoop's steps plus the reset's first one."""
    return max(200, int(round(calibration_s / dt_s))) + 1


# ---- the replay ----------------------------------------------------------------------------
@dataclass
class ControllerTrace:
    """One controller's replay, step by step."""

    name: str
    proposed: np.ndarray
    """(steps, C) mA"""
    applied: np.ndarray
    """(steps, C) mA"""
    estimate: np.ndarray
    """(steps,) the observation's level (fraction of the calibration's level), after each step"""
    intervened: np.ndarray
    distance: np.ndarray
    reasons: list[list[str]]
    violations: dict[str, int]
    params: dict[str, Any] = field(default_factory=dict)
    detected: np.ndarray | None = None
    """(steps,) bool: the device's seizure-detector flag (with a ``[detector]`` only)."""


@dataclass
class ReplayResult:
    run_dir: Path
    summary: dict[str, Any]
    report: tuple[Path, Path] | None = None
    report_error: str | None = None


def load_for_replay(path: Any, lfp_channel: str | None = None):
    """``(recording, channel index)``; :class:`ReplayError` for an unreadable recording or one
    without an LFP channel."""
    from neuromod.data import RecordingError, read_recording

    try:
        rec = read_recording(path, lfp_channels=[lfp_channel] if lfp_channel else None)
    except RecordingError as e:
        raise ReplayError(str(e)) from None
    if rec.lfp.shape[0] < 1:
        raise ReplayError(f"{rec.source}: no LFP channel")
    return rec, 0


def _control_period(s: Any, sfreq: float) -> float:
    """The scenario's control period rounded to a whole number of recorded samples."""
    dt = float(s.patients.dt_s or PatientModel.default_dt_s)
    spp = max(1, int(round(dt * sfreq)))
    return spp / float(sfreq)


def replay(
    recording: Any,
    s: Any,
    out_dir: Path,
    *,
    lfp_channel: str | None = None,
    checkpoint: Path | None = None,
    report: bool = True,
    program: Any = None,
) -> ReplayResult:
    """Replay ``recording`` (a path :func:`neuromod.data.read_recording` reads) through the
    device side of scenario ``s`` (a :class:`neuromod.scenario.Scenario`) and write the run
    directory ``out_dir`` (see ``docs/replay.md``). :class:`ReplayError` for a walker
    scenario, a recording without an LFP channel or one too short.

    ``program``: the recorded patient's :class:`~neuromod.programming.Program` (one row):
    the shield enforces its upper limit, the clinical controllers take their settings from
    it and the observation carries its window, as in a programmed run (a learned policy
    trained on a programmed cohort needs it)."""
    from neuromod.controllers import LEARNED, make_controller
    from neuromod.runner import (
        _clean,
        apply_estimator_settings,
        controller_params,
        mean_ci95,
        versions,
        write_json,
    )
    from safety import Shield
    from safety.audit import count_violations
    from safety.shield import REASONS

    t0 = time.perf_counter()
    started = _dt.datetime.now().isoformat(timespec="seconds")
    if s.is_walker:
        raise ReplayError(
            f"scenario {s.name!r}: a walker task ({s.patients.model}) cannot replay an LFP "
            "recording (allowed: a neuromodulation scenario)"
        )
    r = s.resolved()
    limits = s.stimulation_limits()
    rec, ch = load_for_replay(recording, lfp_channel)
    unit = rec.lfp_units[ch]
    scale = UV_PER_V if unit == "V" else 1.0
    samples = rec.lfp[ch] * scale
    dt = _control_period(s, rec.sfreq)
    calib_s = float(s.estimator.calibration_s)
    n_cal = calibration_periods(calib_s, dt)
    spp = int(round(dt * rec.sfreq))
    n_periods = len(samples) // spp
    min_replay = max(50, int(round(1.0 / dt)))
    if n_periods < n_cal + min_replay + 1:
        need = (n_cal + min_replay + 1) * dt
        raise ReplayError(
            f"{rec.source}: too short to replay ({rec.duration_s:.3g} s; needs at least "
            f"{need:.3g} s: {n_cal * dt:.3g} s of calibration (estimator.calibration_s = "
            f"{calib_s:g}, at least 200 periods) and {min_replay * dt:.3g} s of replay)"
        )
    if not np.isfinite(samples).any():
        raise ReplayError(f"{rec.source}: channel {rec.ch_names[ch]!r} has no finite sample")
    peak = beta_peak_hz(samples[: n_periods * spp], rec.sfreq)
    band = (peak - HALF_WIDTH_HZ, peak + HALF_WIDTH_HZ)

    delivered = _delivered_per_period(rec, spp, n_periods)
    patient = RecordedPatient(
        samples,
        rec.sfreq,
        band,
        dt_s=dt,
        n_channels=limits.n_channels,
        lfp_unit="uV" if unit == "V" else unit,
    )
    detector = None
    if s.detector is not None:
        detector = DetectorConfig(**s.detector.model_dump())
    loop = ReplayLoop(
        patient, limits=limits, calibration_s=calib_s, delivered_ma=delivered, detector=detector
    )
    apply_estimator_settings(loop, s)
    if program is not None:
        if program.n_channels != limits.n_channels:
            raise ReplayError(
                f"--program: {program.n_channels} channel(s), the scenario's limits have "
                f"{limits.n_channels}"
            )
        loop.set_program(program)
    patient.start_period = n_cal
    steps = n_periods - n_cal - 1  # the reset consumes the first replayed period

    cd = float(r.baselines.cdbs.amplitude_ma)
    ref = np.clip(np.full(limits.n_channels, cd), limits.lower_ma, limits.upper_ma)
    teed_cdbs = float(limits.teed_uj_per_s(ref))
    amp_cdbs = float(np.sum(ref)) if np.sum(ref) > 0 else 1.0
    stim_on_ma = STIM_ON_FRACTION * float(np.max(ref))
    shield = Shield(limits, dt, window_upper_ma=None if program is None else program.upper_ma)
    safe = np.asarray(limits.safe_default, dtype=float).reshape(1, -1)
    if program is not None:  # the fallback's target, inside the programmed window
        safe = np.minimum(safe, program.upper_ma)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scenario.toml").write_text(r.to_toml())
    names = list(r.compare.controllers)
    skipped: dict[str, str] = {}
    ckpt = checkpoint or (Path(s.compare.checkpoint) if s.compare.checkpoint else None)

    recorder = _open_recorder(s, out_dir, rec)
    traces: list[ControllerTrace] = []
    feature = measured = None
    try:
        for name in names:
            if name == LEARNED and ckpt is None:
                skipped[name] = "no checkpoint (compare.checkpoint or --checkpoint): not replayed"
                continue
            ctrl = make_controller(
                name,
                None if name == LEARNED else controller_params(r, name),
                limits=limits,
                dt_s=dt,
                checkpoint=ckpt if name == LEARNED else None,
                program=program,
            )
            if (getattr(ctrl, "action_map", None) is not None) and program is None:
                raise ReplayError(
                    "the checkpoint's policy was trained on programmed patients (its actions "
                    "are fractions of each window): give the patient's program (--program)"
                )
            obs = loop.reset(seed=0)
            ctrl.reset(1)
            prev = safe.copy()
            c = limits.n_channels
            tr = ControllerTrace(
                name=name,
                proposed=np.empty((steps, c)),
                applied=np.empty((steps, c)),
                estimate=np.empty(steps),
                intervened=np.zeros(steps, dtype=bool),
                distance=np.zeros(steps),
                reasons=[],
                violations={},
                detected=None if loop.detector is None else np.zeros(steps, dtype=bool),
            )
            z_feat = np.empty(steps)
            z_norm = np.empty(steps)
            prevs = np.empty((steps, c))
            for t in range(steps):
                proposed = np.asarray(ctrl.act(obs), dtype=float).reshape(1, c)
                applied, iv = shield.project(proposed, prev)
                prevs[t] = prev[0]
                obs, _, _, info = loop.step(applied)
                tr.proposed[t] = proposed[0]
                tr.applied[t] = applied[0]
                tr.estimate[t] = float(obs[0, 0])
                tr.intervened[t] = bool(iv.intervened[0])
                tr.distance[t] = float(iv.distance[0])
                why = [x for x, on in zip(REASONS, iv.reason_flags[0], strict=True) if on]
                tr.reasons.append(why)
                if tr.detected is not None:
                    tr.detected[t] = bool(info["detected"][0])
                z_feat[t] = float(info["measured"][0])
                z_norm[t] = z_feat[t] / float(loop.level_off[0])
                energy = float(limits.teed_uj_per_s(applied)[0]) / teed_cdbs
                recorder.log_step(
                    controller=name,
                    patient=0,
                    episode=0,
                    t_s=(t + 1) * dt,
                    measured=z_norm[t],
                    estimate=tr.estimate[t],
                    biomarker_true=None,
                    proposed_ma=proposed[0].tolist(),
                    applied_ma=applied[0].tolist(),
                    costs={"energy": energy},
                    intervened=tr.intervened[t],
                    distance_ma=tr.distance[t],
                    fallback=_fallback(int(iv.fallback[0])),
                    reasons=why,
                    detected=None if tr.detected is None else bool(tr.detected[t]),
                )
                recorder.log_lfp(
                    name, 0, 0, t * dt, patient.lfp[0], patient.lfp_rate_hz, patient.lfp_unit
                )
                prev = applied
            tr.violations = count_violations(limits, dt, prevs, tr.applied)
            tr.params = ctrl.params() if hasattr(ctrl, "params") else {}
            traces.append(tr)
            if feature is None:
                feature, measured = z_feat, z_norm
    finally:
        recorder.close()

    # The end of each replayed period on the recording's clock (its first sample at start_s).
    t_s = rec.start_s + (n_cal + 1 + np.arange(steps)) * dt
    controllers = {
        tr.name: _controller_summary(
            tr, dt, t_s, teed_cdbs, amp_cdbs, stim_on_ma, limits, mean_ci95
        )
        for tr in traces
    }
    summary: dict[str, Any] = {
        "schema": 1,
        "command": "replay",
        "programming": None if program is None else program.record(0),
        "outcome_observed": False,
        "outcome_note": OUTCOME_NOT_OBSERVED,
        "scenario": s.name,
        "seed": s.seed,
        "complete": True,
        "recording": {
            "path": str(recording),
            "source": rec.source,
            "format": rec.format,
            "channels": list(rec.ch_names),
            "channel_types": list(rec.ch_types),
            "replayed_channel": rec.ch_names[ch],
            "unit": unit,
            "scale_to_replay_unit": scale,
            "replay_unit": "uV" if scale == UV_PER_V else unit,
            "sfreq_hz": rec.sfreq,
            "duration_s": rec.duration_s,
            "start_s": rec.start_s,
            "has_stimulation": rec.has_stimulation,
            "recorded_stimulation_on_pct_of_replay": None
            if delivered is None
            else float(100.0 * np.mean(np.nan_to_num(delivered[n_cal:]) > stim_on_ma)),
        },
        "sensing": {
            "feature": "band power (patient_models.features.BandPower), 4th-order Butterworth "
            "band-pass, squared, 0.1 s low-pass; sensor model bypassed",
            "beta_peak_hz": peak,
            "band_hz": list(band),
            "unit": f"{'uV' if scale == UV_PER_V else unit}^2",
        },
        "calibration": {
            "seconds": n_cal * dt,
            "periods": n_cal,
            "from_s": float(rec.start_s),
            "level_off": float(loop.level_off[0]),
            "arx_steady_gain_per_ma": _steady_gain(loop),
            "identified_against": "none delivered (0 mA)"
            if delivered is None
            else "the recording's delivered stimulation",
            "note": "the first estimator.calibration_s of the recording; the models are "
            "identified against the stimulation the recording says was delivered (none: 0 mA), "
            "not a titration probe, so without recorded stimulation the stimulation gain is 0 "
            "and the estimator relies on its ARX model of the unstimulated dynamics",
        },
        "replay": {
            "clock": "the recording's (its first sample at recording.start_s)",
            "from_s": float(rec.start_s + n_cal * dt),
            "to_s": float(rec.start_s + (n_cal + 1 + steps) * dt),
            "steps": steps,
            "dt_s": dt,
        },
        "limits": r.limits,
        "cdbs_amplitude_ma": cd,
        "stim_on_threshold_ma": stim_on_ma,
        "not_available": [
            "biomarker_pct_of_off",
            "symptom_pct_of_off",
            "time_in_window_pct",
            "side_effect",
            "over_suppression",
            "reward",
            "budgets",
        ],
        "skipped": skipped,
        "controllers": controllers,
        "neuromod_version": versions()["neuromod"],
        "versions": versions(),
        "n_patients": 1,
        "timing": {
            "started": started,
            "wall_s": round(time.perf_counter() - t0, 3),
        },
    }
    write_json(out_dir / SUMMARY_NAME, _clean(summary))
    _write_commands(out_dir / COMMANDS_NAME, t_s, feature, measured, traces)
    (out_dir / MARKDOWN_NAME).write_text(markdown(summary))
    result = ReplayResult(out_dir, summary)
    if report:
        from neuromod.runner import RunError, build_report

        try:
            result.report = build_report(out_dir)
        except (RunError, ValueError, OSError) as e:
            result.report_error = str(e)
    return result


def _delivered_per_period(rec: Any, spp: int, n_periods: int) -> np.ndarray | None:
    """(n_periods,) the recorded stimulation's total amplitude, mA, averaged over each control
    period (NaN where the recording does not say); None without stimulation."""
    if not rec.has_stimulation:
        return None
    u = np.asarray(rec.stimulation_ma(), dtype=float)  # (n_stim, n_times)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        total = np.sum(u, axis=0)[: n_periods * spp].reshape(n_periods, spp)
        return np.nanmean(total, axis=1)


def _steady_gain(loop: PatientLoop) -> float | None:
    """The identified ARX model's steady-state change of the feature per mA, as a fraction of
    the calibration's level (~0 for a recording, which does not respond)."""
    a, b = loop.arx.a[0], loop.arx.b[0]
    den = 1.0 - float(np.sum(a))
    if not abs(den) > 1e-12:
        return None
    return float(np.sum(b)) / den / float(loop.level_off[0])


def _open_recorder(s: Any, out_dir: Path, rec: Any) -> Any:
    from neuromod.runner import NullRecorder

    if not (s.outputs.mcap or s.outputs.rerun):
        return NullRecorder()
    from neuromod.telemetry import RunRecorder

    meta = {
        "command": "replay",
        "scenario": s.name,
        "recording": str(rec.source),
        "outcome_observed": "false",
    }
    return RunRecorder(out_dir, rerun=s.outputs.rerun, metadata=meta)


def _fallback(code: int) -> str | None:
    from safety import Fallback

    return None if code == 0 else Fallback(code).name.lower()


def stim_on_runs(on: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop)]`` step indices of the contiguous True runs of ``on``."""
    starts, stops = true_runs(np.asarray(on, dtype=bool))
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _controller_summary(
    tr: ControllerTrace,
    dt: float,
    t_s: np.ndarray,
    teed_cdbs: float,
    amp_cdbs: float,
    stim_on_ma: float,
    limits: StimulationLimits,
    mean_ci95: Any,
) -> dict[str, Any]:
    steps = len(tr.applied)
    teed = np.asarray(limits.teed_uj_per_s(tr.applied), dtype=float)
    on = np.any(tr.applied > stim_on_ma, axis=1)
    runs = stim_on_runs(on)
    reasons: dict[str, int] = {}
    for why in tr.reasons:
        for x in why:
            reasons[x] = reasons.get(x, 0) + 1
    n_iv = int(tr.intervened.sum())
    durations = [(b - a) * dt for a, b in runs]
    out: dict[str, Any] = {}
    if tr.detected is not None:
        found = stim_on_runs(tr.detected)
        out["detections"] = {
            "count": len(found),
            "onsets_s": [float(t_s[a] - dt) for a, _ in found[:MAX_ONSETS]],
            "time_pct": float(100.0 * tr.detected.mean()) if steps else 0.0,
        }
    return {
        "mean_amplitude_ma": float(tr.applied.sum(axis=1).mean()),
        "max_amplitude_ma": float(tr.applied.max()),
        "teed_pct_of_cdbs": mean_ci95([100.0 * teed.mean() / teed_cdbs]),
        "amplitude_pct_of_cdbs": mean_ci95([100.0 * tr.applied.sum(axis=1).mean() / amp_cdbs]),
        "stimulation_time_pct": mean_ci95([100.0 * on.mean()]),
        "stim_on_periods": {
            "count": len(runs),
            "onsets_s": [float(t_s[a] - dt) for a, _ in runs[:MAX_ONSETS]],
            "mean_duration_s": float(np.mean(durations)) if durations else None,
            "total_s": float(on.sum() * dt),
        },
        "shield_interventions": {**mean_ci95([n_iv]), "total": n_iv},
        "shield_interventions_pct": mean_ci95([100.0 * n_iv / max(steps, 1)]),
        "shield_mean_distance_ma": {
            **mean_ci95([tr.distance[tr.intervened].mean()] if n_iv else []),
            "pooled": float(tr.distance[tr.intervened].mean()) if n_iv else None,
        },
        "shield_reasons": reasons,
        "hard_limit_violations": {
            **mean_ci95([tr.violations["total"]]),
            "total": int(tr.violations["total"]),
            "by_limit": {k: int(v) for k, v in tr.violations.items() if k != "total" and v},
        },
        "n_patients": 1,
        "params": tr.params,
    } | out


def _write_commands(
    path: Path,
    t_s: np.ndarray,
    feature: np.ndarray | None,
    measured: np.ndarray | None,
    traces: list[ControllerTrace],
) -> None:
    """One row per replayed period: time, the recorded feature, then each controller's
    estimate, proposed and applied amplitude per channel."""
    head = ["t_s", "feature", "feature_norm"]
    for tr in traces:
        c = tr.applied.shape[1]
        head.append(f"{tr.name}.estimate")
        head += [f"{tr.name}.proposed_ma[{j}]" for j in range(c)]
        head += [f"{tr.name}.applied_ma[{j}]" for j in range(c)]
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for t in range(len(t_s)):
            row: list[Any] = [f"{t_s[t]:.6g}"]
            row += ["" if feature is None else f"{feature[t]:.6g}"]
            row += ["" if measured is None else f"{measured[t]:.6g}"]
            for tr in traces:
                row.append(f"{tr.estimate[t]:.6g}")
                row += [f"{v:.6g}" for v in tr.proposed[t]]
                row += [f"{v:.6g}" for v in tr.applied[t]]
            w.writerow(row)


def markdown(summary: dict[str, Any]) -> str:
    """The replay's own summary (``replay.md`` in the run directory)."""
    rec, cal, rp = summary["recording"], summary["calibration"], summary["replay"]
    sen = summary["sensing"]
    lines = [
        f"# Replay of {Path(str(rec['source'])).name} ({summary['scenario']})",
        "",
        f"> **{OUTCOME_NOT_OBSERVED}**",
        "",
        f"- recording: `{rec['source']}` ({rec['format']}), channels "
        f"{', '.join(rec['channels'])}; replayed: **{rec['replayed_channel']}** at "
        f"{rec['sfreq_hz']:g} Hz, {rec['duration_s']:.4g} s",
        f"- sensing: band power in {sen['band_hz'][0]:.4g}-{sen['band_hz'][1]:.4g} Hz "
        f"(beta peak {sen['beta_peak_hz']:.4g} Hz), {sen['unit']}",
        f"- calibration: the first {cal['seconds']:.4g} s of the recording "
        f"({cal['periods']} periods); {cal['note']}",
        f"- replay: {rp['from_s']:.4g}-{rp['to_s']:.4g} s, {rp['steps']} periods of "
        f"{rp['dt_s'] * 1e3:.4g} ms, every controller on the same samples",
        f"- stim-on: an applied amplitude above {summary['stim_on_threshold_ma']:.3g} mA "
        f"(10 % of cDBS's {summary['cdbs_amplitude_ma']:.3g} mA)",
        "",
        "| controller | mean amplitude (mA) | TEED (% of cDBS) | stim-on (% of time) | "
        "stim-on periods | shield interventions | reasons | hard-limit violations |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for name, m in summary["controllers"].items():
        reasons = ", ".join(f"{k} {v}" for k, v in m["shield_reasons"].items()) or "-"
        lines.append(
            f"| {name} | {m['mean_amplitude_ma']:.3f} | {m['teed_pct_of_cdbs']['mean']:.1f} | "
            f"{m['stimulation_time_pct']['mean']:.1f} | {m['stim_on_periods']['count']} | "
            f"{m['shield_interventions']['total']} | {reasons} | "
            f"{m['hard_limit_violations']['total']} |"
        )
    for name, why in summary["skipped"].items():
        lines.append(f"| {name} | skipped: {why} | | | | | | |")
    lines += [
        "",
        "Not available (they need the outcome, which a recording cannot give): "
        + ", ".join(summary["not_available"])
        + ".",
        "",
        "Amplitude over time: `commands.csv` (every period) and `episodes.mcap`.",
        "",
    ]
    return "\n".join(lines)
