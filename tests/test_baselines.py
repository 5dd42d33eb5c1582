"""Clinical baselines: scripted observations in, amplitudes out, each checked against a hand
computation written next to it."""

import numpy as np
import pytest
from pydantic import ValidationError

from neuromod.controllers import CONTROLLER_NAMES, Controller, make_controller
from neuromod.controllers.baselines import RESYNC_TOLERANCE_MA
from neuromod.scenario import DETECTOR_BASELINES
from safety import StimulationLimits

DT = 0.02
LIM = StimulationLimits(amplitude_ma=(0.0, 3.0), ramp_up_ma_per_s=5.0, ramp_down_ma_per_s=10.0)


def obs(levels, applied_ma=None, top=3.0):
    """Observations (n, 7): level in column 0, last applied / window top in column 5."""
    levels = np.atleast_1d(np.asarray(levels, dtype=float))
    o = np.zeros((len(levels), 7), dtype=np.float32)
    o[:, 0] = levels
    if applied_ma is not None:
        o[:, 5] = np.atleast_1d(applied_ma) / top
    o[:, 6] = 1.0
    return o


def drive(ctrl, levels, n=1):
    """Feed a scripted sequence, the observation reporting what was applied; amplitudes out."""
    ctrl.reset(n)
    u = np.zeros(n)
    out = []
    for y in levels:
        a = ctrl.act(obs(np.full(n, y), u))
        assert a.shape == (n, 1)
        u = a[:, 0]
        out.append(float(a[0, 0]))
    return out


def test_every_baseline_follows_the_controller_protocol():
    for name in CONTROLLER_NAMES:
        if name == "learned":
            continue
        c = make_controller(name, None, limits=LIM, dt_s=DT)
        assert isinstance(c, Controller) and c.name == name
        c.reset(3)
        o = obs([1.0, 0.5, 2.0])
        if name in DETECTOR_BASELINES:  # it reads the detector's entries (flag, valid, 3)
            o = np.concatenate([o, np.zeros((3, 5), dtype=o.dtype)], axis=1)
        assert c.act(o).shape == (3, 1)


def test_off_is_the_window_minimum_whatever_it_sees():
    lim = StimulationLimits(amplitude_ma=(0.5, 3.0))
    c = make_controller("off", None, limits=lim, dt_s=DT)
    assert drive(c, [0.0, 5.0, 1.0]) == [0.5, 0.5, 0.5]


def test_cdbs_soft_starts_at_its_ramp_then_holds_its_amplitude():
    c = make_controller(
        "cdbs", {"amplitude_ma": 0.35, "ramp_up_ma_per_s": 5.0}, limits=LIM, dt_s=DT
    )
    # 5 mA/s * 20 ms = 0.1 mA per period: 0.1, 0.2, 0.3, then 0.35 for ever, whatever beta does.
    assert drive(c, [1.0, 0.1, 9.0, 1.0, 0.0]) == pytest.approx([0.1, 0.2, 0.3, 0.35, 0.35])


def test_cdbs_ramp_defaults_to_the_stimulators_limit_and_never_exceeds_it():
    c = make_controller(
        "cdbs", {"amplitude_ma": 2.5, "ramp_up_ma_per_s": 50.0}, limits=LIM, dt_s=DT
    )
    assert c.params()["ramp_up_ma_per_s"] == [5.0]
    assert drive(c, [1.0] * 3) == pytest.approx([0.1, 0.2, 0.3])


def test_single_threshold_ramps_on_above_and_off_below_the_threshold():
    # on_ma 1.0 over ramp_s 0.5 s: 2 mA/s, 0.04 mA per period, up and down alike.
    c = make_controller(
        "single_threshold", {"threshold": 1.0, "on_ma": 1.0, "ramp_s": 0.5}, limits=LIM, dt_s=DT
    )
    levels = [0.9, 1.2, 1.2, 1.0, 1.3, 0.5, 0.5, 0.5]
    expected = [
        0.0,  # 0.9 <= 1.0: off
        0.04,  # 1.2 > 1.0: up by 0.04
        0.08,
        0.04,  # 1.0 is not above: down by 0.04
        0.08,
        0.04,
        0.0,
        0.0,  # floor at the window minimum
    ]
    assert drive(c, levels) == pytest.approx(expected, abs=1e-12)


def test_single_threshold_littles_250_ms_ramp_is_capped_at_the_limit():
    c = make_controller("single_threshold", {"on_ma": 2.5, "ramp_s": 0.25}, limits=LIM, dt_s=DT)
    p = c.params()  # 2.5 / 0.25 = 10 mA/s asked; limits allow +5 / -10
    assert p["ramp_up_ma_per_s"] == [5.0] and p["ramp_down_ma_per_s"] == [10.0]


def test_dual_threshold_counts_onset_and_termination_holds_between_and_blanks():
    params = {
        "lower": 0.8,
        "upper": 1.2,
        "amplitude_min_ma": 0.0,
        "amplitude_max_ma": 2.0,
        "ramp_up_ma_per_s": 5.0,  # 0.1 mA per period
        "ramp_down_ma_per_s": 2.5,  # 0.05 mA per period
        "onset": 2,
        "termination": 3,
        "blanking_s": 0.04,  # 2 periods
    }
    c = make_controller("dual_threshold", params, limits=LIM, dt_s=DT)
    levels = [1.5, 1.5, 0.1, 0.1, 1.0, 1.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.0]
    expected = [
        0.0,  # above, count 1 < onset 2: hold at 0
        0.1,  # above, count 2: UP (blanking 2 periods starts), +0.1
        0.2,  # blanked: 0.1 ignored, still UP
        0.3,  # blanked
        0.3,  # sensing again, 1.0 between the thresholds: HOLD
        0.3,  # above, count 1: hold
        0.3,  # below, count 1
        0.3,  # below, count 2
        0.25,  # below, count 3 = termination: DOWN (blanking starts), -0.05
        0.2,  # blanked
        0.15,  # blanked
        0.15,  # 1.0 between: HOLD
    ]
    assert drive(c, levels) == pytest.approx(expected, abs=1e-12)


def test_dual_threshold_ramps_only_to_its_amplitude_limits():
    params = {"lower": 0.8, "upper": 1.0, "amplitude_min_ma": 0.5, "amplitude_max_ma": 0.7}
    params |= {"ramp_up_ma_per_s": 5.0, "ramp_down_ma_per_s": 5.0, "onset": 1}
    params |= {"termination": 1, "blanking_s": 0.0}
    c = make_controller("dual_threshold", params, limits=LIM, dt_s=DT)
    out = drive(c, [2.0] * 9 + [0.1] * 4)
    assert out[:9] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.7, 0.7])
    assert out[9:] == pytest.approx([0.6, 0.5, 0.5, 0.5])


def test_pi_follows_fleming_et_al_by_hand():
    # Kp = 0.23, Ti = 0.2 s, T = 0.02 s: Ki T = Kp T / Ti = 0.023. SP = 0.5.
    c = make_controller("pi", {"setpoint": 0.5}, limits=LIM, dt_s=DT)
    u = drive(c, [1.0, 1.0, 0.5, 0.25])
    # k=1: e = (1 - .5)/.5 = 1; I = 0.023; v = 0.23 + 0.023 = 0.253 (ramp allows 0.1): u = 0.1
    #      limited by the ramp while e pushes up: clamping keeps I = 0
    # k=2: e = 1; I = 0 + 0.023; v = 0.253; ramp allows 0.2: u = 0.2; again limited: I = 0
    # k=3: e = 0; I = 0; v = 0: down by at most 0.2 (10 mA/s): u = 0.0, not winding (e = 0)
    # k=4: e = -0.5; I = -0.0115; v = -0.115 - 0.0115 = -0.1265 -> clip 0: u = 0, e < 0 and
    #      limited from below: I stays 0
    assert u == pytest.approx([0.1, 0.2, 0.0, 0.0], abs=1e-12)
    assert c.integral[0] == pytest.approx(0.0)


def test_pi_integrates_when_unlimited():
    c = make_controller(
        "pi",
        {"setpoint": 0.5, "ramp_up_ma_per_s": 1000.0, "ramp_down_ma_per_s": 1000.0},
        limits=StimulationLimits(ramp_up_ma_per_s=1000.0, ramp_down_ma_per_s=1000.0),
        dt_s=DT,
    )
    u = drive(c, [1.0, 1.0, 0.75])
    # k=1: e = 1: I = 0.023, u = 0.23 + 0.023 = 0.253
    # k=2: e = 1: I = 0.046, u = 0.276
    # k=3: e = 0.5: I = 0.0575, u = 0.115 + 0.0575 = 0.1725
    assert u == pytest.approx([0.253, 0.276, 0.1725], abs=1e-12)


def test_pi_clamping_stops_windup_at_the_output_limit():
    lim = StimulationLimits(ramp_up_ma_per_s=1000.0, ramp_down_ma_per_s=1000.0)
    fast = {"ramp_up_ma_per_s": 1000.0, "ramp_down_ma_per_s": 1000.0, "output_max_ma": 0.3}
    c = make_controller("pi", {"setpoint": 0.5, **fast}, limits=lim, dt_s=DT)
    u = drive(c, [1.0] * 5)
    # I: 0.023, 0.046 (v = 0.276), then v = 0.299, then 0.23 + 0.092 = 0.322 > 0.3: clamp, no
    # integration (I stays 0.069); next step the same.
    assert u == pytest.approx([0.253, 0.276, 0.299, 0.3, 0.3], abs=1e-12)
    assert c.integral[0] == pytest.approx(0.069)
    # Error reverses: output leaves the limit at once (no wound-up integral to unwind).
    assert c.act(obs([0.25], [0.3]))[0, 0] == pytest.approx(max(0.0, -0.115 + 0.069 - 0.0115))


def test_pi_back_calculation_pulls_the_integral_back_by_the_saturation():
    lim = StimulationLimits(ramp_up_ma_per_s=1000.0, ramp_down_ma_per_s=1000.0)
    p = {"setpoint": 0.5, "anti_windup": "back_calculation", "tt_s": 0.1, "output_max_ma": 0.25}
    p |= {"ramp_up_ma_per_s": 1000.0, "ramp_down_ma_per_s": 1000.0}
    c = make_controller("pi", p, limits=lim, dt_s=DT)
    u = drive(c, [1.0, 1.0])
    # k=1: I' = 0.023, v = 0.253 > 0.25: u = 0.25, I = 0.023 + (0.02/0.1)(0.25 - 0.253) = 0.0224
    # k=2: I' = 0.0454, v = 0.2754: u = 0.25, I = 0.0454 + 0.2 (0.25 - 0.2754) = 0.04032
    assert u == pytest.approx([0.25, 0.25])
    assert c.integral[0] == pytest.approx(0.04032, abs=1e-12)


def test_a_baseline_continues_from_what_was_applied_when_the_shield_changed_it():
    c = make_controller("cdbs", {"amplitude_ma": 2.0}, limits=LIM, dt_s=DT)
    c.reset(1)
    assert c.act(obs([1.0], [0.0]))[0, 0] == pytest.approx(0.1)
    # The shield held it at 0.05 instead: the next step starts from 0.05 (float32 obs).
    assert c.act(obs([1.0], [0.05]))[0, 0] == pytest.approx(0.15, abs=1e-6)
    # Float32 rounding of its own command (< 1e-3 mA) is not a change: exact 0.25 follows.
    assert c.act(obs([1.0], [0.15 + RESYNC_TOLERANCE_MA / 10]))[0, 0] == pytest.approx(0.25)


def test_baselines_treat_each_patient_in_the_batch_separately():
    c = make_controller(
        "single_threshold", {"threshold": 1.0, "on_ma": 1.0, "ramp_s": 0.5}, limits=LIM, dt_s=DT
    )
    c.reset(2)
    a = c.act(obs([2.0, 0.5], [0.0, 0.0]))
    assert a[:, 0] == pytest.approx([0.04, 0.0])


def test_bad_baseline_parameters_are_rejected_with_the_field():
    with pytest.raises(ValidationError, match="upper"):
        make_controller("dual_threshold", {"lower": 1.5, "upper": 1.0}, limits=LIM, dt_s=DT)
    with pytest.raises(ValidationError, match="kp"):
        make_controller("pi", {"kp": -1.0}, limits=LIM, dt_s=DT)
    with pytest.raises(ValueError, match="unknown baseline"):
        make_controller("bang_bang", None, limits=LIM, dt_s=DT)
