"""Bring your own: outside patient models and controllers by import path or entry point."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import patient_models
from neuromod.controllers import make_controller, resolve_controller
from neuromod.scenario import ScenarioError, load_scenario
from safety import StimulationLimits

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = ROOT / "tests" / "data" / "plugins"
EXAMPLE = ROOT / "examples" / "wilson_cowan"

SCENARIO = """name = "outside"
seed = 0

[patients]
model = "{model}"
train = 1
held_out = 2

[learner]
algo = "none"

[evaluation]
episodes = 1
episode_s = 2.0

[estimator]
calibration_s = 8.0

[compare]
controllers = {controllers}
{extra}
"""


@pytest.fixture
def on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))


def _write(tmp_path, model, controllers='["off", "cdbs"]', extra=""):
    p = tmp_path / "s.toml"
    p.write_text(SCENARIO.format(model=model, controllers=controllers, extra=extra))
    return p


def _problems(path) -> list[str]:
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    return [str(p) for p in err.value.problems]


def test_an_import_path_names_an_outside_model_everywhere(on_path, tmp_path):
    s = load_scenario(_write(tmp_path, "outside_things:RenamedLinear"))
    assert s.env_id == "neuromod/Patient-v0" and s.is_outside_model
    origin = patient_models.origin("outside_things:RenamedLinear")
    assert origin["name"] == "renamed_linear" and origin["module"] == "outside_things"
    assert origin["via"] == "import path"
    from neuromod.runner import env_kwargs

    assert env_kwargs(s, "eval")["model"] == "outside_things:RenamedLinear"


@pytest.mark.parametrize(
    ("model", "says"),
    [
        ("no_such_model", "unknown patient model 'no_such_model'"),
        ("no_such_module:Model", "module 'no_such_module' not found"),
        ("outside_things:Missing", "has no attribute 'Missing'"),
        ("outside_things:NotAModel", "is not a patient model"),
        ("outside_things:HalfModel", "does not implement _advance, _make_feature"),
        ("outside_things:CrashingModel", "could not be simulated (RuntimeError: the integrator"),
    ],
)
def test_a_model_that_cannot_be_used_is_one_line_up_front(on_path, tmp_path, model, says):
    problems = _problems(_write(tmp_path, model))
    assert len(problems) == 1 and "patients.model" in problems[0] and says in problems[0]


def test_the_cli_refuses_a_broken_model_in_one_line(tmp_path):
    path = _write(tmp_path, "outside_things:HalfModel")
    env = {**os.environ, "PYTHONPATH": str(PLUGINS)}
    r = subprocess.run(
        [sys.executable, "-m", "neuromod.cli", "validate", str(path)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "does not implement" in lines[0] and "patients.model" in lines[0]


@pytest.mark.parametrize(
    ("controller", "extra", "says"),
    [
        ("outside_things:HalfController", "", "no act()"),
        ("outside_things:Nope", "", "has no attribute 'Nope'"),
        ("no_such_controller", "", "is not a controller"),
        (
            "outside_things:Constant",
            '[compare.params."outside_things:Constant"]\nvolume = 3',
            "unexpected keyword argument 'volume'",
        ),
    ],
)
def test_a_controller_that_cannot_be_used_is_one_line_up_front(
    on_path, tmp_path, controller, extra, says
):
    path = _write(tmp_path, "linear", f'["off", "{controller}"]', extra)
    problems = _problems(path)
    assert len(problems) == 1 and "compare" in problems[0] and says in problems[0], problems


def test_an_outside_controller_is_built_with_its_params(on_path):
    lim = StimulationLimits(n_channels=2)
    ctrl = make_controller("outside_things:Constant", {"amplitude_ma": 0.7}, limits=lim, dt_s=0.02)
    ctrl.reset(3)
    assert np.array_equal(ctrl.act(np.zeros((3, 8))), np.full((3, 2), 0.7))
    assert resolve_controller("outside_things:Constant")[1]["via"] == "import path"


def test_the_generic_env_id_takes_any_model(on_path):
    env = gym.make("neuromod/Patient-v0", model="outside_things:RenamedLinear", calibration_s=8.0)
    obs, _ = env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5]))
    assert obs.shape == env.observation_space.shape and "shield" in info
    assert env.unwrapped.loop.patients.name == "renamed_linear"
    venv = gym.make_vec("neuromod/Patient-v0", num_envs=2, model="linear", calibration_s=8.0)
    assert venv.reset(seed=0)[0].shape[0] == 2
    with pytest.raises(ValueError, match="needs model="):
        gym.make("neuromod/Patient-v0")
    from gymnasium.utils.env_checker import check_env

    check_env(env.unwrapped, skip_render_check=True)


def test_import_neuromod_registers_the_gymnasium_ids():
    code = (
        "import gymnasium as gym, neuromod\n"
        "gym.register_envs(neuromod)\n"
        "ids = [i for i in gym.registry if i.startswith('neuromod/')]\n"
        "assert 'neuromod/Patient-v0' in ids and 'neuromod/ParkinsonBeta-v0' in ids, ids\n"
        "import sys; assert 'neuromod.envs.neuromod_env' not in sys.modules  # cheap\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def installed_example(tmp_path_factory) -> Path:
    """The example package installed (as pip installs it, entry points and all) into a
    folder of its own, so the test environment itself is left as it was."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(EXAMPLE)],
        check=True, capture_output=True,
    )  # fmt: skip
    return target


def test_the_example_package_runs_through_neuromod_run_by_its_entry_points(
    installed_example, tmp_path
):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(installed_example)}
    r = subprocess.run(
        [sys.executable, "-m", "neuromod.cli", "run", str(EXAMPLE / "scenario.toml"), "-q",
         "--out", str(out)],
        capture_output=True, text=True, env=env, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["env_id"] == "neuromod/Patient-v0"
    model = s["patient_model"]
    assert model["name"] == "wilson_cowan" and model["module"] == "neuromod_wilson_cowan.model"
    assert model["distribution"] == "neuromod-wilson-cowan" and model["version"] == "0.1.0"
    assert "entry point" in model["via"]
    assert s["plugins"]["beta_proportional"]["qualname"] == "BetaProportional"
    assert set(s["controllers"]) == {"off", "cdbs", "dual_threshold", "beta_proportional"}
    for c in s["controllers"].values():
        assert c["hard_limit_violations"]["total"] == 0
    # The outside controller lowers beta (the rhythm the model makes) below off's.
    assert s["controllers"]["beta_proportional"]["biomarker_pct_of_off"]["mean"] < 95.0
    html = (out / "report.html").read_text()
    assert "wilson_cowan (neuromod_wilson_cowan.model.WilsonCowan" in html
    from neuromod.telemetry import read_mcap_metadata

    meta = read_mcap_metadata(out / "episodes.mcap")["run"]
    assert meta["patient_model.name"] == "wilson_cowan"
    assert meta["patient_model.version"] == "0.1.0"
