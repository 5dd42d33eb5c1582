"""StimulationLimits: validated, immutable hard limits with their derived charge values."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety import LimitsError, StimulationLimits


def test_derived_charge_values_match_the_formulas_at_the_top_of_the_window():
    lim = StimulationLimits(amplitude_ma=(0.0, 3.0), pulse_width_us=60, contact_area_cm2=0.06)
    q = 3.0 * 60e-3  # mA * ms = uC
    assert lim.charge_per_phase_uc() == pytest.approx([q])
    assert lim.charge_density_uc_cm2() == pytest.approx([q / 0.06])
    assert lim.shannon_k() == pytest.approx([math.log10(q / 0.06) + math.log10(q)])
    assert lim.charge_per_phase_uc(1.5) == pytest.approx([q / 2])


def test_charge_bound_is_the_tighter_of_density_and_shannon():
    lim = StimulationLimits(amplitude_ma=(0, 1), pulse_width_us=200, contact_area_cm2=0.06)
    pw_ms = 0.2
    i_d = 30 * 0.06 / pw_ms
    i_k = math.sqrt(10**1.75 * 0.06) / pw_ms
    assert lim.charge_bound_ma[0] == pytest.approx(min(i_d, i_k))


def test_teed_is_i_squared_r_f_pw():
    lim = StimulationLimits(frequency_hz=130, pulse_width_us=60, impedance_ohm=1000)
    expected = (2.5e-3) ** 2 * 1000 * 130 * 60e-6 * 1e6  # uJ/s
    assert lim.teed_uj_per_s([[2.5]]) == pytest.approx([expected])


def test_per_channel_values_broadcast_from_scalars():
    lim = StimulationLimits(n_channels=4, amplitude_ma=(0.5, 2.0), ramp_up_ma_per_s=[1, 2, 3, 4])
    assert lim.lower_ma.tolist() == [0.5] * 4
    assert lim.ramp_up.tolist() == [1, 2, 3, 4]
    assert lim.total_ma == pytest.approx(8.0)


def test_limits_are_immutable():
    lim = StimulationLimits()
    with pytest.raises(AttributeError):
        lim.n_channels = 2  # type: ignore[misc]
    with pytest.raises(ValueError):
        lim.upper_ma[0] = 10.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"amplitude_ma": (0.0, float("nan"))}, "amplitude_ma"),
        ({"amplitude_ma": (0.0, float("inf"))}, "amplitude_ma"),
        ({"amplitude_ma": (2.0, 1.0)}, "amplitude_ma"),
        ({"amplitude_ma": (-1.0, 1.0)}, "amplitude_ma.min"),
        ({"pulse_width_us": -60}, "pulse_width_us"),
        ({"pulse_width_us": float("nan")}, "pulse_width_us"),
        ({"contact_area_cm2": 0.0}, "contact_area_cm2"),
        ({"contact_area_cm2": -0.06}, "contact_area_cm2"),
        ({"frequency_hz": float("inf")}, "frequency_hz"),
        ({"frequency_hz": 10000.0}, "frequency_hz"),
        ({"ramp_up_ma_per_s": 0.0}, "ramp_up_ma_per_s"),
        ({"ramp_down_ma_per_s": float("inf")}, "ramp_down_ma_per_s"),
        ({"shannon_k_limit": 1.85}, "shannon_k_limit"),
        ({"shannon_k_limit": 2.5}, "shannon_k_limit"),
        ({"shannon_k_limit": float("nan")}, "shannon_k_limit"),
        ({"charge_density_limit_uc_cm2": 45.0}, "charge_density_limit_uc_cm2"),
        ({"n_channels": 0}, "n_channels"),
        ({"total_current_ma": -1.0, "amplitude_ma": (0.5, 1.0)}, "total_current_ma"),
        ({"safe_default_ma": 5.0}, "safe_default_ma"),
    ],
)
def test_invalid_limits_are_rejected_naming_the_field_and_the_allowed_range(kwargs, field):
    with pytest.raises(LimitsError) as err:
        StimulationLimits(**kwargs)
    assert err.value.field == field
    assert "allowed" in str(err.value) and field in str(err.value)


def test_a_window_whose_top_breaks_charge_density_is_rejected():
    # 8 mA at 450 us on 0.06 cm^2: D = 3.6 / 0.06 = 60 uC/cm^2 > 30.
    with pytest.raises(LimitsError) as err:
        StimulationLimits(amplitude_ma=(0, 8), pulse_width_us=450, contact_area_cm2=0.06)
    assert err.value.field == "amplitude_ma.max"
    assert "charge density" in str(err.value)


def test_a_window_whose_top_breaks_shannon_is_rejected():
    # Large contact, large charge: density fine (< 30) but k = log10(D Q) > 1.75.
    with pytest.raises(LimitsError) as err:
        StimulationLimits(amplitude_ma=(0, 20), pulse_width_us=450, contact_area_cm2=0.5)
    assert "Shannon" in str(err.value)


def test_per_channel_errors_name_the_channel():
    with pytest.raises(LimitsError) as err:
        StimulationLimits(n_channels=3, amplitude_ma=[(0, 1), (0, 1), (2, 1)])
    assert err.value.field == "amplitude_ma[2]"


def test_as_dict_round_trips():
    lim = StimulationLimits(n_channels=2, amplitude_ma=(0, 2), total_current_ma=3.0)
    again = StimulationLimits(**lim.as_dict())
    assert np.array_equal(again.upper_ma, lim.upper_ma) and again.total_ma == lim.total_ma


ANY_NUMBER = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**6), 10**6),
    st.sampled_from([0, -1, 1e300, -1e300]),
)
ANY_VALUE = st.one_of(ANY_NUMBER, st.none(), st.text(max_size=3), st.lists(ANY_NUMBER, max_size=3))


@settings(max_examples=300, deadline=None)
@given(
    data=st.fixed_dictionaries(
        {},
        optional={
            "n_channels": st.one_of(st.integers(-2, 5), ANY_VALUE),
            "amplitude_ma": st.one_of(st.tuples(ANY_NUMBER, ANY_NUMBER), ANY_VALUE),
            "total_current_ma": ANY_VALUE,
            "pulse_width_us": ANY_VALUE,
            "frequency_hz": ANY_VALUE,
            "contact_area_cm2": ANY_VALUE,
            "charge_density_limit_uc_cm2": ANY_VALUE,
            "shannon_k_limit": ANY_VALUE,
            "ramp_up_ma_per_s": ANY_VALUE,
            "ramp_down_ma_per_s": ANY_VALUE,
            "safe_default_ma": ANY_VALUE,
            "impedance_ohm": ANY_VALUE,
        },
    )
)
def test_any_user_input_either_builds_valid_limits_or_raises_limits_error(data):
    try:
        lim = StimulationLimits(**data)
    except LimitsError as e:
        assert e.field and e.allowed and "\n" not in str(e)
        return
    # What was accepted is physically safe and self-consistent.
    assert np.all(np.isfinite(lim.upper_ma)) and np.all(lim.lower_ma >= 0)
    assert np.all(lim.lower_ma <= lim.upper_ma)
    assert np.all(lim.charge_density_uc_cm2() <= lim.charge_density_limit_uc_cm2 + 1e-9)
    top = lim.upper_ma > 0
    assert np.all(lim.shannon_k()[top] <= lim.shannon_k_limit + 1e-9)
    assert lim.shannon_k_limit < 1.85 and np.isfinite(lim.total_ma)


def test_the_limits_keep_their_own_copy_of_what_the_caller_gave():
    window = [[0.0, 1.0], [0.0, 2.0]]
    defaults = np.array([0.5, 0.5])
    lim = StimulationLimits(n_channels=2, amplitude_ma=window, safe_default_ma=defaults)
    window[0][1] = 9.0  # the caller reuses their list and array afterwards
    defaults[0] = 0.9
    assert lim.as_dict()["amplitude_ma"] == [[0.0, 1.0], [0.0, 2.0]]
    assert lim.as_dict()["safe_default_ma"] == [0.5, 0.5]
    assert np.array_equal(lim.upper_ma, [1.0, 2.0])
    assert StimulationLimits(**lim.as_dict()) == lim


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"total_current_ma": True}, "total_current_ma"),
        ({"amplitude_ma": (0.0, True)}, "amplitude_ma"),
        ({"pulse_width_us": 60 + 0j}, "pulse_width_us"),
        ({"ramp_up_ma_per_s": [True]}, "ramp_up_ma_per_s"),
        ({"impedance_ohm": True}, "impedance_ohm"),
    ],
)
def test_booleans_and_complex_numbers_are_not_numbers_here(kwargs, field):
    with pytest.raises(LimitsError) as err:
        StimulationLimits(**kwargs)
    assert err.value.field == field


def test_numpy_scalars_are_numbers():
    lim = StimulationLimits(
        total_current_ma=np.float32(2.5),
        shannon_k_limit=np.float64(1.7),
        charge_density_limit_uc_cm2=np.float32(25.0),
        impedance_ohm=np.int64(900),
        n_channels=np.int64(1),
    )
    assert lim.total_ma == pytest.approx(2.5) and lim.n_channels == 1
    assert isinstance(lim.n_channels, int)


def test_a_window_exactly_at_the_charge_density_limit_is_allowed():
    # The top at the bound, 30 uC/cm^2 x 0.0613 cm^2 / 210 us: Q/A rounds to 30.000000000000004.
    top = 30.0 * 0.0613 / 0.21
    lim = StimulationLimits(amplitude_ma=(0, top), pulse_width_us=210, contact_area_cm2=0.0613)
    assert lim.upper_ma[0] == pytest.approx(top)


def test_a_refused_window_names_the_pulse_width_and_the_contact_area_that_set_the_bound():
    with pytest.raises(LimitsError) as err:
        StimulationLimits(amplitude_ma=(0, 20.5), pulse_width_us=90, contact_area_cm2=0.06)
    assert "pulse_width_us = 90" in str(err.value) and "contact_area_cm2 = 0.06" in str(err.value)
