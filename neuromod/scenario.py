"""Scenarios: one experiment per TOML file, validated into pydantic models.

    >>> from neuromod.scenario import load_scenario
    >>> s = load_scenario("scenarios/quickstart.toml")      # raises ScenarioError
    >>> s.env_id, s.resolved().learner.n_envs

Validation is strict: unknown keys, wrong types and values out of range are errors, and so
are limits that :class:`safety.StimulationLimits` rejects (the charge-density and Shannon
rules among them), unknown patient-model parameters, baselines asked of a walker task and
amplitudes outside the stimulator's window. Every problem is reported with its field path
(``limits.amplitude_ma.max``) and what is allowed, all at once (:class:`ScenarioError`).

Every field, its unit, range and default: ``docs/scenarios.md``. Defaults that depend on the
patient model (the reward weights, which controllers to compare, ...) are filled in by
:meth:`Scenario.resolved`; the run directory keeps that resolved scenario as
``scenario.toml``, which loads back to the same scenario.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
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
from neuromod.programming import ProgrammingConfig
from neuromod.tomlio import dumps_toml

NEUROMOD_MODELS = ("pavlides", "kuramoto", "epileptor", "linear")
WALKER_MODELS = ("walker2d", "ant", "bipedal_walker", "walker2d_v4", "ant_v4")
ENV_IDS: dict[str, str] = {
    "pavlides": "neuromod/ParkinsonBeta-v0",
    "kuramoto": "neuromod/KuramotoSync-v0",
    "epileptor": "neuromod/EpilepsyRNS-v0",
    "linear": "neuromod/LinearBiomarker-v0",
    "walker2d": "neuromod/SafeWalker2dVelocity-v0",
    "ant": "neuromod/SafeAntVelocity-v0",
    "bipedal_walker": "neuromod/SafeBipedalWalker-v0",
    "walker2d_v4": "neuromod/SafeWalker2dVelocity-v1",
    "ant_v4": "neuromod/SafeAntVelocity-v1",
}
"""The gymnasium id each built-in ``patients.model`` runs on."""
GENERIC_ENV_ID = "neuromod/Patient-v0"
"""The env id for any patient model, built-in or outside (``model=`` names it)."""

HELD_OUT_SEED_OFFSET = 1_000_000
"""Held-out patients are drawn with seed ``seed + HELD_OUT_SEED_OFFSET`` (training: ``seed``);
patient ``k`` of seed ``s`` comes from ``default_rng([s, k])``, so the two cohorts differ."""

BASELINE_NAMES = ("off", "cdbs", "single_threshold", "dual_threshold", "pi", "responsive")
STIMULATION_CHANNEL = "stimulation"
"""The cost channel a ``budgets.stimulations_per_hour`` adds (``neuromod.loop``)."""
DETECTOR_BASELINES = ("responsive",)
"""Baselines that act on the seizure detector's flag: only with a ``[detector]``, and then
compared by default."""
LEARNED = "learned"
NEUROMOD_BUDGETS = {"energy": 0.5, "side_effect": 0.02, "over_suppression": 0.05}
"""Default budgets (per-step averages) of the neuromodulation cost channels."""
WALKER_BUDGETS = {"velocity": 25.0}
"""Default budget of the walker cost channel (per episode; Safety-Gymnasium's limit)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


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


class Scenario(_Strict):
    """One experiment (see the module docstring and ``docs/scenarios.md``)."""

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
    description: str = ""
    seed: int = Field(0, ge=0, le=2**31 - 1)
    patients: Patients
    sensor: Sensor = Sensor()
    estimator: Estimator = Estimator()
    detector: Detector | None = None
    """The device's seizure detector (``[detector]``; absent: none)."""
    limits: dict[str, Any] = Field(default_factory=dict)
    """``safety.StimulationLimits`` fields (docs/safety.md); validated by that class."""
    objective: Objective = Objective()
    budgets: Budgets = Budgets()
    learner: Learner = Learner()
    evaluation: Evaluation = Evaluation()
    compare: Compare = Compare()
    baselines: Baselines = Baselines()
    outputs: Outputs = Outputs()
    programming: ProgrammingConfig = ProgrammingConfig()
    """How each patient is programmed before evaluation (:mod:`neuromod.programming`)."""
    walker: Walker | None = None

    # ---- derived -----------------------------------------------------------------------
    @property
    def is_walker(self) -> bool:
        return self.patients.model in WALKER_MODELS

    @property
    def env_id(self) -> str:
        """The gymnasium id: the model's task, or the generic ``neuromod/Patient-v0`` for an
        outside model (``model=`` then names it)."""
        return ENV_IDS.get(self.patients.model, GENERIC_ENV_ID)

    @property
    def is_outside_model(self) -> bool:
        """The patient model is not one of the built-ins (an import path or entry point)."""
        return self.patients.model not in ENV_IDS

    @property
    def held_out_seed(self) -> int:
        """The seed the held-out patients are drawn with."""
        return self.seed + HELD_OUT_SEED_OFFSET

    @property
    def has_learner(self) -> bool:
        return self.learner.algo != "none"

    @property
    def learned_name(self) -> str:
        """The name the learned controller goes by in summaries (its algorithm)."""
        return self.learner.algo if self.has_learner else LEARNED

    def stimulation_limits(self):
        """The validated :class:`safety.StimulationLimits` (neuromod tasks)."""
        from safety import StimulationLimits

        return StimulationLimits(**_limits_kwargs(self.limits))

    def budget_map(self) -> dict[str, float]:
        """Budgets by cost channel (per-step averages for neuromodulation), defaults filled in."""
        defaults = WALKER_BUDGETS if self.is_walker else NEUROMOD_BUDGETS
        out = {k: _or(getattr(self.budgets, k), d) for k, d in defaults.items()}
        per_hour = self.budgets.stimulations_per_hour
        if per_hour is not None and not self.is_walker:
            out[STIMULATION_CHANNEL] = float(per_hour) * self.control_period_s() / 3600.0
        return out

    def control_period_s(self) -> float:
        """The control period, s: ``patients.dt_s`` or the model's default."""
        if self.patients.dt_s is not None:
            return float(self.patients.dt_s)
        import patient_models

        return float(patient_models.resolve(self.patients.model).default_dt_s)

    def controllers(self) -> list[str]:
        """The controllers to compare, defaults filled in."""
        if self.compare.controllers is not None:
            return list(self.compare.controllers)
        learned = [LEARNED] if (self.has_learner or self.compare.checkpoint) else []
        if self.is_walker:
            return learned
        names = [b for b in BASELINE_NAMES if self.detector or b not in DETECTOR_BASELINES]
        return [*names, *learned]

    def resolved(self) -> Scenario:
        """This scenario with every model-dependent default written out."""
        upd: dict[str, Any] = {
            "budgets": Budgets(
                **{k: v for k, v in self.budget_map().items() if k != STIMULATION_CHANNEL},
                stimulations_per_hour=self.budgets.stimulations_per_hour,
            ),
            "compare": self.compare.model_copy(update={"controllers": self.controllers()}),
            "learner": self.learner.model_copy(
                update={
                    "n_envs": _or(self.learner.n_envs, self.patients.train),
                    "episode_s": _or(self.learner.episode_s, self.evaluation.episode_s),
                }
            ),
        }
        if not self.is_walker:
            from neuromod.envs.neuromod_env import TASKS
            from neuromod.loop import Scoring

            lim = self.stimulation_limits()
            scoring = TASKS[self.env_id].get("scoring", Scoring())
            upd["limits"] = {k: v for k, v in lim.as_dict().items() if v is not None}
            upd["objective"] = self.objective.model_copy(
                update={
                    "energy_weight": _or(self.objective.energy_weight, scoring.energy_weight),
                    "over_suppression_floor": _or(
                        self.objective.over_suppression_floor, scoring.over_suppression_floor
                    ),
                }
            )
            freq = lim.as_dict()["frequency_hz"]
            upd["sensor"] = self.sensor.model_copy(
                update={
                    "stim_frequency_hz": _or(
                        self.sensor.stim_frequency_hz,
                        float(freq if not isinstance(freq, list) else freq[0]),
                    )
                }
            )
        return self.model_copy(update=upd)

    def to_toml(self) -> str:
        """The scenario as TOML (None values left out: they mean "the default")."""
        data = self.model_dump(mode="json")
        if self.is_walker:  # sections that do not apply to walkers stay out
            for sec in (
                "sensor",
                "estimator",
                "detector",
                "limits",
                "objective",
                "baselines",
                "programming",
            ):
                data.pop(sec, None)
        return dumps_toml(data)


def _or(value: Any, default: Any) -> Any:
    return default if value is None else value


def _limits_kwargs(table: Mapping[str, Any]) -> dict[str, Any]:
    # TOML has lists; StimulationLimits takes tuples or lists alike.
    return dict(table)


# ---- errors --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    """One thing wrong with a scenario: where, what was given, what is allowed."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class ScenarioError(ValueError):
    """A scenario a user wrote is invalid; ``problems`` lists each one with its field path."""

    def __init__(self, problems: Iterable[Problem], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """One line per problem, prefixed with the file when known."""
        pre = f"{self.source}: " if self.source else ""
        return [f"{pre}{p}" for p in self.problems]


def _fmt(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict | list):
        s = json.dumps(value, default=str)
        return s if len(s) <= 60 else s[:57] + "..."
    return repr(value)


_NOUNS = {
    "int": "an integer",
    "float": "a number",
    "bool": "true or false",
    "string": "a string",
    "str": "a string",
    "dict": "a table",
    "model": "a table",
    "list": "a list",
    "tuple": "a list",
}


_UNION_TAGS = {"float", "int", "str", "bool", "list", "dict", "tuple", "none"}
"""Location parts pydantic adds for the members of a union (no field has these names)."""


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The pydantic model a location points into (for listing its allowed keys)."""
    model: Any = Scenario
    for part in loc:
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        cand = [a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)]
        model = cand[0] if cand else None
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _pydantic_problems(err: ValidationError) -> list[Problem]:
    out = []
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        # Unions add the member type as a location part ("float", "list[float]"): drop it.
        loc = tuple(p for p in loc if not (isinstance(p, str) and ("[" in p or p in _UNION_TAGS)))
        path = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in loc).replace(".[", "[")
        t, ctx = e["type"], e.get("ctx", {})
        given = e.get("input")
        if t == "extra_forbidden":
            model = _model_at(loc[:-1])
            allowed = ", ".join(model.model_fields) if model else "none"
            out.append(Problem(path, f"unknown key (allowed: {allowed})"))
            continue
        if t == "missing":
            out.append(Problem(path, "missing (required)"))
            continue
        if t in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
            op = {
                "greater_than_equal": ">=",
                "greater_than": ">",
                "less_than_equal": "<=",
                "less_than": "<",
            }[t]
            bound = next(iter(ctx.values()))
            allowed = f"{op} {bound}"
            if isinstance(given, float) and not math.isfinite(given):  # nan, inf
                allowed = f"a finite number {op} {bound}"
        elif t == "literal_error":
            allowed = f"one of {ctx.get('expected')}"
        elif t == "string_pattern_mismatch":
            allowed = "letters, digits, '_', '.', '-' (up to 64, starting with a letter or digit)"
        elif t.endswith("_type") or t.endswith("_parsing"):
            noun = t.split("_")[0]
            allowed = _NOUNS.get(noun, noun)
        elif t in ("too_short", "too_long"):
            allowed = f"a list of {ctx.get('min_length', ctx.get('max_length'))}"
            if "min_length" in ctx and "max_length" in ctx:
                allowed = f"a list of {ctx['min_length']} to {ctx['max_length']} items"
            elif t == "too_short":
                allowed = f"a list of at least {ctx.get('min_length')}"
            else:
                allowed = f"a list of at most {ctx.get('max_length')}"
        elif t == "value_error":
            # Our validators write whole sentences: "<given> is not allowed (allowed: ...)".
            out.append(Problem(path, str(ctx.get("error", e["msg"]))))
            continue
        else:
            allowed = e["msg"]
        out.append(Problem(path, f"{_fmt(given)} is not allowed (allowed: {allowed})"))
    # A union reports once per member; keep the first of each path.
    seen: set[str] = set()
    uniq = []
    for p in out:
        if p.path not in seen:
            seen.add(p.path)
            uniq.append(p)
    return uniq


# ---- semantic checks (after the structure is valid) ----------------------------------------
def _limits_problems(table: Any) -> tuple[list[Problem], Any]:
    from safety import LimitsError, StimulationLimits

    if not isinstance(table, dict):
        return [], None
    known = [f for f in StimulationLimits.__dataclass_fields__ if not f.startswith("_")]
    unknown = [k for k in table if k not in known]
    if unknown:
        return [
            Problem(f"limits.{k}", f"unknown key (allowed: {', '.join(known)})") for k in unknown
        ], None
    try:
        return [], StimulationLimits(**_limits_kwargs(table))
    except LimitsError as e:
        return [
            Problem(f"limits.{e.field}", f"{_fmt(e.value)} is not allowed (allowed: {e.allowed})")
        ], None
    except (TypeError, ValueError) as e:
        return [Problem("limits", str(e))], None


def _semantic_problems(s: Scenario, limits: Any) -> list[Problem]:
    out: list[Problem] = []
    walker = s.is_walker
    fields = s.model_fields_set
    if walker:
        for sec in (
            "sensor",
            "estimator",
            "detector",
            "limits",
            "objective",
            "baselines",
            "programming",
        ):
            if sec in fields:
                out.append(Problem(sec, "does not apply to walker tasks (allowed: leave it out)"))
        for k in ("energy", "side_effect", "over_suppression", "stimulations_per_hour"):
            if getattr(s.budgets, k) is not None:
                out.append(
                    Problem(f"budgets.{k}", "does not apply to walker tasks (allowed: velocity)")
                )
        if s.patients.overrides:
            out.append(Problem("patients.overrides", "does not apply to walker tasks"))
        if s.patients.dt_s is not None:
            out.append(Problem("patients.dt_s", "does not apply to walker tasks"))
        for name in s.compare.controllers or []:
            if name != LEARNED:
                out.append(
                    Problem(
                        "compare.controllers",
                        f"{name!r}: baselines do not apply to walker tasks (allowed: 'learned')",
                    )
                )
    else:
        if s.walker is not None:
            out.append(Problem("walker", "only for walker models (allowed: leave it out)"))
        if s.budgets.velocity is not None:
            out.append(
                Problem(
                    "budgets.velocity",
                    "only for walker models (allowed: energy, side_effect, over_suppression)",
                )
            )
        out += _overrides_problems(s)
        out += _sensor_problems(s)
        if s.detector is None:
            for name in s.compare.controllers or []:
                if name in DETECTOR_BASELINES:
                    out.append(
                        Problem(
                            "compare.controllers",
                            f"{name!r} acts on the seizure detector, and the scenario has none "
                            "(allowed: add a [detector] section)",
                        )
                    )
        if limits is not None:
            out += _amplitude_problems(s, limits)
            out += _outside_model_problems(s, limits)
            out += _outside_controller_problems(s, limits)
    ctrl = s.compare.controllers
    wants_learned = ctrl is None or LEARNED in ctrl
    if ctrl is not None and LEARNED in ctrl and not (s.has_learner or s.compare.checkpoint):
        out.append(
            Problem(
                "compare.controllers",
                "'learned' needs a learner (learner.algo ppo_lag or a2c_lag) or compare.checkpoint",
            )
        )
    if walker and not s.has_learner and not s.compare.checkpoint:
        out.append(
            Problem(
                "learner.algo",
                "'none' leaves a walker task nothing to run (allowed: ppo_lag, a2c_lag)",
            )
        )
    if s.compare.checkpoint and wants_learned and not Path(s.compare.checkpoint).exists():
        out.append(Problem("compare.checkpoint", f"{s.compare.checkpoint}: no such file"))
    out += _learner_config_problems(s)
    return out


def _overrides_problems(s: Scenario) -> list[Problem]:
    if not s.patients.overrides and not s.patients.scale:
        return []
    import patient_models

    try:
        patient_models.make(
            s.patients.model,
            n_patients=1,
            seed=0,
            param_scale=dict(s.patients.scale) or None,
            **s.patients.overrides,
        )
    except ValueError as e:
        msg = str(e)
        m = re.match(r"unknown parameter\(s\) for '\w+': \[(.*)\]; known: \[(.*)\]", msg)
        if m:
            names = [x.strip(" '") for x in m.group(1).split(",")]
            known = ", ".join(x.strip(" '") for x in m.group(2).split(","))
            return [
                Problem(
                    f"patients.{'scale' if n in s.patients.scale else 'overrides'}.{n}",
                    f"unknown parameter (allowed: {known})",
                )
                for n in names
            ]
        return [Problem("patients.overrides", msg)]
    return []


def _outside_model_problems(s: Scenario, limits: Any) -> list[Problem]:
    """An outside model is built and stepped once, unstimulated and stimulated, up front:
    a model that cannot simulate one patient is a scenario error, not a crash mid-run."""
    if not s.is_outside_model:
        return []
    import numpy as np

    import patient_models

    try:
        m = patient_models.make(
            s.patients.model, n_patients=1, seed=0, n_channels=limits.n_channels
        )
        m.reset(seed=0)
        z = m.step(np.asarray(limits.upper_ma, float)[None, :])
        if np.shape(z) != (1, m.n_biomarkers):
            raise ValueError(f"step returned shape {np.shape(z)}, not (1, {m.n_biomarkers})")
    except Exception as e:  # noqa: BLE001 - whatever the outside model raises
        return [
            Problem(
                "patients.model",
                f"{s.patients.model!r}: one patient could not be simulated "
                f"({type(e).__name__}: {e})",
            )
        ]
    return []


def _outside_controller_problems(s: Scenario, limits: Any) -> list[Problem]:
    """Outside controllers are built once with their params, up front."""
    from neuromod.controllers import is_plugin, make_controller

    names = s.compare.controllers or []
    out = [
        Problem(f"compare.params.{k}", f"not an outside controller in compare.controllers ({k!r})")
        for k in s.compare.params
        if k not in names or not is_plugin(k)
    ]
    dt = s.patients.dt_s or 0.02
    for name in names:
        if not is_plugin(name):
            continue
        try:
            ctrl = make_controller(name, s.compare.params.get(name), limits=limits, dt_s=dt)
            ctrl.reset(1)
        except Exception as e:  # noqa: BLE001 - whatever the outside controller raises
            msg = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            out.append(Problem("compare.controllers", msg if name in msg else f"{name!r}: {msg}"))
    return out


def _sensor_problems(s: Scenario) -> list[Problem]:
    import patient_models

    try:
        patient_models.Sensor(**{k: v for k, v in s.sensor.model_dump().items() if v is not None})
    except ValueError as e:
        return [Problem("sensor", str(e))]
    return []


def _amplitude_problems(s: Scenario, limits: Any) -> list[Problem]:
    """Baseline amplitudes must lie inside the stimulator's window (else the shield would
    rewrite every command: a configuration error, not a test of the shield)."""
    lo = float(min(limits.lower_ma))
    hi = float(max(limits.upper_ma))
    b = s.baselines
    checks = [
        ("cdbs.amplitude_ma", b.cdbs.amplitude_ma),
        ("single_threshold.on_ma", b.single_threshold.on_ma),
        ("dual_threshold.amplitude_min_ma", b.dual_threshold.amplitude_min_ma),
        ("dual_threshold.amplitude_max_ma", b.dual_threshold.amplitude_max_ma),
        ("pi.output_min_ma", b.pi.output_min_ma),
        ("pi.output_max_ma", b.pi.output_max_ma),
    ]
    return [
        Problem(
            f"baselines.{path}",
            f"{v!r} is not allowed (allowed: inside the stimulator's window [{lo:g}, {hi:.4g}] mA)",
        )
        for path, v in checks
        if not (lo - 1e-12 <= v <= hi + 1e-12)
    ]


def _learner_config_problems(s: Scenario) -> list[Problem]:
    if not s.learner.config or not s.has_learner:
        return []
    cls = learner_config_class(s.learner.algo)
    if cls is None:
        return []  # the learner is not installed: the runner says so when it is needed
    known = _config_fields(cls)
    return [
        Problem(f"learner.config.{k}", f"unknown key (allowed: {', '.join(sorted(known))})")
        for k in s.learner.config
        if k not in known
    ]


def learner_config_class(algo: str) -> type | None:
    """``PPOLagConfig`` / ``A2CLagConfig`` from ``neuromod.learn``, or None if absent."""
    try:
        import neuromod.learn as learn
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("neuromod"):
            return None
        raise
    return {
        "ppo_lag": getattr(learn, "PPOLagConfig", None),
        "a2c_lag": getattr(learn, "A2CLagConfig", None),
    }.get(algo)


def _config_fields(cls: type) -> set[str]:
    if hasattr(cls, "__dataclass_fields__"):
        return set(cls.__dataclass_fields__)
    if hasattr(cls, "model_fields"):
        return set(cls.model_fields)
    return set()


# ---- loading -------------------------------------------------------------------------------
def validate(data: Mapping[str, Any], source: str | None = None) -> Scenario:
    """A scenario from parsed TOML data; raises :class:`ScenarioError` listing every problem."""
    problems: list[Problem] = []
    lim_problems, limits = _limits_problems(data.get("limits", {}))
    try:
        s = Scenario.model_validate(dict(data))
    except ValidationError as e:
        problems = _pydantic_problems(e)
        have = {p.path for p in problems}
        problems += [p for p in lim_problems if p.path not in have]
        raise ScenarioError(problems, source) from None
    problems = lim_problems + _semantic_problems(s, limits)
    if problems:
        raise ScenarioError(problems, source)
    return s


def loads_scenario(text: str, source: str | None = None) -> Scenario:
    """A scenario from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError([Problem("", f"not valid TOML ({e})")], source) from None
    return validate(data, source)


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from a TOML file (raises :class:`ScenarioError`, never a traceback's worth)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError([Problem("", "no such file")], str(p)) from None
    except IsADirectoryError:
        raise ScenarioError([Problem("", "is a directory, not a scenario file")], str(p)) from None
    except UnicodeDecodeError:
        raise ScenarioError([Problem("", "not a UTF-8 text file")], str(p)) from None
    except OSError as e:
        raise ScenarioError([Problem("", f"cannot be read ({e.strerror})")], str(p)) from None
    return loads_scenario(text, str(p))


SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"
"""Where the shipped scenarios live (``scenarios/`` at the repository root)."""


def shipped_scenarios() -> list[Path]:
    """The shipped scenario files, sorted by name."""
    return sorted(SCENARIO_DIR.glob("*.toml"))


def find_scenario(name_or_path: str | Path) -> Path:
    """A scenario path: as given if it exists, else a shipped scenario by name."""
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    shipped = SCENARIO_DIR / f"{p.name}.toml"
    return shipped if shipped.exists() else p
