"""ShieldWrapper: any gymnasium env only ever sees shielded actions."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from safety import (
    INTERVENTION_COST_NAME,
    Shield,
    ShieldWrapper,
    StimulationLimits,
    VectorShieldWrapper,
)


class _Recorder(gym.Env):
    """A minimal env with a cost vector that records the actions it receives."""

    metadata = {"cost_names": ["energy"]}

    def __init__(self):
        self.action_space = spaces.Box(-10.0, 10.0, shape=(2,))
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,))
        self.received = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.received.append(np.array(action))
        return (
            np.zeros(1, dtype=np.float32),
            0.0,
            False,
            False,
            {"cost": np.array([float(np.sum(action))])},
        )


def _shield():
    lim = StimulationLimits(
        n_channels=2, amplitude_ma=(0, 3), total_current_ma=4.0, ramp_up_ma_per_s=5
    )
    return Shield(lim, 0.02)


def test_wrapped_env_only_receives_shielded_actions_and_reports_the_intervention():
    env = ShieldWrapper(_Recorder(), _shield())
    env.reset(seed=0)
    for action in ([9.0, -4.0], [np.nan, 1.0], [0.05, 0.05]):
        _, _, _, _, info = env.step(np.array(action))
        got = env.unwrapped.received[-1]
        assert np.all(got >= 0) and np.all(got <= 3) and got.sum() <= 4 + 1e-9
        assert "shield" in info
    _, _, _, _, info = env.step(np.array([2.0, 2.0]))
    assert info["shield"]["intervened"] and "ramp_up" in [
        c
        for c, a in zip(
            ("amplitude_min", "amplitude_max", "ramp_up", "ramp_down", "total_current"),
            info["shield"]["active"],
            strict=True,
        )
        if a
    ]


def test_intervention_cost_channel_is_appended_and_named():
    env = ShieldWrapper(_Recorder(), _shield(), intervention_cost="indicator")
    assert env.metadata["cost_names"] == ["energy", INTERVENTION_COST_NAME]
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.05, 0.0]))
    assert info["cost"].shape == (2,) and info["cost"][1] == 0.0
    _, _, _, _, info = env.step(np.array([3.0, 0.0]))
    assert info["cost"][1] == 1.0


def test_reset_returns_the_previous_command_to_the_initial_one():
    env = ShieldWrapper(_Recorder(), _shield())
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([3.0, 0.0]))
    env.reset(seed=0)
    env.step(np.array([3.0, 0.0]))
    got = float(env.unwrapped.received[-1][0])
    assert got <= 0.1 and got == pytest.approx(0.1, abs=1e-6)  # one ramp step from 0, not 10


def test_vector_wrapper_shields_every_env():
    venv = gym.vector.SyncVectorEnv([_Recorder, _Recorder, _Recorder])
    venv.metadata = {**venv.metadata, "cost_names": ["energy"]}
    w = VectorShieldWrapper(venv, _shield(), intervention_cost="distance")
    w.reset(seed=0)
    _, _, _, _, info = w.step(np.array([[5.0, 5.0], [np.nan, 0.0], [0.01, 0.01]]))
    assert info["shield"]["intervened"].tolist() == [True, True, False]
    assert info["cost"].shape == (3, 2)
    for e in venv.envs:
        a = e.unwrapped.received[-1]
        assert np.all(np.isfinite(a)) and np.all(a >= 0) and a.sum() <= 4 + 1e-6


def test_float32_actions_are_rounded_toward_the_inside_of_the_limits():
    from safety.wrappers import deliver

    applied = np.array([0.1, 2.3, 1.0])
    out, held = deliver(
        applied, np.float32, np.array([0.1, 0.0, 0.0]), np.array([3.0, 2.3, 3.0]), 9.0, applied
    )
    out = out[0]
    assert out.dtype == np.float32 and not held.any()
    assert float(out[0]) >= 0.1 and float(out[1]) <= 2.3 and float(out[2]) == 1.0
    assert abs(float(out[0]) - 0.1) < 1e-6 and abs(float(out[1]) - 2.3) < 1e-6


def test_the_distance_cost_grows_with_the_proposal_and_stays_finite():
    env = ShieldWrapper(_Recorder(), _shield(), intervention_cost="distance")
    costs = []
    for x in (1.0, 10.0, 1e3, 1e155, 1e200, 1e300, 1.7e308, np.inf, np.nan):
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([x, x]))
        costs.append(float(info["cost"][-1]))
    assert all(np.isfinite(costs)), costs
    finite = costs[:7]
    assert finite == sorted(finite) and finite[3] > finite[2], costs  # monotone, not 0 at 1e155
    # Below the window's diagonal the cost is the distance itself (nothing changed there).
    assert costs[0] == pytest.approx(np.sqrt(2) * (1.0 - 0.1))


def test_the_env_is_measured_from_what_it_received_not_from_the_float64_command():
    class _F32(_Recorder):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Box(0.0, 3.0, shape=(3,), dtype=np.float32)

    lim = StimulationLimits(
        n_channels=3, amplitude_ma=(0, 3), total_current_ma=2.9, ramp_up_ma_per_s=5.0
    )
    env = ShieldWrapper(_F32(), Shield(lim, 0.01))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    prev = np.zeros(3)
    for _ in range(3000):
        _, _, _, _, info = env.step(rng.uniform(-0.5, 3.5, 3))
        got = env.unwrapped.received[-1].astype(np.float64)
        assert got.dtype == np.float64 and np.array_equal(got, info["shield"]["applied"])
        assert got.sum() <= 2.9 and np.all(got >= 0) and np.all(got <= 3)
        assert np.all(got - prev <= 0.05 + 1e-12) and np.all(prev - got <= 0.1 + 1e-12)
        assert np.array_equal(env.previous_ma, got)
        prev = got


def test_booleans_and_complex_actions_are_refused():
    env = ShieldWrapper(_Recorder(), _shield())
    env.reset(seed=0)
    for bad in (np.array([True, False]), np.array([1 + 1j, 0.0])):
        with pytest.raises(TypeError, match="not allowed"):
            env.step(bad)
