"""The command line as a user meets it: one line per mistake and exit 2, runs that leave a
readable directory, even when interrupted."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from neuromod.cli import app
from neuromod.scenario import shipped_scenarios

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()

GOOD = 'name = "t"\n[patients]\nmodel = "linear"\n'
TINY = """name = "tiny"
seed = 3
[patients]
model = "linear"
train = 2
held_out = 2
[estimator]
calibration_s = 12.0
[evaluation]
episodes = 1
episode_s = 1.0
[compare]
controllers = ["off", "cdbs", "dual_threshold"]
[outputs]
rerun = false
report = false
"""

# (what is wrong, the scenario text or None for "no such file", a string the line must name)
BAD = [
    ("unknown top-level key", GOOD + "colour = 'red'\n", "colour: unknown key"),
    ("unknown key in a table", GOOD + "cohort = true\n", "patients.cohort: unknown key"),
    ("wrong type", GOOD + 'train = "8"\n', "patients.train"),
    ("out of range", GOOD + "held_out = 0\n", "patients.held_out"),
    ("unknown model", GOOD.replace("linear", "hodgkin"), "patients.model"),
    ("missing table", 'name = "t"\n', "patients: missing"),
    ("bad name", GOOD.replace('"t"', '"a b"'), "name:"),
    ("charge density", GOOD + "[limits]\namplitude_ma = [0.0, 31.0]\n", "limits.amplitude_ma.max"),
    (
        "Shannon k",
        GOOD + "[limits]\namplitude_ma = [0, 10]\npulse_width_us = 400\ncontact_area_cm2 = 0.2\n",
        "limits.amplitude_ma.max",
    ),
    ("negative ramp", GOOD + "[limits]\nramp_up_ma_per_s = -1.0\n", "limits.ramp_up_ma_per_s"),
    ("sensor range", GOOD + "[sensor]\ndropout = 1.5\n", "sensor.dropout"),
    ("estimator gate", GOOD + "[estimator]\ngate_p = 1.0\n", "estimator.gate_p"),
    ("learner algo", GOOD + '[learner]\nalgo = "sac"\n', "learner.algo"),
    ("unknown controller", GOOD + '[compare]\ncontrollers = ["aDBS"]\n', "compare.controllers"),
    (
        "thresholds reversed",
        GOOD + "[baselines.dual_threshold]\nlower = 1.2\nupper = 0.8\n",
        "baselines.dual_threshold.upper",
    ),
    (
        "amplitude outside the window",
        GOOD + "[baselines.pi]\noutput_max_ma = 4.0\n",
        "baselines.pi.output_max_ma",
    ),
    (
        "window reversed",
        GOOD + "[objective]\ntherapeutic_window = [0.8, 0.2]\n",
        "objective.therapeutic_window",
    ),
    ("unknown override", GOOD + "overrides = { speed = 2.0 }\n", "patients.overrides.speed"),
    (
        "baseline on a walker",
        'name = "w"\n[patients]\nmodel = "walker2d"\n[learner]\nalgo = "ppo_lag"\n'
        '[compare]\ncontrollers = ["pi"]\n',
        "compare.controllers",
    ),
    (
        "unknown learner setting",
        GOOD + '[learner]\nalgo = "ppo_lag"\n[learner.config]\nlearning_rate = 0.1\n',
        "learner.config.learning_rate",
    ),
    ("not TOML", "name = \n[patients", "not valid TOML"),
    (
        "nan budget",
        GOOD + "[budgets]\nenergy = nan\n",
        "budgets.energy: nan is not allowed (allowed: a finite number",
    ),
    (
        "unknown programming mode",
        GOOD + '[programming]\nmode = "clinic"\n',
        "programming.mode",
    ),
    (
        "programming step out of range",
        GOOD + '[programming]\nmode = "per_patient"\nstep_ma = 5.0\n',
        "programming.step_ma",
    ),
    (
        "programming settle longer than the hold",
        GOOD + '[programming]\nmode = "per_patient"\nhold_s = 5.0\nsettle_s = 6.0\n',
        "programming.settle_s",
    ),
    (
        "programming on a walker",
        'name = "w"\n[patients]\nmodel = "walker2d"\n[learner]\nalgo = "ppo_lag"\n'
        '[programming]\nmode = "per_patient"\n',
        "programming",
    ),
    ("missing file", None, "no such file"),
]


@pytest.mark.parametrize("what,text,field", BAD, ids=[b[0] for b in BAD])
def test_a_bad_scenario_prints_one_line_naming_the_field_and_exits_2(tmp_path, what, text, field):
    path = tmp_path / "bad.toml"
    if text is not None:
        path.write_text(text)
    for command in ("validate", "run"):
        out = runner.invoke(app, [command, str(path)])
        assert out.exit_code == 2, (what, out.stdout, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1, lines
        assert lines[0].startswith("error: ") and field in lines[0], lines[0]
        assert "allowed" in lines[0] or field in (
            "no such file",
            "not valid TOML",
            "patients: missing",
        )
        assert not isinstance(out.exception, Exception) or isinstance(out.exception, SystemExit)


def test_several_problems_give_one_line_each(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD + "train = 0\nheld_out = -2\n[sensor]\nsnr_db = 'loud'\n")
    out = runner.invoke(app, ["validate", str(path)])
    assert out.exit_code == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("error: ") for line in lines)


def test_user_errors_never_print_a_traceback_from_the_real_command():
    out = subprocess.run(
        [sys.executable, "-m", "neuromod.cli", "run", "no/such/scenario.toml"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == "error: no/such/scenario.toml: no such file"


def test_validate_accepts_every_shipped_scenario_by_path_or_name():
    names = [p.stem for p in shipped_scenarios()]
    out = runner.invoke(app, ["validate", *names])
    assert out.exit_code == 0, out.stderr
    assert out.stdout.count("ok: ") == len(names)


def test_scenarios_lists_each_shipped_scenario_on_one_line():
    out = runner.invoke(app, ["scenarios"])
    assert out.exit_code == 0
    lines = out.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == [p.stem for p in shipped_scenarios()]
    assert all("INVALID" not in ln for ln in lines)
    assert any(ln.startswith("quickstart") and "pavlides" in ln for ln in lines)


def test_bad_options_are_user_errors(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(GOOD)
    out = runner.invoke(app, ["run", str(path), "--seed", "-1"])
    assert out.exit_code == 2 and "--seed" in out.stderr
    out = runner.invoke(app, ["evaluate", str(path), "--controller", "bang_bang"])
    assert out.exit_code == 2 and "--controller" in out.stderr and "dual_threshold" in out.stderr
    out = runner.invoke(app, ["evaluate", str(path), "--controller", "learned"])
    assert out.exit_code == 2 and "--checkpoint" in out.stderr
    out = runner.invoke(app, ["train", str(path)])
    assert out.exit_code == 2 and "learner.algo" in out.stderr
    out = runner.invoke(app, ["report", str(tmp_path / "nothing")])
    assert out.exit_code == 2 and "no such run directory" in out.stderr
    out = runner.invoke(app, ["view", str(tmp_path)])
    assert out.exit_code == 2 and "episodes.rrd" in out.stderr


def test_evaluate_runs_one_controller_and_prints_the_run_directory(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    run_dir = tmp_path / "run"
    out = runner.invoke(
        app, ["evaluate", str(path), "--controller", "cdbs", "--out", str(run_dir), "--quiet"]
    )
    assert out.exit_code == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == str(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert list(summary["controllers"]) == ["cdbs"] and summary["complete"]
    assert summary["command"] == "evaluate"


def test_view_says_how_to_open_the_recording_without_a_display(tmp_path, monkeypatch):
    (tmp_path / "episodes.rrd").write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = runner.invoke(app, ["view", str(tmp_path)])
    # Nothing can be shown here: a user error that says what to do (issue 17), not exit 0.
    assert out.exit_code == 2
    assert "--web" in out.stderr and str(tmp_path / "episodes.rrd") in out.stderr


def _ctrl_c_reaches_it() -> None:
    """In the child, before exec: SIGINT back to its default, as in a foreground terminal.
    A test suite started as a background job (``cmd &`` without job control) has SIGINT
    ignored, and a child inherits that, so Ctrl-C would never reach the command under test."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_leaves_a_run_directory_that_report_can_read(tmp_path):
    path = tmp_path / "long.toml"
    long = TINY.replace("episode_s = 1.0", "episode_s = 60.0").replace(
        "report = false", "report = true"
    )
    path.write_text(long)
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "neuromod.cli", "run", str(path), "--out", str(run_dir), "-q"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_ctrl_c_reaches_it,
    )
    summary = run_dir / "summary.json"
    deadline = time.time() + 60
    while time.time() < deadline:  # wait until the first controller (off) is in the summary
        if summary.exists() and json.loads(summary.read_text())["controllers"]:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    data = json.loads(summary.read_text())
    assert data["complete"] is False and data["interrupted"] is True
    assert "off" in data["controllers"]
    assert (run_dir / "scenario.toml").exists() and (run_dir / "episodes.mcap").exists()
    out = runner.invoke(app, ["report", str(run_dir)])
    assert out.exit_code == 0, out.stderr
    assert (run_dir / "report.html").exists()


# ---- user errors, path by path: one line naming the file or field, exit 2, nothing left ----
def _one_error_line(out, *names: str) -> str:
    """The single ``error:`` line of a user error (exit 2, no traceback), naming ``names``."""
    assert out.exit_code == 2, (out.exit_code, out.stdout, out.stderr, out.exception)
    assert out.exception is None or isinstance(out.exception, SystemExit), out.exception
    assert "Traceback" not in out.stdout + out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: "), lines[0]
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


TINY_LEARNER = TINY.replace("calibration_s = 12.0", "calibration_s = 4.0") + (
    '[learner]\nalgo = "ppo_lag"\nenv_steps = 32\nn_envs = 1\n'
    "[learner.config]\nrollout_steps = 32\nhidden_sizes = [8]\nupdate_epochs = 1\n"
    "num_minibatches = 1\n"
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A real (tiny) checkpoint of the linear task, as `neuromod train` writes it."""
    from neuromod.runner import train_only
    from neuromod.scenario import loads_scenario

    t = train_only(loads_scenario(TINY_LEARNER), tmp_path_factory.mktemp("train") / "run")
    return t.checkpoint


def _bad_checkpoint(kind: str, good: Path, d: Path) -> tuple[Path, str]:
    """A checkpoint argument that is wrong in way ``kind``, and the scenario to use it with."""
    if kind == "missing":
        return d / "nope.pt", "tiny"
    if kind == "not a checkpoint":
        (d / "notes.pt").write_text("not a checkpoint")
        return d / "notes.pt", "tiny"
    if kind == "a short text file":  # torch's unpickler raises KeyError on this one
        (d / "notes.txt").write_text("hi\n")
        return d / "notes.txt", "tiny"
    if kind == "empty":
        (d / "empty.pt").write_bytes(b"")
        return d / "empty.pt", "tiny"
    if kind == "directory":
        (d / "folder").mkdir()
        return d / "folder", "tiny"
    if kind == "run directory":  # the run folder instead of RUN/training/checkpoint.pt
        return good.parents[1], "tiny"
    if kind == "truncated":
        data = good.read_bytes()
        (d / "half.pt").write_bytes(data[: len(data) // 2])
        return d / "half.pt", "tiny"
    if kind == "another task":  # the linear task's policy on a walker
        return good, str(ROOT / "scenarios" / "bipedal_walker.toml")
    if kind == "other dimensions":  # a walker's costs, but 7 observations and 1 action
        import torch

        from neuromod.learn.checkpoint import save_checkpoint

        state = torch.load(good, map_location="cpu", weights_only=True)
        state.pop("format")
        state.update(cost_names=["velocity"], budgets={"velocity": 25.0})
        return save_checkpoint(d / "walker.pt", state), str(
            ROOT / "scenarios" / "bipedal_walker.toml"
        )
    raise AssertionError(kind)


CHECKPOINT_CASES = {
    # kind: what the line must say besides the file
    "missing": "no such file",
    "not a checkpoint": "neuromod train",
    "a short text file": "not a torch checkpoint file",
    "empty": "empty",
    "directory": "checkpoint.pt",
    "run directory": "training/checkpoint.pt",
    "truncated": "cut short",
    "another task": "walker task",
    "other dimensions": "24 and 4",
}


@pytest.mark.parametrize("kind", list(CHECKPOINT_CASES))
def test_a_bad_checkpoint_is_one_line_and_leaves_no_run_directory(
    kind, checkpoint, tmp_path, monkeypatch
):
    work = tmp_path / "work"
    work.mkdir()
    ckpt, scenario = _bad_checkpoint(kind, checkpoint, tmp_path)
    if scenario == "tiny":
        scenario = str(tmp_path / "tiny.toml")
        Path(scenario).write_text(TINY)
    monkeypatch.chdir(work)  # the default run directory would go to work/runs
    args = ["evaluate", scenario, "-c", "learned", "--checkpoint", str(ckpt), "-q"]
    out = runner.invoke(app, args)
    _one_error_line(out, "--checkpoint", str(ckpt), CHECKPOINT_CASES[kind])
    out = runner.invoke(app, [*args, "--out", str(tmp_path / "run")])
    _one_error_line(out, "--checkpoint", str(ckpt))
    assert list(work.iterdir()) == [] and not (tmp_path / "run").exists()


def test_a_bad_checkpoint_in_the_scenario_names_the_file_and_field(tmp_path):
    (tmp_path / "notes.pt").write_text("not a checkpoint")
    path = tmp_path / "s.toml"
    text = TINY.replace('controllers = ["off", "cdbs", "dual_threshold"]', "")
    path.write_text(text.replace("[compare]", f"[compare]\ncheckpoint = '{tmp_path / 'notes.pt'}'"))
    for command in (["run", str(path)], ["evaluate", str(path), "-c", "learned"]):
        out = runner.invoke(app, [*command, "--out", str(tmp_path / "run"), "-q"])
        _one_error_line(out, f"{path}: compare.checkpoint", "notes.pt", "neuromod train")
        assert not (tmp_path / "run").exists()


def test_a_good_checkpoint_still_evaluates(checkpoint, tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    run_dir = tmp_path / "run"
    args = ["evaluate", str(path), "-c", "learned", "--checkpoint", str(checkpoint)]
    out = runner.invoke(app, [*args, "--out", str(run_dir), "-q"])
    assert out.exit_code == 0, out.stderr
    assert list(json.loads((run_dir / "summary.json").read_text())["controllers"]) == ["learned"]


def test_a_training_error_leaves_no_run_directory(tmp_path, monkeypatch):
    path = tmp_path / "t.toml"
    path.write_text(TINY_LEARNER.replace("update_epochs = 1", "update_epochs = 1\ngamma = 2.0"))
    monkeypatch.chdir(tmp_path)
    out = runner.invoke(app, ["train", str(path), "--out", "new/run", "-q"])
    _one_error_line(out, "gamma", "allowed")
    assert not (tmp_path / "new").exists()


def _limits_case(kind: str, d: Path) -> tuple[Path, tuple[str, ...]]:
    if kind == "directory":
        return d, (str(d), "directory")
    if kind == "binary":
        (d / "b.toml").write_bytes(b"\xff\xfe\x00binary")
        return d / "b.toml", ("b.toml", "UTF-8")
    if kind == "walker scenario":
        p = ROOT / "scenarios" / "ant_velocity.toml"
        return p, (str(p), "patients.model", "walker", "action limits")
    if kind == "unknown key":
        (d / "l.toml").write_text("amplitude_ma = [0.0, 3.0]\ncolour = 1\n")
        return d / "l.toml", ("l.toml", "colour: unknown key", "pulse_width_us")
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["directory", "binary", "walker scenario", "unknown key"])
def test_limits_on_a_bad_file_is_one_line(kind, tmp_path):
    path, names = _limits_case(kind, tmp_path)
    _one_error_line(runner.invoke(app, ["limits", str(path)]), *names)


def test_limits_on_a_directory_prints_no_traceback_from_the_real_command(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "neuromod.cli", "limits", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip() == f"error: {tmp_path}: is a directory (allowed: a TOML file)"


def test_limits_of_a_scenario_without_a_limits_table_are_the_default_stimulator(tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(GOOD)
    out = runner.invoke(app, ["limits", str(path)])
    assert out.exit_code == 0, out.stderr
    assert "0.18" in out.stdout  # charge per phase at the default 3 mA, 60 us


@pytest.mark.parametrize(
    "args,name",
    [
        (["run", "{s}", "--seed", "abc"], "--seed: "),
        (["sweep", "{s}", "--workers", "two"], "--workers: "),
        (["run", "{s}", "--colour", "red"], "--colour"),
        (["evaluate", "{s}"], "--controller"),
    ],
    ids=["non-integer seed", "non-integer workers", "unknown option", "missing option"],
)
def test_usage_errors_are_one_line(args, name, tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(GOOD)
    out = runner.invoke(app, [a.replace("{s}", str(path)) for a in args])
    _one_error_line(out, name, f"neuromod {args[0]} --help")


@pytest.mark.parametrize("command", ["run", "evaluate", "train", "sweep"])
def test_an_output_path_that_is_a_file_is_one_line(command, tmp_path):
    path = tmp_path / "t.toml"
    path.write_text(TINY_LEARNER)
    (tmp_path / "taken").write_text("keep me")
    extra = ["-c", "cdbs"] if command == "evaluate" else []
    for out_path in (tmp_path / "taken", tmp_path / "taken" / "run"):
        out = runner.invoke(app, [command, str(path), *extra, "--out", str(out_path), "-q"])
        _one_error_line(out, "--out", str(out_path), "not a directory")
    assert (tmp_path / "taken").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.toml", "taken"]


def test_an_output_directory_that_cannot_be_written_is_one_line(tmp_path, monkeypatch):
    path = tmp_path / "t.toml"
    path.write_text(TINY)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: let the check see what a user would
        real = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != locked and real(p, mode))
    try:
        out = runner.invoke(app, ["run", str(path), "--out", str(locked / "run"), "-q"])
        _one_error_line(out, "--out", str(locked), "not writable")
    finally:
        locked.chmod(0o755)
    assert list(locked.iterdir()) == []


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "run"
    path = d.parent / "tiny.toml"
    path.write_text(TINY)
    out = runner.invoke(app, ["evaluate", str(path), "-c", "cdbs", "--out", str(d), "-q"])
    assert out.exit_code == 0, out.stderr
    return d


@pytest.mark.parametrize(
    "file,content,what",
    [
        ("summary.json", b'{"complete": tru', "summary.json: not a run summary"),
        ("summary.json", b"[1, 2]", "summary.json: not a run summary"),
        ("scenario.toml", b"\xff\xfe", "scenario.toml: not a UTF-8 text file"),
        ("episodes.mcap", b"garbage, not MCAP", "episodes.mcap: not an MCAP recording"),
    ],
    ids=["summary not JSON", "summary not an object", "scenario not text", "mcap garbage"],
)
def test_report_on_a_damaged_run_file_is_one_line(run_dir, tmp_path, file, content, what):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    (d / file).write_bytes(content)
    _one_error_line(runner.invoke(app, ["report", str(d)]), str(d / file).replace(file, what))
    assert not (d / "report.html").exists() and not (d / "report.md").exists()


def test_view_of_a_recording_that_is_not_one_is_one_line(tmp_path):
    (tmp_path / "episodes.rrd").write_text("garbage")
    out = runner.invoke(app, ["view", str(tmp_path)])
    _one_error_line(out, str(tmp_path / "episodes.rrd"), "not a Rerun recording")
