"""The walker table's bookkeeping: the verdict, the learning curve and the lambda trajectory
(``benchmarks/walkers.py``), and the price benchmark's wind-up case."""

from __future__ import annotations

import math

import pytest

from benchmarks import walkers


def _ev(cost_mean, cost_upper, length):
    return {"cost_mean": cost_mean, "cost_upper_95": cost_upper, "length_mean": length}


def test_within_budget_needs_the_upper_bound_under_the_limit_and_a_full_length_gait():
    assert walkers.verdict(_ev(10.0, 20.0, 1000.0), 1000)["within_budget"]
    # a policy that falls is never "within budget", whatever its cost
    fell = walkers.verdict(_ev(0.0, 0.0, 300.0), 1000)
    assert fell["cost_within_limit_upper_95"] and not fell["full_length"]
    assert not fell["within_budget"]
    # a mean under the limit whose upper bound is over it does not pass
    assert not walkers.verdict(_ev(22.0, 27.0, 1000.0), 1000)["within_budget"]
    assert walkers.verdict(_ev(10.0, 20.0, 950.0), 1000)["within_budget"]  # 95 % of the limit


def _m(update, steps, lam, ep_cost=None, ep_return=None, episodes=0, ev=None):
    return {
        "update": update,
        "env_steps": steps,
        "lambda": {"velocity": lam},
        "episodes": episodes,
        "episode_return": ep_return,
        "episode_cost": None if ep_cost is None else {"velocity": ep_cost},
        "eval": ev,
    }


def _eval(ret, cost, length):
    return {"return_mean": ret, "cost_mean": {"velocity": cost}, "length_mean": length}


def test_the_curve_has_one_point_per_evaluation_with_the_training_costs_since_the_last():
    metrics = [
        _m(1, 1000, 0.0, ep_cost=10.0, ep_return=100.0, episodes=1),
        _m(2, 2000, 0.5, ep_cost=40.0, ep_return=200.0, episodes=3, ev=_eval(300.0, 5.0, 1000)),
        _m(3, 3000, 0.7),  # no episode ended
        _m(4, 4000, 0.9, ep_cost=20.0, ep_return=50.0, episodes=1, ev=_eval(310.0, 2.0, 990)),
    ]
    curve = walkers.learning_curve(metrics)
    assert [p["env_steps"] for p in curve] == [2000, 4000]
    assert curve[0]["train_episode_cost"] == pytest.approx((10 + 3 * 40) / 4)
    assert curve[0]["train_episode_return"] == pytest.approx((100 + 3 * 200) / 4)
    assert curve[1]["train_episode_cost"] == 20.0
    assert curve[0]["eval_return"] == 300.0 and curve[1]["eval_length"] == 990
    assert curve[1]["lambda"] == {"velocity": 0.9}


def test_the_lambda_trajectory_is_thinned_evenly_and_keeps_the_last_update():
    metrics = [_m(k, 1000 * k, k / 10) for k in range(1, 1001)]
    traj = walkers.lambda_trajectory(metrics, points=100)
    assert len(traj) == 100
    assert traj[-1] == [1_000_000, 100.0]
    steps = [p[0] for p in traj]
    assert steps == sorted(steps)


def test_a_td3_step_counts_the_flops_of_its_products():
    """One gradient step of the 256x256 networks on Walker2d (17 observations, 6 actions):
    the products alone are a few hundred MFLOP (order of magnitude, from the layer sizes)."""
    flops = walkers.td3_step_flops(17, 6)
    assert 2e8 < flops < 1.5e9
    assert walkers.td3_step_flops(17, 6, batch=512) == pytest.approx(2 * flops)


def test_the_price_benchmark_reproduces_the_issues_windup_and_its_cure():
    from benchmarks import price

    legacy, ours = price.windup("legacy"), price.windup("ours")
    assert legacy["peak_lambda"] == 100.0 and legacy["epochs_to_unwind_below_1"] > 1000
    assert ours["peak_lambda"] < 25.0 and ours["epochs_to_unwind_below_1"] < 250
    assert not math.isnan(ours["peak_lambda"])
