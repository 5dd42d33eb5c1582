"""Scenario files: the shipped ones validate, bad ones name every problem, and the resolved
scenario a run keeps loads back to the same experiment."""

import tomllib

import pytest

from neuromod.scenario import (
    ENV_IDS,
    HELD_OUT_SEED_OFFSET,
    ScenarioError,
    dumps_toml,
    load_scenario,
    loads_scenario,
    shipped_scenarios,
)

REQUIRED = {
    "quickstart",
    "parkinson_beta",
    "kuramoto_dbsgym",
    "epilepsy_rns",
    "walker2d_velocity",
    "ant_velocity",
    "bipedal_walker",
}
SHIPPED = shipped_scenarios()
MINIMAL = 'name = "m"\n[patients]\nmodel = "linear"\n'


def problems(text: str) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        loads_scenario(text)
    return [str(p) for p in e.value.problems]


def test_the_required_scenarios_are_shipped():
    assert REQUIRED <= {p.stem for p in SHIPPED}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_validates_and_its_name_matches_its_file(path):
    s = load_scenario(path)
    assert s.name == path.stem and s.description
    assert s.env_id == ENV_IDS[s.patients.model]
    r = s.resolved()
    # every budget the accountant holds is in the resolved scenario (the per-hour
    # stimulation budget is the per-step "stimulation" channel's)
    written = {
        "stimulation" if k == "stimulations_per_hour" else k
        for k in r.budgets.model_dump(exclude_none=True)
    }
    assert written == set(s.budget_map())


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_the_resolved_scenario_loads_back_to_the_same_experiment(path):
    r = load_scenario(path).resolved()
    again = loads_scenario(r.to_toml())
    assert again.resolved() == r
    assert again.resolved().to_toml() == r.to_toml()


def test_quickstart_compares_every_baseline_with_a_learner():
    s = load_scenario("scenarios/quickstart.toml")
    assert s.patients.model == "pavlides" and s.has_learner
    assert s.controllers() == ["off", "cdbs", "single_threshold", "dual_threshold", "pi", "learned"]


def test_parkinson_beta_has_at_least_twenty_held_out_patients():
    assert load_scenario("scenarios/parkinson_beta.toml").patients.held_out >= 20


@pytest.mark.parametrize("name", ["walker2d_velocity", "ant_velocity", "bipedal_walker"])
def test_walker_scenarios_compare_only_the_learner_against_the_velocity_budget(name):
    s = load_scenario(f"scenarios/{name}.toml")
    assert s.is_walker and s.has_learner
    assert s.controllers() == ["learned"] and s.budget_map() == {"velocity": 25.0}


def test_held_out_patients_come_from_another_seed_than_training():
    s = loads_scenario(MINIMAL + "\n")
    assert s.held_out_seed == s.seed + HELD_OUT_SEED_OFFSET != s.seed


def test_model_dependent_defaults_are_filled_in_by_resolving():
    r = loads_scenario('name = "e"\n[patients]\nmodel = "epileptor"\n').resolved()
    assert r.objective.energy_weight == 0.05 and r.objective.over_suppression_floor == 0.0
    assert r.compare.controllers == ["off", "cdbs", "single_threshold", "dual_threshold", "pi"]
    assert r.learner.n_envs == r.patients.train
    assert r.limits["amplitude_ma"] == [0.0, 3.0] and r.sensor.stim_frequency_hz == 130.0


def test_every_problem_is_reported_at_once_with_its_field_path():
    text = (
        'name = "x"\nfoo = 1\n[patients]\nmodel = "linear"\ntrain = 0\n'
        '[sensor]\ndropout = 2.0\n[learner]\nalgo = "sac"\n'
    )
    got = problems(text)
    assert any(p.startswith("foo: unknown key") for p in got)
    assert any(p.startswith("patients.train: 0 is not allowed (allowed: >= 1)") for p in got)
    assert any(p.startswith("sensor.dropout: 2.0") for p in got)
    assert any(p.startswith("learner.algo: 'sac'") and "ppo_lag" in p for p in got)


def test_limits_are_validated_by_stimulation_limits_with_the_field_path():
    (p,) = problems(MINIMAL + "[limits]\namplitude_ma = [0.0, 31.0]\n")
    assert p.startswith("limits.amplitude_ma.max: 31.0 is not allowed") and "charge density" in p
    shannon = "amplitude_ma = [0.0, 10.0]\npulse_width_us = 400.0\ncontact_area_cm2 = 0.2\n"
    (p,) = problems(MINIMAL + "[limits]\n" + shannon)  # Q = 4 uC, D = 20: k = 1.90
    assert p.startswith("limits.amplitude_ma.max") and "Shannon" in p
    (p,) = problems(MINIMAL + "[limits]\nramp_up = 5.0\n")
    assert p.startswith("limits.ramp_up: unknown key") and "ramp_up_ma_per_s" in p


def test_strict_types_reject_strings_for_numbers_and_floats_for_integers():
    assert problems(MINIMAL.replace('"linear"\n', '"linear"\ntrain = "8"\n')) == [
        "patients.train: '8' is not allowed (allowed: an integer)"
    ]
    assert problems('name = "x"\nseed = 1.5\n[patients]\nmodel = "linear"\n') == [
        "seed: 1.5 is not allowed (allowed: an integer)"
    ]


def test_unknown_patient_model_parameters_are_named_with_what_is_known():
    (p,) = problems(MINIMAL + "overrides = { gain = 2.0 }\n")
    assert p.startswith("patients.overrides.gain: unknown parameter (allowed:")


def test_baselines_do_not_apply_to_walkers():
    text = 'name = "w"\n[patients]\nmodel = "ant"\n[learner]\nalgo = "ppo_lag"\n'
    got = problems(text + '[compare]\ncontrollers = ["cdbs", "learned"]\n[sensor]\nsnr_db = 3.0\n')
    assert any(p.startswith("compare.controllers: 'cdbs'") for p in got)
    assert any(p.startswith("sensor: does not apply to walker tasks") for p in got)
    assert loads_scenario(text).controllers() == ["learned"]


@pytest.mark.parametrize(
    ("model", "env_id"),
    [
        ("walker2d_v4", "neuromod/SafeWalker2dVelocity-v1"),
        ("ant_v4", "neuromod/SafeAntVelocity-v1"),
    ],
)
def test_the_like_for_like_walkers_are_scenario_models(model, env_id):
    text = f'name = "w"\n[patients]\nmodel = "{model}"\n[learner]\nalgo = "ppo_lag"\n'
    sc = loads_scenario(text)
    assert sc.is_walker and sc.env_id == env_id and sc.controllers() == ["learned"]


def test_baseline_amplitudes_must_lie_inside_the_stimulator_window():
    (p,) = problems(MINIMAL + "[baselines.cdbs]\namplitude_ma = 3.5\n")
    assert p.startswith("baselines.cdbs.amplitude_ma: 3.5") and "[0, 3]" in p


def test_learned_needs_a_learner_or_a_checkpoint():
    (p,) = problems(MINIMAL + '[compare]\ncontrollers = ["learned"]\n')
    assert p.startswith("compare.controllers:") and "learner" in p


def test_toml_writer_round_trips_awkward_values():
    data = {
        "s": 'quote " and \\ and ü',
        "f": 1e-7,
        "big": 409_600,
        "lst": [[0.0, 3.0], [0.5, 2.0]],
        "t": {"empty": {}, "x": True, "odd key": 1},
    }
    assert tomllib.loads(dumps_toml(data)) == data


def test_docs_describe_every_scenario_field():
    from pathlib import Path

    from pydantic import BaseModel

    from neuromod.scenario import Scenario
    from safety import StimulationLimits

    doc = (Path(__file__).resolve().parents[1] / "docs" / "scenarios.md").read_text()

    def paths(model, prefix=""):
        for name, f in model.model_fields.items():
            ann = [f.annotation, *getattr(f.annotation, "__args__", ())]
            sub = [a for a in ann if isinstance(a, type) and issubclass(a, BaseModel)]
            if sub and sub[0].model_fields:
                yield from paths(sub[0], f"{prefix}{name}.")
            elif not sub:
                yield f"{prefix}{name}"

    missing = [p for p in paths(Scenario) if f"`{p}`" not in doc]
    missing += [
        f"limits.{k}"
        for k in StimulationLimits.__dataclass_fields__
        if not k.startswith("_") and f"`limits.{k}`" not in doc
    ]
    assert not missing, missing
