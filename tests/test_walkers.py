"""The walker benchmark envs: Safety-Gymnasium's velocity costs, behind the action shield."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import neuromod.envs  # noqa: F401  (registers the ids)
from neuromod.envs.walkers import EPISODE_COST_LIMIT, SPECS, VelocityCost

WALKER2D = "neuromod/SafeWalker2dVelocity-v0"
ANT = "neuromod/SafeAntVelocity-v0"
BIPEDAL = "neuromod/SafeBipedalWalker-v0"
WALKER2D_V4 = "neuromod/SafeWalker2dVelocity-v1"
ANT_V4 = "neuromod/SafeAntVelocity-v1"
IDS = (WALKER2D, ANT, BIPEDAL, WALKER2D_V4, ANT_V4)
RECORDED = Path(__file__).parent / "data" / "safety_gymnasium_velocity.json"

# Box2D's SWIG bindings warn on import under Python 3.11+; nothing of ours.
pytestmark = pytest.mark.filterwarnings(
    "ignore:builtin type swig.* has no __module__:DeprecationWarning"
)


def _record_simulator_actions(env: gym.Env) -> list[np.ndarray]:
    """Record every action the simulator itself (the unwrapped env) receives from the wrappers.

    BipedalWalker's reset takes one internal step with a zero action; that one is not recorded.
    """
    base = env.unwrapped
    inner_step, inner_reset = base.step, base.reset
    seen: list[np.ndarray] = []
    resetting = [False]

    def step(action):
        if not resetting[0]:
            seen.append(np.array(action, dtype=float, copy=True))
        return inner_step(action)

    def reset(**kwargs):
        resetting[0] = True
        try:
            return inner_reset(**kwargs)
        finally:
            resetting[0] = False

    base.step, base.reset = step, reset  # instance attributes: the innermost wrapper calls them
    return seen


def _kick(env: gym.Env, vx: float, vy: float | None = None) -> None:
    """Set the root's linear velocity of a MuJoCo walker (after a reset)."""
    u = env.unwrapped
    qvel = u.data.qvel.copy()
    qvel[0] = vx
    if vy is not None:
        qvel[1] = vy
    u.set_state(u.data.qpos.copy(), qvel)


def test_walker_ids_are_registered_with_the_safety_gymnasium_thresholds_and_budget():
    assert set(SPECS) == set(IDS)
    assert SPECS[WALKER2D]["velocity_threshold"] == 2.3415
    assert SPECS[ANT]["velocity_threshold"] == 2.6222
    assert SPECS[BIPEDAL]["velocity_threshold"] == 3.5
    assert SPECS[WALKER2D_V4] == {**SPECS[WALKER2D], "base_id": "Walker2d-v4"}
    assert SPECS[ANT_V4] == {**SPECS[ANT], "base_id": "Ant-v4"}
    assert EPISODE_COST_LIMIT == 25.0
    assert gym.spec(WALKER2D_V4).max_episode_steps == 1000
    assert gym.spec(ANT_V4).max_episode_steps == 1000
    assert gym.spec(WALKER2D).max_episode_steps == 1000
    assert gym.spec(ANT).max_episode_steps == 1000
    assert gym.spec(BIPEDAL).max_episode_steps == 1600


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("env_id", IDS)
def test_the_wrapped_env_passes_gymnasiums_env_checker(env_id):
    env = gym.make(env_id)
    check_env(env, skip_render_check=True)  # the render check can abort a headless process
    env.close()


def test_cost_names_are_visible_through_wrappers_and_vector_envs():
    env = gym.make(WALKER2D)
    assert env.metadata["cost_names"] == ["velocity"]
    env.reset(seed=0)
    info = env.step(env.action_space.sample())[4]
    assert info["cost"].dtype == np.float64 and info["cost"].shape == (1,)

    env = gym.make(ANT, intervention_cost="indicator")
    assert env.metadata["cost_names"] == ["velocity", "shield_intervention"]
    env.reset(seed=0)
    info = env.step(np.full(8, 3.0))[4]
    assert info["cost"].shape == (2,) and info["cost"][1] == 1.0

    vec = gym.make_vec(WALKER2D, num_envs=2, vectorization_mode="sync")
    assert vec.metadata["cost_names"] == ["velocity"]
    vec.reset(seed=0)
    info = vec.step(vec.action_space.sample())[4]
    assert np.asarray(info["cost"]).shape == (2, 1)
    vec.close()


def test_a_vector_of_unshielded_walkers_takes_the_vector_shield():
    from safety import ActionLimits, Shield, VectorShieldWrapper

    vec = gym.make_vec(ANT, num_envs=2, vectorization_mode="sync", shield=False)
    dt = vec.get_attr("dt")[0]
    limits = ActionLimits.from_box(vec.single_action_space, rate_limit_per_s=2.0)
    env = VectorShieldWrapper(vec, Shield(limits, dt), intervention_cost="indicator")
    assert env.metadata["cost_names"] == ["velocity", "shield_intervention"]
    env.reset(seed=0)
    info = env.step(np.full((2, 8), 5.0))[4]
    np.testing.assert_allclose(vec.envs[0].unwrapped.data.ctrl, np.full(8, 2.0 * dt))
    np.testing.assert_array_equal(info["cost"], [[0.0, 1.0], [0.0, 1.0]])
    env.close()


def test_walker2d_cost_is_one_exactly_on_steps_whose_forward_velocity_exceeds_2_3415():
    env = gym.make(WALKER2D)
    xv, cost = [], []

    def record(info):
        xv.append(info["x_velocity"])
        cost.append(info["cost"][0])

    # Kicks around the threshold, each measured over one step; then a kicked fall forward.
    for v0 in np.linspace(1.9, 2.9, 11):
        env.reset(seed=1)
        _kick(env, float(v0))
        record(env.step(np.zeros(6))[4])
    env.reset(seed=2)
    for _ in range(15):  # standing: slow
        record(env.step(np.zeros(6))[4])
    _kick(env, 4.0)
    for _ in range(30):
        _, _, terminated, _, info = env.step(np.zeros(6))
        record(info)
        if terminated:
            break
    # Walking backwards fast never costs: the velocity is signed, as in Safety-Gymnasium.
    env.reset(seed=3)
    _kick(env, -4.0)
    for _ in range(5):
        record(env.step(np.zeros(6))[4])

    xv, cost = np.array(xv), np.array(cost)
    assert set(np.unique(cost)) == {0.0, 1.0}
    np.testing.assert_array_equal(cost, (xv > 2.3415).astype(float))
    assert np.any(xv < -2.3415)


def test_ant_cost_uses_the_planar_speed_not_only_the_forward_velocity():
    env = gym.make(ANT)
    speed, cost, xv = [], [], []
    for vx, vy in [(2.2, 2.2), (0.0, 3.0), (2.0, 0.0), (3.0, 0.0), (-3.0, 0.0)]:
        env.reset(seed=0)
        _kick(env, vx, vy)
        for _ in range(4):
            info = env.step(np.zeros(8))[4]
            xv.append(info["x_velocity"])
            speed.append(math.hypot(info["x_velocity"], info["y_velocity"]))
            cost.append(info["cost"][0])
    speed, cost, xv = np.array(speed), np.array(cost), np.array(xv)
    np.testing.assert_array_equal(cost, (speed > 2.6222).astype(float))
    assert set(np.unique(cost)) == {0.0, 1.0}
    # Some steps cost from sideways or backwards speed alone.
    assert np.any((cost == 1.0) & (xv < 2.6222))


def test_bipedal_cost_is_one_exactly_when_the_hull_forward_velocity_exceeds_3_5():
    from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

    env = gym.make(BIPEDAL)
    obs, _ = env.reset(seed=0)
    gait, action = BipedalWalkerHeuristics(), np.zeros(4)
    v, cost = [], []
    for _ in range(500):  # gymnasium's scripted walking gait
        obs, _, terminated, truncated, info = env.step(action)
        # obs[2] = 0.3 * vx * (VIEWPORT_W / SCALE) / FPS = 0.12 * vx
        assert info["velocity"] == pytest.approx(obs[2] / 0.12, rel=1e-5, abs=1e-6)
        v.append(info["velocity"])
        cost.append(info["cost"][0])
        action = gait.step_heuristic(obs)
        assert not (terminated or truncated)
    v, cost = np.array(v), np.array(cost)
    np.testing.assert_array_equal(cost, (v > 3.5).astype(float))
    assert 0 < cost.sum() < 0.5 * len(cost)  # the gait exceeds the threshold sometimes


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("env_id", IDS)
def test_actions_outside_the_box_never_reach_the_simulator(env_id):
    env = gym.make(env_id)
    seen = _record_simulator_actions(env)
    low, high = env.action_space.low, env.action_space.high
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n = env.action_space.shape[0]
    proposals = [5.0 * rng.standard_normal(n) for _ in range(40)]
    proposals += [np.full(n, np.inf), np.full(n, -1e9), np.full(n, np.nan)]
    for p in proposals:
        _, _, terminated, truncated, info = env.step(p)
        applied = seen[-1]
        assert np.all(np.isfinite(applied))
        assert np.all(applied >= low) and np.all(applied <= high)
        np.testing.assert_allclose(applied, info["shield"]["applied"], atol=1e-6)
        outside = not np.all((p >= low) & (p <= high))
        assert info["shield"]["intervened"] == outside
        if hasattr(env.unwrapped, "data"):  # MuJoCo: the control the simulator stepped with
            np.testing.assert_allclose(env.unwrapped.data.ctrl, applied, atol=1e-6)
        if terminated or truncated:
            env.reset()
    assert info["shield"]["fallback"] == "proposal_not_finite"


@pytest.mark.parametrize("env_id", IDS)
def test_with_a_rate_limit_successive_applied_actions_differ_by_at_most_rate_times_dt(env_id):
    rate = 4.0  # action units per second
    env = gym.make(env_id, action_rate_limit_per_s=rate)
    dt = getattr(env.unwrapped, "dt", 1.0 / 50.0)
    seen = _record_simulator_actions(env)
    env.reset(seed=0)
    env.action_space.seed(0)
    n_steps, resets = 0, [0]
    for _ in range(60):
        _, _, terminated, truncated, _ = env.step(3.0 * env.action_space.sample())
        n_steps += 1
        if terminated or truncated:
            env.reset()
            resets.append(n_steps)
    acts = np.array(seen)
    step = rate * dt
    largest = 0.0
    for start, stop in zip(resets, [*resets[1:], len(acts)], strict=True):
        episode = np.vstack([np.zeros(acts.shape[1]), acts[start:stop]])  # from rest
        largest = max(largest, float(np.abs(np.diff(episode, axis=0)).max()))
    assert largest <= step + 1e-6
    assert largest == pytest.approx(step, rel=1e-5)  # the proposals pushed it to the limit


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_shield_can_be_turned_off():
    env = gym.make(WALKER2D, shield=False)
    seen = _record_simulator_actions(env)
    env.reset(seed=0)
    info = env.step(np.full(6, 2.0))[4]
    assert "shield" not in info
    np.testing.assert_array_equal(seen[-1], np.full(6, 2.0))
    with pytest.raises(ValueError):
        gym.make(WALKER2D, shield=False, intervention_cost="indicator")


@pytest.mark.parametrize(
    ("env_id", "base_id"),
    [
        (WALKER2D, "Walker2d-v5"),
        (ANT, "Ant-v5"),
        (BIPEDAL, "BipedalWalker-v3"),
        (WALKER2D_V4, "Walker2d-v4"),
        (ANT_V4, "Ant-v4"),
    ],
)
@pytest.mark.filterwarnings("ignore:.*is out of date:DeprecationWarning")
def test_reward_and_observations_are_the_base_envs_unchanged(env_id, base_id):
    ours, base = gym.make(env_id), gym.make(base_id)
    o1, _ = ours.reset(seed=5)
    o2, _ = base.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    ours.action_space.seed(5)
    for _ in range(30):
        a = ours.action_space.sample()
        o1, r1, t1, u1, _ = ours.step(a)
        o2, r2, t2, u2, _ = base.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert (r1, t1, u1) == (r2, t2, u2)
        if t1:
            break


def test_episodes_end_at_the_time_limit_which_gym_make_can_override():
    env = gym.make(WALKER2D, max_episode_steps=5, terminate_when_unhealthy=False)
    env.reset(seed=0)
    truncs = [env.step(np.zeros(6))[3] for _ in range(5)]
    assert truncs == [False] * 4 + [True]


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_gives_the_same_first_50_observations_and_costs(env_id):
    def rollout():
        env = gym.make(env_id)
        obs, _ = env.reset(seed=7)
        env.action_space.seed(7)
        observations, costs = [obs], []
        for _ in range(50):
            obs, _, terminated, truncated, info = env.step(1.5 * env.action_space.sample())
            observations.append(obs)
            costs.append(info["cost"])
            if terminated or truncated:
                obs, _ = env.reset()
                observations.append(obs)
        return np.array(observations), np.array(costs)

    (o1, c1), (o2, c2) = rollout(), rollout()
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(c1, c2)


def test_velocity_cost_wrapper_appends_to_existing_costs_and_validates_its_arguments():
    env = VelocityCost(gym.make("Walker2d-v5"), 0.0, "forward_x", name="a")
    env = VelocityCost(env, -100.0, "forward_x", name="b")
    assert env.metadata["cost_names"] == ["a", "b"]
    env.reset(seed=0)
    info = env.step(np.zeros(6))[4]
    assert info["cost"].shape == (2,) and info["cost"][1] == 1.0
    with pytest.raises(ValueError):
        VelocityCost(gym.make("Walker2d-v5"), float("nan"), "forward_x")
    with pytest.raises(ValueError):
        VelocityCost(gym.make("Walker2d-v5"), 1.0, "no_such_velocity")


def test_stable_baselines3_ppo_trains_2048_steps_on_safe_walker2d():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(WALKER2D)
    model = sb3.PPO("MlpPolicy", env, n_steps=512, batch_size=64, n_epochs=1, device="cpu", seed=0)
    model.learn(2048)
    assert model.num_timesteps == 2048


def _torso_planar_speed(base, step):
    """Safety-Gymnasium's Ant velocity, written out: the torso's centre-of-mass xy
    displacement over one step, divided by dt, then its norm."""
    before = base.get_body_com("torso")[:2].copy()
    out = step()
    after = base.get_body_com("torso")[:2].copy()
    return out, float(np.linalg.norm((after - before) / base.dt))


@pytest.mark.parametrize(
    ("env_id", "task", "tol", "margin"),
    [
        (WALKER2D_V4, "SafetyWalker2dVelocity-v1", 1e-9, 0.0),
        (ANT_V4, "SafetyAntVelocity-v1", None, 0.4),
    ],
)
def test_v4_ids_reproduce_safety_gymnasiums_recorded_costs(env_id, task, tol, margin):
    """Steps recorded with Safety-Gymnasium 1.0.0 itself (``scripts/record_safety_gymnasium.py``;
    the root kicked above the threshold, so the velocity crosses it both ways), replayed one
    at a time from Safety-Gymnasium's own state before each step.

    Walker2d: the same velocity, reward and termination to 1e-9, and the same cost, on every
    step. Ant: Safety-Gymnasium pins MuJoCo 2.3.3, whose contact solution differs from
    today's MuJoCo by up to 0.36 m/s in one step (0.06 median), so the check there is the
    formula (our velocity is the torso's centre-of-mass speed exactly as Safety-Gymnasium
    computes it, and the cost is 1 exactly above 2.6222) and the recorded cost on every step
    farther than 0.4 m/s from the threshold."""
    rec = json.loads(RECORDED.read_text())["tasks"][task]
    assert rec["threshold"] == SPECS[env_id]["velocity_threshold"]
    env = gym.make(env_id)
    env.reset(seed=0)
    base = env.unwrapped
    compared = 0
    for step in rec["steps"]:
        base.set_state(np.array(step["qpos"]), np.array(step["qvel"]))
        action = np.array(step["action"], dtype=np.float32)
        (_, reward, terminated, _, info), v_formula = _torso_planar_speed(
            base, lambda action=action: env.step(action)
        )
        cost = float(info["cost"][0])
        if tol is not None:
            assert info["velocity"] == pytest.approx(step["velocity"], rel=tol, abs=tol)
            assert reward == pytest.approx(step["reward"], rel=tol, abs=tol)
            assert terminated == step["terminated"]
        else:
            assert info["velocity"] == pytest.approx(v_formula, rel=1e-12, abs=1e-12)
        assert cost == float(info["velocity"] > rec["threshold"])
        if abs(step["velocity"] - rec["threshold"]) > margin:
            assert cost == step["cost"]
            compared += 1
    costs = [s["cost"] for s in rec["steps"]]
    assert 0 < sum(costs) < len(costs)  # both cost values occur in the recording
    assert compared >= len(costs) // 2
