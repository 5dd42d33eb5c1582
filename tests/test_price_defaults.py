"""The PID price's defaults (issue 29): no derivative kick from a constant cost, a price that
falls back after a burst as fast as the replay measured, an integral that stops growing once
lambda is at its cap, and checkpoints written before these changes still load.

The replay figures are ``benchmarks/price.py --defaults`` (``benchmarks/results/
price_defaults.json``): with the quickstart's gains the price before issue 29 peaked at 1.87
after 5 updates at 5 times the budget and was back under 0.01 only at update 24 of 40."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from neuromod.learn import A2CLagConfig, PPOLagConfig, TD3LagConfig
from neuromod.learn.lagrangian import make_accountant
from safety import Accountant, PIDGains

ROOT = Path(__file__).resolve().parent.parent


def _quickstart(cls=PPOLagConfig, **over):
    """The quickstart's [learner.config] on ``cls``'s defaults (its gains are PPO-Lag's)."""
    scen = tomllib.loads((ROOT / "scenarios" / "quickstart.toml").read_text())
    names = {f.name for f in fields(cls)}
    keep = {"budget_margin"} if cls is not PPOLagConfig else names
    cfg = {k: v for k, v in scen["learner"]["config"].items() if k in names and k in keep}
    return replace(cls(**cfg), accountant="pid", **over)


def _replay(acc: Accountant, costs) -> list[float]:
    return [acc.update([c])[acc.names[0]] for c in costs]


def _back_below(lams: list[float], start: int, below: float = 0.01) -> int | None:
    """The first update (1-based, counted from the run's start) from ``start`` on below."""
    return next((i + 1 for i in range(start, len(lams)) if lams[i] < below), None)


def test_every_learner_clips_the_error_at_one_budget_by_default():
    assert PPOLagConfig().lambda_error_clip == 1.0
    assert A2CLagConfig().lambda_error_clip == 1.0
    assert TD3LagConfig().lambda_error_clip == 1.0


# ---- the derivative's first updates --------------------------------------------------------
@pytest.mark.parametrize("init", [0.0, 0.3])
@pytest.mark.parametrize(
    "gains",
    [
        PIDGains(kp=0.2, ki=0.05, kd=0.02, p_ema=0.5, d_ema=0.5, d_delay=5),  # quickstart
        PIDGains(kp=0.1, ki=0.1, kd=0.05, p_ema=0.5, d_ema=0.5, d_delay=5),  # TD3-Lag
        PIDGains(kp=0.0, ki=0.0, kd=1.0, p_ema=0.9, d_ema=0.95, d_delay=10),  # D alone, strong
    ],
)
def test_a_constant_cost_at_the_budget_keeps_lambda_where_it_is(gains, init):
    """No derivative kick: a cost that never changes is not a rising one, from the first
    update on, and the multiplier starts where it was put (the integral holds it)."""
    acc = Accountant({"c": 0.9}, method="pid", pid=gains, init=init, error_clip=1.0)
    lams = _replay(acc, [0.9] * 30)
    assert lams == [init] * 30


def test_a_constant_cost_over_the_budget_has_no_derivative_term_but_a_rise_has_one():
    """Above the budget lambda rises by P and I alone while the cost is constant; a step up
    in the cost then shows in the derivative (the term still works)."""
    kw = {"method": "pid", "error_clip": 1.0}
    g = PIDGains(kp=0.2, ki=0.05, kd=0.5, p_ema=0.5, d_ema=0.5, d_delay=5)
    with_d = Accountant({"c": 0.9}, pid=g, **kw)
    without = Accountant({"c": 0.9}, pid=replace(g, kd=0.0), **kw)
    flat = [3.0] * 10
    assert _replay(with_d, flat) == pytest.approx(_replay(without, flat), abs=1e-12)
    step = [4.0] * 3
    rise = zip(_replay(with_d, step), _replay(without, step), strict=True)
    assert all(a > b + 0.05 for a, b in rise)


def test_the_quickstart_price_sees_no_derivative_kick_at_its_aim():
    """The learner's accountant (quickstart gains, margin 0.1): a rollout cost at the aim
    d (1 - m) leaves lambda at 0; before issue 29 the zero cost history read it as rising
    and lambda went to 0.009, about the size of the price that holds a tight budget."""
    cfg = _quickstart()
    acc = make_accountant(cfg, {"side_effect": 0.1})
    assert max(_replay(acc, [1.0 - cfg.budget_margin] * 40)) == 0.0


def test_a_channel_refused_on_its_first_update_starts_its_derivative_at_its_first_cost():
    g = PIDGains(kp=0.0, ki=0.0, kd=1.0, p_ema=0.0, d_ema=0.5, d_delay=3)
    acc = Accountant({"a": 1.0, "b": 1.0}, method="pid", pid=g, on_invalid="refuse")
    acc.update([2.0, math.nan])
    for _ in range(5):
        lam = acc.update([2.0, 5.0])
    assert lam == {"a": 0.0, "b": 0.0}


# ---- falling back after a burst --------------------------------------------------------------
def test_after_a_burst_the_quickstart_price_falls_back_as_the_replay_measured():
    """5 updates at 5 times the side-effect budget, then 35 at 0 or at half the budget:
    measured back under 0.01 at update 8 and 14 (before issue 29: 24, and never within 40;
    peak 1.87, now 0.44)."""
    cfg = _quickstart()
    for after, within in ((0.0, 10), (0.5, 17)):
        acc = make_accountant(cfg, {"side_effect": 0.1})
        lams = _replay(acc, [5.0] * 5 + [after] * 35)
        assert 0.3 < max(lams) < 0.6, lams  # the burst is still priced
        back = _back_below(lams, 5)
        assert back is not None and back <= within, lams


def test_after_a_burst_the_a2c_price_falls_back_in_the_same_env_steps():
    """A2C-Lag's defaults (16 updates per PPO-Lag update): 80 updates at 5 times the budget,
    then 0; measured back under 0.01 at update 163 of 640 (before: 439)."""
    acc = make_accountant(_quickstart(A2CLagConfig), {"side_effect": 0.1})
    lams = _replay(acc, [5.0] * 80 + [0.0] * 560)
    back = _back_below(lams, 80)
    assert back is not None and back <= 180, (max(lams), back)


def test_rising_and_falling_are_about_equally_fast_in_budget_units():
    """With the error clipped at one budget and a margin of 0.1, lambda rises at most ki per
    update and falls at most 0.9 ki: a burst of n updates far over the budget is undone in
    about n / 0.9 updates at zero cost (plus the P term's smoothing)."""
    cfg = _quickstart(pid_kd=0.0, pid_kp=0.0)
    acc = make_accountant(cfg, {"side_effect": 0.1})
    lams = _replay(acc, [40.0] * 20 + [0.0] * 60)
    assert lams[19] == pytest.approx(20 * cfg.pid_ki)
    back = _back_below(lams, 20, below=1e-9)
    assert back is not None and back - 20 <= math.ceil(20 / 0.9) + 1


# ---- anti-windup at lambda's cap -------------------------------------------------------------
def test_the_integral_does_not_grow_while_lambda_is_at_its_cap():
    """P alone holds lambda at its cap, so the integral has no room and stays at 0; once the
    cost is back under the budget lambda leaves the cap at once and is 0 within a few
    updates. (Clamped only at lambda_max, the integral grew to the cap behind it and held
    lambda up for ~300 updates of a cost just under the budget.)"""
    g = PIDGains(kp=5.0, ki=0.05, kd=0.0, p_ema=0.0, d_ema=0.0, d_delay=1)
    acc = Accountant({"c": 1.0}, method="pid", pid=g, lambda_max=2.0, error_clip=1.0)
    integral = []
    for _ in range(200):
        assert acc.update([3.0])["c"] == 2.0
        integral.append(acc.state_dict()["pid_i"][0])
    assert max(integral) == 0.0
    lams = _replay(acc, [0.9] * 5)
    assert lams[0] < 2.0 and lams[-1] < 0.01, lams


def test_the_integral_fills_only_the_room_the_cap_leaves():
    """A sustained violation with P and D at work: the integral rises only until lambda
    reaches its cap, so the first update at a cost under the aim moves lambda off the cap."""
    g = PIDGains(kp=0.5, ki=0.05, kd=0.2, p_ema=0.5, d_ema=0.5, d_delay=5)
    acc = Accountant({"c": 1.0}, method="pid", pid=g, lambda_max=1.0, error_clip=1.0)
    lams = _replay(acc, [2.0 + 0.5 * (k % 3) for k in range(300)])
    assert lams[-1] == 1.0
    s = acc.state_dict()
    # P + I within the cap, up to P's last rise (the bound never lowers the integral)
    assert 0.5 * s["pid_p"][0] + s["pid_i"][0] <= 1.0 + 1e-3, s
    assert acc.update([0.5])["c"] < 0.9


@pytest.mark.parametrize("clip, within", [(1.0, 16), (None, 8)])
def test_with_a_cap_the_p_term_reaches_the_price_unwinds_as_measured(clip, within):
    """The replay's saturation case: quickstart gains with lambda_max = 1, 40 updates at 5
    times the budget, then 0. Measured back under 0.01 14 updates after the burst (clip 1)
    and 5 (unclipped); before issue 29: 19 for both."""
    cfg = _quickstart(lambda_max=1.0, lambda_error_clip=clip)
    acc = make_accountant(cfg, {"side_effect": 0.1})
    lams = _replay(acc, [5.0] * 40 + [0.0] * 40)
    assert lams[39] == 1.0
    back = _back_below(lams, 40)
    assert back is not None and back - 40 <= within, lams


# ---- checkpoints written before issue 29 -------------------------------------------------------
_OLD_STATE = {
    "names": ["energy", "side_effect"],
    "budgets": [0.9, 0.9],
    "lambdas": [0.20875000000000002, 0.135],
    "adam_m": [0.0, 0.0],
    "adam_v": [0.0, 0.0],
    "pid_p": [0.5, 0.2875],
    "pid_i": [0.0975, 0.05],
    "pid_c": [1.3125, 1.625],
    "pid_hist": [[0.75, 0.25], [1.375, 0.25], [1.3125, 1.625]],
    "n_updates": 3,
    "ledger": [
        {
            "update": u,
            "channel": ch,
            "cost": c,
            "budget": 0.9,
            "lambda_before": b,
            "lambda_after": a,
            "refused": False,
        }
        for u, ch, c, b, a in (
            (1, "energy", 1.5, 0.0, 0.105),
            (1, "side_effect", 0.5, 0.0, 0.0),
            (2, "energy", 2.0, 0.105, 0.22250000000000003),
            (2, "side_effect", 0.25, 0.0, 0.0),
            (3, "energy", 1.25, 0.22250000000000003, 0.20875000000000002),
            (3, "side_effect", 3.0, 0.0, 0.135),
        )
    ],
}
"""``Accountant.state_dict()`` as the code before issue 29 wrote it (no "pid_started"): PID
with the quickstart's gains, error clip 1, after the costs (1.5, 0.5), (2, 0.25), (1.25, 3)."""
_OLD_NEXT = [
    {"energy": 0.170625, "side_effect": 0.115},
    {"energy": 0.07406249999999999, "side_effect": 0.2525},
    {"energy": 0.0, "side_effect": 0.04125000000000001},
]
"""What that code computed next, for the costs (1, 1), (0.5, 2), (0, 0)."""


def _quickstart_pid() -> Accountant:
    g = PIDGains(kp=0.2, ki=0.05, kd=0.02, p_ema=0.5, d_ema=0.5, d_delay=5)
    return Accountant({"energy": 0.9, "side_effect": 0.9}, method="pid", pid=g, error_clip=1.0)


def test_a_state_saved_before_issue_29_loads_and_continues_as_it_would_have():
    acc = _quickstart_pid()
    acc.load_state_dict(_OLD_STATE)
    assert acc.multipliers == {"energy": 0.20875000000000002, "side_effect": 0.135}
    got = [acc.update(c) for c in ([1.0, 1.0], [0.5, 2.0], [0.0, 0.0])]
    for g, w in zip(got, _OLD_NEXT, strict=True):
        assert g == pytest.approx(w, abs=1e-12)
    state = acc.state_dict()
    assert state["pid_started"] == [True, True]
    again = _quickstart_pid()
    again.load_state_dict(state)  # and the new format round-trips
    assert again.state_dict() == state


def test_an_old_state_that_never_stepped_starts_its_derivative_at_the_first_cost():
    fresh = _quickstart_pid().state_dict()
    old = {k: v for k, v in fresh.items() if k != "pid_started"}
    acc = Accountant({"energy": 0.9, "side_effect": 0.9}, method="pid", pid=PIDGains(kd=1.0))
    acc.load_state_dict(old)
    assert acc.update([0.9, 0.9]) == {"energy": 0.0, "side_effect": 0.0}


@pytest.mark.parametrize(
    "bad, message",
    [
        ([True], "accountant state: pid_started = [True] is not allowed"),
        ([True, 1], "accountant state: pid_started[1] = 1 is not allowed"),
        ("yes", "accountant state: pid_started = 'yes' is not allowed"),
    ],
)
def test_a_bad_pid_started_is_refused_and_changes_nothing(bad, message):
    acc = _quickstart_pid()
    acc.update([1.0, 1.0])
    before = repr(acc.state_dict())
    state = {**acc.state_dict(), "pid_started": bad}
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        acc.load_state_dict(state)
    assert repr(acc.state_dict()) == before
    assert np.all(acc.lambdas >= 0)
