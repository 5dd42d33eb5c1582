"""``neuromod export-controller``: a trained run's learned controller becomes a checked device
artifact; user errors are one line, exit 2, and nothing already there is lost."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from neuromod.cli import app
from neuromod.device import MANIFEST_FILE, load_controller

runner = CliRunner()

TINY = """name = "tinydev"
seed = 3
[patients]
model = "linear"
train = 1
held_out = 2
[estimator]
calibration_s = 4.0
[evaluation]
episodes = 1
episode_s = 1.0
[compare]
controllers = ["off", "learned"]
[outputs]
rerun = false
report = false
[learner]
algo = "ppo_lag"
env_steps = 32
n_envs = 1
[learner.config]
rollout_steps = 32
hidden_sizes = [8]
update_epochs = 1
num_minibatches = 1
"""


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A real (tiny) run: trained, then evaluated with the learned controller."""
    d = tmp_path_factory.mktemp("devcli")
    (d / "tiny.toml").write_text(TINY)
    out = runner.invoke(app, ["run", str(d / "tiny.toml"), "--out", str(d / "run"), "-q"])
    assert out.exit_code == 0, out.stderr
    return d / "run"


def _error_line(out, *names: str) -> str:
    assert out.exit_code == 2, (out.exit_code, out.stdout, out.stderr)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert "Traceback" not in out.stdout + out.stderr
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def test_export_controller_writes_an_artifact_checked_against_the_run(trained_run, tmp_path):
    out = tmp_path / "ctl"
    r = runner.invoke(app, ["export-controller", str(trained_run), "--out", str(out)])
    assert r.exit_code == 0, r.stderr
    assert "equal within 1e-09 mA" in r.stdout and "0 hard-limit violations" in r.stdout
    m = json.loads((out / MANIFEST_FILE).read_text())
    assert m["format"] == "neuromod-device-controller" and m["patient_ids"] == [0, 1]
    v = m["verification"]
    assert v["equal"] and v["max_abs_diff_ma"] <= 1e-9 and v["hard_limit_violations"] == 0
    assert v["patients"] == 2 and v["periods_per_episode"] > 10
    summary = json.loads((trained_run / "summary.json").read_text())
    [entry] = [c for c in summary["controllers"].values() if "checkpoint" in c]
    ck = (trained_run / entry["checkpoint"]).resolve()
    assert m["source"]["checkpoint"] == str(ck)
    assert sorted(p.name for p in out.iterdir()) == [
        "controller.npz",
        "manifest.json",
        "policy.npz",
    ]
    ctrl = load_controller(out, patient=1)
    spp = ctrl.samples_per_period
    cmd = ctrl.reset(1.0, np.zeros(spp))
    assert cmd.shape == (1,) and np.isfinite(cmd).all()


def test_export_controller_refuses_user_errors_in_one_line(trained_run, tmp_path):
    out = tmp_path / "ctl"
    ok = ["export-controller", str(trained_run), "--out", str(out), "--verify-episodes", "0"]
    assert runner.invoke(app, ok).exit_code == 0
    before = (out / MANIFEST_FILE).read_text()
    _error_line(runner.invoke(app, ok), "--out", "not empty")
    assert (out / MANIFEST_FILE).read_text() == before  # nothing lost
    assert runner.invoke(app, [*ok, "--overwrite"]).exit_code == 0
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    bad = ["export-controller", str(trained_run), "--out", str(other), "--overwrite"]
    _error_line(runner.invoke(app, bad), "not an earlier export")
    assert (other / "keep.txt").read_text() == "mine"
    _error_line(runner.invoke(app, ["export-controller", str(tmp_path / "nope")]), "no such run")
    empty = tmp_path / "empty_run"
    empty.mkdir()
    _error_line(runner.invoke(app, ["export-controller", str(empty)]), "scenario.toml")
    _error_line(
        runner.invoke(app, ["export-controller", str(trained_run), "--verify-episodes", "-1"]),
        "--verify-episodes",
    )
    _error_line(
        runner.invoke(
            app, ["export-controller", str(trained_run), "--checkpoint", str(tmp_path / "x.pt")]
        ),
        "--checkpoint",
    )
    assert not (trained_run / "export").exists()  # no default-out folder left by the errors
