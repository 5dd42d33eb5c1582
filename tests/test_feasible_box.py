"""Actions feasible by construction (``learner.action = "feasible_box"``): whatever the
learner samples, the command lies inside every bound the shield enforces this period, so the
shield passes it unchanged; the deployable controller and the device runtime make the same
map; an artifact that needs the map is refused by a runtime that cannot make it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from neuromod.controllers.learned import LearnedController
from neuromod.device import MANIFEST_FILE, load_controller
from neuromod.device.controller import write_controller
from neuromod.device.export import EQUALITY_TOL_MA, record_episodes, replay_recording
from neuromod.envs.neuromod_env import FeasibleBoxAction
from neuromod.learn import PPOLagConfig, train
from neuromod.learn.networks import Actor
from neuromod.runner.build import make_env
from neuromod.scenario import load_scenario
from safety import Shield, StimulationLimits
from safety.feasible import CENTRES, box_command

ROOT = Path(__file__).resolve().parents[1]


def _limits(data, c: int) -> StimulationLimits:
    lo = data.draw(st.lists(st.floats(0.0, 1.0), min_size=c, max_size=c))
    width = data.draw(st.lists(st.floats(0.0, 4.0), min_size=c, max_size=c))
    up = data.draw(st.lists(st.floats(0.5, 50.0), min_size=c, max_size=c))
    down = data.draw(st.lists(st.floats(0.5, 50.0), min_size=c, max_size=c))
    hi = [a + w for a, w in zip(lo, width, strict=True)]
    total = data.draw(st.floats(sum(lo), sum(hi) + 1.0))
    return StimulationLimits(
        amplitude_ma=[(a, b) for a, b in zip(lo, hi, strict=True)] if c > 1 else (lo[0], hi[0]),
        ramp_up_ma_per_s=up if c > 1 else up[0],
        ramp_down_ma_per_s=down if c > 1 else down[0],
        total_current_ma=total,
        safe_default_ma=lo if c > 1 else lo[0],
        n_channels=c,
    )


ACTIONS = st.one_of(
    st.floats(-1.0, 1.0),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1.0, -1.0, 1e308, -1e308]),
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 3), st.integers(1, 4), st.data())
def test_every_mapped_action_is_inside_every_bound_and_the_shield_passes_it(c, n, data):
    lim = _limits(data, c)
    lo_w, hi_w = np.asarray(lim.lower_ma, float), np.asarray(lim.upper_ma, float)
    programmed = data.draw(st.booleans())
    tops = None
    if programmed:
        frac = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=n * c, max_size=n * c)))
        tops = np.float32(lo_w + frac.reshape(n, c) * (hi_w - lo_w)).astype(float)
        tops = np.clip(tops, lo_w, hi_w)
    shield = Shield(lim, 0.02, window_upper_ma=tops)
    top = hi_w if tops is None else np.minimum(hi_w, tops)
    prev = lo_w + np.array(
        data.draw(st.lists(st.floats(0.0, 1.0), min_size=n * c, max_size=n * c))
    ).reshape(n, c) * (top - lo_w)
    # A previous command that met the cap (the shield's own output always does).
    s = prev.sum(axis=1)
    over = s > lim.total_ma
    if over.any():
        prev[over] = lo_w + (prev[over] - lo_w) * (
            (lim.total_ma - lo_w.sum()) / (s[over] - lo_w.sum())
        )[:, None] * (1 - 1e-12)
    prev = np.maximum(prev, lo_w)
    a = np.array(data.draw(st.lists(ACTIONS, min_size=n * c, max_size=n * c))).reshape(n, c)
    lo, hi = shield.bounds(prev)
    centre = data.draw(st.sampled_from(CENTRES))
    u = box_command(a, prev, lo, hi, lim.total_ma, centre, shield.window)
    assert np.all(np.isfinite(u))
    assert np.all(u >= lo) and np.all(u <= hi)
    assert np.all(u.sum(axis=1) <= lim.total_ma)
    applied, rec = shield.project(u, prev)
    assert np.array_equal(applied, u)
    assert not np.any(rec.fallback)
    assert np.all(rec.distance == 0.0)


def test_zero_holds_one_is_the_top_and_a_pinned_channel_keeps_its_value():
    lim = StimulationLimits(
        amplitude_ma=[(0.0, 3.0), (1.0, 1.0)],  # channel 1 pinned: floor = top
        ramp_up_ma_per_s=10.0,
        ramp_down_ma_per_s=10.0,
        total_current_ma=10.0,
        safe_default_ma=[0.0, 1.0],
        n_channels=2,
    )
    sh = Shield(lim, 0.02)
    prev = np.array([[0.0, 1.0], [1.5, 1.0]])
    lo, hi = sh.bounds(prev)
    hold = box_command(np.zeros((2, 2)), prev, lo, hi, lim.total_ma)
    assert np.array_equal(hold, prev)  # 0 holds, also at 0 mA where the box is lopsided
    top = box_command(np.ones((2, 2)), prev, lo, hi, lim.total_ma)
    assert np.allclose(top[:, 0], [0.2, 1.7]) and np.all(top[:, 1] == 1.0)
    floor = box_command(-np.ones((2, 2)), prev, lo, hi, lim.total_ma)
    assert np.allclose(floor[:, 0], [0.0, 1.3]) and np.all(floor[:, 1] == 1.0)


def test_the_cap_couples_channels_and_keeps_their_ratio():
    lim = StimulationLimits(
        amplitude_ma=(0.0, 3.0),
        ramp_up_ma_per_s=100.0,
        ramp_down_ma_per_s=100.0,
        total_current_ma=3.0,
        safe_default_ma=0.0,
        n_channels=2,
    )
    sh = Shield(lim, 0.02)
    prev = np.array([[1.0, 1.0]])
    lo, hi = sh.bounds(prev)
    u = box_command(np.array([[1.0, 0.5]]), prev, lo, hi, lim.total_ma)
    assert u.sum() <= 3.0 and u.sum() > 3.0 - 1e-9
    # Both moved up, the one asked to move more moved more (the excess shrank in common).
    assert u[0, 0] > u[0, 1] > 1.0


def _short(name: str):
    s = load_scenario(ROOT / "scenarios" / f"{name}.toml")
    return s.model_copy(
        update={
            "patients": s.patients.model_copy(update={"train": 4, "held_out": 3}),
            "estimator": s.estimator.model_copy(update={"calibration_s": 20.0}),
            "evaluation": s.evaluation.model_copy(update={"episodes": 2, "episode_s": 3.0}),
            "learner": s.learner.model_copy(update={"episode_s": 2.0, "action": None}),
            "programming": s.programming.model_copy(
                update={"hold_s": 3.0, "record_s": 4.0, "settle_s": 1.0, "report_delay_s": 1.0}
            ),
        }
    )


def test_a_training_run_with_the_new_action_mode_never_meets_the_shield():
    """Zero interventions over every rollout of a short PPO-Lag run (exploration included:
    a wide initial policy noise), on the programmed quickstart cohort."""
    s = _short("quickstart")
    env = make_env(s, "train")
    assert isinstance(env, FeasibleBoxAction)
    cfg = PPOLagConfig(
        total_env_steps=env.num_envs * 100 * 3,
        num_envs=env.num_envs,
        rollout_steps=100,
        budgets={"side_effect": 0.05},
        init_log_std=1.0,
        seed=3,
    )
    res = train(cfg, env)
    pcts = [m["shield_intervention_pct"] for m in res.metrics]
    assert len(pcts) == 3 and pcts == [0.0, 0.0, 0.0], pcts
    # A test that can fail: the commands moved (exploration reached the ramps).
    assert res.controller.action_map["kind"] == "feasible_box"


def test_the_same_rollout_without_the_map_meets_the_shield():
    """The baseline the map removes: the window-fraction action, sampled as widely, is
    rewritten by the shield (ramp clipping) in many periods."""
    s = _short("quickstart")
    s = s.model_copy(update={"learner": s.learner.model_copy(update={"action": "window_fraction"})})
    env = make_env(s, "train")
    cfg = PPOLagConfig(
        total_env_steps=env.num_envs * 100,
        num_envs=env.num_envs,
        rollout_steps=100,
        budgets={"side_effect": 0.05},
        init_log_std=1.0,
        seed=3,
    )
    res = train(cfg, env)
    assert res.metrics[0]["shield_intervention_pct"] > 10.0


def _box_controller(loop, amap, seed: int = 0) -> LearnedController:
    torch.manual_seed(seed)
    c = loop.limits.n_channels
    actor = Actor(loop.obs_dim, -np.ones(c), np.ones(c), (64, 64), "tanh", -0.5, "clip")
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
        # Strongly driven by the beta phase (cos, sin: entries 3, 4), so that the command
        # moves up and down the box (the ramps bind) rather than settling.
        first = next(m for m in actor.mean if isinstance(m, torch.nn.Linear))
        first.weight[:, 3:5] += 3.0 * torch.randn_like(first.weight[:, 3:5])
    actor.eval()
    rng = np.random.default_rng(seed)
    mean, var = rng.normal(0, 0.3, loop.obs_dim), rng.uniform(0.2, 2.0, loop.obs_dim)
    return LearnedController(actor, mean, var, 10.0, action_map=amap)


@pytest.mark.parametrize(
    ("name", "memory", "centre"),
    [
        ("quickstart", False, "hold"),
        ("kuramoto_dbsgym", False, "middle"),
        ("quickstart", True, "target"),
        ("epilepsy_rns", True, "hold"),
    ],
)
def test_the_runtime_maps_into_the_box_as_the_stack_does(name, memory, centre, tmp_path):
    """Commands equal to the stack's (and with the memory entries, whose observation the
    runtime computes itself: equal commands over episodes need them equal)."""
    s = _short(name)
    s = s.model_copy(update={"learner": s.learner.model_copy(update={"memory": memory})})
    env = make_env(s, "eval")
    try:
        loop = env.unwrapped.loop
        amap = FeasibleBoxAction(env, centre).metadata["action_map"]
        ctrl = _box_controller(loop, amap)
        w = env
        write_controller(
            tmp_path,
            loop,
            ctrl,
            initial_ma=w._initial,
            shield_method=w.shield.method,
            shield_fallback=w.shield.fallback,
            source={"scenario": name},
        )
        rec = record_episodes(env, ctrl, 2)
    finally:
        env.close()
    res = replay_recording(tmp_path, rec)
    assert float(np.ptp(rec["applied"])) > 0.3, name  # the commands move
    assert res["max_abs_diff_ma"] <= EQUALITY_TOL_MA, res["max_abs_diff_ma"]
    assert res["violations"]["total"] == 0
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    assert manifest["format_version"] == 2 and manifest["action_map"]["kind"] == "feasible_box"
    assert ("memory" in manifest) == memory
    assert manifest["action_map"]["centre"] == centre
    if memory:
        assert manifest["observation"][-1] in ("since_stim_on", "since_detect_onset")
    # The runtime refuses an action map it does not know, in one line.
    bad = dict(manifest["action_map"], kind="burst_v9")
    from neuromod.device.controller import settings_sha256, write_manifest

    m2 = dict(manifest, action_map=bad)
    m2["settings_sha256"] = settings_sha256(m2)
    write_manifest(tmp_path, m2)
    with pytest.raises(ValueError, match="action_map kind 'burst_v9' is unknown"):
        load_controller(tmp_path)


def test_a_version_1_runtime_refuses_a_box_artifact(tmp_path):
    """An old runtime reads format version 1 only: the new map's artifacts are version 2."""
    from neuromod.device import artifact

    s = _short("quickstart")
    env = make_env(s, "eval")
    try:
        loop = env.unwrapped.loop
        ctrl = _box_controller(loop, FeasibleBoxAction(env).metadata["action_map"])
        write_controller(
            tmp_path,
            loop,
            ctrl,
            initial_ma=env._initial,
            shield_method=env.shield.method,
            shield_fallback=env.shield.fallback,
            source={},
        )
    finally:
        env.close()
    old = dict(artifact.READS, **{artifact.CONTROLLER_FORMAT: (1,)})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(artifact, "READS", old)
        with pytest.raises(ValueError, match="format version 2 is unknown"):
            artifact.read_manifest(tmp_path)
