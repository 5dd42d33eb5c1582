"""Checkpoints: an interrupted-and-resumed run equals an uninterrupted one, bit for bit."""

import copy
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch

import neuromod.envs  # noqa: F401
from neuromod.controllers import load_learned
from neuromod.controllers.learned import LearnedController
from neuromod.learn import A2CLagConfig, ConfigError, PPOLagConfig, train
from neuromod.learn.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def linear_env():
    """Eight linear-biomarker patients, calibrated once; each run gets a fresh deep copy."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=8, calibration_s=10.0, episode_s=1.0
        )


class Interrupt(Exception):
    pass


def _stop_after(k):
    def progress(m):
        if m["update"] == k:
            raise Interrupt

    return progress


def _same(a, b):
    """Two results hold identical parameters, optimiser moments, multipliers and metrics."""
    for x, y in zip(a.actor.state_dict().values(), b.actor.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    for x, y in zip(a.critics.state_dict().values(), b.critics.state_dict().values(), strict=True):
        assert torch.equal(x, y)
    assert a.accountant.state_dict() == b.accountant.state_dict()
    strip = [{k: v for k, v in m.items() if k != "steps_per_s"} for m in a.metrics]
    assert strip == [{k: v for k, v in m.items() if k != "steps_per_s"} for m in b.metrics]


CASES = {
    # PPO-Lag on the pickled env (episodes of 50 steps run across the 32-step rollouts).
    "ppo_lag-pickle": PPOLagConfig(
        total_env_steps=8 * 32 * 4,
        num_envs=8,
        rollout_steps=32,
        update_epochs=2,
        num_minibatches=2,
        accountant="pid",
        budgets={"energy": 0.1},
        anneal_lr=True,
    ),
    # A2C-Lag with every rollout reseeded (the mode for envs that do not pickle).
    "a2c_lag-reseed": A2CLagConfig(
        total_env_steps=8 * 16 * 4,
        num_envs=8,
        accountant="dual_ascent",
        lambda_optimizer="adam",
        env_state="reseed",
        average_reward=True,
    ),
}


# PPO-Lag with exploration noise correlated across steps: the noise carried from one rollout
# into the next is part of the checkpoint.
CASES["ppo_lag-correlated-noise"] = replace(
    CASES["ppo_lag-pickle"], noise_correlation=0.9, anneal_lr=False
)


@pytest.mark.parametrize("case", list(CASES))
def test_an_interrupted_and_resumed_run_equals_an_uninterrupted_one_bit_for_bit(
    case, linear_env, tmp_path
):
    cfg = CASES[case]

    def fresh():
        return copy.deepcopy(linear_env)

    straight = train(cfg, fresh)
    assert straight.updates == 4

    run = tmp_path / "run"
    with pytest.raises(Interrupt):
        train(replace(cfg, checkpoint_every=1), fresh, out_dir=run, progress=_stop_after(2))
    assert load_checkpoint(run)["update"] == 2
    resumed = train(cfg, fresh, out_dir=run, resume=True)  # fresh objects, from the file
    _same(straight, resumed)
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 4
    assert not list(run.glob(".*tmp*"))  # atomic writes leave no temporary files


def test_resume_refuses_a_different_configuration(linear_env, tmp_path):
    cfg = CASES["ppo_lag-pickle"]
    train(cfg, lambda: copy.deepcopy(linear_env), out_dir=tmp_path)
    changed = replace(cfg, gamma=0.95)
    with pytest.raises(ConfigError, match=r"learner\.gamma"):
        train(changed, lambda: copy.deepcopy(linear_env), out_dir=tmp_path, resume=True)
    longer = replace(cfg, total_env_steps=8 * 32 * 5)
    assert train(longer, None, out_dir=tmp_path, resume=True).updates == 5  # env from the file


def test_the_learned_controller_loads_from_a_checkpoint_and_acts_in_milliamps(linear_env, tmp_path):
    res = train(CASES["ppo_lag-pickle"], lambda: copy.deepcopy(linear_env), out_dir=tmp_path)
    ctrl = LearnedController.from_checkpoint(tmp_path / "checkpoint.pt")
    obs, _ = copy.deepcopy(linear_env).reset(seed=3)
    ctrl.reset(8)
    u = ctrl.act(obs)
    assert u.shape == (8, 1) and u.dtype == np.float64
    assert np.all((u >= 0.0) & (u <= 3.0))
    assert np.array_equal(u, ctrl.act(obs))  # deterministic at evaluation
    assert np.array_equal(u, res.controller.act(obs))
    assert ctrl.act(obs[0]).shape == (1,)
    by_name = load_learned(tmp_path / "checkpoint.pt", name="ppo")
    assert by_name.name == "ppo" and np.array_equal(by_name.act(obs), u)
