"""Domain randomisation of the training cohort (``[patients.randomise]``): the draws stay in
their ranges and are reproducible by seed, the training patients really change (parameters,
sensor noise, calibration and programming), and the held-out cohort never does."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import patient_models
from neuromod.randomise import draw_randomisation, randomise_training_kwargs
from neuromod.runner import env_kwargs, make_env
from neuromod.scenario import ScenarioError, loads_scenario
from patient_models.noise import NoiseBank

PAVLIDES = """name = "r"
seed = 4
[patients]
model = "pavlides"
train = 3
held_out = 2
[sensor]
snr_db = 10.0
[estimator]
calibration_s = 4.0
"""
RANDOMISE = """[patients.randomise]
scale = { C = [0.6, 1.4], time_scale = [0.75, 1.4] }
snr_db = [-12.0, 3.0]
"""


def with_randomise(text: str, section: str = RANDOMISE) -> str:
    return text.replace("[sensor]", section + "[sensor]", 1)


def problems(text: str) -> list[str]:
    with pytest.raises(ScenarioError) as e:
        loads_scenario(text)
    return [str(p) for p in e.value.problems]


# ---- the draws ------------------------------------------------------------------------------
positive = st.floats(1e-3, 1e3, allow_nan=False, allow_infinity=False)
offsets = st.floats(-60.0, 60.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    a=positive,
    b=positive,
    c=offsets,
    d=offsets,
    seed=st.integers(0, 2**31 - 1),
    first=st.integers(0, 10_000),
    n=st.integers(1, 12),
)
def test_every_draw_lies_within_its_range(a, b, c, d, seed, first, n):
    (lo, hi), (slo, shi) = sorted((a, b)), sorted((c, d))
    cfg = {"scale": {"C": [lo, hi], "time_scale": [lo, lo]}, "snr_db": [slo, shi]}
    draws = draw_randomisation(cfg, seed, range(first, first + n))
    m = draws["scale"]["C"]
    assert m.shape == (n,) and np.all((lo <= m) & (m <= hi))
    assert np.all(draws["scale"]["time_scale"] == lo)  # a zero-width range is its value
    off = draws["snr_offset_db"]
    assert off.shape == (n,) and np.all((slo <= off) & (off <= shi))


def test_the_multipliers_are_log_uniform_and_the_offsets_uniform():
    cfg = {"scale": {"C": [0.5, 2.0]}, "snr_db": [-10.0, 10.0]}
    d = draw_randomisation(cfg, 0, range(4000))
    logm = np.log(d["scale"]["C"])
    # log-uniform on [0.5, 2]: log m uniform on [-ln 2, ln 2], halving as likely as doubling
    assert abs(np.mean(logm)) < 0.03
    assert np.mean(d["scale"]["C"] < 1.0) == pytest.approx(0.5, abs=0.03)
    assert np.std(logm) == pytest.approx(2 * math.log(2) / math.sqrt(12), rel=0.05)
    assert np.mean(d["snr_offset_db"]) == pytest.approx(0.0, abs=0.4)
    assert np.std(d["snr_offset_db"]) == pytest.approx(20 / math.sqrt(12), rel=0.05)


def test_the_same_seed_gives_the_same_draws_and_another_seed_others():
    cfg = {"scale": {"C": [0.6, 1.4], "time_scale": [0.75, 1.4]}, "snr_db": [-12.0, 3.0]}
    a = draw_randomisation(cfg, 7, range(8))
    b = draw_randomisation(cfg, 7, range(8))
    c = draw_randomisation(cfg, 8, range(8))
    for name in ("C", "time_scale"):
        np.testing.assert_array_equal(a["scale"][name], b["scale"][name])
        assert not np.any(a["scale"][name] == c["scale"][name])
    np.testing.assert_array_equal(a["snr_offset_db"], b["snr_offset_db"])
    assert not np.any(a["snr_offset_db"] == c["snr_offset_db"])
    # the parameters draw from streams of their own: C and time_scale are not the same draw
    u = np.log(a["scale"]["C"] / 0.6) / np.log(1.4 / 0.6)
    v = np.log(a["scale"]["time_scale"] / 0.75) / np.log(1.4 / 0.75)
    assert not np.allclose(u, v)


def test_a_patient_draws_the_same_alone_in_a_batch_and_beside_other_parameters():
    both = {"scale": {"C": [0.6, 1.4], "time_scale": [0.75, 1.4]}, "snr_db": [-12.0, 3.0]}
    only_c = {"scale": {"C": [0.6, 1.4]}}
    batch = draw_randomisation(both, 3, range(6))
    alone = draw_randomisation(only_c, 3, [4])
    assert alone["scale"]["C"][0] == batch["scale"]["C"][4]
    assert alone["snr_offset_db"] is None
    assert set(alone["scale"]) == {"C"}


# ---- the scenario section -------------------------------------------------------------------
def test_the_section_validates_and_round_trips_through_the_resolved_toml():
    s = loads_scenario(with_randomise(PAVLIDES))
    assert s.patients.randomise.scale == {"C": [0.6, 1.4], "time_scale": [0.75, 1.4]}
    assert s.patients.randomise.snr_db == [-12.0, 3.0]
    r = s.resolved()
    again = loads_scenario(r.to_toml())
    assert again.resolved() == r
    assert loads_scenario(PAVLIDES).patients.randomise is None  # default: off


@pytest.mark.parametrize(
    "section,field",
    [
        ("scale = { C = [1.4, 0.6] }", "patients.randomise.scale.C"),
        ("scale = { C = [0.0, 1.4] }", "patients.randomise.scale.C"),
        ("scale = { C = [-1.0, 1.4] }", "patients.randomise.scale.C"),
        ("scale = { C = [0.5] }", "patients.randomise.scale.C"),
        ("scale = { C = [0.5, 1.0, 2.0] }", "patients.randomise.scale.C"),
        ("scale = { C = [0.5, inf] }", "patients.randomise.scale.C"),
        ("scale = { C = [nan, 1.0] }", "patients.randomise.scale.C"),
        ("snr_db = [3.0, -12.0]", "patients.randomise.snr_db"),
        ("snr_db = [-inf, 0.0]", "patients.randomise.snr_db"),
        ("snr_db = [-100.0, 0.0]", "patients.randomise.snr_db"),
        ("snr = [-1.0, 1.0]", "patients.randomise.snr"),
        ("scale = { nope = [0.5, 2.0] }", "scale.nope"),
        ("", "patients.randomise"),
    ],
)
def test_a_bad_range_is_one_line_naming_the_field_and_what_is_allowed(section, field):
    lines = problems(with_randomise(PAVLIDES, "[patients.randomise]\n" + section + "\n"))
    assert len(lines) == 1, lines
    assert field in lines[0] and "allowed" in lines[0], lines[0]


def test_an_unknown_parameter_lists_the_models_parameters():
    (line,) = problems(with_randomise(PAVLIDES, "[patients.randomise]\nscale = { cc = [1, 2] }\n"))
    assert line.startswith("patients.randomise: unknown parameter")
    assert "scale.cc" in line and "time_scale" in line and "'pavlides'" in line


def test_walkers_take_no_randomisation():
    text = 'name = "w"\n[patients]\nmodel = "walker2d"\n[patients.randomise]\nsnr_db = [-1, 1]\n'
    (line,) = problems(text)
    assert line.startswith("patients.randomise: does not apply to walker tasks")


def test_a_bad_range_exits_2_from_the_command_line_with_one_line(tmp_path):
    from typer.testing import CliRunner

    from neuromod.cli import app

    path = tmp_path / "bad.toml"
    path.write_text(with_randomise(PAVLIDES, "[patients.randomise]\nscale = { C = [2, 1] }\n"))
    out = CliRunner().invoke(app, ["validate", str(path)])
    assert out.exit_code == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "patients.randomise.scale.C" in lines[0], lines


# ---- the environments -----------------------------------------------------------------------
def test_the_held_out_cohort_is_never_randomised():
    plain = loads_scenario(PAVLIDES)
    rand = loads_scenario(with_randomise(PAVLIDES))
    assert env_kwargs(rand, "eval") == env_kwargs(plain, "eval")
    train = env_kwargs(rand, "train")
    assert train != env_kwargs(plain, "train")
    assert len(train["model_overrides"]["param_scale"]["C"]) == 3  # one per training patient
    assert len(train["sensor"]["snr_offset_db"]) == 3


def test_the_training_kwargs_compose_with_patients_scale():
    text = with_randomise(PAVLIDES).replace(
        "held_out = 2\n", "held_out = 2\nscale = { C = 1.3, Str = 0.9 }\n"
    )
    s = loads_scenario(text)
    kw = env_kwargs(s, "train")
    d = draw_randomisation(s.patients.randomise, s.seed, range(3))
    ps = kw["model_overrides"]["param_scale"]
    np.testing.assert_allclose(ps["C"], 1.3 * d["scale"]["C"], rtol=0, atol=0)
    np.testing.assert_allclose(ps["time_scale"], d["scale"]["time_scale"], rtol=0, atol=0)
    assert ps["Str"] == 0.9
    assert env_kwargs(s, "eval")["model_overrides"]["param_scale"] == {"C": 1.3, "Str": 0.9}
    # no randomise section: the kwargs are untouched
    plain = loads_scenario(PAVLIDES)
    kw = env_kwargs(plain, "train")
    assert randomise_training_kwargs(dict(kw), plain) == kw


def test_a_training_patients_parameter_is_its_own_value_times_its_multiplier():
    s = loads_scenario(
        with_randomise(PAVLIDES, "[patients.randomise]\nscale = { C = [0.6, 1.4] }\n")
    )
    kw = env_kwargs(s, "train")
    d = draw_randomisation(s.patients.randomise, s.seed, range(3))
    common = dict(n_patients=3, seed=s.seed, variability=True)
    plain = patient_models.make("pavlides", **common)
    rand = patient_models.make("pavlides", **common, **kw["model_overrides"])
    np.testing.assert_array_equal(rand.params["C"], plain.params["C"] * d["scale"]["C"])
    for name in plain.params:  # randomisation draws nothing from the patient's own streams
        if name != "C":
            np.testing.assert_array_equal(rand.params[name], plain.params[name])
    # the model calibrated on the randomised patient: its off level moved with its drive
    assert not np.allclose(rand._bp_off, plain._bp_off)


def test_time_scale_randomisation_moves_each_patients_calibrated_beta_peak():
    cfg = {"scale": {"time_scale": [0.75, 0.75]}}
    d = draw_randomisation(cfg, 0, range(2))
    plain = patient_models.make("pavlides", n_patients=2, seed=0, variability=True)
    fast = patient_models.make(
        "pavlides", n_patients=2, seed=0, variability=True, param_scale=d["scale"]
    )
    assert np.all(fast.peak_hz > plain.peak_hz + 2.0)  # every period 25 % shorter


def test_the_sensor_noise_follows_each_patients_snr_offset():
    n, spp = 3, 20_000
    off = (-10.0, 0.0, 6.0)
    sensor = patient_models.Sensor(snr_db=10.0, snr_offset_db=off)
    noise = NoiseBank([np.random.default_rng([0, k]) for k in range(n)], block=1)
    y, _, _ = sensor.measure(np.zeros((n, spp)), np.zeros((n, 1)), np.ones(n), noise, 500.0, 1.0)
    expected = 10.0 ** (-(10.0 + np.asarray(off)) / 20.0)
    np.testing.assert_allclose(y.std(axis=1), expected, rtol=0.03)
    np.testing.assert_array_equal(sensor.patient_snr_db(n), 10.0 + np.asarray(off))
    # without offsets the sensor is the one it always was, bit for bit
    noise_a = NoiseBank([np.random.default_rng([0, k]) for k in range(n)], block=1)
    noise_b = NoiseBank([np.random.default_rng([0, k]) for k in range(n)], block=1)
    a, _, _ = patient_models.Sensor(snr_db=10.0).measure(
        np.ones((n, 50)), np.zeros((n, 1)), np.ones(n), noise_a, 500.0, 1.0
    )
    b, _, _ = patient_models.Sensor(snr_db=10.0, snr_offset_db=(0.0,) * n).measure(
        np.ones((n, 50)), np.zeros((n, 1)), np.ones(n), noise_b, 500.0, 1.0
    )
    np.testing.assert_array_equal(a, b)


def test_per_patient_factors_and_offsets_must_match_the_batch():
    with pytest.raises(ValueError, match=r"param_scale\.gain_per_ma must be one number or one"):
        patient_models.make("linear", n_patients=2, param_scale={"mu": 1.0, "gain_per_ma": [1.0]})
    with pytest.raises(ValueError, match=r"param_scale\.mu must be one number or one per patient"):
        patient_models.make("linear", n_patients=2, param_scale={"mu": [1.0, 1.0, 1.0]})
    with pytest.raises(ValueError, match=r"param_scale\.mu must be positive and finite"):
        patient_models.make("linear", n_patients=2, param_scale={"mu": [1.0, -1.0]})
    m = patient_models.make("linear", n_patients=2, param_scale={"mu": [2.0, 0.5]})
    base = patient_models.make("linear", n_patients=2)
    np.testing.assert_array_equal(m.params["mu"], base.params["mu"] * [2.0, 0.5])
    with pytest.raises(ValueError, match="snr_offset_db has 2 values"):
        patient_models.Sensor(snr_offset_db=(1.0, 2.0)).patient_snr_db(3)
    with pytest.raises(ValueError, match="snr_offset_db must be finite"):
        patient_models.Sensor(snr_offset_db=(1.0, math.nan))


LINEAR_PROGRAMMED = """name = "p"
seed = 2
[patients]
model = "linear"
train = 3
held_out = 2
[estimator]
calibration_s = 12.0
[programming]
mode = "per_patient"
hold_s = 2.0
record_s = 2.0
settle_s = 0.5
report_delay_s = 0.5
miss_probability = 0.0
"""


def test_the_device_is_calibrated_and_programmed_on_each_randomised_training_patient():
    plain = make_env(loads_scenario(LINEAR_PROGRAMMED), "train").unwrapped.loop
    section = (
        "[patients.randomise]\nscale = { side_effect_threshold_ma = [0.5, 0.5], "
        "stationary_sd = [2.0, 2.0] }\nsnr_db = [-20.0, -20.0]\n"
    )
    text = LINEAR_PROGRAMMED.replace("[estimator]", section + "[estimator]")
    rand = make_env(loads_scenario(text), "train").unwrapped.loop
    thr = plain.patients.side_effect_threshold_ma
    np.testing.assert_array_equal(rand.patients.side_effect_threshold_ma, 0.5 * thr)
    np.testing.assert_array_equal(rand.patients.sensor.patient_snr_db(3), np.full(3, 0.0))
    # programmed on the randomised patient: its upper limit under the halved threshold,
    # where the unrandomised patient's lies above it
    assert np.all(rand.program.upper_ma[:, 0] < 0.5 * thr)
    assert np.all(plain.program.upper_ma[:, 0] > 0.5 * thr)
    # calibrated on the randomised patient: the untreated level spreads wider
    assert np.all(rand.level_off_var > plain.level_off_var)
