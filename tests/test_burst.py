"""The event-triggered action (``learner.action = "burst"``): bursts start only on the
device's detections, outside a running burst and its refractory time; ``a = 0`` is the
programmed burst; the shield never rewrites the commands; the learner's policy gradient is
taken at the decisions; the runtime runs the same schedule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from neuromod.burst import BurstConfig, BurstSchedule, decode
from neuromod.controllers.learned import LearnedController
from neuromod.device.controller import write_controller
from neuromod.device.export import EQUALITY_TOL_MA, record_episodes, replay_recording
from neuromod.envs.neuromod_env import BurstAction
from neuromod.learn import PPOLagConfig, train
from neuromod.learn.networks import Actor
from neuromod.runner.build import make_env
from neuromod.scenario import ScenarioError, load_scenario, validate

ROOT = Path(__file__).resolve().parents[1]
DT = 0.02


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.booleans(), min_size=1, max_size=400),
    st.integers(0, 2**32 - 1),
    st.floats(0.0, 3.0),
)
def test_bursts_start_only_on_detections_outside_a_burst_and_its_refractory_time(
    detections, seed, refractory_s
):
    cfg = BurstConfig(refractory_s=refractory_s, max_s=2.0)
    sched = BurstSchedule(cfg, DT, 1)
    sched.reset(1)
    rng = np.random.default_rng(seed)
    top, lower = np.array([[2.5]]), np.array([0.0])
    running_until = -1  # the last period of the running burst
    free_from = 0  # the first period a new burst may start
    for t, det in enumerate(detections):
        a = rng.uniform(-1.5, 1.5, (1, 2))
        target, decision = sched.step(np.array([det]), a, top, lower)
        if decision[0]:
            assert det and t > running_until and t >= free_from
            _, periods = decode(a, top, lower, cfg, DT)
            running_until = t + int(periods[0]) - 1
            free_from = running_until + 1 + sched.refractory_periods
        else:
            assert not (det and t > running_until and t >= free_from)
        on = target[0, 0] > 0.0
        # Stimulation only inside a burst that a detection started.
        assert on == (t <= running_until) or (t <= running_until and target[0, 0] == 0.0)


def test_zero_is_the_programmed_burst_and_the_extremes_its_range():
    cfg = BurstConfig(duration_s=1.0, min_s=0.2, max_s=4.0, amplitude_centre=0.8)
    top, lower = np.array([[2.0]]), np.array([0.0])
    amp, periods = decode(np.array([[0.0, 0.0]]), top, lower, cfg, DT)
    assert amp[0, 0] == pytest.approx(1.6) and periods[0] == 50
    amp, periods = decode(np.array([[1.0, 1.0]]), top, lower, cfg, DT)
    assert amp[0, 0] == pytest.approx(2.0) and periods[0] == 200
    amp, periods = decode(np.array([[-1.0, -1.0]]), top, lower, cfg, DT)
    assert amp[0, 0] == 0.0 and periods[0] == 10
    amp, periods = decode(np.array([[np.nan, np.inf]]), top, lower, cfg, DT)
    assert amp[0, 0] == pytest.approx(1.6) and periods[0] == 50  # non-finite: programmed


def _short(episode_s: float = 8.0):
    s = load_scenario(ROOT / "scenarios" / "epilepsy_rns.toml")
    return s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"train": 4, "held_out": 3}),
            "estimator": s.estimator.model_copy(update={"calibration_s": 30.0}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 2, "episode_s": episode_s}),
            "learner": s.learner.model_copy(
                update={"episode_s": episode_s, "action": "burst", "n_envs": 4}
            ),
            "programming": s.programming.model_copy(
                update={"hold_s": 3.0, "record_s": 4.0, "settle_s": 1.0, "report_delay_s": 1.0}
            ),
        }
    )


def test_the_env_stimulates_only_in_bursts_decided_on_detections_and_never_meets_the_shield():
    s = _short()
    env = make_env(s, "train")
    assert isinstance(env, BurstAction)
    det = env._det
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(0)
    decisions = 0
    since_decision = np.full(env.num_envs, 10**9)
    longest = int(round(env.burst.max_s / env.unwrapped.dt))
    for _ in range(int(8.0 / env.unwrapped.dt) * 2):
        flag = obs[:, det] > 0.5
        obs, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        d = info["decision"]
        assert not np.any(d & ~flag)  # a decision only where the detector had fired
        decisions += int(d.sum())
        since_decision = np.where(d, 0, since_decision + 1)
        on = np.any(info["applied_ma"] > 0, axis=1)
        # On only within a burst's length (plus the ramp down) of a decision.
        assert not np.any(on & (since_decision > longest + 20))
        assert not np.any(info["shield"]["intervened"])
    assert decisions > 0  # a test that can fail: the detector fired and bursts ran


def test_a_short_training_run_learns_at_the_decisions_only():
    s = _short()
    env = make_env(s, "train")
    cfg = PPOLagConfig(
        total_env_steps=env.num_envs * 400 * 2,
        num_envs=env.num_envs,
        rollout_steps=400,
        budgets={"energy": 0.2},
        seed=0,
    )
    res = train(cfg, env)
    m = res.metrics
    assert all(x["shield_intervention_pct"] == 0.0 for x in m)
    assert sum(x["decisions"] for x in m) > 0
    assert all(x["decisions"] < env.num_envs * 400 for x in m)
    assert res.controller.action_map["kind"] == "burst"


def test_the_runtime_runs_the_same_bursts(tmp_path):
    s = _short()
    env = make_env(s, "eval")
    try:
        loop = env.unwrapped.loop
        amap = BurstAction(env, BurstConfig()).metadata["action_map"]
        torch.manual_seed(0)
        c = loop.limits.n_channels
        actor = Actor(loop.obs_dim, -np.ones(c + 1), np.ones(c + 1), (64, 64), "tanh", -0.5, "clip")
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(0.3 * torch.randn_like(p))
        actor.eval()
        ctrl = LearnedController(actor, action_map=amap)
        write_controller(
            tmp_path,
            loop,
            ctrl,
            initial_ma=env._initial,
            shield_method=env.shield.method,
            shield_fallback=env.shield.fallback,
            source={"scenario": "epilepsy_rns"},
        )
        rec = record_episodes(env, ctrl, 2)
    finally:
        env.close()
    res = replay_recording(tmp_path, rec)
    assert float(np.max(rec["applied"])) > 0.5  # bursts ran
    assert res["max_abs_diff_ma"] <= EQUALITY_TOL_MA, res["max_abs_diff_ma"]
    assert res["violations"]["total"] == 0


def test_a_burst_action_without_a_detector_is_refused_in_one_line():
    s = load_scenario(ROOT / "scenarios" / "quickstart.toml")
    data = s.model_dump(mode="json", exclude_unset=True)
    data.setdefault("learner", {})["action"] = "burst"
    with pytest.raises(ScenarioError, match="learner.action: 'burst' acts on the seizure detector"):
        validate(data)
    data["learner"]["action"] = "feasible_box"
    data["learner"]["burst"] = {"min_s": 5.0}
    with pytest.raises(ScenarioError, match="learner.burst"):
        validate(data)
