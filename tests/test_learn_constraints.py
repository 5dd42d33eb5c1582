"""The accountant makes the learner hold an energy budget on the linear-biomarker task.

On ``neuromod/LinearBiomarker-v0`` the energy cost per step is (u / 2.5 mA)^2, so a budget of
0.1 means an average amplitude of about 0.8 mA, while the unconstrained optimum sits near the
top of the window (the reward pays only 0.1 per unit of energy). A tight budget must be held
with the multiplier active; a loose one must leave it at 0 and earn more reward. The other
channels get loose budgets. Each run is 80 PPO-Lag updates of 32 patients x 64 steps.
"""

import copy
import warnings
from functools import cache

import gymnasium as gym
import numpy as np
import pytest

import neuromod.envs  # noqa: F401
from neuromod.learn import PPOLagConfig, train

TIGHT = 0.1
LOOSE = {"side_effect": 1.0, "over_suppression": 1.0}
WINDOW = 40  # the budget is judged over the second half of training


@cache
def _base_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=32, calibration_s=10.0, episode_s=5.0
        )


@cache
def _run(accountant: str, energy_budget: float):
    cfg = PPOLagConfig(
        total_env_steps=32 * 64 * 80,
        num_envs=32,
        rollout_steps=64,
        update_epochs=4,
        num_minibatches=2,
        actor_lr=1e-3,
        critic_lr=3e-3,
        accountant=accountant,
        lambda_lr=0.02,
        budgets={"energy": energy_budget, **LOOSE},
    )
    res = train(cfg, lambda: copy.deepcopy(_base_env()))
    tail = res.metrics[-WINDOW:]
    return {
        "energy": float(np.mean([m["cost_per_step"]["energy"] for m in tail])),
        "lambda": float(np.mean([m["lambda"]["energy"] for m in tail])),
        "lambda_active_tail": float(np.mean([m["lambda"]["energy"] > 0 for m in tail])),
        "lambda_max": max(m["lambda"]["energy"] for m in res.metrics),
        "reward": float(np.mean([m["reward_per_step"] for m in tail])),
        "first_energy": res.metrics[0]["cost_per_step"]["energy"],
    }


@pytest.mark.parametrize("accountant", ["dual_ascent", "pid"])
def test_a_tight_energy_budget_is_held_within_ten_percent_with_lambda_active(accountant):
    r = _run(accountant, TIGHT)
    assert r["first_energy"] > 1.5 * TIGHT  # the first policy spends well over the budget
    assert abs(r["energy"] - TIGHT) <= 0.1 * TIGHT, r
    # Active: the multiplier is above 0 on most updates of the judged half (the loose budget's
    # stays at 0 throughout). Its size depends on the advantages' units: with the reward
    # advantage standardised before pricing, as OmniSafe does, a mean of 0.01 to 0.02 holds
    # this budget; standardising after combining needed about twice that.
    assert r["lambda_active_tail"] >= 0.5, r
    assert r["lambda"] > 0.005, r


def test_a_loose_budget_leaves_lambda_at_zero_and_earns_more_reward():
    loose = _run("pid", 2.0)
    tight = _run("pid", TIGHT)
    assert loose["lambda_max"] < 1e-6, loose
    assert loose["energy"] > 5 * TIGHT  # it stimulates as the reward asks
    assert loose["reward"] > tight["reward"] + 0.05, (loose, tight)
