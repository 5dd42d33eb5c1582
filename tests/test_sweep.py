"""Sweeps: every seed x setting is a full run in its own directory, on a process pool or on
Ray with the same numbers; a killed sweep resumes where it stopped; a failing run is recorded
and the others finish; a large cohort evaluated in chunks equals one batch."""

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
from neuromod.scenario import load_scenario
from neuromod.sweep import (
    SweepError,
    evaluate_cohort,
    parse_seeds,
    parse_setting,
    parse_value,
    plan,
    sweep,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "sweep_tiny.toml"
SEEDS = [0, 1]
SETTINGS = ["budgets.energy=0.05,0.5"]
NAMES = [f"seed{k}__budgets.energy={e}" for k in SEEDS for e in ("0.05", "0.5")]
cli = CliRunner()


def _no_report_scenario(tmp: Path) -> Path:
    """The tiny scenario without reports (the slow part of a tiny run)."""
    path = tmp / "tiny_no_report.toml"
    path.write_text(TINY.read_text().replace("rerun = false\n", "rerun = false\nreport = false\n"))
    return path


def _numbers(run_dir: Path) -> dict:
    """What must not depend on the backend: every controller's metrics and the training."""
    s = json.loads((run_dir / "summary.json").read_text())
    training = {k: v for k, v in (s["training"] or {}).items() if k != "wall_s"}
    return {"controllers": s["controllers"], "training": training}


@pytest.fixture(scope="module")
def tiny():
    return load_scenario(TINY)


@pytest.fixture(scope="module")
def local_sweep(tiny, tmp_path_factory):
    return sweep(tiny, SEEDS, SETTINGS, tmp_path_factory.mktemp("sweeps") / "local", workers=2)


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def warm_backend(request):
    """Ray when installed (its workers stay warm across tests), else the local pool."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "local"
    request.getfixturevalue("ray_local")
    return "ray"


# ---- the plan ------------------------------------------------------------------------------
def test_the_plan_is_every_seed_times_every_setting_named_by_both(tiny):
    specs = plan(tiny, [0, 1], ["budgets.energy=0.3,0.5", "learner.env_steps=1e2"])
    assert [sp.name for sp in specs] == [
        "seed0__budgets.energy=0.3__learner.env_steps=100",
        "seed0__budgets.energy=0.5__learner.env_steps=100",
        "seed1__budgets.energy=0.3__learner.env_steps=100",
        "seed1__budgets.energy=0.5__learner.env_steps=100",
    ]
    sp = specs[3]
    assert sp.scenario.seed == 1 and sp.scenario.budgets.energy == 0.5
    assert sp.scenario.learner.env_steps == 100 and isinstance(
        sp.settings["learner.env_steps"], int
    )
    assert sp.scenario.budgets.side_effect == tiny.budgets.side_effect  # the rest as written


def test_values_are_read_as_toml_and_seeds_as_ranges():
    assert parse_value("0.3") == 0.3 and parse_value("true") is True
    assert parse_value('"a b"') == "a b" and parse_value("linear") == "linear"
    assert parse_value("[0, 2]") == [0, 2]
    assert parse_setting("limits.amplitude_ma=[0,2],[0,3]") == (
        "limits.amplitude_ma",
        [[0, 2], [0, 3]],
    )
    assert parse_seeds("0-3,7,2") == [0, 1, 2, 3, 7]
    for bad in ("3-1", "a", "1-"):
        with pytest.raises(SweepError, match="--seeds"):
            parse_seeds(bad)


def test_every_invalid_combination_is_reported_before_anything_runs(tiny):
    with pytest.raises(SweepError) as e:
        plan(tiny, [0], ["budgets.energy=0.3,200", "learner.config.actor_lr=-1"])
    assert sorted(e.value.lines) == [
        "--set budgets.energy: 200 is not allowed (allowed: <= 100.0)",
        "--set learner.config.actor_lr: -1 is not allowed (allowed: a finite number > 0)",
    ]


@pytest.mark.parametrize(
    "args, line",
    [
        (
            ["--set", "budgets.energy=0.3,200"],
            "--set budgets.energy: 200 is not allowed (allowed: <= 100.0)",
        ),
        (
            ["--set", "budgets.enrgy=0.3"],
            "--set budgets.enrgy: unknown key (allowed: energy, side_effect",
        ),
        (
            ["--set", "patients.held_out=0"],
            "--set patients.held_out: 0 is not allowed (allowed: >= 1)",
        ),
        (["--seeds", "9-1"], "--seeds: '9-1' is not allowed"),
        (["--set", "seed=1"], "--set seed: not allowed (allowed: --seeds"),
        (["--address", "auto"], "--address: only with --backend ray"),
        (["--patients", "10"], "--patients: only with --cohort-eval"),
        (["--cohort-eval", "learned"], "--checkpoint: missing"),
    ],
)
def test_a_bad_option_prints_one_line_and_exits_2_without_running(tmp_path, args, line):
    out = tmp_path / "sweep"
    r = cli.invoke(app, ["sweep", str(TINY), "--out", str(out), "-q", *args])
    assert r.exit_code == 2, r.output
    errors = [x for x in r.stderr.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {line}"), r.stderr
    assert "Traceback" not in r.output and not out.exists()


def test_without_ray_the_ray_backend_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    out = tmp_path / "sweep"
    r = cli.invoke(app, ["sweep", str(TINY), "--backend", "ray", "--out", str(out), "-q"])
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [
        "error: --backend ray: Ray is not installed (install it with: "
        "pip install 'neuromod[distributed]')"
    ]
    assert not out.exists()


# ---- running -------------------------------------------------------------------------------
def test_a_sweep_runs_every_combination_into_its_own_run_directory(local_sweep):
    d = local_sweep.sweep_dir
    assert local_sweep.complete and not local_sweep.failed
    data = json.loads((d / "sweep.json").read_text())
    assert [r["name"] for r in data["runs"]] == NAMES
    for r in data["runs"]:
        run = d / r["name"]
        summary = json.loads((run / "summary.json").read_text())
        assert summary["complete"] is True and summary["seed"] == r["seed"]
        assert summary["budgets"]["energy"] == r["settings"]["budgets.energy"]
        assert summary["training"]["updates"] >= 1  # the learner trained
        assert (run / "episodes.mcap").exists() and (run / "report.html").exists()
        assert r["status"] == "complete" and r["report"] == f"{r['name']}/report.html"
    html = (d / "sweep.html").read_text()
    for name in NAMES:
        assert f"href='{name}/report.html'" in html


def test_the_aggregate_summarises_across_seeds_and_by_setting_value(local_sweep):
    agg = local_sweep.data["aggregate"]
    assert [g["group"] for g in agg["groups"]] == ["budgets.energy=0.05", "budgets.energy=0.5"]
    for g in agg["groups"]:
        assert g["seeds"] == SEEDS and g["n_complete"] == 2
        assert list(g["controllers"]) == ["off", "cdbs", "dual_threshold", "ppo_lag"]
        stat = g["controllers"]["ppo_lag"]["metrics"]["biomarker_pct_of_off"]
        assert stat["n"] == 2 and stat["ci95"][0] <= stat["mean"] <= stat["ci95"][1]
        runs = [
            json.loads((local_sweep.sweep_dir / n / "summary.json").read_text()) for n in g["runs"]
        ]
        per_run = [s["controllers"]["ppo_lag"]["biomarker_pct_of_off"]["mean"] for s in runs]
        assert stat["mean"] == pytest.approx(sum(per_run) / 2)
    (low, high) = agg["effects"]["budgets.energy"]
    assert low["value"] == 0.05 and high["value"] == 0.5 and low["n_complete"] == 2
    # The tight budget is priced: the learner's energy multiplier rose; the loose one's did not.
    lam = {
        n: json.loads((local_sweep.sweep_dir / n / "summary.json").read_text())["training"][
            "lambdas_final"
        ]["energy"]
        for n in NAMES
    }
    assert all(lam[n] > 0 for n in NAMES if "0.05" in n)
    assert all(lam[n] == 0 for n in NAMES if "0.5" in n and "0.05" not in n)


def test_each_seed_pairs_the_learned_controller_with_the_best_clinical_one_in_budget(local_sweep):
    """Per seed, the Wilcoxon signed-rank test over the held-out patients, on the learned
    controller's and the comparator's per-patient biomarker from the run's own summary."""
    from scipy import stats

    for g in local_sweep.data["aggregate"]["groups"]:
        paired = g["paired"]
        assert [r["seed"] for r in paired["rows"]] == SEEDS
        for name, row in zip(g["runs"], paired["rows"], strict=True):
            summary = json.loads((local_sweep.sweep_dir / name / "summary.json").read_text())
            ctrls = summary["controllers"]
            in_budget = [c for c in ("cdbs", "dual_threshold") if ctrls[c]["budgets_pass"]]
            assert row["clinical_in_budget"] == in_budget
            assert row["learned"] == "ppo_lag"
            assert row["learned_budgets_pass"] == ctrls["ppo_lag"]["budgets_pass"]
            pool = in_budget
            if not in_budget:  # then: the best clinical at no more energy than the learned
                e = ctrls["ppo_lag"]["teed_pct_of_cdbs"]["mean"]
                pool = [
                    c
                    for c in ("cdbs", "dual_threshold")
                    if ctrls[c]["teed_pct_of_cdbs"]["mean"] <= e
                ]
            if not pool:
                assert row["best_clinical"] is None and row["at_least_as_good"] is None
                continue
            best = min(pool, key=lambda c: ctrls[c]["biomarker_pct_of_off"]["mean"])
            assert row["comparator_rule"].startswith("inside" if in_budget else "no more energy")
            assert row["best_clinical"] == best
            x = ctrls["ppo_lag"]["per_patient"]["biomarker_pct_of_off"]
            y = ctrls[best]["per_patient"]["biomarker_pct_of_off"]
            d = [a - b for a, b in zip(x, y, strict=True)]
            assert row["wilcoxon"]["n"] == len(d)
            if any(v != 0 for v in d):
                assert row["wilcoxon"]["p_value"] == pytest.approx(stats.wilcoxon(d).pvalue)
        li = paired["learned_in_budget"]
        assert li["runs"] == 2 and li["passed"] == sum(
            r["learned_budgets_pass"] for r in paired["rows"]
        )


def test_the_sweep_page_draws_suppression_against_energy_with_the_budgets(local_sweep):
    """sweep.html has the picture (a PNG with one point per seed and controller) and the
    per-seed paired table; the picture's data are every seed's own cohort means."""
    html = (local_sweep.sweep_dir / "sweep.html").read_text()
    assert html.count("<img src='data:image/png;base64,") == 2  # one per settings group
    assert "Wilcoxon signed-rank" in html and "best clinical in budget" in html
    g = local_sweep.data["aggregate"]["groups"][0]
    pts = {(p["seed"], p["controller"]): p for p in g["points"]}
    assert len(pts) == 2 * 4
    for name, seed in zip(g["runs"], g["seeds"], strict=True):
        summary = json.loads((local_sweep.sweep_dir / name / "summary.json").read_text())
        for c, e in summary["controllers"].items():
            assert pts[seed, c]["y"] == e["biomarker_pct_of_off"]["mean"]
            assert pts[seed, c]["x"] == e["energy"]["mean"]
            assert pts[seed, c]["budgets"]["energy"]["budget"] == summary["budgets"]["energy"]


def test_ray_gives_the_same_numbers_as_the_local_pool(local_sweep, ray_local, tiny, tmp_path):
    result = sweep(tiny, SEEDS, SETTINGS, tmp_path / "ray", backend="ray", report=False)
    assert result.complete and result.data["backend"] == "ray" and result.data["parallelism"] == 2
    for name in NAMES:
        assert _numbers(tmp_path / "ray" / name) == _numbers(local_sweep.sweep_dir / name), name
    assert ray_local.is_initialized()  # a Ray the caller started is left running


def test_a_failing_run_is_recorded_and_the_others_complete(local_sweep, warm_backend, tmp_path):
    good = local_sweep.sweep_dir / NAMES[0] / "training" / "checkpoint.pt"
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    out = tmp_path / "sweep"
    r = cli.invoke(
        app,
        [
            "sweep", str(_no_report_scenario(tmp_path)), "-q", "--out", str(out),
            "--backend", warm_backend,
            "--set", f"compare.checkpoint='{good}','{bad}'",
            "--set", 'compare.controllers=["off", "learned"]',
        ],
    )  # fmt: skip
    assert r.exit_code == 1, r.output
    assert r.stdout.strip().splitlines()[-1] == str(out)
    assert "1 of 2 runs failed" in r.stderr
    data = json.loads((out / "sweep.json").read_text())
    ok, failed = data["runs"]
    assert ok["status"] == "complete" and ok["error"] is None
    assert failed["status"] == "failed" and failed["error"]
    assert "checkpoint" in (out / failed["name"] / "error.txt").read_text()
    summary = json.loads((out / ok["name"] / "summary.json").read_text())
    assert summary["complete"] and "ppo_lag" in summary["controllers"]
    assert data["counts"] == {"complete": 1, "failed": 1, "pending": 0}
    assert failed["error"] in (out / "sweep.html").read_text()


def _live_members(pgid: int) -> list[int]:
    """Processes of the group that are still running (not zombies)."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(p.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_sweep_resumes_and_reruns_only_the_unfinished_runs(warm_backend, tmp_path):
    path = _no_report_scenario(tmp_path)
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "neuromod.cli", "sweep", str(path), "--seeds", "0-1", "-q"]
    cmd += ["--set", SETTINGS[0], "--workers", "2", "--out", str(out)]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        cmd, start_new_session=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )

    def finished() -> dict[str, int]:
        done = {}
        for name in NAMES:
            f = out / name / "summary.json"
            try:
                if json.loads(f.read_text())["complete"]:
                    done[name] = f.stat().st_mtime_ns
            except (OSError, ValueError):
                pass
        return done

    deadline = time.time() + 60
    while not finished() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10  # the workers notice their parent is gone
    while _live_members(proc.pid) and time.time() < deadline:
        time.sleep(0.1)
    assert not _live_members(proc.pid), "workers outlived the killed sweep"
    before = finished()
    assert 1 <= len(before) < len(NAMES), before

    # Killed on the pool; resumed on whichever backend is warm (resuming reads only the disk).
    result = sweep(load_scenario(path), SEEDS, SETTINGS, out, backend=warm_backend, workers=2)
    assert result.complete
    runs = {r["name"]: r for r in result.data["runs"]}
    after = finished()
    for name in NAMES:
        if name in before:  # finished before the kill: left alone
            assert runs[name]["skipped"] and after[name] == before[name]
        else:
            assert not runs[name]["skipped"] and runs[name]["status"] == "complete"
    assert len(after) == len(NAMES)
    # and a third start finds nothing to do
    again = sweep(load_scenario(path), SEEDS, SETTINGS, out, backend=warm_backend, workers=2)
    assert all(r["skipped"] for r in again.data["runs"]) and finished() == after


# ---- large cohorts -------------------------------------------------------------------------
def test_a_cohort_evaluated_in_chunks_equals_one_batch(local_sweep, warm_backend):
    s = load_scenario(local_sweep.sweep_dir / NAMES[0] / "scenario.toml")
    chunked = evaluate_cohort(s, "dual_threshold", n_patients=3, chunk=2, backend=warm_backend)
    whole = evaluate_cohort(s, "dual_threshold", n_patients=3, chunk=3, backend=warm_backend)
    assert [c["first_patient"] for c in chunked["chunks"]] == [0, 2]
    assert chunked["controllers"] == whole["controllers"]
    assert chunked["controllers"]["dual_threshold"]["n_patients"] == 3


def test_a_cohort_sweep_evaluates_each_seeds_own_policy_as_its_run_did(
    local_sweep, warm_backend, tmp_path
):
    # Each run's 2 held-out patients in chunks of 1, with the policy that run trained: the
    # numbers are the run's own (one batch of 2), learned included.
    out = tmp_path / "cohort"
    ckpt = str(local_sweep.sweep_dir / "{run}" / "training" / "checkpoint.pt")
    r = cli.invoke(
        app,
        [
            "sweep", str(TINY), "-q", "--out", str(out), "--backend", warm_backend,
            "--seeds", "0-1", "--set", "budgets.energy=0.05",
            "--cohort-eval", "dual_threshold,learned", "--patients", "2", "--chunk", "1",
            "--checkpoint", ckpt,
        ],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    data = json.loads((out / "sweep.json").read_text())
    assert data["kind"] == "cohort" and data["counts"]["complete"] == 2
    for name in ("seed0__budgets.energy=0.05", "seed1__budgets.energy=0.05"):
        cohort = json.loads((out / name / "cohort.json").read_text())
        summary = json.loads((local_sweep.sweep_dir / name / "summary.json").read_text())
        assert [c["first_patient"] for c in cohort["chunks"]] == [0, 1]
        assert list(cohort["controllers"]) == ["off", "dual_threshold", "ppo_lag"]
        for ctrl, m in cohort["controllers"].items():
            run_m = summary["controllers"][ctrl]
            keep = [
                k for k in run_m if k not in ("checkpoint", "lambdas_final", "lambda_trajectory")
            ]
            ours, theirs = {k: m[k] for k in keep}, {k: run_m[k] for k in keep}
            if ctrl == "ppo_lag":
                # The policy's matrix products round differently for a batch of 1 and of 2:
                # every number within 1e-7, the interval bounds within that times the
                # t quantile that multiplies a difference of 2 patients (t(0.975, 1) = 12.7).
                assert _close(ours, theirs, rel=1e-7, bound_rel=12.71e-7), (name, ctrl)
            else:  # the simulation itself is bit for bit the same in any batch
                assert ours == theirs, (name, ctrl)


def _close(a, b, rel: float, bound_rel: float | None = None) -> bool:
    """Nested JSON values equal, numbers within ``rel`` (``ci95`` and ``ucb95``, the
    interval bounds, within ``bound_rel`` when given)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(
            _close(
                a[k], b[k], bound_rel if k in ("ci95", "ucb95") and bound_rel else rel, bound_rel
            )
            for k in a
        )
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(
            _close(x, y, rel, bound_rel) for x, y in zip(a, b, strict=True)
        )
    if isinstance(a, float) or isinstance(b, float):
        return a == pytest.approx(b, rel=rel, abs=1e-12)
    return a == b


def _entry(beta: float, teed: float, ok: bool, per: list[float], seizure: bool = False) -> dict:
    m = {
        "biomarker_pct_of_off": {"mean": beta},
        "symptom_pct_of_off": {"mean": beta},
        "teed_pct_of_cdbs": {"mean": teed},
        "budgets_pass": ok,
        "budget_verdicts": {"energy": "pass" if ok else "fail"},
        "per_patient": {"biomarker_pct_of_off": per, "symptom_pct_of_off": per},
    }
    if seizure:
        m["seizure_burden_pct"] = {"mean": beta / 10}
    return m


def test_the_paired_comparison_says_whether_the_learned_wins_at_no_more_energy():
    from neuromod.sweep.report import paired_comparison

    per = [80.0, 82.0, 79.0, 85.0, 81.0, 83.0]
    summary = {
        "seed": 3,
        "training": {"algo": "ppo_lag"},
        "controllers": {
            "off": _entry(100.0, 0.0, True, [100.0] * 6),
            "single_threshold": _entry(92.0, 7.0, True, [92.0, 93.0, 91.0, 90.0, 94.0, 92.5]),
            "pi": _entry(76.0, 22.0, True, [76.0, 75.0, 77.0, 78.0, 74.0, 76.5]),
            "ppo_lag": _entry(81.0, 14.0, True, per),
        },
    }
    row = paired_comparison(summary)
    # The best in-budget clinical controller suppresses most: PI, at more energy.
    assert row["best_clinical"] == "pi" and row["metric"] == "biomarker_pct_of_off"
    assert row["no_more_energy"] and not row["better_at_no_more_energy"]
    summary["controllers"]["pi"]["budgets_pass"] = False
    row = paired_comparison(summary)
    # Now single threshold: the learned suppresses more, but with more energy.
    assert row["best_clinical"] == "single_threshold" and row["at_least_as_good"]
    assert not row["no_more_energy"] and not row["better_at_no_more_energy"]


def test_epilepsy_is_compared_on_the_seizure_burden_with_responsive_among_the_clinic():
    from neuromod.sweep.report import paired_comparison

    per = [50.0, 60.0, 55.0, 58.0]
    summary = {
        "seed": 0,
        "training": {"algo": "ppo_lag"},
        "controllers": {
            "off": _entry(100.0, 0.0, True, [100.0] * 4, seizure=True),
            "responsive": _entry(63.0, 19.0, True, [60.0, 65.0, 62.0, 64.0], seizure=True),
            "ppo_lag": _entry(55.0, 12.0, True, per, seizure=True),
        },
    }
    row = paired_comparison(summary)
    assert row["metric"] == "symptom_pct_of_off" and row["best_clinical"] == "responsive"
    assert row["better_at_no_more_energy"] and row["wilcoxon"]["n"] == 4
