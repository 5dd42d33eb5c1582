"""The safety accountant: one multiplier per cost channel, priced against its budget."""

import copy
import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety import Accountant, CostError, PIDGains


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_lambda_rises_while_cost_exceeds_the_budget_and_falls_to_zero_below(optimizer):
    acc = Accountant({"energy": 0.5}, lr=0.1, optimizer=optimizer)
    history = [acc.update({"energy": 0.9})["energy"] for _ in range(20)]
    assert all(b > a for a, b in zip(history, history[1:], strict=False))
    for _ in range(400):
        acc.update({"energy": 0.1})
    assert acc.multipliers["energy"] == 0.0


def test_dual_ascent_is_projected_gradient_ascent():
    acc = Accountant({"a": 1.0, "b": 2.0}, lr=0.5)
    acc.update([3.0, 1.0])
    assert acc.multipliers == {"a": pytest.approx(1.0), "b": 0.0}
    acc.update([2.0, 4.0])
    assert acc.multipliers == {"a": pytest.approx(1.5), "b": pytest.approx(1.0)}


def test_pid_rule_matches_a_hand_computed_sequence():
    gains = PIDGains(kp=1.0, ki=0.5, kd=2.0, p_ema=0.5, d_ema=0.5, d_delay=1)
    acc = Accountant({"c": 1.0}, method="pid", pid=gains)
    # Worked by hand from the update rule in safety/accountant.py's docstring (e the error;
    # the cost EMA starts at the first cost, C_0 = 1, so the first update has no derivative):
    # t1: e=0 P=0 I=0 C=1 D=0 -> 0
    # t2: e=2 P=1 I=1 C=2 D=2-1=1 -> 1 + 1 + 2 = 4
    # t3: e=1 P=1 I=1.5 C=2 D=0 -> 1 + 1.5 = 2.5
    # t4: e=-.5 P=.25 I=1.25 C=1.25 D=0 -> 1.5
    got = [acc.update([c])["c"] for c in (1.0, 3.0, 2.0, 0.5)]
    assert got == pytest.approx([0.0, 4.0, 2.5, 1.5])


def test_pid_multiplier_is_clamped_at_zero_and_at_its_maximum():
    acc = Accountant({"c": 0.0}, method="pid", pid=PIDGains(kp=10, ki=10, kd=0), lambda_max=3.0)
    assert acc.update([5.0])["c"] == 3.0
    for _ in range(50):
        lam = acc.update([-100.0])["c"]
    assert lam == 0.0


def test_combined_advantage_prices_each_cost_channel():
    acc = Accountant({"a": 0.0, "b": 0.0}, init={"a": 1.0, "b": 3.0})
    adv_r = np.array([2.0, -1.0])
    adv_c = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert acc.combine_advantages(adv_r, adv_c) == pytest.approx([(2 - 1) / 5, (-1 - 3) / 5])


def test_a_nan_cost_raises_naming_the_channel_and_leaves_lambda_unchanged():
    acc = Accountant({"energy": 0.5, "side_effect": 0.02}, lr=1.0)
    acc.update([1.0, 1.0])
    before = acc.multipliers
    with pytest.raises(CostError, match="side_effect"):
        acc.update({"energy": 1.0, "side_effect": math.nan})
    with pytest.raises(CostError, match="energy"):
        acc.update([math.inf, 0.0])
    assert acc.multipliers == before


def test_refused_costs_are_written_in_the_ledger_and_never_reach_lambda():
    acc = Accountant({"energy": 0.5}, lr=1.0, on_invalid="refuse")
    acc.update([1.5])
    acc.update([math.nan])
    lam = acc.multipliers["energy"]
    assert lam == pytest.approx(1.0) and not math.isnan(lam)
    last = acc.ledger[-1]
    assert last.refused and last.lambda_before == last.lambda_after == lam


def test_ledger_records_every_update():
    acc = Accountant({"a": 1.0, "b": 1.0}, lr=0.1)
    for c in (2.0, 0.0):
        acc.update([c, c])
    assert [(e.update, e.channel) for e in acc.ledger] == [(1, "a"), (1, "b"), (2, "a"), (2, "b")]
    e = acc.ledger[0]
    assert (e.cost, e.budget, e.lambda_before) == (
        2.0,
        1.0,
        0.0,
    ) and e.lambda_after == pytest.approx(0.1)


@pytest.mark.parametrize("method", ["dual_ascent", "pid"])
def test_state_dict_round_trip_continues_identically(method):
    costs = np.random.default_rng(0).uniform(0, 2, (30, 2))
    a = Accountant(
        {"x": 1.0, "y": 0.5}, method=method, optimizer="adam" if method == "dual_ascent" else "sgd"
    )
    b = Accountant(
        {"x": 1.0, "y": 0.5}, method=method, optimizer="adam" if method == "dual_ascent" else "sgd"
    )
    for c in costs[:15]:
        a.update(c)
    b.load_state_dict(a.state_dict())
    for c in costs[15:]:
        assert a.update(c) == b.update(c)
    assert a.ledger == b.ledger


def test_bad_settings_are_rejected():
    with pytest.raises(ValueError, match="budgets.energy"):
        Accountant({"energy": math.nan})
    with pytest.raises(ValueError, match="accountant.method"):
        Accountant({"energy": 1.0}, method="magic")  # type: ignore[arg-type]


# ---- validation: the gains, the settings, a loaded state (issue 16) ---------------------------
@pytest.mark.parametrize(
    "field, value, allowed",
    [
        ("p_ema", 2, "a number in [0, 1)"),
        ("p_ema", 1.0, "a number in [0, 1)"),
        ("d_ema", -0.1, "a number in [0, 1)"),
        ("d_ema", math.nan, "a number in [0, 1)"),
        ("d_delay", -3, "an integer >= 1"),
        ("d_delay", 0, "an integer >= 1"),
        ("d_delay", 2.5, "an integer >= 1"),
        ("d_delay", True, "an integer >= 1"),
        ("ki", -1, "a finite number >= 0"),
        ("kp", math.inf, "a finite number >= 0"),
        ("kd", math.nan, "a finite number >= 0"),
        ("kp", True, "a finite number >= 0"),
        ("kd", "0.1", "a finite number >= 0"),
    ],
)
def test_pid_gains_refuse_values_out_of_range_in_one_line(field, value, allowed):
    want = f"accountant.pid.{field}: {value!r} is not allowed (allowed: {allowed})"
    with pytest.raises(ValueError, match=f"^{re.escape(want)}$"):
        PIDGains(**{field: value})


def test_numpy_scalars_are_numbers_and_booleans_are_not():
    gains = PIDGains(kp=np.float32(0.1), ki=np.float64(0.0), d_delay=np.int64(3))
    assert (gains.kp, gains.ki, gains.d_delay) == (pytest.approx(0.1), 0.0, 3)
    assert type(gains.kp) is float and type(gains.d_delay) is int
    acc = Accountant(
        {"c": np.float32(0.5)},
        lr=np.float32(0.1),
        lambda_max=np.int64(5),
        init={"c": np.float64(1.0)},
        warmup=np.int64(1),
        error_clip=np.float32(2.0),
        adam_clip=np.int64(4),
        pid=gains,
    )
    assert acc.multipliers == {"c": 1.0} and acc.warmup == 1 and acc.lambda_max == 5.0
    with pytest.raises(ValueError, match=re.escape("budgets.c: True is not allowed")):
        Accountant({"c": True})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"init": {"enregy": 5}},
            "accountant.init.enregy: no such channel (allowed: energy, side_effect)",
        ),
        (
            {"init": {"energy": 200.0}},
            "accountant.init.energy: 200.0 is not allowed (allowed: a finite number in [0, 100])",
        ),
        (
            {"init": {"side_effect": -1}},
            "accountant.init.side_effect: -1 is not allowed (allowed: a finite number in [0, 100])",
        ),
        (
            {"init": math.nan},
            "accountant.init: nan is not allowed (allowed: a finite number in [0, 100])",
        ),
        (
            {"init": 3.0, "lambda_max": 2.5},
            "accountant.init: 3.0 is not allowed (allowed: a finite number in [0, 2.5])",
        ),
        (
            {"init": True},
            "accountant.init: True is not allowed (allowed: a finite number in [0, 100])",
        ),
        (
            {"lambda_max": math.inf},
            "accountant.lambda_max: inf is not allowed (allowed: a finite number > 0)",
        ),
        (
            {"lambda_max": math.nan},
            "accountant.lambda_max: nan is not allowed (allowed: a finite number > 0)",
        ),
        (
            {"lambda_max": True},
            "accountant.lambda_max: True is not allowed (allowed: a finite number > 0)",
        ),
        ({"lr": True}, "accountant.lr: True is not allowed (allowed: a finite number > 0)"),
        ({"lr": "0.1"}, "accountant.lr: '0.1' is not allowed (allowed: a finite number > 0)"),
        (
            {"error_clip": True},
            "accountant.error_clip: True is not allowed (allowed: None or a finite number > 0)",
        ),
        (
            {"adam_clip": 0.0},
            "accountant.adam_clip: 0.0 is not allowed (allowed: None or a finite number > 0)",
        ),
        (
            {"adam_clip": math.inf},
            "accountant.adam_clip: inf is not allowed (allowed: None or a finite number > 0)",
        ),
        (
            {"adam_clip": False},
            "accountant.adam_clip: False is not allowed (allowed: None or a finite number > 0)",
        ),
        (
            {"pid": {"kp": 1.0}},
            "accountant.pid: {'kp': 1.0} is not allowed (allowed: None or PIDGains)",
        ),
    ],
)
def test_the_accountant_refuses_bad_settings_naming_them(kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        Accountant({"energy": 0.5, "side_effect": 0.02}, **kwargs)


def test_init_up_to_lambda_max_is_kept_as_given():
    acc = Accountant({"a": 1.0, "b": 1.0}, init={"b": 2.5}, lambda_max=2.5)
    assert acc.multipliers == {"a": 0.0, "b": 2.5}


def _trained(method="pid", optimizer="sgd", n=12):
    acc = Accountant({"x": 1.0, "y": 0.5}, method=method, optimizer=optimizer, on_invalid="refuse")
    for c in np.random.default_rng(1).uniform(0, 3, (n, 2)):
        acc.update(c)
    acc.update([math.nan, 1.0])  # a refused cost in the ledger: NaN is a valid ledger cost
    return acc


def _set(state, key, value, *index):
    """A copy of ``state`` with ``state[key][index...]`` (or ``state[key]``) set to ``value``."""
    state = copy.deepcopy(state)
    if not index:
        state[key] = value
        return state
    inner = state[key]
    for i in index[:-1]:
        inner = inner[i]
    inner[index[-1]] = value
    return state


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda s: _set(s, "lambdas", -5.0, 1),
            "accountant state: lambdas[1] = -5.0 is not allowed "
            "(allowed: a finite number in [0, 100])",
        ),
        (lambda s: _set(s, "lambdas", math.nan, 0), "accountant state: lambdas[0] = nan"),
        (lambda s: _set(s, "lambdas", 101.0, 0), "accountant state: lambdas[0] = 101.0"),
        (lambda s: _set(s, "lambdas", True, 0), "accountant state: lambdas[0] = True"),
        (lambda s: _set(s, "budgets", math.inf, 1), "accountant state: budgets[1] = inf"),
        (
            lambda s: _set(s, "budgets", [1.0, 0.5, 2.0]),
            "accountant state: budgets = [1.0, 0.5, 2.0] is not allowed "
            "(allowed: a list of 2 numbers, one per channel)",
        ),
        (
            lambda s: _set(s, "adam_v", -1.0, 0),
            "accountant state: adam_v[0] = -1.0 is not allowed (allowed: a finite number >= 0)",
        ),
        (lambda s: _set(s, "adam_m", -math.inf, 1), "accountant state: adam_m[1] = -inf"),
        (lambda s: _set(s, "pid_p", math.nan, 1), "accountant state: pid_p[1] = nan"),
        (lambda s: _set(s, "pid_i", 100.5, 1), "accountant state: pid_i[1] = 100.5"),
        (lambda s: _set(s, "pid_c", "1.0", 0), "accountant state: pid_c[0] = '1.0'"),
        (lambda s: _set(s, "pid_c", [1.0]), "accountant state: pid_c = [1.0]"),
        (
            lambda s: _set(s, "pid_hist", [[0.0, 0.0]] * 11),
            "accountant state: pid_hist has 11 entries (allowed: at most 10, pid.d_delay)",
        ),
        (lambda s: _set(s, "pid_hist", math.inf, 0, 1), "accountant state: pid_hist[0][1] = inf"),
        (lambda s: _set(s, "pid_hist", [0.0], 3), "accountant state: pid_hist[3] = [0.0]"),
        (
            lambda s: _set(s, "n_updates", -1),
            "accountant state: n_updates = -1 is not allowed (allowed: an integer >= 0)",
        ),
        (lambda s: _set(s, "n_updates", 1.5), "accountant state: n_updates = 1.5"),
        (lambda s: _set(s, "n_updates", True), "accountant state: n_updates = True"),
        (lambda s: _set(s, "ledger", {"update": 1}, 2), "accountant state: ledger[2] = {"),
        (
            lambda s: _set(s, "ledger", {**s["ledger"][0], "channel": "z"}, 0),
            "accountant state: ledger[0].channel = 'z' is not allowed (allowed: one of x, y)",
        ),
        (
            lambda s: _set(s, "ledger", {**s["ledger"][0], "lambda_after": math.nan}, 0),
            "accountant state: ledger[0].lambda_after = nan",
        ),
        (lambda s: {k: v for k, v in s.items() if k != "adam_m"}, "accountant state: adam_m is"),
        (lambda s: {**s, "extra": 1}, "accountant state: unknown key 'extra' (allowed: names,"),
        (lambda s: _set(s, "names", ["y", "x"]), "accountant channels differ"),
    ],
)
def test_load_state_dict_checks_everything_before_changing_anything(edit, message):
    src, dst = _trained(), _trained(n=3)
    state = edit(src.state_dict())
    before = dst.state_dict()
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        dst.load_state_dict(state)
    after = dst.state_dict()
    # NaN in the ledger (the refused cost) compares unequal to itself: compare reprs.
    assert repr(after) == repr(before)
    dst.load_state_dict(src.state_dict())  # a good state still loads afterwards
    assert repr(dst.state_dict()) == repr(src.state_dict())


_VECTORS = {
    "budgets": None,
    "lambdas": (0.0, 100.0),
    "adam_m": None,
    "adam_v": (0.0, None),
    "pid_p": None,
    "pid_i": (0.0, 100.0),
    "pid_c": None,
}


@st.composite
def _bad_entry(draw):
    key = draw(st.sampled_from(sorted(_VECTORS)))
    lo, hi = _VECTORS[key] or (None, None)
    bad = [st.sampled_from([math.nan, math.inf, -math.inf, True, None, "1"])]
    if lo is not None:
        bad.append(st.floats(max_value=lo, exclude_max=True, allow_nan=False))
    if hi is not None:
        bad.append(st.floats(min_value=hi, exclude_min=True, allow_nan=False))
    return key, draw(st.integers(0, 1)), draw(st.one_of(bad))


@settings(max_examples=60, deadline=None)
@given(_bad_entry())
def test_any_non_finite_or_out_of_range_loaded_value_is_refused_naming_it(bad):
    key, i, value = bad
    acc = _trained(method="dual_ascent", optimizer="adam", n=4)
    state = acc.state_dict()
    good = repr(state)
    state[key][i] = value
    with pytest.raises(ValueError, match=re.escape(f"accountant state: {key}[{i}] = {value!r}")):
        acc.load_state_dict(state)
    assert repr(acc.state_dict()) == good


@settings(max_examples=40, deadline=None)
@given(
    method=st.sampled_from(["dual_ascent", "pid"]),
    optimizer=st.sampled_from(["sgd", "adam"]),
    warmup=st.integers(0, 3),
    costs=st.lists(
        st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=2, max_size=2),
        min_size=1,
        max_size=25,
    ),
)
def test_a_state_dict_round_trip_loads_and_continues_identically(method, optimizer, warmup, costs):
    kw = {"method": method, "optimizer": optimizer, "warmup": warmup}
    a = Accountant({"x": 1.0, "y": 0.5}, **kw)
    for c in costs:
        a.update(c)
    b = Accountant({"x": 1.0, "y": 0.5}, **kw)
    b.load_state_dict(json.loads(json.dumps(a.state_dict())))  # as plain data would travel
    assert b.state_dict() == a.state_dict()
    for c in costs[:5]:
        assert a.update(c) == b.update(c)


# ---- Adam's bounded moments (issue 16) --------------------------------------------------------
def _rise_after(first, budget, **kw):
    """(lambda's rise over 20 updates at twice the budget after one update at ``first``, the
    smallest of those 20 steps, the accountant)."""
    acc = Accountant({"c": budget}, optimizer="adam", lr=0.05, **kw)
    acc.update([first])
    lams = [acc.multipliers["c"]] + [acc.update([2 * budget])["c"] for _ in range(20)]
    return lams[-1] - lams[0], float(np.min(np.diff(lams))), acc


@pytest.mark.parametrize("budget", [1.0, 25.0])
@pytest.mark.parametrize("outlier", [1e10, 1e155, 1e300])
def test_one_outlier_cost_cannot_freeze_adam(outlier, budget):
    """Before: one cost of 1e10 left v ~ 1e17 (the next 20 ordinary steps summed to the
    outlier's decaying momentum, then ~0 for ~40 000 updates); 1e155 made the bias-corrected
    v overflow and froze lambda at once; 1e300 made v itself inf, for ever. Bounded at 10
    budgets, the outlier weighs 100 ordinary updates in v: the next 20 updates each move
    lambda at least 40 % of the outlier-free rate (measured: 46 %, rising from there), and
    their sum is half the outlier-free rise (measured 0.50)."""
    clean_rise, clean_min, _ = _rise_after(2 * budget, budget)
    assert clean_rise == pytest.approx(20 * 0.05) and clean_min == pytest.approx(0.05)
    rise, smallest, acc = _rise_after(outlier, budget)
    assert rise >= 0.45 * clean_rise
    assert smallest >= 0.4 * clean_min
    assert np.isfinite(acc.state_dict()["adam_v"]).all()
    assert acc.state_dict()["adam_v"][0] <= (10 * budget) ** 2


def test_ordinary_costs_give_exactly_the_plain_adam_sequence():
    """Errors inside the bound (10 budgets) are untouched: value for value plain Adam."""
    costs = np.random.default_rng(3).uniform(0.0, 5.0, (200, 2))
    clipped = Accountant({"a": 1.0, "b": 0.5}, optimizer="adam", lr=0.05)
    plain = Accountant({"a": 1.0, "b": 0.5}, optimizer="adam", lr=0.05, adam_clip=None)
    for c in costs:
        assert clipped.update(c) == plain.update(c)
    assert clipped.state_dict() == plain.state_dict()


_MAX = float(np.finfo(float).max)


@pytest.mark.parametrize(
    "kw, costs",
    [
        ({"optimizer": "adam"}, [1e300, 2.0]),
        ({"optimizer": "adam", "adam_clip": None}, [1e300, 2.0, -1e200]),
        ({"method": "pid", "pid": PIDGains(kd=0.0, d_ema=0.0, d_delay=1)}, [-_MAX, _MAX, 1.0]),
        ({"method": "pid", "pid": PIDGains(kp=10.0, p_ema=0.9, d_ema=0.0)}, [-_MAX] * 3 + [_MAX]),
        ({"method": "pid", "pid": PIDGains(kp=_MAX, kd=_MAX)}, [_MAX, -_MAX, _MAX]),
    ],
)
def test_no_finite_cost_makes_the_price_or_its_state_non_finite(kw, costs):
    acc = Accountant({"c": -1e308}, **kw)
    for c in costs:
        with np.errstate(invalid="raise"):  # an inf - inf or 0 * inf would raise here
            lam = acc.update([c])["c"]
        assert 0.0 <= lam <= 100.0
    _assert_finite_state(acc)


def test_sgd_meets_a_huge_cost_at_lambda_max_by_design_and_stays_finite():
    """Plain dual ascent has no moments to freeze: a cost of 1e155 (or the largest double,
    against the most negative budget) sends lambda to its cap, clamped; ordinary costs then
    move it by lr (J_c - d) per update again."""
    acc = Accountant({"c": -1e308}, lr=0.5)
    assert acc.update([_MAX])["c"] == 100.0
    assert acc.update([-_MAX])["c"] == 0.0
    acc = Accountant({"c": 1.0}, lr=0.5)
    assert acc.update([1e155])["c"] == 100.0
    assert acc.update([0.0])["c"] == pytest.approx(99.5)
    _assert_finite_state(acc)


def _assert_finite_state(acc):
    s = acc.state_dict()
    for key in ("lambdas", "adam_m", "adam_v", "pid_p", "pid_i", "pid_c"):
        assert np.isfinite(s[key]).all(), (key, s[key])
    assert all(np.isfinite(h).all() for h in s["pid_hist"])
    Accountant({"c": s["budgets"][0]}, **acc_kw(acc)).load_state_dict(s)  # and it reloads


def acc_kw(acc):
    return {"method": acc.method, "optimizer": acc.optimizer, "pid": acc.pid}


@settings(max_examples=80, deadline=None)
@given(
    method=st.sampled_from(["dual_ascent", "pid"]),
    optimizer=st.sampled_from(["sgd", "adam"]),
    budget=st.floats(allow_nan=False, allow_infinity=False),
    gain=st.floats(0.0, _MAX),
    ema=st.floats(0.0, 0.99),
    adam_clip=st.sampled_from([None, 10.0]),
    costs=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=12),
)
def test_any_finite_costs_keep_every_number_finite(
    method, optimizer, budget, gain, ema, adam_clip, costs
):
    gains = PIDGains(kp=gain, ki=gain, kd=gain, p_ema=ema, d_ema=ema, d_delay=2)
    acc = Accountant(
        {"c": budget}, method=method, optimizer=optimizer, pid=gains, adam_clip=adam_clip
    )
    for c in costs:
        with np.errstate(invalid="raise"):  # an inf - inf or 0 * inf would raise here
            lam = acc.update([c])["c"]
        assert 0.0 <= lam <= 100.0
    _assert_finite_state(acc)
