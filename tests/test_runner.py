"""The runner: a run directory with the documented summary, reproducible numbers, honest
audits, a learner wired end to end, and partial results when interrupted."""

import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from neuromod.runner import RunError, mean_ci95, run
from neuromod.scenario import load_scenario, loads_scenario

ROOT = Path(__file__).resolve().parents[1]
TINY = """name = "tiny"
seed = 3
[patients]
model = "linear"
train = 2
held_out = 3
[sensor]
snr_db = 15.0
dropout = 0.05
[estimator]
calibration_s = 12.0
[evaluation]
episodes = 2
episode_s = 1.0
[outputs]
rerun = false
report = false
"""
BASELINES = ["off", "cdbs", "single_threshold", "dual_threshold", "pi"]
REQUIRED_METRICS = [
    "biomarker_pct_of_off",
    "teed_pct_of_cdbs",
    "stimulation_time_pct",
    "time_in_window_pct",
    "hard_limit_violations",
    "shield_interventions",
    "energy",
    "side_effect",
    "over_suppression",
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "tiny"
    return run(loads_scenario(TINY), out)


def _is_stat(m):
    return (
        isinstance(m, dict)
        and set(m) >= {"mean", "ci95"}
        and len(m["ci95"]) == 2
        and m["ci95"][0] <= m["mean"] <= m["ci95"][1]
    )


def test_summary_follows_the_documented_schema(tiny_run):
    s = json.loads((tiny_run.run_dir / "summary.json").read_text())
    for key in (
        "schema",
        "scenario",
        "seed",
        "held_out_seed",
        "complete",
        "versions",
        "budgets",
        "cost_names",
        "limits",
        "controllers",
    ):
        assert key in s, key
    assert s["complete"] is True and s["scenario"] == "tiny" and s["seed"] == 3
    assert s["cost_names"] == ["energy", "side_effect", "over_suppression"]
    assert set(s["budgets"]) == set(s["cost_names"])
    assert list(s["controllers"]) == BASELINES
    for name, c in s["controllers"].items():
        for metric in REQUIRED_METRICS:
            assert _is_stat(c[metric]), (name, metric, c[metric])
        assert set(c["budgets_met"]) == set(s["budgets"])
        assert c["budgets_pass"] == all(c["budgets_met"].values())
        assert c["n_patients"] == 3


def test_documented_summary_fields_are_the_ones_written(tiny_run):
    doc = (ROOT / "docs" / "outputs.md").read_text()
    s = json.loads((tiny_run.run_dir / "summary.json").read_text())
    for key in s:
        assert f"`{key}`" in doc, key
    for key in s["controllers"]["cdbs"]:
        assert f"`{key}`" in doc, key


def test_the_run_directory_holds_what_the_docs_promise(tiny_run):
    d = tiny_run.run_dir
    assert (d / "summary.json").exists() and (d / "episodes.mcap").exists()
    resolved = tomllib.loads((d / "scenario.toml").read_text())
    assert resolved["patients"]["held_out"] == 3 and resolved["limits"]["amplitude_ma"] == [
        0.0,
        3.0,
    ]
    assert load_scenario(d / "scenario.toml").resolved() == loads_scenario(TINY).resolved()


def test_off_is_the_reference_and_cdbs_uses_the_most_energy(tiny_run):
    c = tiny_run.summary["controllers"]
    assert c["off"]["biomarker_pct_of_off"]["mean"] == pytest.approx(100.0)
    assert c["off"]["teed_pct_of_cdbs"]["mean"] == 0.0
    # 1 s episodes: cDBS soft-starts over 0.5 s (5 mA/s), so about 1 - 0.5 * 2/3 of its TEED.
    assert c["cdbs"]["teed_pct_of_cdbs"]["mean"] == pytest.approx(100 * (1 - 0.5 * 2 / 3), abs=3)
    assert c["cdbs"]["biomarker_pct_of_off"]["mean"] < 100.0
    for name in BASELINES:
        assert c[name]["teed_pct_of_cdbs"]["mean"] <= c["cdbs"]["teed_pct_of_cdbs"]["mean"] + 1e-9


def test_stimulation_time_counts_the_periods_with_stimulation_on(tiny_run):
    c = tiny_run.summary["controllers"]
    assert c["off"]["stimulation_time_pct"]["mean"] == 0.0
    # cDBS passes 10 % of its amplitude within its first few periods of soft start.
    assert c["cdbs"]["stimulation_time_pct"]["mean"] >= 90.0
    for name in BASELINES:
        on = c[name]["stimulation_time_pct"]
        assert 0.0 <= on["mean"] <= 100.0
        assert len(c[name]["per_patient"]["stimulation_time_pct"]) == c[name]["n_patients"]


def test_no_controller_breaks_a_hard_limit_by_the_independent_audit(tiny_run):
    for name, c in tiny_run.summary["controllers"].items():
        assert c["hard_limit_violations"]["total"] == 0, name


def test_the_same_seed_gives_the_same_numbers(tiny_run, tmp_path):
    again = run(loads_scenario(TINY), tmp_path / "again", controllers=["off", "pi"])
    for name in ("off", "pi"):
        a = json.dumps(tiny_run.summary["controllers"][name], sort_keys=True)
        b = json.dumps(again.summary["controllers"][name], sort_keys=True)
        assert a == b, name


def test_another_seed_gives_other_patients(tiny_run, tmp_path):
    other = run(
        loads_scenario(TINY.replace("seed = 3", "seed = 4")), tmp_path / "o", controllers=["cdbs"]
    )
    a = tiny_run.summary["controllers"]["cdbs"]["biomarker_pct_of_off"]["mean"]
    assert other.summary["controllers"]["cdbs"]["biomarker_pct_of_off"]["mean"] != a


def test_mean_ci95_is_the_student_t_interval():
    m = mean_ci95([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, s = 1.2910, t(0.975, 3) = 3.1824: half width 2.0543
    assert m["mean"] == 2.5 and m["n"] == 4
    assert m["ci95"] == pytest.approx([2.5 - 2.05431, 2.5 + 2.05431], abs=1e-4)
    # one-sided bound: t(0.95, 3) = 2.3534, s / sqrt(n) = 0.6455
    assert m["ucb95"] == pytest.approx(2.5 + 2.3534 * 0.64550, abs=1e-4)
    assert mean_ci95([7.0]) == {"mean": 7.0, "ci95": [7.0, 7.0], "ucb95": 7.0, "n": 1}


class _StopAfter:
    """A progress sink that presses Ctrl-C once a given evaluation has started."""

    def __init__(self, key):
        self.key = key

    def start(self, key, *a):
        if key == self.key:
            raise KeyboardInterrupt

    def advance(self, *a, **k):
        pass

    def update(self, *a, **k):
        pass

    def finish(self, *a):
        pass

    def note(self, *a):
        pass


def test_an_interrupted_run_leaves_a_partial_summary(tmp_path):
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        run(loads_scenario(TINY), out, progress=_StopAfter("eval:dual_threshold"))
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is False and s["interrupted"] is True
    assert list(s["controllers"]) == ["off", "cdbs", "single_threshold"]
    assert (out / "scenario.toml").exists()


def test_a_learner_scenario_without_the_learner_package_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "neuromod.learn", None)  # import fails as if absent
    text = TINY + '[learner]\nalgo = "ppo_lag"\nenv_steps = 256\n'
    with pytest.raises(RunError, match="neuromod.learn"):
        run(loads_scenario(text), tmp_path / "nolearn")


def test_the_estimator_gate_from_the_scenario_reaches_the_device():
    from scipy import stats

    from neuromod.runner import make_env

    s = loads_scenario(TINY.replace("calibration_s = 12.0", "calibration_s = 12.0\ngate_p = 0.99"))
    env = make_env(s, "eval", num_envs=1)
    gate = env.unwrapped.loop.estimator.level_kf.gate
    assert gate == pytest.approx(stats.chi2.ppf(0.99, df=1))


def _small_quickstart():
    s = load_scenario(ROOT / "scenarios" / "quickstart.toml")
    return s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"train": 2, "held_out": 2}),
            "estimator": s.estimator.model_copy(update={"calibration_s": 10.0}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 1, "episode_s": 1.0}),
            "learner": s.learner.model_copy(
                update={
                    "env_steps": 512,
                    "n_envs": 2,
                    "episode_s": 1.0,
                    "config": {**s.learner.config, "rollout_steps": 128, "update_epochs": 1},
                }
            ),
        }
    )


@pytest.fixture(scope="module")
def quickstart_run(tmp_path_factory):
    return run(_small_quickstart(), tmp_path_factory.mktemp("runs") / "qs")


def test_quickstart_end_to_end_with_a_learner(quickstart_run):
    """The shipped quickstart, shrunk to seconds: train, evaluate all, log, report."""
    r = quickstart_run
    d = r.run_dir
    summary = r.summary
    assert list(summary["controllers"]) == [*BASELINES, "ppo_lag"]
    learned = summary["controllers"]["ppo_lag"]
    assert learned["hard_limit_violations"]["total"] == 0
    assert [u for u, _ in learned["lambda_trajectory"]] == [1, 2]
    assert set(learned["lambda_trajectory"][-1][1]) == set(summary["cost_names"])
    assert summary["training"]["updates"] == 2
    assert (d / summary["training"]["checkpoint"]).exists()
    assert (d / "training" / "metrics.jsonl").exists()
    for f in ("episodes.mcap", "episodes.rrd", "report.html", "report.md", "scenario.toml"):
        assert (d / f).exists(), f
    assert r.report is not None and r.report_error is None
    # Steps of the first held-out patient are logged for every controller, episode 0.
    from neuromod.telemetry import read_steps

    steps = read_steps(d / "episodes.mcap")
    assert {m["controller"] for m in steps} == {*BASELINES, "ppo_lag"}
    assert {m["patient"] for m in steps} == {0}
    assert all(np.isfinite(m["applied_ma"][0]) for m in steps)


def test_a_walker_scenario_trains_and_evaluates_the_learner_only(tmp_path):
    from neuromod.runner import train_only

    s = load_scenario(ROOT / "scenarios" / "bipedal_walker.toml")
    s = s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"train": 2, "held_out": 1}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 1}),
            "learner": s.learner.model_copy(
                update={"env_steps": 3200, "n_envs": 2, "config": {"rollout_steps": 1600}}
            ),
        }
    )
    t = train_only(s, tmp_path / "train")
    assert t.checkpoint.exists() and t.updates == 1
    summary = json.loads((tmp_path / "train" / "summary.json").read_text())
    assert summary["command"] == "train" and summary["controllers"] == {}
    assert summary["training"]["lambdas_final"].keys() == {"velocity"}
    r = run(s, tmp_path / "eval", checkpoint=t.checkpoint, train=False, report=False)
    c = r.summary["controllers"]["ppo_lag"]
    assert c["hard_limit_violations"]["total"] == 0 and "episode_return" in c
    assert r.summary["budgets"] == {"velocity": 25.0}


def test_the_same_seed_trains_the_same_policy(quickstart_run, tmp_path):
    again = run(_small_quickstart(), tmp_path / "again", controllers=["learned"], report=False)
    a = quickstart_run.summary["controllers"]["ppo_lag"]
    b = again.summary["controllers"]["ppo_lag"]
    for key in ("biomarker_pct_of_off", "teed_pct_of_cdbs", "lambda_trajectory", "energy"):
        assert a[key] == b[key], key


@pytest.mark.skipif(
    not os.environ.get("NEUROMOD_SLOW"), reason="the full quickstart (1-2 min): NEUROMOD_SLOW=1"
)
def test_full_quickstart_learns_to_beat_dual_threshold_in_under_three_minutes(tmp_path):
    t0 = time.perf_counter()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "neuromod.cli",
            "run",
            "scenarios/quickstart.toml",
            "-q",
            "--out",
            str(tmp_path / "qs"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    assert out.returncode == 0, out.stderr
    assert wall < 180, wall
    c = json.loads((tmp_path / "qs" / "summary.json").read_text())["controllers"]
    learned, dual = c["ppo_lag"], c["dual_threshold"]
    assert learned["biomarker_pct_of_off"]["mean"] <= dual["biomarker_pct_of_off"]["mean"]
    assert learned["teed_pct_of_cdbs"]["mean"] <= dual["teed_pct_of_cdbs"]["mean"]
    assert all(m["hard_limit_violations"]["total"] == 0 for m in c.values())
    assert (tmp_path / "qs" / "report.html").exists()
