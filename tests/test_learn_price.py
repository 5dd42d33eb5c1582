"""The price: lambda's sign and weight in each learner's actor objective, the actor's delay,
wind-up and its cure, warm-up, the episode window, cost centring, the noise-free evaluation,
and resume with the PID accountant and a fractional update ratio."""

from __future__ import annotations

import copy
import warnings
from dataclasses import replace
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
import torch

import neuromod.envs  # noqa: F401  (registers the ids)
from neuromod.learn import (
    WALKER_BUDGETS,
    A2CLagConfig,
    ConfigError,
    PPOLagConfig,
    TD3LagConfig,
    a2c_lag,
    ppo_lag,
    train,
)
from neuromod.learn.lagrangian import (
    CostWindow,
    cost_offsets,
    episode_costs,
    make_accountant,
    priced_advantage,
)
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.rollout import Batch as RolloutBatch
from neuromod.learn.td3_lag import (
    Batch,
    DeterministicActor,
    QCritics,
    TD3Nets,
    actor_loss,
    update,
)
from safety import Accountant, PIDGains


# ---- wind-up -----------------------------------------------------------------------------------
def _updates_until(acc: Accountant, cost: float, below: float, limit: int = 100_000) -> int:
    for n in range(1, limit + 1):
        if acc.update([cost])["c"] <= below:
            return n
    return limit + 1


def test_the_pid_integral_never_holds_more_than_lambda_max():
    """Anti-windup: 2 000 updates at 40 times the budget pin lambda at its cap; the integral
    stops there, so at zero cost lambda leaves the cap at once and is back near 0 within
    lambda_max / (ki * 1) updates (the error at zero cost is -1), not the ~78 000 an
    unclamped integral of 2 000 x 39 x ki would need."""
    gains = PIDGains(kp=0.0, ki=0.05, kd=0.0, p_ema=0.0, d_ema=0.0, d_delay=1)
    acc = Accountant({"c": 1.0}, method="pid", pid=gains, lambda_max=10.0)
    for _ in range(2000):
        acc.update([40.0])
    assert acc.multipliers["c"] == 10.0
    assert acc.state_dict()["pid_i"] == [10.0]
    n = _updates_until(acc, 0.0, below=0.05)
    assert n <= 10.0 / 0.05 + 1


@pytest.mark.parametrize("method", ["pid", "dual_ascent"])
def test_with_the_symmetric_error_lambda_unwinds_as_fast_as_it_wound_up(method):
    """The issue's case: 187 updates at an episode cost of 250 against a budget of 25 (10 in
    budget units), then zero cost. Clipped to [-1, 1], the error falls as fast as it rose:
    lambda is back near 0 within the 187 updates it took to rise (plus the PID's smoothing);
    unclipped it rises 9 times faster than it falls."""
    gains = PIDGains(kp=0.1, ki=0.05, kd=0.05, p_ema=0.5, d_ema=0.5, d_delay=5)
    kw = {"method": method, "pid": gains, "lr": 0.05, "lambda_max": 100.0}
    clipped = Accountant({"c": 1.0}, error_clip=1.0, **kw)
    raw = Accountant({"c": 1.0}, **kw)
    for _ in range(187):
        clipped.update([10.0])
        raw.update([10.0])
    peak = clipped.multipliers["c"]
    assert 5.0 < peak < 12.0  # about 187 x 0.05
    assert raw.multipliers["c"] > 80.0  # the wind-up the issue measured (85)
    assert _updates_until(clipped, 0.0, below=0.1) <= 187 + 10
    assert _updates_until(raw, 0.0, below=0.1) > 5 * 187


def test_warmup_holds_lambda_then_it_moves():
    acc = Accountant({"c": 1.0}, lr=0.1, init=0.5, warmup=3)
    got = [acc.update([3.0])["c"] for _ in range(5)]
    assert got[:3] == [0.5, 0.5, 0.5]
    assert got[3] > 0.5 and got[4] > got[3]
    assert len(acc.ledger) == 5  # the warm-up's costs are still recorded


def test_adam_after_warmup_takes_its_first_step_unbiased():
    """OmniSafe-style: Adam on lambda after a warm-up; its first step is lr (bias-corrected),
    whatever the warm-up's length."""
    acc = Accountant({"c": 1.0}, lr=0.01, optimizer="adam", init=0.001, warmup=200)
    for _ in range(200):
        acc.update([50.0])
    assert acc.multipliers["c"] == pytest.approx(0.001)
    assert acc.update([50.0])["c"] == pytest.approx(0.011, rel=1e-6)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_error_clip_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match="error_clip"):
        Accountant({"c": 1.0}, error_clip=bad)


# ---- the cost window, centring -----------------------------------------------------------------
def test_the_cost_window_averages_the_last_n_episodes_across_updates():
    w = CostWindow(3)
    cfg = TD3LagConfig(budgets=WALKER_BUDGETS, cost_mode="per_episode", cost_window=3)
    ep = [{"cost": np.array([c]), "length": 1000} for c in (10.0, 40.0)]
    assert episode_costs(cfg, ep, np.array([0]), w) == pytest.approx([25.0])
    assert episode_costs(cfg, [], np.array([0]), w) == pytest.approx([25.0])  # no new episode
    ep2 = [{"cost": np.array([c]), "length": 1000} for c in (1.0, 4.0)]
    assert episode_costs(cfg, ep2, np.array([0]), w) == pytest.approx([(40 + 1 + 4) / 3])
    state = w.state_dict()
    w2 = CostWindow(3)
    w2.load_state_dict(state)
    assert w2.add([]) == pytest.approx([15.0])


def test_cost_centring_is_the_budgets_per_step_rate():
    per_episode = TD3LagConfig(budgets=WALKER_BUDGETS, cost_mode="per_episode")
    scale = np.array([25.0])
    assert cost_offsets(per_episode, {"velocity": 25.0}, scale, 1000) == pytest.approx([0.001])
    raw = replace(per_episode, cost_scale="none")
    assert cost_offsets(raw, {"velocity": 25.0}, np.ones(1), 1000) == pytest.approx([0.025])
    per_step = TD3LagConfig(budgets={"energy": 0.1})  # auto: no centring for continuing tasks
    assert cost_offsets(per_step, {"energy": 0.1}, np.array([0.1]), 500) == [0.0]
    forced = replace(per_step, cost_centering="budget")
    assert cost_offsets(forced, {"energy": 0.1}, np.array([0.1]), 500) == pytest.approx([1.0])
    with pytest.raises(ConfigError, match="cost_centering"):
        cost_offsets(per_episode, {"velocity": 25.0}, scale, None)


def test_with_centring_falling_is_no_cheaper_than_a_gait_at_its_budget():
    """The cost-to-go of a centred cost: a gait spending exactly its budget (25 steps over the
    threshold in 1000) and a fall after 100 safe steps are worth the same undiscounted; a safe
    gait is worth less (cheaper) than falling. Uncentred, falling is the cheapest of all."""
    b = 25.0 / 1000

    def cost_to_go(costs, centre):
        return float(np.sum(np.asarray(costs) - (b if centre else 0.0)))

    at_budget = [1.0] * 25 + [0.0] * 975
    safe_gait = [0.0] * 1000
    fall = [1.0] * 2 + [0.0] * 98  # then the episode terminates: no cost after
    assert cost_to_go(fall, centre=False) < cost_to_go(at_budget, centre=False)
    # centred: the fall's 900 missing steps no longer count as free savings
    assert cost_to_go(safe_gait, True) < cost_to_go(fall, True) - 0.5
    assert cost_to_go(at_budget, True) == pytest.approx(0.0)


def test_config_refuses_a_cost_window_on_per_step_budgets_and_unpriced_deterministic_runs():
    with pytest.raises(ConfigError, match="cost_window"):
        PPOLagConfig(cost_window=10)
    with pytest.raises(ConfigError, match="eval_every"):
        TD3LagConfig(price_policy="deterministic")
    with pytest.raises(ConfigError, match="lambda_error_clip"):
        TD3LagConfig(lambda_error_clip=0.0)
    with pytest.raises(ConfigError, match="lambda_warmup"):
        PPOLagConfig(lambda_warmup=-1)


def test_config_bounds_adam_and_refuses_a_start_above_the_cap():
    from neuromod.learn.lagrangian import make_accountant

    for cls in (PPOLagConfig, TD3LagConfig):
        with pytest.raises(ConfigError, match="lambda_adam_clip"):
            cls(lambda_adam_clip=0.0)
        with pytest.raises(ConfigError, match="lambda_init"):
            cls(lambda_init=200.0, lambda_max=100.0)
    cfg = PPOLagConfig(accountant="dual_ascent", lambda_optimizer="adam")
    acc = make_accountant(cfg, {"energy": 0.5})
    acc.update({"energy": 1e155})  # one outlier episode, then ordinary ones above budget
    before = acc.multipliers["energy"]
    for _ in range(20):
        acc.update({"energy": 2.0})
    assert acc.multipliers["energy"] - before > 0.15  # the price still moves (0.09 unclipped)


# ---- the sign and weight of lambda in the actors' objectives ----------------------------------
def test_priced_advantage_standardises_the_reward_advantage_and_centres_costs_first():
    acc = Accountant({"a": 1.0, "b": 1.0}, init={"a": 2.0, "b": 0.5})
    adv = torch.tensor([[1.0, 0.2, 3.0], [3.0, 0.4, 1.0], [-1.0, 0.9, 2.0], [5.0, 0.1, 0.0]])
    got = priced_advantage(acc, adv, normalize=True)
    a_r = (adv[:, 0] - adv[:, 0].mean()) / (adv[:, 0].std() + 1e-8)
    a_c = adv[:, 1:] - adv[:, 1:].mean(0)
    want = (a_r - 2.0 * a_c[:, 0] - 0.5 * a_c[:, 1]) / 3.5
    torch.testing.assert_close(got, want)
    # Not standardised after combining: the 1 / (1 + sum lambda) weight survives.
    assert float(got.std()) != pytest.approx(1.0, abs=1e-3)
    raw = priced_advantage(acc, adv, normalize=False)
    torch.testing.assert_close(raw, (adv[:, 0] - 2.0 * adv[:, 1] - 0.5 * adv[:, 2]) / 3.5)


def _onpolicy_batch(n=64, obs_dim=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, obs_dim, generator=g)
    actions = torch.randn(n, 1, generator=g)
    adv = torch.randn(n, 2, generator=g)
    return RolloutBatch(
        obs=obs,
        actions=actions,
        logp=torch.zeros(n),  # filled in by the caller from the actor
        advantages=adv,
        targets=torch.zeros(n, 2),
        values=torch.zeros(n, 2),
    )


@pytest.mark.parametrize("algo", ["ppo_lag", "a2c_lag"])
@pytest.mark.parametrize("lam", [0.0, 3.0])
def test_the_on_policy_actor_step_is_the_gradient_of_the_priced_advantage(algo, lam):
    """One plain-SGD step (one epoch, one minibatch, no clipping active at ratio 1) moves the
    actor by exactly -lr * grad of -E[rho A] with A = (A_r~ - lambda A_c~) / (1 + lambda):
    lambda enters with a minus sign and the 1 / (1 + lambda) weight."""
    torch.manual_seed(0)
    actor = Actor(3, np.array([0.0]), np.array([1.0]), (8,), "tanh", -0.5)
    critics = Critics(3, 2, (8,), "tanh")
    batch = _onpolicy_batch()
    with torch.no_grad():
        batch.logp = actor.log_prob_entropy(batch.obs, batch.actions)[0]
    acc = Accountant({"c": 1.0}, init=lam)
    lr = 1e-2
    if algo == "ppo_lag":
        cfg = PPOLagConfig(update_epochs=1, num_minibatches=1, max_grad_norm=1e6, budgets={"c": 1})
    else:
        cfg = A2CLagConfig(max_grad_norm=1e6, budgets={"c": 1})
    # By hand, on a copy: the gradient at ratio 1 of -mean(logp * A) (= that of -mean(rho A)).
    ref = copy.deepcopy(actor)
    a = priced_advantage(acc, batch.advantages, True)
    a_r = (batch.advantages[:, 0] - batch.advantages[:, 0].mean()) / (
        batch.advantages[:, 0].std() + 1e-8
    )
    a_c = batch.advantages[:, 1] - batch.advantages[:, 1].mean()
    torch.testing.assert_close(a, (a_r - lam * a_c) / (1 + lam))
    logp, _ = ref.log_prob_entropy(batch.obs, batch.actions)
    (-(logp * a).mean()).backward()
    want = [p.detach() - lr * p.grad for p in ref.parameters()]
    opt = torch.optim.SGD(actor.parameters(), lr=lr)
    copt = torch.optim.SGD(critics.parameters(), lr=0.0)
    fn = ppo_lag.update if algo == "ppo_lag" else a2c_lag.update
    fn(actor, critics, opt, copt, batch, acc, cfg, torch.Generator().manual_seed(0))
    for p, w in zip(actor.parameters(), want, strict=True):
        torch.testing.assert_close(p.detach(), w, rtol=1e-5, atol=1e-6)


def test_a2c_reports_the_kl_of_the_step_it_took():
    torch.manual_seed(1)
    actor = Actor(3, np.array([0.0]), np.array([1.0]), (8,), "tanh", -0.5)
    critics = Critics(3, 2, (8,), "tanh")
    batch = _onpolicy_batch(seed=1)
    with torch.no_grad():
        batch.logp = actor.log_prob_entropy(batch.obs, batch.actions)[0]
    opt = torch.optim.Adam(actor.parameters(), lr=0.05)
    copt = torch.optim.Adam(critics.parameters(), lr=0.0)
    cfg = A2CLagConfig(budgets={"c": 1})
    acc = Accountant({"c": 1.0})
    out = a2c_lag.update(actor, critics, opt, copt, batch, acc, cfg, torch.Generator())
    with torch.no_grad():
        lr_ = actor.log_prob_entropy(batch.obs, batch.actions)[0] - batch.logp
        want = float(((lr_.exp() - 1) - lr_).mean())
    assert out["approx_kl"] == pytest.approx(want, rel=1e-5)
    assert out["approx_kl"] > 1e-6  # before the fix it was measured before the step: 0


def _td3_nets(k_costs=1, seed=0):
    torch.manual_seed(seed)
    actor = DeterministicActor(3, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), (16,), "relu")
    critics = QCritics(3, 2, 2 + k_costs, (16,), "relu")
    return TD3Nets(
        actor=actor,
        critics=critics,
        actor_target=copy.deepcopy(actor),
        critics_target=copy.deepcopy(critics),
        actor_opt=torch.optim.SGD(actor.parameters(), lr=0.1),
        critic_opt=torch.optim.SGD(critics.parameters(), lr=0.1),
    )


@pytest.mark.parametrize("normalize", [True, False])
def test_td3_actor_loss_prices_the_cost_critic_with_minus_lambda(normalize):
    nets = _td3_nets(k_costs=2)
    obs = torch.randn(32, 3, generator=torch.Generator().manual_seed(4))
    lam = torch.tensor([2.0, 0.5])
    got = actor_loss(nets, obs, lam, normalize)
    with torch.no_grad():
        q = nets.critics(obs, nets.actor(obs))
    objective = q[:, 0] - 2.0 * q[:, 2] - 0.5 * q[:, 3]
    want = -(objective / 3.5 if normalize else objective).mean()
    torch.testing.assert_close(got, want)
    got.backward()
    assert all(p.grad is None for p in nets.critics.parameters())  # the actor's alone
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in nets.actor.parameters())


def test_a_large_price_steers_the_td3_actor_down_its_cost_critic():
    """With lambda >> 1 one actor step lowers Q_c(s, mu(s)); with lambda = 0 it raises Q_r."""
    obs = torch.randn(64, 3, generator=torch.Generator().manual_seed(5))

    def q_after(lam):
        nets = _td3_nets(k_costs=1, seed=2)
        loss = actor_loss(nets, obs, torch.tensor([lam]), True)
        nets.actor_opt.zero_grad()
        loss.backward()
        nets.actor_opt.step()
        with torch.no_grad():
            return nets.critics(obs, nets.actor(obs)).mean(0)

    nets0 = _td3_nets(k_costs=1, seed=2)
    with torch.no_grad():
        q0 = nets0.critics(obs, nets0.actor(obs)).mean(0)
    assert q_after(1000.0)[2] < q0[2]
    assert q_after(0.0)[0] > q0[0]


def test_the_td3_actor_and_targets_move_only_on_delayed_steps():
    nets = _td3_nets()
    g = torch.Generator().manual_seed(0)
    batch = Batch(
        obs=torch.randn(16, 3, generator=g),
        actions=torch.rand(16, 2, generator=g) * 2 - 1,
        rewards=torch.randn(16, generator=g),
        costs=torch.rand(16, 1, generator=g),
        next_obs=torch.randn(16, 3, generator=g),
        terminated=torch.zeros(16),
    )
    cfg = TD3LagConfig(budgets={"c": 1.0})

    def snapshot(m):
        return [p.detach().clone() for p in m.parameters()]

    a0, t0, c0 = snapshot(nets.actor), snapshot(nets.critics_target), snapshot(nets.critics)
    _, loss, _ = update(
        nets, batch, torch.randn(16, 2, generator=g), torch.tensor([1.0]), cfg, False
    )
    assert loss is None
    assert all(torch.equal(a, b) for a, b in zip(a0, snapshot(nets.actor), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(t0, snapshot(nets.critics_target), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(c0, snapshot(nets.critics), strict=True))
    _, loss, _ = update(
        nets, batch, torch.randn(16, 2, generator=g), torch.tensor([1.0]), cfg, True
    )
    assert loss is not None
    assert not all(torch.equal(a, b) for a, b in zip(a0, snapshot(nets.actor), strict=True))
    assert not all(
        torch.equal(a, b) for a, b in zip(t0, snapshot(nets.critics_target), strict=True)
    )


# ---- the loops: delay, evaluation, deterministic pricing, resume -------------------------------
@cache
def _linear(n: int):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=n, calibration_s=10.0, episode_s=1.0
        )


def _short_walker() -> gym.Env:
    return gym.make("neuromod/SafeWalker2dVelocity-v1", max_episode_steps=30)


WALKER = TD3LagConfig(
    total_env_steps=30 * 4,
    num_envs=1,
    epoch_steps=30,
    learning_starts=40,
    batch_size=32,
    hidden_sizes=(16, 16),
    updates_per_step=0.5,  # fractional: the update credit carries across epochs
    policy_delay=3,
    budgets=WALKER_BUDGETS,
    cost_mode="per_episode",
    accountant="pid",  # the PID history is in the checkpoint
    cost_window=3,
    lambda_warmup=1,
    price_policy="deterministic",
    eval_every=1,
    eval_episodes=2,
)


def test_td3_counts_one_actor_update_per_policy_delay_critic_steps():
    res = train(replace(WALKER, price_policy="behaviour", eval_every=0), _short_walker)
    total = sum(m["gradient_steps"] for m in res.metrics)
    actors = sum(m["actor_updates"] for m in res.metrics)
    assert total == res.metrics[-1]["gradient_steps_total"] > 0
    assert actors == total // 3


def test_deterministic_pricing_moves_lambda_on_the_noise_free_episodes():
    res = train(WALKER, _short_walker)
    for m in res.metrics:
        ev = m["eval"]
        assert ev["episodes"] == 2 and 1 <= ev["length_mean"] <= 30
        assert set(ev["cost_mean"]) == {"velocity"}
    # epoch 1 warms up; afterwards J_c is the window's mean of the evaluation episodes
    assert res.metrics[0]["lambda"] == res.metrics[0]["lambda_before"]
    last3 = [
        c for m in res.metrics[-2:] for c in [m["eval"]["cost_mean"]["velocity"]] * 2
    ]  # means of 2 episodes each; the window holds the last 3 episodes
    assert res.metrics[-1]["constraint_cost"]["velocity"] <= max(last3) + 1e-9


@pytest.mark.parametrize("case", ["td3-walker-pid", "ppo-linear-pid-eval"])
def test_resume_with_pid_a_fractional_ratio_a_cost_window_and_evaluations_is_exact(case, tmp_path):
    from neuromod.learn.checkpoint import load_checkpoint

    if case == "td3-walker-pid":
        cfg, env = WALKER, _short_walker
    else:
        cfg = PPOLagConfig(
            total_env_steps=8 * 32 * 4,
            num_envs=8,
            rollout_steps=32,
            update_epochs=2,
            num_minibatches=2,
            accountant="pid",
            budgets={"energy": 0.1},
            eval_every=2,
            lambda_error_clip=1.0,
        )

        def env():
            return copy.deepcopy(_linear(8))

    straight = train(cfg, env)

    class Interrupt(Exception):
        pass

    def stop(m):
        if m["update"] == 2:
            raise Interrupt

    run = tmp_path / "run"
    with pytest.raises(Interrupt):
        train(replace(cfg, checkpoint_every=1), env, out_dir=run, progress=stop)
    state = load_checkpoint(run)
    assert state["update"] == 2
    resumed = train(cfg, env, out_dir=run, resume=True)
    for x, y in ((straight.actor, resumed.actor), (straight.critics, resumed.critics)):
        for u, v in zip(x.state_dict().values(), y.state_dict().values(), strict=True):
            assert torch.equal(u, v)
    assert straight.accountant.state_dict() == resumed.accountant.state_dict()

    def strip(ms):
        return [{k: v for k, v in m.items() if k != "steps_per_s"} for m in ms]

    assert strip(straight.metrics) == strip(resumed.metrics)


@pytest.mark.parametrize("cls", [PPOLagConfig, TD3LagConfig])
def test_a_budget_margin_aims_the_price_inside_the_budget(cls):
    """With margin m the multiplier rises on a cost between d (1 - m) and d, where without
    it the cost is within budget and lambda falls; the critics centre on the same target."""
    budgets = {"energy": 0.35, "side_effect": 0.1}
    plain = cls(budgets=budgets, accountant="dual_ascent", cost_centering="budget")
    aimed = replace(plain, budget_margin=0.2)
    scale = np.array([0.35, 0.1])
    np.testing.assert_allclose(cost_offsets(plain, budgets, scale, None), [1.0, 1.0])
    np.testing.assert_allclose(cost_offsets(aimed, budgets, scale, None), [0.8, 0.8])
    cost = np.array([0.9, 0.9])  # 90 % of each budget, in budget units
    lam = {}
    for name, cfg in (("plain", plain), ("aimed", aimed)):
        acc = make_accountant(cfg, budgets)
        acc.update(cost)
        lam[name] = acc.lambdas
    assert np.all(lam["plain"] == 0.0) and np.all(lam["aimed"] > 0.0), lam
    for bad in (-0.1, 1.0, float("nan"), True):
        with pytest.raises(ConfigError, match="budget_margin"):
            cls(budget_margin=bad)


def test_ppo_deterministic_pricing_moves_lambda_on_the_noise_free_episodes():
    """PPO-Lag with ``price_policy="deterministic"``: J_c is the mean cost of the update's
    noise-free episodes (run before the update), not the exploring rollout's."""
    cfg = PPOLagConfig(
        total_env_steps=2 * 30 * 3,
        num_envs=2,
        rollout_steps=30,
        update_epochs=1,
        num_minibatches=1,
        hidden_sizes=(16, 16),
        budgets=WALKER_BUDGETS,
        cost_mode="per_episode",
        price_policy="deterministic",
        eval_every=1,
        eval_episodes=2,
    )
    res = train(cfg, _short_walker)
    for m in res.metrics:
        ev = m["eval"]
        assert ev["episodes"] == 2
        assert m["constraint_cost"]["velocity"] == pytest.approx(ev["cost_mean"]["velocity"])
    with pytest.raises(ConfigError, match="eval_every"):
        PPOLagConfig(price_policy="deterministic")
