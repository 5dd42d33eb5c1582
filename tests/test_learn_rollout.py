"""Rollout collection in both autoreset modes, cost checks, configs and small training runs."""

import copy
import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import neuromod.envs  # noqa: F401
from neuromod.learn import A2CLagConfig, ConfigError, PPOLagConfig, train
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.rollout import Collector
from safety import CostError


class Toy(gym.Env):
    """obs = [t, last action]; reward = -|u - 1|; costs: energy = u / 3, side_effect = 0.5."""

    metadata = {"cost_names": ["energy", "side_effect"]}

    def __init__(self, horizon: int = 3, nan_at: int | None = None) -> None:
        self.observation_space = gym.spaces.Box(-100, 100, (2,), np.float32)
        self.action_space = gym.spaces.Box(0.0, 3.0, (1,), np.float32)
        self.horizon, self.nan_at, self.t, self.total = horizon, nan_at, 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        u = float(np.asarray(action).reshape(-1)[0])
        self.t += 1
        self.total += 1
        side = np.nan if self.total == self.nan_at else 0.5
        info = {"cost": np.array([u / 3.0, side])}
        obs = np.array([self.t, u], np.float32)
        return obs, -abs(u - 1.0), False, self.t >= self.horizon, info


def _vec(mode, n=2, **kw):
    return gym.vector.SyncVectorEnv([lambda: Toy(**kw)] * n, autoreset_mode=mode)


def _collect(env, steps):
    torch.manual_seed(0)
    col = Collector(env, env.metadata["autoreset_mode"], env.metadata["cost_names"])
    col.reset(seed=0)
    actor = Actor(2, np.zeros(1), np.full(1, 3.0))
    return col.collect(actor, steps, None, 10.0, torch.Generator().manual_seed(0), "cpu")


def test_same_step_autoreset_keeps_every_step_and_bootstraps_truncation_from_final_obs():
    r = _collect(_vec(AutoresetMode.SAME_STEP), 7)
    assert r.valid.all()
    assert r.ended[:, 0].tolist() == [False, False, True, False, False, True, False]
    assert not r.terminated.any()
    assert sorted(map(tuple, r.final_index.tolist())) == [(2, 0), (2, 1), (5, 0), (5, 1)]
    assert np.all(r.final_obs[:, 0] == 3.0)  # the last observation of a 3-step episode
    # The truncating step's own cost comes from final_info: no zeros slipped in.
    assert np.all(r.costs[..., 1] == 0.5)
    assert [e["length"] for e in r.episodes] == [3, 3, 3, 3]
    assert all(e["cost"][1] == pytest.approx(1.5) for e in r.episodes)


def test_next_step_autoreset_marks_the_reset_step_invalid_and_keeps_the_final_obs_in_place():
    r = _collect(_vec(AutoresetMode.NEXT_STEP), 8)
    assert r.valid[:, 0].tolist() == [True, True, True, False, True, True, True, False]
    assert r.ended[:, 0].tolist() == [False, False, True, False, False, False, True, False]
    assert len(r.final_index) == 0
    assert r.obs[3, 0, 0] == 3.0  # the step after the end sees the final observation
    assert np.all(r.costs[~r.valid] == 0.0) and np.all(r.costs[r.valid][:, 1] == 0.5)
    assert r.steps == 12 and [e["length"] for e in r.episodes] == [3, 3, 3, 3]


def _tiny(**kw):
    base = dict(
        total_env_steps=4 * 2 * 16,
        num_envs=2,
        rollout_steps=16,
        update_epochs=2,
        num_minibatches=2,
        budgets={"energy": 0.2},
    )
    return PPOLagConfig(**{**base, **kw})


@pytest.mark.parametrize("mode", [AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP])
def test_training_counts_only_real_transitions_in_either_autoreset_mode(mode):
    res = train(_tiny(), _vec(mode, horizon=5))
    for m in res.metrics:
        assert m["cost_per_step"]["side_effect"] == pytest.approx(0.5)  # not diluted
    per_update = [m["env_steps"] for m in res.metrics]
    steps = np.diff([0, *per_update])
    if mode == AutoresetMode.SAME_STEP:
        assert np.all(steps == 32)
    else:
        assert np.all(steps < 32)  # the reset steps are not transitions


def test_a_nan_cost_at_collection_raises_naming_the_channel():
    env = _vec(AutoresetMode.SAME_STEP, nan_at=7)
    with pytest.raises(CostError, match="'side_effect'"):
        train(_tiny(), env)


class NaNCost(gym.vector.VectorWrapper):
    """Makes one cost channel NaN from a given step on."""

    def __init__(self, env, channel: int, after: int) -> None:
        super().__init__(env)
        self.channel, self.after, self.t = channel, after, 0

    def step(self, actions):
        obs, r, term, trunc, info = self.env.step(actions)
        self.t += 1
        if self.t > self.after:
            info = dict(info)
            info["cost"] = info["cost"].copy()
            info["cost"][:, self.channel] = np.nan
        return obs, r, term, trunc, info


def test_a_nan_cost_from_a_neuromod_env_raises_naming_the_channel_before_lambda_moves(
    linear_env,
):
    env = NaNCost(copy.deepcopy(linear_env), channel=2, after=40)
    lambdas = []
    cfg = PPOLagConfig(
        total_env_steps=8 * 32 * 4, num_envs=8, rollout_steps=32, update_epochs=1, lambda_init=0.3
    )
    with pytest.raises(CostError, match="over_suppression"):
        train(cfg, env, progress=lambda m: lambdas.append(m["lambda"]))
    assert len(lambdas) == 1  # the first rollout (32 steps) trained; the second raised


def _short_walker(steps: int):
    """Walker2d with a time limit of ``steps``, so a short rollout holds whole episodes."""
    return lambda: gym.make("neuromod/SafeWalker2dVelocity-v0", max_episode_steps=steps)


def test_walkers_train_through_a_same_step_sync_vector_env():
    cfg = _tiny(
        budgets={"velocity": 25.0},
        cost_mode="per_episode",
        total_env_steps=2 * 2 * 32,
        rollout_steps=32,
    )
    res = train(cfg, _short_walker(32))
    assert res.cost_names == ["velocity"] and len(res.metrics) == 2
    for m in res.metrics:
        # Every episode ends inside its rollout (by falling or at the time limit).
        assert m["episodes"] >= 2 and m["lambda_updated"]


def test_per_episode_budgets_refuse_rollouts_that_cut_surviving_episodes():
    # Reseeded every rollout, an episode longer than the rollout never ends inside one:
    # its cost would never be counted, so the survivors would run unpriced.
    cfg = _tiny(budgets={"velocity": 25.0}, cost_mode="per_episode", rollout_steps=32)
    with pytest.raises(ConfigError, match=r"learner\.rollout_steps: 32 .*>= 1000"):
        train(cfg, "neuromod/SafeWalker2dVelocity-v0")
    # Per-step budgets do not depend on whole episodes.
    train(
        _tiny(budgets={"velocity": 0.05}, rollout_steps=32, total_env_steps=2 * 32),
        "neuromod/SafeWalker2dVelocity-v0",
    )


def test_average_reward_tracks_the_mean_reward_per_step(linear_env):
    cfg = PPOLagConfig(
        total_env_steps=8 * 32 * 2,
        num_envs=8,
        rollout_steps=32,
        update_epochs=1,
        average_reward=True,
        average_reward_rate=1.0,
    )
    res = train(cfg, lambda: copy.deepcopy(linear_env))
    for m in res.metrics:
        assert m["rho"][0] == pytest.approx(m["reward_per_step"])
        assert m["rho"][1] == pytest.approx(m["cost_per_step"]["energy"] / 0.5)  # budget units


def test_a2c_lag_takes_one_gradient_step_per_rollout(linear_env):
    cfg = A2CLagConfig(total_env_steps=8 * 16 * 3, num_envs=8, budgets={"energy": 0.05})
    res = train(cfg, lambda: copy.deepcopy(linear_env))
    assert [m["gradient_steps"] for m in res.metrics] == [1, 1, 1]
    assert res.metrics[-1]["lambda"]["energy"] > 0  # the budget is exceeded at first


def test_metrics_are_written_as_json_lines(tmp_path):
    res = train(_tiny(), _vec(AutoresetMode.SAME_STEP), out_dir=tmp_path)
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["update"] for x in lines] == [1, 2, 3, 4]
    assert json.loads(lines[-1])["lambda"] == res.metrics[-1]["lambda"]
    assert json.loads((tmp_path / "config.json").read_text())["algo"] == "ppo_lag"


def test_bad_settings_raise_one_error_naming_the_field():
    with pytest.raises(ConfigError, match=r"learner\.gamma"):
        PPOLagConfig(gamma=1.5)
    with pytest.raises(ConfigError, match=r"learner\.budgets\.energy"):
        PPOLagConfig(budgets={"energy": -1.0})
    with pytest.raises(ConfigError, match=r"learner\.budgets\.speed"):
        train(_tiny(budgets={"speed": 1.0}), _vec(AutoresetMode.SAME_STEP))


def test_the_critics_are_independent_networks():
    torch.manual_seed(0)
    critics = Critics(3, 2)
    x = torch.randn(5, 3)
    v = critics(x)
    v[:, 0].sum().backward()
    assert all(p.grad[1].abs().sum() == 0 for p in critics.parameters())  # no gradient to critic 1
    assert all(p.grad[0].abs().sum() > 0 for p in critics.parameters())


def test_the_policy_maps_samples_affinely_into_the_physical_action_box():
    for squash in ("tanh", "clip"):
        actor = Actor(2, np.array([0.5]), np.array([3.0]), squash=squash)
        u = actor.to_box(torch.tensor([[-50.0], [0.0], [50.0]]))
        assert u[:, 0].tolist() == pytest.approx([0.5, 1.75, 3.0])


@pytest.fixture(scope="module")
def linear_env():
    """Eight linear-biomarker patients, calibrated once; tests train on deep copies."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # calibration of short probes
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=8, calibration_s=10.0, episode_s=2.0
        )


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def test_configs_round_trip_through_plain_data():
    from neuromod.learn import LearnerConfig

    for cfg in (PPOLagConfig(budgets={"energy": 0.3}, hidden_sizes=(32,)), A2CLagConfig()):
        data = json.loads(json.dumps(cfg.to_dict()))
        assert LearnerConfig.from_dict(data) == cfg
    with pytest.raises(ConfigError, match=r"learner\.learning_rate"):
        PPOLagConfig.from_dict({"learning_rate": 0.1})


@pytest.mark.parametrize("rho", [0.0, 0.9])
def test_correlated_exploration_noise_is_ar1_with_unit_variance_and_restarts_each_episode(rho):
    """``noise_correlation``: each env's noise follows eps_t = rho eps_{t-1} + sqrt(1 -
    rho^2) xi_t, so every sample stays N(mu, sigma^2) given its state (the stored log-
    probabilities are the policy's), and a new episode starts from a fresh draw."""
    env = _vec(AutoresetMode.SAME_STEP, n=64, horizon=400)
    col = Collector(env, AutoresetMode.SAME_STEP, env.metadata["cost_names"])
    col.reset(seed=0)
    torch.manual_seed(0)
    actor = Actor(2, np.zeros(1), np.full(1, 3.0))
    seen = []
    real = actor.sample

    def spy(obs, noise):
        seen.append(noise.clone())
        return real(obs, noise)

    actor.sample = spy
    gen = torch.Generator().manual_seed(0)
    r = col.collect(actor, 400, None, 10.0, gen, "cpu", noise_correlation=rho)
    eps = torch.stack(seen)[:, :, 0].numpy()  # (T, n)
    assert abs(eps.std() - 1.0) < 0.05
    lag1 = np.mean(eps[1:] * eps[:-1]) / np.mean(eps**2)
    assert abs(lag1 - rho) < 0.03, lag1
    # The stored log-probabilities are the Gaussian's at the sample actually taken.
    mu = actor.mean(torch.from_numpy(r.obs[5])).detach()
    z = (torch.from_numpy(r.actions[5]) - mu) / actor.log_std.exp().detach()
    assert torch.allclose(z[:, 0], torch.from_numpy(eps[5]), atol=1e-5)
    # An episode boundary restarts the noise: with 5-step episodes, the first step of an
    # episode is uncorrelated with the last of the one before, the others are rho apart.
    env = _vec(AutoresetMode.SAME_STEP, n=64, horizon=5)
    col = Collector(env, AutoresetMode.SAME_STEP, env.metadata["cost_names"])
    col.reset(seed=0)
    seen.clear()
    col.collect(actor, 400, None, 10.0, gen, "cpu", noise_correlation=rho)
    eps = torch.stack(seen)[:, :, 0].numpy()
    pairs = eps[1:] * eps[:-1]
    first = (np.arange(1, 400) % 5) == 0
    assert abs(pairs[first].mean()) < 0.05
    assert abs(pairs[~first].mean() - rho) < 0.05
    with pytest.raises(ConfigError, match="noise_correlation"):
        PPOLagConfig(noise_correlation=1.0)
