"""The :class:`Scenario`: every section together, its derived values and its TOML."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import (
    Field,
)

from neuromod.programming import ProgrammingConfig
from neuromod.scenario.constants import (
    BASELINE_NAMES,
    DETECTOR_BASELINES,
    ENV_IDS,
    GENERIC_ENV_ID,
    HELD_OUT_SEED_OFFSET,
    LEARNED,
    NEUROMOD_BUDGETS,
    NEUROMOD_SECTIONS,
    STIMULATION_CHANNEL,
    WALKER_BUDGETS,
    WALKER_MODELS,
)
from neuromod.scenario.sections import (
    Baselines,
    Budgets,
    Compare,
    Detector,
    Estimator,
    Evaluation,
    Learner,
    Objective,
    Outputs,
    Patients,
    Sensor,
    Walker,
    _Strict,
)
from neuromod.tomlio import dumps_toml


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
            for sec in NEUROMOD_SECTIONS:
                data.pop(sec, None)
        return dumps_toml(data)


def _or(value: Any, default: Any) -> Any:
    return default if value is None else value


def _limits_kwargs(table: Mapping[str, Any]) -> dict[str, Any]:
    # TOML has lists; StimulationLimits takes tuples or lists alike.
    return dict(table)
