"""The scenario's sections, one pydantic model each (``docs/scenarios.md``)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from neuromod.controllers.baselines import (
    CdbsParams,
    DualThresholdParams,
    OffParams,
    PIParams,
    ResponsiveParams,
    SingleThresholdParams,
)
from neuromod.scenario.constants import (
    BASELINE_NAMES,
    LEARNED,
    NEUROMOD_MODELS,
    WALKER_MODELS,
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


RANDOMISE_MULTIPLIER_MAX = 1e6
"""The largest multiplier ``patients.randomise.scale`` allows (as ``patients.scale``)."""
RANDOMISE_SNR_DB_MAX = 60.0
"""The largest SNR offset, either way, ``patients.randomise.snr_db`` allows (dB)."""


def _multiplier_range(v: list[float]) -> list[float]:
    lo, hi = (v + [math.nan, math.nan])[:2]
    if not (len(v) == 2 and all(math.isfinite(x) for x in v)) or not (
        0.0 < lo <= hi <= RANDOMISE_MULTIPLIER_MAX
    ):
        raise ValueError(
            f"{v} is not allowed (allowed: [lo, hi], finite multipliers with 0 < lo <= hi <= 1e6)"
        )
    return [float(lo), float(hi)]


def _snr_offset_range(v: list[float]) -> list[float]:
    lo, hi = (v + [math.nan, math.nan])[:2]
    m = RANDOMISE_SNR_DB_MAX
    if not (len(v) == 2 and all(math.isfinite(x) for x in v)) or not (-m <= lo <= hi <= m):
        raise ValueError(
            f"{v} is not allowed (allowed: [lo, hi], finite offsets in dB with "
            f"{-m:g} <= lo <= hi <= {m:g})"
        )
    return [float(lo), float(hi)]


class Randomise(_Strict):
    """Domain randomisation of the training cohort (``[patients.randomise]``; the held-out
    cohort is never randomised): each training patient draws, from its own stream, a
    multiplier per named parameter (log-uniform in ``[lo, hi]``, on top of its drawn value
    and of ``patients.scale``) and an offset of the sensor's SNR (uniform in ``[lo, hi]``
    dB). ``neuromod/randomise.py`` draws them; docs/scenarios.md."""

    scale: dict[str, Annotated[list[float], AfterValidator(_multiplier_range)]] = Field(
        default_factory=dict
    )
    """Patient-model parameter -> ``[lo, hi]``: the multiplier's range (log-uniform)."""
    snr_db: Annotated[list[float], AfterValidator(_snr_offset_range)] | None = None
    """``[lo, hi]``: the range of the offset added to ``sensor.snr_db`` (uniform, dB)."""

    @model_validator(mode="after")
    def _not_empty(self) -> Randomise:
        if not self.scale and self.snr_db is None:
            raise ValueError(
                "nothing to randomise (allowed: scale = { <parameter> = [lo, hi] } and/or "
                "snr_db = [lo, hi])"
            )
        return self


def _model_parameters(model: str) -> list[str] | None:
    """The parameter names of a patient model (None: it cannot be built here; the outside
    model check says why)."""
    if model not in _MODEL_PARAMETERS:
        _MODEL_PARAMETERS[model] = _build_parameters(model)
    return _MODEL_PARAMETERS[model]


_MODEL_PARAMETERS: dict[str, list[str] | None] = {}


def _build_parameters(model: str) -> list[str] | None:
    import patient_models

    try:
        return sorted(patient_models.make(model, n_patients=1, seed=0).params)
    except Exception:  # noqa: BLE001 - an outside model's own failure is reported elsewhere
        return None


class Patients(_Strict):
    """Which simulated patients (or walker), how many, and how varied."""

    model: str
    """A built-in model (pavlides, kuramoto, epileptor, linear, or a walker), an outside
    patient model by import path (``"my_models.wilson_cowan:WilsonCowan"``) or by the name of
    an entry point of group ``neuromod.patient_models`` (docs/bring_your_own.md)."""
    train: int = Field(8, ge=1, le=4096)
    """Training patients (walkers: training env copies)."""
    held_out: int = Field(8, ge=1, le=4096)
    """Evaluation patients, never seen in training (walkers: evaluation env copies)."""
    variability: bool = True
    """Draw varied virtual patients (a cohort) instead of copies of the nominal patient."""
    overrides: dict[str, float | list[float]] = Field(default_factory=dict)
    """Patient-model parameters to set for every patient (docs/patient_models.md)."""
    scale: dict[str, Annotated[float, Field(gt=0.0, le=1e6)]] = Field(default_factory=dict)
    """Patient-model parameters to multiply, patient by patient, after they are drawn: a
    population shifted away from the cohort's (e.g. ``C = 1.3``: 30 % more cortical drive),
    for robustness checks."""
    dt_s: float | None = Field(None, gt=0.0, le=1.0)
    """Control period, s (None: the model's, 20 ms for most)."""
    randomise: Randomise | None = None
    """Domain randomisation of the training patients (None: off); the held-out patients
    are never randomised (:class:`Randomise`)."""

    @field_validator("randomise")
    @classmethod
    def _randomise(cls, v: Randomise | None, info: ValidationInfo) -> Randomise | None:
        model = info.data.get("model")
        if v is None or model is None:
            return v
        if model in WALKER_MODELS:
            raise ValueError("does not apply to walker tasks (allowed: leave it out)")
        known = _model_parameters(model) if v.scale else None
        unknown = sorted(set(v.scale) - set(known)) if known is not None else []
        if unknown:
            raise ValueError(
                f"unknown parameter(s) {', '.join(f'scale.{n}' for n in unknown)} of "
                f"{model!r} (allowed: {', '.join(known)})"
            )
        return v

    @field_validator("model")
    @classmethod
    def _model(cls, v: str) -> str:
        if v in NEUROMOD_MODELS or v in WALKER_MODELS:
            return v
        import patient_models

        try:
            patient_models.resolve(v)
        except patient_models.PluginError as e:
            raise ValueError(str(e)) from None
        return v

    fitted: str | None = None
    """A fit file ``neuromod fit`` writes (path from the working directory): its fitted
    parameters become ``overrides``, explicit ``overrides`` winning (docs/fit.md)."""

    @field_validator("fitted")
    @classmethod
    def _fitted(cls, v: str | None, info: ValidationInfo) -> str | None:
        if v is not None:
            from neuromod.fit import load_fitted

            model, _ = load_fitted(v)  # a one-line ValueError if it is not a fit file
            if "model" in info.data and model != info.data["model"]:
                raise ValueError(
                    f"{v}: a fit of model {model!r}, not {info.data['model']!r} "
                    f"(allowed: patients.model = {model!r})"
                )
        return v

    @model_validator(mode="after")
    def _fitted_overrides(self) -> Patients:
        if self.fitted is not None:
            from neuromod.fit import load_fitted

            merged = {**load_fitted(self.fitted)[1], **self.overrides}
            object.__setattr__(self, "overrides", merged)
        return self


class Sensor(_Strict):
    """The sensing front end (``patient_models.Sensor``)."""

    snr_db: float = Field(20.0, ge=-40.0, le=120.0)
    dropout: float = Field(0.0, ge=0.0, le=1.0)
    artifact_rate: float = Field(0.0, ge=0.0, le=1.0)
    artifact_gain: float = Field(0.0, ge=0.0, le=1000.0)
    artifact_size: float = Field(10.0, ge=0.0, le=1e6)
    artifact_tau_s: float = Field(0.005, gt=0.0, le=10.0)
    saturation: float = Field(50.0, gt=0.0, le=1e9)
    stim_frequency_hz: float | None = Field(None, gt=0.0, le=100_000.0)
    """Frequency of the continuous artifact (None: the stimulator's ``limits.frequency_hz``)."""


class Estimator(_Strict):
    """The device's calibration and Kalman filters (``neuromod.estimation``)."""

    calibration_s: float = Field(40.0, ge=4.0, le=3600.0)
    """Length of the titration-like recording the device identifies its models from, s."""
    gate_p: float = Field(0.9999, gt=0.5, lt=1.0)
    """Innovation gate: a measurement beyond this chi-square(1) quantile is rejected."""
    max_rejections: int = Field(5, ge=1, le=100_000)
    """Consecutive rejections after which the filter accepts again (covariance inflated)."""


class Detector(_Strict):
    """The device's seizure detector on the sensed LFP (``neuromod.detection``; present:
    on). Its thresholds come from the calibration's unstimulated parts."""

    window_s: float = Field(0.256, ge=0.02, le=4.0)
    """Analysis window, s."""
    features: list[Literal["line_length", "area", "band_power"]] = Field(
        ["line_length", "area", "band_power"], min_length=1, max_length=3
    )
    """Features compared with their thresholds."""
    band_hz: list[float] = Field([8.0, 20.0], min_length=2, max_length=2)
    """[low, high] of the band-power feature's band-pass, Hz (below the LFP's Nyquist)."""
    threshold_k: float = Field(4.0, gt=0.0, le=100.0)
    """Threshold = calibration median + k robust standard deviations, per patient and feature."""
    rule: Literal["any", "all"] = "any"
    """A window is positive when any (or all) of the features exceed their thresholds."""
    consecutive: int = Field(2, ge=1, le=50)
    """Positive windows in a row before a detection."""

    @field_validator("features")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"{v!r} is not allowed (allowed: each feature at most once)")
        return v

    @field_validator("band_hz")
    @classmethod
    def _band(cls, v: list[float]) -> list[float]:
        lo, hi = v
        if not (0.0 < lo < hi) or not math.isfinite(hi):
            raise ValueError(f"{v!r} is not allowed (allowed: [low, high] with 0 < low < high)")
        return v


class Objective(_Strict):
    """Reward weights and the therapeutic window used in the evaluation."""

    energy_weight: float | None = Field(None, ge=0.0, le=1000.0)
    """w_E in r = -s - w_E e (None: the task's, 0.1; 0.05 for epilepsy)."""
    over_suppression_floor: float | None = Field(None, ge=0.0, lt=1.0)
    """Biomarker below this fraction of untreated is over-suppression (None: task's; 0 = off)."""
    therapeutic_window: list[float] = Field([0.2, 0.8], min_length=2, max_length=2)
    """[low, high]: the biomarker as a fraction of its level with stimulation off."""

    @field_validator("therapeutic_window")
    @classmethod
    def _window(cls, v: list[float]) -> list[float]:
        lo, hi = v
        if not (0.0 <= lo < hi) or not math.isfinite(hi):
            raise ValueError(f"{v!r} is not allowed (allowed: [low, high] with 0 <= low < high)")
        return v


class Budgets(_Strict):
    """Cost budgets the accountant holds (neuromod: per-step averages; walkers: per episode)."""

    energy: float | None = Field(None, ge=0.0, le=100.0)
    """Mean energy as a fraction of continuous DBS's (default 0.5)."""
    side_effect: float | None = Field(None, ge=0.0, le=1.0)
    """Fraction of periods above the side-effect threshold (default 0.02)."""
    over_suppression: float | None = Field(None, ge=0.0, le=1.0)
    """Fraction of periods with over-suppressed biomarker (default 0.05)."""
    velocity: float | None = Field(None, ge=0.0, le=100_000.0)
    """Walkers: cost (steps over the velocity threshold) per episode (default 25)."""
    stimulations_per_hour: float | None = Field(None, ge=0.0, le=1e6)
    """Times stimulation may come on per hour (None: no budget, no ``stimulation`` channel).
    Set, the env reports a ``stimulation`` cost channel (1 in a period in which stimulation
    comes on) and the learner holds its per-step mean to this times dt / 3600."""


class Learner(_Strict):
    """The constrained learner (``neuromod.learn``)."""

    algo: Literal["ppo_lag", "a2c_lag", "none"] = "none"
    env_steps: int = Field(200_000, ge=1, le=10_000_000_000)
    """Environment steps to train for, over all envs."""
    accountant: Literal["dual_ascent", "pid"] = "pid"
    """How the multipliers move: projected dual ascent or the PID Lagrangian."""
    n_envs: int | None = Field(None, ge=1, le=4096)
    """Envs stepped together (None: ``patients.train``)."""
    episode_s: float | None = Field(None, gt=0.0, le=86_400.0)
    """Training episode length, s (None: ``evaluation.episode_s``)."""
    config: dict[str, Any] = Field(default_factory=dict)
    """Overrides of the learner's config fields (``PPOLagConfig`` / ``A2CLagConfig``)."""
    action: Literal["feasible_box", "window_fraction", "ma", "burst"] | None = None
    """What the policy's action means (None: ``feasible_box``). ``feasible_box``: [-1, 1] per
    channel mapped into the box the shield allows this period (0 holds, +1 the box's top;
    :mod:`safety.feasible`), so the shield never rewrites it; ``window_fraction``: [0, 1] of
    each patient's programmed window (programmed cohorts only), ramps left to the shield;
    ``ma``: the amplitude itself, the window the action box (cohort programming only);
    ``burst``: a burst's amplitude and length, decided at each detection (needs a
    ``[detector]``; :mod:`neuromod.burst`)."""
    box_centre: Literal["hold", "middle", "target"] = "target"
    """``feasible_box``: how an action becomes a command (:data:`safety.feasible.CENTRES`):
    0 holds the previous command (``hold``); a linear map onto this period's box
    (``middle``); or a target in the whole window, the command the box's point nearest it
    (``target``: it moves toward the target at the ramps' rate, as the clinical controllers
    do)."""
    burst: dict[str, float] = Field(default_factory=dict)
    """``burst`` actions: the programmed burst they are read around and its range
    (:class:`neuromod.burst.BurstConfig`: ``duration_s``, ``min_s``, ``max_s``,
    ``refractory_s``, ``amplitude_centre``, ``max_per_day``; ``duration_s``,
    ``refractory_s`` and ``max_per_day`` default to ``[baselines.responsive]``'s)."""
    memory: bool | None = None
    """Whether the observation carries the device's memory of its own delivery (the dose
    over 10 s and 60 s, the time since stimulation was last on; with a detector its
    detection rate over 30 s and the time since its last onset), computed on the device and
    exported (None: the default, docs/learner.md)."""


class Evaluation(_Strict):
    """How every controller is scored on the held-out patients."""

    episodes: int = Field(2, ge=1, le=10_000)
    """Episodes per held-out patient (the same noise seeds for every controller)."""
    episode_s: float = Field(10.0, gt=0.0, le=86_400.0)
    """Episode length, s (walkers: their own step limits apply)."""


class Compare(_Strict):
    """Which controllers to evaluate."""

    controllers: list[str] | None = None
    """Names from off, cdbs, single_threshold, dual_threshold, pi, learned, or outside
    controllers by import path (``"my_ctrl:Proportional"``) or entry point of group
    ``neuromod.controllers`` (None: every baseline, plus learned where there is a learner;
    walkers: learned only)."""
    checkpoint: str | None = None
    """A trained policy to evaluate as ``learned`` without training (path)."""
    params: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Keyword arguments of each outside controller, by its name in ``controllers``."""

    @field_validator("controllers")
    @classmethod
    def _names(cls, v: list[str] | None) -> list[str] | None:
        if v is None:
            return v
        from neuromod.controllers import resolve_controller

        for name in v:
            if name in (*BASELINE_NAMES, LEARNED):
                continue
            try:
                resolve_controller(name)
            except ValueError as e:
                raise ValueError(str(e)) from None
        if len(set(v)) != len(v):
            raise ValueError(f"{v!r} is not allowed (allowed: each controller at most once)")
        if not v:
            raise ValueError("[] is not allowed (allowed: at least one controller)")
        return v


class Baselines(_Strict):
    """Parameters of the baseline controllers (``neuromod/controllers/baselines.py``)."""

    off: OffParams = OffParams()
    cdbs: CdbsParams = CdbsParams()
    single_threshold: SingleThresholdParams = SingleThresholdParams()
    dual_threshold: DualThresholdParams = DualThresholdParams()
    pi: PIParams = PIParams()
    responsive: ResponsiveParams = ResponsiveParams()


class Outputs(_Strict):
    """What the run writes besides ``summary.json`` and ``scenario.toml``."""

    mcap: bool = True
    """``episodes.mcap``: per-episode summaries of every controller and patient, training
    updates, and every step of the logged patients and episodes."""
    rerun: bool = True
    """``episodes.rrd``: the same for the Rerun viewer."""
    report: bool = True
    """``report.html`` and ``report.md``."""
    log_patients: int = Field(1, ge=0, le=4096)
    """Held-out patients (the first ones) whose every step is logged, per controller."""
    log_episodes: int = Field(1, ge=0, le=10_000)
    """Evaluation episodes (the first ones) whose every step is logged."""
    log_lfp: bool = True
    """Log the sensed LFP (the device's input, every sample) of the logged steps too: the
    ``/lfp`` topic of ``episodes.mcap`` and the Rerun view; ``neuromod export`` then writes
    it as the recording's LFP channel. Off: the logs hold the per-period biomarker only."""


class Walker(_Strict):
    """Walker tasks only: the action shield's settings and the base env's arguments."""

    action_rate_limit_per_s: float | None = Field(None, gt=0.0)
    """Per-channel rate limit of the action shield, action units per second (None: box only)."""
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    """Arguments for the base gymnasium env (e.g. ``ctrl_cost_weight``)."""
