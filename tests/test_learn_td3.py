"""TD3-Lag: the update on hand-checked cases, the replay conventions, the budget, resume."""

from __future__ import annotations

import copy
import warnings
from dataclasses import replace
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import neuromod.envs  # noqa: F401  (registers the ids)
from neuromod.controllers.learned import LearnedController
from neuromod.learn import (
    CONFIGS,
    WALKER_BUDGETS,
    ConfigError,
    LearnerConfig,
    TD3LagConfig,
    train,
)
from neuromod.learn.checkpoint import load_checkpoint
from neuromod.learn.ensemble import EnsembleMLP
from neuromod.learn.offpolicy import StepCollector
from neuromod.learn.td3_lag import (
    Batch,
    DeterministicActor,
    LeanAdam,
    QCritics,
    TD3Nets,
    critic_losses,
    polyak_,
    smoothed_target_actions,
    td_targets,
)
from neuromod.loop import Scoring


# ---- the update, by hand ---------------------------------------------------------------------
def test_targets_take_the_smaller_twin_and_bootstrap_unless_terminated():
    next_q = torch.tensor([[10.0, 7.0, 2.0], [3.0, 5.0, 4.0], [8.0, 9.0, 1.0]])
    rewards = torch.tensor([1.0, -1.0, 0.5])
    costs = torch.tensor([[0.1], [0.0], [1.0]])
    terminated = torch.tensor([0.0, 0.0, 1.0])
    y = td_targets(next_q, rewards, costs, terminated, gamma=0.9)
    expected = torch.tensor(
        [
            [1 + 0.9 * 7, 1 + 0.9 * 7, 0.1 + 0.9 * 2],  # min(10, 7) = 7
            [-1 + 0.9 * 3, -1 + 0.9 * 3, 0.0 + 0.9 * 4],  # min(3, 5) = 3
            [0.5, 0.5, 1.0],  # terminated: no bootstrap for any critic
        ]
    )
    assert torch.allclose(y, expected)


def test_target_policy_smoothing_clips_the_noise_then_the_action():
    torch.manual_seed(0)
    actor = DeterministicActor(3, -np.ones(2), np.ones(2), (8,))
    s = torch.randn(4, 3)
    noise = 0.2 * torch.randn(4, 2, generator=torch.Generator().manual_seed(7))
    noise[0, 0] = 0.9  # beyond the clip
    noise[1, 1] = -2.0
    got = smoothed_target_actions(actor, s, noise, clip=0.5)
    mu = torch.tanh(actor.net(s)).detach().numpy()
    hand = np.clip(mu + np.clip(noise.numpy(), -0.5, 0.5), -1.0, 1.0)
    assert np.allclose(got.detach().numpy(), hand, atol=1e-7)
    assert np.isclose(got[0, 0].item(), min(1.0, mu[0, 0] + 0.5), atol=1e-7)


def _nets(obs_dim=3, act_dim=2, n_costs=1, hidden=(8, 8), seed=0):
    torch.manual_seed(seed)
    actor = DeterministicActor(obs_dim, -np.ones(act_dim), np.ones(act_dim), hidden)
    critics = QCritics(obs_dim, act_dim, 2 + n_costs, hidden)
    return TD3Nets(
        actor,
        critics,
        copy.deepcopy(actor),
        copy.deepcopy(critics),
        LeanAdam(actor.parameters(), lr=1e-3),
        LeanAdam(critics.parameters(), lr=1e-3),
    )


def _numpy_q(critics: QCritics, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """Each critic's MLP written out in numpy, from its parameters: (B, K)."""
    x = np.concatenate([obs, act], axis=1).astype(np.float64)
    ws = [w.detach().double().numpy() for w in critics.weights]
    bs = [b.detach().double().numpy() for b in critics.biases]
    out = []
    for k in range(critics.n_critics):
        h = x
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = h @ w[k] + b[k, 0]
            if i < len(ws) - 1:
                h = np.maximum(h, 0.0)
        out.append(h[:, 0])
    return np.stack(out, axis=1)


@pytest.mark.parametrize("cost_action", ["noise_free", "smoothed"])
def test_critic_loss_matches_a_hand_computation_with_a_fixed_smoothing_noise(cost_action):
    """The reward twins bootstrap on the smoothed a~', the cost critic on mu'(s') (the
    default, the acting policy's cost) or on a~' ("smoothed", TD3's target for both)."""
    nets = _nets()
    # Targets that differ from the online networks, so the test sees which is used.
    for p in (*nets.actor_target.parameters(), *nets.critics_target.parameters()):
        p.data.add_(0.3 * torch.randn_like(p))
    rng = np.random.default_rng(3)
    b = 5
    batch = Batch(
        obs=torch.tensor(rng.normal(size=(b, 3)), dtype=torch.float32),
        actions=torch.tensor(rng.uniform(-1, 1, (b, 2)), dtype=torch.float32),
        rewards=torch.tensor(rng.normal(size=b), dtype=torch.float32),
        costs=torch.tensor(rng.random((b, 1)), dtype=torch.float32),
        next_obs=torch.tensor(rng.normal(size=(b, 3)), dtype=torch.float32),
        terminated=torch.tensor([0, 1, 0, 0, 1], dtype=torch.float32),
    )
    eps = torch.randn(b, 2, generator=torch.Generator().manual_seed(11))
    cfg = TD3LagConfig(
        gamma=0.97, target_noise=0.2, target_noise_clip=0.5, cost_target_action=cost_action
    )
    errors, _ = critic_losses(nets, batch, eps, cfg)

    mu_next = torch.tanh(nets.actor_target.net(batch.next_obs)).detach().numpy()
    a_next = np.clip(mu_next + np.clip(0.2 * eps.numpy(), -0.5, 0.5), -1, 1)
    q_next = _numpy_q(nets.critics_target, batch.next_obs.numpy(), a_next)
    q_mu = _numpy_q(nets.critics_target, batch.next_obs.numpy(), mu_next)
    not_done = 0.97 * (1 - batch.terminated.numpy())
    y_r = batch.rewards.numpy() + not_done * np.minimum(q_next[:, 0], q_next[:, 1])
    q_cost = q_mu[:, 2] if cost_action == "noise_free" else q_next[:, 2]
    y_c = batch.costs.numpy()[:, 0] + not_done * q_cost
    q = _numpy_q(nets.critics, batch.obs.numpy(), batch.actions.numpy())
    hand = [np.mean((q[:, 0] - y_r) ** 2), np.mean((q[:, 1] - y_r) ** 2)]
    hand.append(np.mean((q[:, 2] - y_c) ** 2))
    assert np.allclose(errors.detach().numpy(), hand, rtol=1e-5, atol=1e-6)


def test_polyak_step_moves_each_target_parameter_by_tau_towards_the_online_one():
    nets = _nets()
    for p in nets.critics.parameters():
        p.data.add_(1.0)
    before = [p.detach().clone() for p in nets.critics_target.parameters()]
    online = [p.detach().clone() for p in nets.critics.parameters()]
    nets.polyak(0.005)
    for t, t0, s in zip(nets.critics_target.parameters(), before, online, strict=True):
        assert torch.allclose(t, 0.005 * s + 0.995 * t0, atol=1e-7)
    a, b = [torch.tensor([2.0, -4.0])], [torch.tensor([0.0, 6.0])]
    polyak_(a, b, 0.25)
    assert torch.allclose(a[0], torch.tensor([1.5, -1.5]))  # 0.25 * s + 0.75 * t


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_the_written_out_ensemble_backward_equals_autograd(activation):
    torch.manual_seed(0)
    k, b, d, sizes = 3, 6, 4, [4, 5, 3, 1]
    params = []
    for i, j in zip(sizes[:-1], sizes[1:], strict=True):
        params += [torch.randn(k, i, j, dtype=torch.float64, requires_grad=True)]
        params += [torch.randn(k, 1, j, dtype=torch.float64, requires_grad=True)]
    x = torch.randn(b, d, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x, *p: EnsembleMLP.apply(x, activation, *p), (x, *params)
    )


def test_lean_adam_steps_exactly_as_torch_adam():
    torch.manual_seed(0)
    a = [torch.nn.Parameter(torch.randn(4, 3)), torch.nn.Parameter(torch.randn(3))]
    b = [torch.nn.Parameter(p.detach().clone()) for p in a]
    ref, lean = torch.optim.Adam(a, lr=1e-2, fused=True), LeanAdam(b, lr=1e-2)
    for _ in range(5):
        for p, q in zip(a, b, strict=True):
            p.grad = torch.randn_like(p)
            q.grad = p.grad.clone()
        ref.step()
        lean.step()
    assert all(torch.equal(p, q) for p, q in zip(a, b, strict=True))


# ---- transitions: bootstrap on truncation, not on termination ----------------------------------
class _Counter(gym.Env):
    """obs = [t]; terminates at t = 3 if ``falls``; a TimeLimit of 5 truncates otherwise."""

    metadata = {"cost_names": ["c"]}

    def __init__(self, falls: bool) -> None:
        self.falls = falls
        self.observation_space = gym.spaces.Box(-10, 10, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.t += 1
        term = self.falls and self.t == 3
        return np.array([self.t], np.float32), 1.0, term, False, {"cost": np.array([0.5])}


def test_a_truncated_step_keeps_its_final_observation_and_a_terminated_one_is_flagged():
    env = gym.vector.SyncVectorEnv(
        [lambda f=f: gym.wrappers.TimeLimit(_Counter(f), 5) for f in (False, True)],
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    col = StepCollector(env, AutoresetMode.SAME_STEP, ["c"])
    col.reset(seed=0)
    rows = [col.step(np.zeros((2, 1), np.float32)) for _ in range(5)]
    obs, nxt, rew, cost, term, valid = (np.stack(x) for x in zip(*rows, strict=True))
    assert valid.all() and np.all(cost == 0.5)
    # Env 0 is truncated at its 5th step: next_obs is the final observation (5), no flag.
    assert nxt[4, 0, 0] == 5.0 and not term[4, 0]
    # Env 1 falls at its 3rd step: flagged; its next_obs is the final one (3) all the same.
    assert term[2, 1] and nxt[2, 1, 0] == 3.0 and obs[3, 1, 0] == 0.0  # then a fresh episode
    assert [e["length"] for e in col.episodes] == [3, 5]


# ---- configuration ---------------------------------------------------------------------------
def test_td3_config_round_trips_and_rejects_bad_values_by_name():
    cfg = TD3LagConfig(hidden_sizes=(32, 32), budgets={"energy": 0.1})
    assert CONFIGS["td3_lag"] is TD3LagConfig
    assert LearnerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match=r"learner\.tau"):
        TD3LagConfig(tau=0.0)
    with pytest.raises(ConfigError, match=r"learner\.matmul_precision"):
        TD3LagConfig(matmul_precision="fp8")


# ---- the budget ------------------------------------------------------------------------------
BUDGET = 0.1
TAIL = 20  # epochs the budget is judged over


@cache
def _linear_cohort(n: int):
    """Linear-biomarker patients whose reward pays nothing for energy: unconstrained, the
    policy would stimulate near the top of the window, so only the accountant holds it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0",
            num_envs=n,
            calibration_s=8.0,
            episode_s=5.0,
            scoring=Scoring(energy_weight=0.0),
        )


def test_td3_lag_holds_a_tight_energy_budget_with_lambda_active():
    cfg = TD3LagConfig(
        total_env_steps=16 * 50 * 60,
        num_envs=16,
        epoch_steps=50,
        learning_starts=1600,
        batch_size=128,
        hidden_sizes=(64, 64),
        updates_per_step=2 / 16,
        gamma=0.95,
        tau=0.05,
        actor_lr=1e-3,
        critic_lr=1e-3,
        exploration_noise=0.3,
        accountant="pid",
        pid_kp=0.02,
        pid_ki=0.005,
        pid_kd=0.0,
        budgets={"energy": BUDGET, "side_effect": 1.0, "over_suppression": 1.0},
    )
    res = train(cfg, lambda: copy.deepcopy(_linear_cohort(16)))
    tail = res.metrics[-TAIL:]
    energy = float(np.mean([m["cost_per_step"]["energy"] for m in tail]))
    lam = float(np.mean([m["lambda"]["energy"] for m in tail]))
    # The policy did try to spend more than the budget: with noise and before the price rose
    # it went well over it, for several epochs after learning started (the peak alone was
    # tuned to one trajectory at 2x; it reads 1.97x since episodes start at the calibrated
    # level, so the learning epochs over budget are counted too).
    learning = [m["cost_per_step"]["energy"] for m in res.metrics if m["env_steps"] > 1600]
    peak = max(m["cost_per_step"]["energy"] for m in res.metrics)
    assert peak > 1.5 * BUDGET, peak
    assert sum(e > 1.2 * BUDGET for e in learning) >= 3, learning
    assert abs(energy - BUDGET) <= 0.15 * BUDGET, (energy, lam)
    assert lam > 0.005, (energy, lam)


# ---- checkpoints -----------------------------------------------------------------------------
class Interrupt(Exception):
    pass


def _stop_after(k):
    def progress(m):
        if m["update"] == k:
            raise Interrupt

    return progress


def _same(a, b):
    for x, y in ((a.actor, b.actor), (a.critics, b.critics)):
        for u, v in zip(x.state_dict().values(), y.state_dict().values(), strict=True):
            assert torch.equal(u, v)
    assert a.accountant.state_dict() == b.accountant.state_dict()
    strip = [{k: v for k, v in m.items() if k != "steps_per_s"} for m in a.metrics]
    assert strip == [{k: v for k, v in m.items() if k != "steps_per_s"} for m in b.metrics]


TINY = TD3LagConfig(
    total_env_steps=8 * 10 * 4,
    num_envs=8,
    epoch_steps=10,
    learning_starts=40,
    batch_size=32,
    hidden_sizes=(16, 16),
    updates_per_step=0.25,
    budgets={"energy": 0.1},
    accountant="dual_ascent",
    normalize_obs=True,
)
TINY_WALKER = replace(
    TINY,
    total_env_steps=30 * 4,
    num_envs=1,
    epoch_steps=30,
    learning_starts=40,
    updates_per_step=1.0,
    budgets=WALKER_BUDGETS,
    cost_mode="per_episode",
    normalize_obs=False,
)


def _short_walker() -> gym.Env:
    return gym.make("neuromod/SafeWalker2dVelocity-v0", max_episode_steps=30)


@pytest.mark.parametrize("case", ["neuromod-pickle", "walker-reseed"])
def test_an_interrupted_and_resumed_td3_run_equals_an_uninterrupted_one(case, tmp_path):
    if case == "neuromod-pickle":
        cfg, env = TINY, lambda: copy.deepcopy(_linear_cohort(8))
    else:
        # A 30-step time limit, so each 30-step epoch holds whole episodes.
        cfg, env = TINY_WALKER, _short_walker
    straight = train(cfg, env)
    assert straight.updates == 4 and straight.metrics[-1]["gradient_steps"] > 0
    run = tmp_path / "run"
    with pytest.raises(Interrupt):
        train(replace(cfg, checkpoint_every=1), env, out_dir=run, progress=_stop_after(2))
    state = load_checkpoint(run)
    assert state["update"] == 2 and state["replay"]["size"] == 2 * cfg.num_envs * cfg.epoch_steps
    resumed = train(cfg, env, out_dir=run, resume=True)
    _same(straight, resumed)
    assert not list(run.glob(".*tmp*"))


def test_the_learned_controller_loads_a_td3_checkpoint_and_acts_deterministically(tmp_path):
    res = train(TINY, lambda: copy.deepcopy(_linear_cohort(8)), out_dir=tmp_path)
    ctrl = LearnedController.from_checkpoint(tmp_path)
    obs, _ = copy.deepcopy(_linear_cohort(8)).reset(seed=3)
    u = ctrl.act(obs)
    assert u.shape == (8, 1) and np.all((u >= 0.0) & (u <= 3.0))
    assert np.array_equal(u, ctrl.act(obs))  # no exploration noise at evaluation
    assert np.array_equal(u, res.controller.act(obs))
    assert ctrl.n_channels == 1


@pytest.mark.parametrize("kind", ["gaussian-tanh", "gaussian-clip", "deterministic"])
def test_the_learned_controller_acts_as_the_actor_bit_for_bit(kind):
    # The controller's lean forward pass (one observation per control period on a device)
    # must be the actor's own evaluation action, normaliser included.
    from neuromod.learn.networks import Actor

    torch.manual_seed(0)
    low, high = np.array([0.0, -1.0]), np.array([3.0, 2.0])
    if kind == "deterministic":
        actor = DeterministicActor(5, low, high, (16, 16), "relu")
    else:
        actor = Actor(5, low, high, (16, 16), "tanh", -0.5, kind.split("-")[1])
    rng = np.random.default_rng(0)
    mean, var = rng.normal(0, 1, 5), rng.uniform(0.1, 4, 5)
    ctrl = LearnedController(actor, mean, var, obs_clip=3.0, precision="float32")
    obs = rng.normal(0, 4, (64, 5))
    x = torch.from_numpy(ctrl.normalize(obs).astype(np.float32))
    ref = actor.deterministic(x).numpy().astype(np.float64)
    assert np.array_equal(ctrl.act(obs), ref)
    for i in range(8):  # one observation, as a device asks (torch's one-row kernels)
        one = actor.deterministic(x[i : i + 1]).numpy().astype(np.float64)[0]
        assert np.array_equal(ctrl.act(obs[i]), one)


@pytest.mark.parametrize("kind", ["gaussian-tanh", "gaussian-clip", "deterministic"])
def test_the_learned_controller_evaluates_in_float64_by_default(kind):
    # The default precision is the device runtime's: the float32 weights widened exactly, the
    # whole pass in float64. It is the actor's action computed on a float64 copy of itself,
    # to float64 rounding, and the float32 action to float32 rounding.
    from neuromod.learn.networks import Actor

    torch.manual_seed(1)
    low, high = np.array([0.0, -1.0]), np.array([3.0, 2.0])
    if kind == "deterministic":
        actor = DeterministicActor(5, low, high, (16, 16), "tanh")
    else:
        actor = Actor(5, low, high, (16, 16), "tanh", -0.5, kind.split("-")[1])
    rng = np.random.default_rng(1)
    mean, var = rng.normal(0, 1, 5), rng.uniform(0.1, 4, 5)
    ctrl = LearnedController(actor, mean, var, obs_clip=3.0)
    assert ctrl.precision == "float64"
    obs = rng.normal(0, 4, (64, 5))
    wide = copy.deepcopy(actor).double()
    ref = wide.deterministic(torch.from_numpy(ctrl.normalize(obs))).numpy()
    u = ctrl.act(obs)
    assert u.dtype == np.float64 and np.max(np.abs(u - ref)) < 1e-12
    f32 = LearnedController(actor, mean, var, obs_clip=3.0, precision="float32").act(obs)
    assert 0 < np.max(np.abs(u - f32)) < 1e-5
    with pytest.raises(ValueError, match="precision"):
        LearnedController(actor, mean, var, precision="float16")
