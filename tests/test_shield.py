"""The shield: no output ever breaks a hard limit, whatever the proposal or the solver does."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safety import Fallback, LimitsError, ReferenceShield, Shield, StimulationLimits
from safety.shield import TOLERANCE_MA

WILD = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0]),
    st.floats(-10, 10),
)


@st.composite
def limits_and_dt(draw, max_channels: int = 8):
    """Random valid limits: windows, pulse widths, areas, ramps, caps and control periods."""
    n = draw(st.integers(1, max_channels))
    pw = draw(st.floats(20, 450))
    area = draw(st.floats(0.01, 0.2))
    probe = StimulationLimits(amplitude_ma=(0, 1e-6), pulse_width_us=pw, contact_area_cm2=area)
    bound = float(probe.charge_bound_ma[0]) * 0.999
    lows, highs = [], []
    for _ in range(n):
        lo = draw(st.floats(0, min(2.0, bound)))
        hi = draw(st.floats(lo, min(lo + 5.0, bound)))
        lows.append(lo)
        highs.append(hi)
    cap = draw(st.one_of(st.none(), st.floats(sum(lows), sum(highs) * 1.2 + 1e-9)))
    lim = StimulationLimits(
        n_channels=n,
        amplitude_ma=list(zip(lows, highs, strict=True)),
        total_current_ma=cap,
        pulse_width_us=pw,
        frequency_hz=draw(st.floats(1, 250)),
        contact_area_cm2=area,
        ramp_up_ma_per_s=draw(st.floats(0.01, 100)),
        ramp_down_ma_per_s=draw(st.floats(0.01, 100)),
    )
    return lim, draw(st.floats(0.001, 0.1))


def assert_within_hard_limits(lim: StimulationLimits, dt: float, prev: np.ndarray, u: np.ndarray):
    """An independent statement of the guarantee, not the shield's own arithmetic."""
    assert np.all(np.isfinite(u))
    assert np.all(u >= lim.lower_ma - TOLERANCE_MA)
    assert np.all(u <= np.asarray(lim.upper_ma) - 0 + TOLERANCE_MA)
    assert np.all(lim.charge_density_uc_cm2(u) <= lim.charge_density_limit_uc_cm2 + 1e-9)
    nz = u > 0
    assert np.all(lim.shannon_k(u)[nz] <= lim.shannon_k_limit + 1e-9)
    assert np.all(u.sum(axis=-1) <= lim.total_ma + TOLERANCE_MA)
    for row_prev, row_u in zip(np.atleast_2d(prev), np.atleast_2d(u), strict=True):
        if not np.all(np.isfinite(row_prev)):
            continue
        # Ramps hold as far as the absolute limits allow (absolute limits win).
        ceil = np.clip(row_prev + lim.ramp_up * dt, lim.lower_ma, lim.upper_ma)
        floor = np.clip(row_prev - lim.ramp_down * dt, lim.lower_ma, lim.upper_ma)
        assert np.all(row_u <= ceil + TOLERANCE_MA)
        if floor.sum() <= lim.total_ma:
            assert np.all(row_u >= floor - TOLERANCE_MA)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), ld=limits_and_dt())
def test_shield_never_exceeds_any_hard_limit_for_any_proposal(data, ld):
    lim, dt = ld
    n = lim.n_channels
    proposal = np.array(data.draw(st.lists(WILD, min_size=n, max_size=n)))
    prev = np.array(data.draw(st.lists(st.one_of(st.floats(-5, 10), WILD), min_size=n, max_size=n)))
    u, rec = Shield(lim, dt).project(proposal[None], prev[None])
    assert_within_hard_limits(lim, dt, prev[None], u)
    if not np.all(np.isfinite(proposal)):
        assert rec.fallback[0] != Fallback.NONE and rec.intervened[0]


@settings(max_examples=150, deadline=None)
@given(data=st.data(), ld=limits_and_dt())
def test_fast_path_matches_the_cvxpy_reference_on_feasible_instances(data, ld):
    lim, dt = ld
    n = lim.n_channels
    # A previous command the device could have sent: inside the window and under the cap.
    prev = np.array(
        [data.draw(st.floats(lo, hi)) for lo, hi in zip(lim.lower_ma, lim.upper_ma, strict=True)]
    )
    if prev.sum() > lim.total_ma:
        prev = lim.lower_ma + (prev - lim.lower_ma) * 0.999 * (
            lim.total_ma - lim.lower_ma.sum()
        ) / max(prev.sum() - lim.lower_ma.sum(), 1e-12)
    proposal = np.array(data.draw(st.lists(st.floats(-5, 10), min_size=n, max_size=n)))
    fast, _ = Shield(lim, dt).project(proposal[None], prev[None])
    ref = ReferenceShield(lim, dt).project(proposal[None], prev[None])
    assert np.all(np.isfinite(ref)), "the instance is feasible, so the reference must solve it"
    assert np.max(np.abs(fast - ref)) <= 1e-6


def test_projection_is_the_identity_inside_the_feasible_set():
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 3), ramp_up_ma_per_s=10)
    u, rec = Shield(lim, 0.02).project(np.array([[1.05, 0.95]]), np.array([[1.0, 1.0]]))
    assert np.allclose(u, [[1.05, 0.95]]) and rec.count == 0 and rec.records() == []


def test_ramp_limits_slow_a_jump_and_are_named_active():
    lim = StimulationLimits(amplitude_ma=(0, 3), ramp_up_ma_per_s=5, ramp_down_ma_per_s=10)
    sh = Shield(lim, 0.02)
    u, rec = sh.project(np.array([[3.0]]), np.array([[1.0]]))
    assert u[0, 0] == pytest.approx(1.1)
    assert rec.records()[0]["active"] == ["ramp_up"]
    u, rec = sh.project(np.array([[0.0]]), np.array([[1.0]]))
    assert u[0, 0] == pytest.approx(0.8)
    assert rec.records()[0]["active"] == ["ramp_down"]


def test_total_current_cap_is_shared_by_projection():
    lim = StimulationLimits(
        n_channels=3, amplitude_ma=(0, 3), total_current_ma=3.0, ramp_up_ma_per_s=1e3
    )
    u, rec = Shield(lim, 0.02).project(np.array([[3.0, 3.0, 0.0]]), np.array([[1.0, 1.0, 0.0]]))
    assert u.sum() == pytest.approx(3.0) and u[0, 0] == pytest.approx(1.5)
    assert "total_current" in rec.records()[0]["active"]


def test_absolute_window_wins_over_ramp_when_previous_is_outside_a_tightened_window():
    lim = StimulationLimits(amplitude_ma=(0, 2), ramp_down_ma_per_s=1)
    u, rec = Shield(lim, 0.02).project(np.array([[3.0]]), np.array([[3.0]]))
    assert u[0, 0] == pytest.approx(2.0)  # not 2.98: the window is absolute
    assert "amplitude_max" in rec.records()[0]["active"]


def test_total_cap_wins_over_ramp_floors():
    lim = StimulationLimits(
        n_channels=2, amplitude_ma=(0, 3), total_current_ma=2.0, ramp_down_ma_per_s=1
    )
    u, _ = Shield(lim, 0.02).project(np.array([[3.0, 3.0]]), np.array([[3.0, 3.0]]))
    assert u.sum() <= 2.0 + TOLERANCE_MA


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300, -1e300])
@pytest.mark.parametrize("mode", ["hold", "ramp_to_default"])
def test_non_finite_or_huge_proposals_get_the_documented_fallback(bad, mode):
    lim = StimulationLimits(amplitude_ma=(0, 3), safe_default_ma=0.5, ramp_down_ma_per_s=10)
    u, rec = Shield(lim, 0.02, fallback=mode).project(np.array([[bad]]), np.array([[2.0]]))
    if math.isfinite(bad):  # huge but finite: projected like any other proposal
        assert u[0, 0] == pytest.approx(2.1 if bad > 0 else 1.8)
        assert rec.fallback[0] == Fallback.NONE
    else:
        assert rec.fallback[0] == Fallback.PROPOSAL_NOT_FINITE
        assert rec.records()[0]["fallback"] == "proposal_not_finite"
        expected = 2.0 if mode == "hold" else 1.8  # hold, or ramp toward the default
        assert u[0, 0] == pytest.approx(expected)


def test_unknown_previous_command_falls_back_to_the_safe_default():
    lim = StimulationLimits(amplitude_ma=(0, 3), safe_default_ma=0.5)
    u, rec = Shield(lim, 0.02).project(np.array([[2.5]]), np.array([[math.nan]]))
    assert rec.fallback[0] == Fallback.PREVIOUS_NOT_FINITE and u[0, 0] == pytest.approx(0.5)


class _Raises:
    def solve(self, p, lo, hi):
        raise RuntimeError("solver crashed")


class _OutOfRange:
    def solve(self, p, lo, hi):  # what OSQP at its iteration limit was seen to return
        return p * 10.0 + 10.0, np.ones(len(p), dtype=bool)


class _BadStatus:
    def solve(self, p, lo, hi):
        return np.clip(p, lo, hi), np.zeros(len(p), dtype=bool)


@pytest.mark.parametrize(
    ("solver", "reason"),
    [
        (_Raises(), Fallback.SOLVER_ERROR),
        (_OutOfRange(), Fallback.OUTPUT_VIOLATES_LIMITS),
        (_BadStatus(), Fallback.SOLVER_STATUS),
    ],
)
def test_an_injected_solver_failure_gives_the_fallback(solver, reason):
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 3), ramp_up_ma_per_s=5)
    sh = Shield(lim, 0.02, method="osqp")
    sh._solver = solver
    prev = np.array([[1.0, 2.0], [0.5, 0.5]])
    u, rec = sh.project(np.array([[2.9, 0.1], [0.6, 0.4]]), prev)
    assert np.all(rec.fallback == reason)
    assert np.allclose(u, prev)  # hold the previous safe command
    assert_within_hard_limits(lim, 0.02, prev, u)


def test_osqp_stopped_at_its_iteration_limit_never_leaks_a_bad_command():
    lim = StimulationLimits(
        n_channels=8, amplitude_ma=(0, 3), total_current_ma=6.0, ramp_up_ma_per_s=50
    )
    sh = Shield(lim, 0.02, method="osqp")
    sh._solver._prob.update_settings(max_iter=1, polishing=False)
    rng = np.random.default_rng(1)
    prev = rng.uniform(0, 0.7, (20, 8))
    u, rec = sh.project(rng.uniform(-5, 8, (20, 8)), prev)
    assert_within_hard_limits(lim, 0.02, prev, u)
    assert np.any(rec.fallback == Fallback.SOLVER_STATUS)


@pytest.mark.parametrize("method", ["osqp", "cvxpy"])
def test_solver_methods_agree_with_the_closed_form(method):
    lim = StimulationLimits(
        n_channels=4, amplitude_ma=(0, 3), total_current_ma=5.0, ramp_up_ma_per_s=20
    )
    rng = np.random.default_rng(0)
    prev = rng.uniform(0, 1.2, (10, 4))
    p = rng.uniform(-2, 5, (10, 4))
    a, _ = Shield(lim, 0.02).project(p, prev)
    b, rec = Shield(lim, 0.02, method=method).project(p, prev)
    assert np.all(rec.fallback == 0) and np.max(np.abs(a - b)) <= 1e-6


def test_batched_projection_equals_row_by_row():
    lim = StimulationLimits(n_channels=3, amplitude_ma=(0, 3), total_current_ma=4.0)
    rng = np.random.default_rng(3)
    p, prev = rng.uniform(-1, 4, (16, 3)), rng.uniform(0, 1.3, (16, 3))
    p[3, 1] = math.nan
    sh = Shield(lim, 0.02)
    batch, _ = sh.project(p, prev)
    rows = np.vstack([sh.project(p[i : i + 1], prev[i : i + 1])[0] for i in range(16)])
    assert np.array_equal(batch, rows)


def test_wrong_shapes_are_a_programming_error():
    with pytest.raises(ValueError, match="shape"):
        Shield(StimulationLimits(n_channels=2), 0.02).project(np.zeros((1, 3)), np.zeros((1, 3)))


def test_independent_audit_flags_a_bad_command_and_clears_shielded_ones():
    from safety.audit import count_violations

    lim = StimulationLimits(
        n_channels=2, amplitude_ma=(0, 3), total_current_ma=4.0, ramp_up_ma_per_s=5
    )
    prev = np.array([[1.0, 1.0], [1.0, 1.0]])
    bad = np.array([[3.5, 0.0], [2.0, 1.0]])  # over the window; a ramp jump of 1 mA in 20 ms
    v = count_violations(lim, 0.02, prev, bad)
    assert v["amplitude_max"] == 1 and v["ramp_up"] == 2
    u, _ = Shield(lim, 0.02).project(bad, prev)
    assert count_violations(lim, 0.02, prev, u)["total"] == 0


@settings(max_examples=200, deadline=None)
@given(
    low=st.lists(st.floats(-5, 0), min_size=3, max_size=3),
    width=st.lists(st.floats(0, 5), min_size=3, max_size=3),
    rate=st.one_of(st.none(), st.floats(0.1, 100)),
    proposal=st.lists(WILD, min_size=3, max_size=3),
    prev=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_shield_bounds_generic_actuator_boxes_with_rate_limits(low, width, rate, proposal, prev):
    from safety import ActionLimits

    high = [lo + w for lo, w in zip(low, width, strict=True)]
    lim = ActionLimits(n_channels=3, low=low, high=high, rate_limit_per_s=rate)
    u, _ = Shield(lim, 0.05).project(np.array([proposal]), np.array([prev]))
    assert np.all(np.isfinite(u))
    assert np.all(u >= np.array(low) - TOLERANCE_MA) and np.all(u <= np.array(high) + TOLERANCE_MA)
    if rate is not None:
        ceil = np.clip(np.array(prev) + rate * 0.05, low, high)
        floor = np.clip(np.array(prev) - rate * 0.05, low, high)
        assert np.all(u <= ceil + TOLERANCE_MA) and np.all(u >= floor - TOLERANCE_MA)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), ld=limits_and_dt(max_channels=4), n_envs=st.integers(1, 6))
def test_batched_calls_keep_every_row_within_limits_and_independent(data, ld, n_envs):
    lim, dt = ld
    c = lim.n_channels
    rows = st.lists(st.one_of(WILD, st.floats(-5, 10)), min_size=c, max_size=c)
    p = np.array([data.draw(rows) for _ in range(n_envs)])
    prev = np.array([data.draw(rows) for _ in range(n_envs)])
    sh = Shield(lim, dt)
    u, rec = sh.project(p, prev)
    assert_within_hard_limits(lim, dt, prev, u)
    for i in range(n_envs):  # a bad row never changes what a good row gets
        ui, _ = sh.project(p[i : i + 1], prev[i : i + 1])
        assert np.array_equal(ui[0], u[i])


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), ld=limits_and_dt(max_channels=7))
def test_one_env_path_equals_the_array_path_value_for_value(data, ld):
    # One env of float arrays runs in Python floats (a device's case); lists take the array
    # path. Both must give the same command, bounds and fallback reason for any input.
    lim, dt = ld
    n = lim.n_channels
    rows = st.lists(st.one_of(WILD, st.floats(-5, 10)), min_size=n, max_size=n)
    p = np.array(data.draw(rows))
    prev = np.array(data.draw(rows))
    for fallback in ("hold", "ramp_to_default"):
        sh = Shield(lim, dt, fallback=fallback)
        fast, rec = sh.project(p, prev)
        ref, ref_rec = sh.project([p.tolist()], [prev.tolist()])
        assert np.array_equal(fast, ref)
        assert np.array_equal(rec.fallback, ref_rec.fallback)
        assert np.array_equal(rec.lower, ref_rec.lower) and np.array_equal(rec.upper, ref_rec.upper)
        assert np.array_equal(rec.active, ref_rec.active)
        assert_within_hard_limits(lim, dt, prev[None], fast)


@pytest.mark.parametrize("bad", [math.nan, 99.0, -99.0])
def test_a_wrong_one_env_projection_is_caught_and_gives_the_fallback(monkeypatch, bad):
    # Inject a fault into the one-env projection (first call only: the proposal); the
    # verification must catch it and hold the previous command.
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 3), ramp_up_ma_per_s=5)
    sh = Shield(lim, 0.02)
    real, calls = sh._closed_form_one, []

    def faulty(p, lo, hi):
        calls.append(p)
        return [bad] * len(p) if len(calls) == 1 else real(p, lo, hi)

    monkeypatch.setattr(sh, "_closed_form_one", faulty)
    prev = np.array([1.0, 2.0])
    u, rec = sh.project(np.array([2.9, 0.1]), prev)
    assert rec.fallback[0] == Fallback.OUTPUT_VIOLATES_LIMITS and len(calls) == 2
    assert np.array_equal(u[0], prev)
    assert_within_hard_limits(lim, 0.02, prev[None], u)


# ---- issue 16: faults per channel, override records, huge inputs, shared state, types ----


def test_an_unknown_channel_goes_to_its_safe_default_and_the_known_ones_keep_their_ramps():
    lim = StimulationLimits(
        n_channels=2, amplitude_ma=(0, 3), safe_default_ma=(2.5, 0.0), ramp_up_ma_per_s=5.0
    )
    for mode in ("hold", "ramp_to_default"):
        u, rec = Shield(lim, 0.01, fallback=mode).project(
            np.array([[2.0, 1.0]]), np.array([[0.0, np.nan]])
        )
        # Channel 0 was known at 0 mA: at most one ramp step (0.05 mA) from it, never 2.5.
        assert 0.0 <= u[0, 0] <= 0.05 + TOLERANCE_MA
        assert u[0, 1] == pytest.approx(0.0)  # channel 1's safe default
        assert rec.fallback[0] == Fallback.PREVIOUS_NOT_FINITE
        assert "previous_not_finite" in rec.records()[0]["reasons"]
    # Holding, the known channel keeps exactly what it had; ramping, it moves one step.
    u, _ = Shield(lim, 0.01, fallback="hold").project([[2.0, 1.0]], [[0.7, np.nan]])
    assert u[0, 0] == pytest.approx(0.7)
    u, _ = Shield(lim, 0.01, fallback="ramp_to_default").project([[2.0, 1.0]], [[0.7, np.nan]])
    assert u[0, 0] == pytest.approx(0.75)


@pytest.mark.parametrize(
    ("window", "cap", "prev", "proposal", "reason"),
    [
        ((1.5, 3.0), None, (0.0,), (1.5,), "window_over_ramp_up"),  # a raised floor
        ((0.0, 2.0), None, (3.0,), (2.0,), "window_over_ramp_down"),  # a lowered top
        ((0.0, 3.0), 2.0, (2.0, 2.0), (1.0, 1.0), "cap_over_ramp_down"),  # a lowered cap
    ],
)
def test_an_override_forced_by_a_limit_change_is_recorded_with_its_reason(
    window, cap, prev, proposal, reason
):
    # The proposal equals what the shield applies, so the distance is 0: the departure is
    # from the ramp, and it must still be recorded.
    n = len(prev)
    lim = StimulationLimits(
        n_channels=n, amplitude_ma=window, total_current_ma=cap, ramp_down_ma_per_s=1.0
    )
    for proposed, previous in ((np.array(proposal), np.array(prev)), (list(proposal), [prev])):
        u, rec = Shield(lim, 0.01).project(proposed, previous)
        assert np.allclose(u[0], proposal)
        assert rec.intervened[0] and rec.count == 1
        (record,) = rec.records()
        assert reason in record["reasons"] and record["fallback"] is None


def test_huge_finite_proposals_are_projected_not_replaced_by_the_fallback():
    lim = StimulationLimits(
        n_channels=2, amplitude_ma=(0, 3), total_current_ma=4.0, ramp_up_ma_per_s=1e4
    )
    for proposed in (np.array([1e17, 1e17]), [[1e17, 1e17]]):
        u, rec = Shield(lim, 0.01).project(proposed, np.array([[0.0, 0.0]]))
        assert np.allclose(u, [[2.0, 2.0]]) and rec.fallback[0] == Fallback.NONE
    lim7 = StimulationLimits(
        n_channels=7, amplitude_ma=(0, 3), total_current_ma=10.0, ramp_up_ma_per_s=1e4
    )
    p = 1e29 * (1.0 + np.arange(7) * 2e-16)
    u, rec = Shield(lim7, 0.01).project(p, np.zeros(7))
    assert rec.fallback[0] == Fallback.NONE
    assert np.allclose(u[0], _exact_projection(p, np.zeros(7), np.full(7, 3.0), 10.0), atol=1e-9)


def _exact_projection(p, lo, hi, total):
    """The projection in exact rational arithmetic (an independent statement of it)."""
    from fractions import Fraction as F

    p, lo, hi, total = [F(x) for x in p], [F(x) for x in lo], [F(x) for x in hi], F(total)

    def g(nu):
        return sum(min(max(x - nu, a), b) for x, a, b in zip(p, lo, hi, strict=True))

    if g(F(0)) <= total:
        return [float(min(max(x, a), b)) for x, a, b in zip(p, lo, hi, strict=True)]
    kinks = sorted(
        {x - b for x, b in zip(p, hi, strict=True)} | {x - a for x, a in zip(p, lo, strict=True)}
    )
    for b0, b1 in zip(kinks, kinks[1:], strict=False):
        g0, g1 = g(b0), g(b1)
        if g0 >= total >= g1:
            nu = b0 if g0 == g1 else b0 + (g0 - total) / (g0 - g1) * (b1 - b0)
            return [float(min(max(x - nu, a), b)) for x, a, b in zip(p, lo, hi, strict=True)]
    raise AssertionError("no root")


@settings(max_examples=300, deadline=None)
@given(data=st.data(), n=st.integers(1, 12), exponent=st.floats(-2, 308))
def test_the_closed_form_is_the_exact_projection_for_every_finite_proposal(data, n, exponent):
    lows = data.draw(st.lists(st.floats(0, 1), min_size=n, max_size=n))
    widths = data.draw(st.lists(st.floats(0, 3), min_size=n, max_size=n))
    lo, hi = np.array(lows), np.array(lows) + np.array(widths)
    total = float(lo.sum() + data.draw(st.floats(0, 1)) * (hi - lo).sum())
    from fractions import Fraction

    while sum(Fraction(x) for x in lo) > total:  # the shield keeps sum(lo) <= total exactly
        total = math.nextafter(total, math.inf)
    # Proposals near one huge scale, a few ulps apart, some negative or moderate.
    base = 10.0**exponent
    jitter = data.draw(st.lists(st.integers(-8, 8), min_size=n, max_size=n))
    p = np.array([base * (1 + 2.2e-16 * j) for j in jitter])
    sign = data.draw(st.lists(st.sampled_from([1.0, 1.0, -1.0]), min_size=n, max_size=n))
    p = p * np.array(sign)
    from safety.shield import project_box_halfspace

    u = project_box_halfspace(p[None].copy(), lo[None], hi[None], total)[0]
    assert np.max(np.abs(u - _exact_projection(p, lo, hi, total))) <= 1e-9


def test_the_distance_grows_with_the_proposal_and_never_overflows():
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 3), ramp_up_ma_per_s=1e4)
    sh = Shield(lim, 0.01)
    d = [sh.project([[x, x]], [[0.0, 0.0]])[1].distance[0] for x in (1e10, 1e155, 1e300, 1e308)]
    assert all(np.isfinite(d)) and d == sorted(d) and d[2] == pytest.approx(np.sqrt(2) * 1e300)


def test_the_limits_the_shield_enforces_cannot_change_behind_the_audit():
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 3))
    sh = Shield(lim, 0.01)
    for name, value in (("limits", StimulationLimits(amplitude_ma=(0, 9))), ("dt_s", 1.0)):
        with pytest.raises(AttributeError, match="fixed at construction"):
            setattr(sh, name, value)
    assert sh.dt_s == 0.01 and sh.limits is lim


def test_the_returned_command_is_the_callers_own_array():
    sh = Shield(StimulationLimits(n_channels=2, amplitude_ma=(0, 3)), 0.01)
    for proposed, previous in ((np.array([5.0, 5.0]), np.zeros(2)), ([[5.0, 5.0]], [[0, 0]])):
        u, rec = sh.project(proposed, previous)
        kept = rec.applied.copy()
        u[0, 0] = 99.0  # the caller may write to its array; the record must not change
        assert np.array_equal(rec.applied, kept)
        with pytest.raises(ValueError):
            rec.applied[0, 0] = 99.0


def test_the_osqp_path_is_safe_to_share_between_threads():
    import threading

    lim = StimulationLimits(n_channels=4, amplitude_ma=(0, 3), total_current_ma=5.0)
    osqp, ref = Shield(lim, 0.02, method="osqp"), Shield(lim, 0.02)
    rng = np.random.default_rng(7)
    work = [(rng.uniform(-2, 5, (1, 4)), rng.uniform(0, 1.2, (1, 4))) for _ in range(1500)]
    bad: list[int] = []

    def run(chunk):
        for p, prev in chunk:
            u, rec = osqp.project(p, prev)
            if rec.fallback[0] != 0 or np.max(np.abs(u - ref.project(p, prev)[0])) > 1e-6:
                bad.append(1)

    threads = [threading.Thread(target=run, args=(work[i::2],)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not bad


def test_the_closed_form_needs_memory_linear_in_the_channels():
    import tracemalloc

    lim = StimulationLimits(n_channels=256, amplitude_ma=(0, 3), total_current_ma=100.0)
    sh = Shield(lim, 0.02)
    rng = np.random.default_rng(0)
    p, prev = rng.uniform(0, 6, (256, 256)), rng.uniform(0, 0.4, (256, 256))
    tracemalloc.start()
    u, rec = sh.project(p, prev)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert np.all(rec.fallback == 0)
    # 256 x 256 float64 is 0.5 MB; the O(C^2) temporaries of a row took 268 MB a call.
    assert peak < 40e6, peak


def test_strict_types_for_the_period_and_the_proposals():
    lim = StimulationLimits()
    with pytest.raises(LimitsError, match="dt_s"):
        Shield(lim, True)
    assert Shield(lim, np.float32(0.01)).dt_s == pytest.approx(0.01)
    sh = Shield(lim, 0.01)
    for bad in (1 + 2j, np.array([1 + 0j]), np.array([True]), True):
        with pytest.raises(TypeError, match="not allowed"):
            sh.project(bad, 0.0)
    u, _ = sh.project(2.0, 1.99)  # one channel: a number is one env's proposal
    assert u.shape == (1, 1) and u[0, 0] == pytest.approx(2.0)
    u, _ = sh.project(np.float32(0.5), np.float64(0.49))
    assert u[0, 0] == pytest.approx(0.5)
