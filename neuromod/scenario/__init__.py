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

The schema by concern: :mod:`~neuromod.scenario.constants` (names and defaults),
:mod:`~neuromod.scenario.sections` (one model per section; ``[programming]`` is
:class:`neuromod.programming.ProgrammingConfig`), :mod:`~neuromod.scenario.model` (the
:class:`Scenario`), :mod:`~neuromod.scenario.validation` (problems, loading) and
:mod:`~neuromod.scenario.files` (the shipped scenarios). Every name is importable from
``neuromod.scenario`` as before the split.
"""

from __future__ import annotations

from neuromod.programming import ProgrammingConfig
from neuromod.scenario.constants import (
    BASELINE_NAMES,
    DETECTOR_BASELINES,
    ENV_IDS,
    GENERIC_ENV_ID,
    HELD_OUT_SEED_OFFSET,
    LEARNED,
    NEUROMOD_BUDGETS,
    NEUROMOD_MODELS,
    NEUROMOD_SECTIONS,
    STIMULATION_CHANNEL,
    WALKER_BUDGETS,
    WALKER_MODELS,
)
from neuromod.scenario.files import SCENARIO_DIR, find_scenario, shipped_scenarios
from neuromod.scenario.model import Scenario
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
)
from neuromod.scenario.validation import (
    Problem,
    ScenarioError,
    learner_config_class,
    load_scenario,
    loads_scenario,
    validate,
)
from neuromod.tomlio import dumps_toml

__all__ = [
    "BASELINE_NAMES",
    "Baselines",
    "Budgets",
    "Compare",
    "DETECTOR_BASELINES",
    "Detector",
    "ENV_IDS",
    "Estimator",
    "Evaluation",
    "GENERIC_ENV_ID",
    "HELD_OUT_SEED_OFFSET",
    "LEARNED",
    "Learner",
    "NEUROMOD_BUDGETS",
    "NEUROMOD_MODELS",
    "NEUROMOD_SECTIONS",
    "Objective",
    "Outputs",
    "Patients",
    "Problem",
    "ProgrammingConfig",
    "SCENARIO_DIR",
    "STIMULATION_CHANNEL",
    "Scenario",
    "ScenarioError",
    "Sensor",
    "WALKER_BUDGETS",
    "WALKER_MODELS",
    "dumps_toml",
    "Walker",
    "find_scenario",
    "learner_config_class",
    "load_scenario",
    "loads_scenario",
    "shipped_scenarios",
    "validate",
]
