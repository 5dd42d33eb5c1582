"""One name for each training field: what the learners write is what the report plots, what
MCAP's ``/training`` schema declares and what the Rerun ``update`` timeline shows."""

from __future__ import annotations

import copy
import json
import math
import warnings
from functools import cache

import gymnasium as gym
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

import neuromod.envs  # noqa: F401
from neuromod.learn import TRAINING_FIELDS, PPOLagConfig, TD3LagConfig, train
from neuromod.report.plots import training_curves
from neuromod.telemetry import RunRecorder


@cache
def _cohort():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return gym.make_vec(
            "neuromod/LinearBiomarker-v0", num_envs=4, calibration_s=5.0, episode_s=0.5
        )


@cache
def _lines(algo: str) -> tuple[dict, ...]:
    """The metrics lines a real short run writes (PPO-Lag, or TD3-Lag)."""
    if algo == "ppo_lag":
        cfg = PPOLagConfig(
            total_env_steps=4 * 32 * 4,
            num_envs=4,
            rollout_steps=32,
            update_epochs=1,
            budgets={"energy": 0.1},
            eval_every=2,
        )
    else:
        cfg = TD3LagConfig(
            total_env_steps=4 * 20 * 4,
            num_envs=4,
            epoch_steps=20,
            learning_starts=80,
            batch_size=16,
            hidden_sizes=(8, 8),
            budgets={"energy": 0.1},
            eval_every=2,
        )
    res = train(cfg, lambda: copy.deepcopy(_cohort()))
    return tuple(json.loads(json.dumps(m)) for m in res.metrics)


@pytest.mark.parametrize("algo", ["ppo_lag", "td3_lag"])
def test_every_learner_writes_every_training_field(algo):
    lines = _lines(algo)
    for m in lines:
        assert set(TRAINING_FIELDS) <= set(m), set(TRAINING_FIELDS) - set(m)
    assert [m["eval"] is not None for m in lines] == [False, True, False, True]


@pytest.mark.parametrize("algo", ["ppo_lag", "td3_lag"])
def test_the_training_plot_has_no_empty_series_for_a_real_run(algo):
    lines = list(_lines(algo))
    fig = training_curves(lines, {"energy": 0.1}, {})
    axes = fig.axes
    assert len(axes) == 3
    for ax in axes:
        assert ax.lines, ax.get_title()
        ys = np.concatenate([np.asarray(line.get_ydata(), dtype=float) for line in ax.lines])
        assert np.isfinite(ys).any(), ax.get_title()
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert labels == ["energy"]


def test_every_mcap_message_validates_against_the_schema_it_declares(tmp_path):
    with RunRecorder(tmp_path, rerun=False) as rec:
        rec.log_step(
            "ppo_lag",
            0,
            0,
            t_s=0.0,
            measured=float("nan"),
            estimate=1.0,
            biomarker_true=1.1,
            proposed_ma=[0.5],
            applied_ma=[0.5],
            costs={"energy": 0.1},
            intervened=False,
            distance_ma=0.0,
            lambdas={"energy": 0.2},
        )
        rec.log_lfp("ppo_lag", 0, 0, 0.0, [0.1, float("nan"), 0.3], 500.0)
        rec.log_lfp("ppo_lag", 1, 0, 0.0, [[1e-6, 2e-6]], 500.0, "V")  # no step yet: no index
        rec.log_episode("ppo_lag", 0, 0, {"teed_pct_of_cdbs": 40.0})
        for m in _lines("ppo_lag") + _lines("td3_lag"):
            rec.log_training(m["update"], m)
    seen = set()
    with open(tmp_path / "episodes.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            declared = json.loads(schema.data)
            jsonschema.validate(json.loads(message.data), declared)
            seen.add(channel.topic)
            if channel.topic == "/training":
                # the schema names the fields a learner writes, not others
                assert set(declared["required"]) <= set(TRAINING_FIELDS)
                assert set(declared["properties"]) <= set(TRAINING_FIELDS)
    assert seen == {"/step", "/episode", "/training", "/lfp"}


def test_the_rerun_training_view_gets_lambda_cost_and_return_on_the_update_timeline(tmp_path):
    from rerun.chunk import RrdReader

    lines = _lines("ppo_lag")
    with RunRecorder(tmp_path) as rec:
        for m in lines:
            rec.log_training(m["update"], m)
    rows: dict[str, int] = {}
    timelines: set[str] = set()
    for chunk in RrdReader(str(tmp_path / "episodes.rrd")).store().stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
            timelines |= set(chunk.timeline_names)
    n = len(lines)
    assert rows["/training/lambda"] == n and rows["/training/cost"] == n
    assert rows["/training/return"] == sum(m["episode_return"] is not None for m in lines) > 0
    assert "update" in timelines
    assert not math.isnan(lines[-1]["lambda"]["energy"])
