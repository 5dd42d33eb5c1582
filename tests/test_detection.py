"""The device-style seizure detector: features, calibration, the consecutive rule, scoring."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from neuromod.detection import (
    FEATURES,
    DetectorConfig,
    SeizureDetector,
    detection_quality,
    quality_summary,
)

FS = 500.0
DT = 0.02
SPP = 10  # samples per period


def _noise(n: int, periods: int, seed: int = 0, sd: float = 1.0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, sd, (n, periods * SPP))


def _stream(det: SeizureDetector, x: np.ndarray) -> dict[str, np.ndarray]:
    """Step ``x`` (n, samples) period by period; stack the outputs along a trailing axis."""
    steps = [det.step(x[:, i * SPP : (i + 1) * SPP]) for i in range(x.shape[1] // SPP)]
    return {
        k: np.stack([getattr(s, k) for s in steps], axis=-1)
        for k in ("features", "above", "positive", "detected", "onset", "valid")
    }


def _detector(n: int = 1, **kw) -> SeizureDetector:
    return SeizureDetector(DetectorConfig(**kw), n, FS, DT)


# ---- features ------------------------------------------------------------------------------
def test_line_length_and_area_of_a_ramp_and_a_sampled_sine_are_exact():
    # Ramp of slope c (units/s): every difference is c / fs, so LL = c exactly; area is the
    # mean of |x| over the window's samples.
    c = 3.0
    det = _detector(window_s=0.1, features=("line_length", "area"))  # 50 samples, 5 periods
    det.thresholds = {"line_length": np.array([np.inf]), "area": np.array([np.inf])}
    x = (c * np.arange(20 * SPP) / FS)[None]
    out = _stream(det, x)
    f = out["features"][0]  # (F, periods)
    assert np.all(np.isnan(f[:, :4])) and not np.any(out["valid"][0, :4])
    np.testing.assert_allclose(f[0, 4:], c, rtol=1e-12)
    for p in range(4, 20):  # window = samples (p + 1) * 10 - 50 .. (p + 1) * 10 - 1
        i = np.arange((p + 1) * SPP - 50, (p + 1) * SPP)
        np.testing.assert_allclose(f[1, p], c * i.mean() / FS, rtol=1e-12)
    # A sine of amplitude a at fs / 4, sampled at its peaks and zeros (0, a, 0, -a, ...): each
    # |difference| is a, so LL = a fs = 4 a f (the continuous value); area = a / 2.
    a = 2.5
    det.reset()
    s = (a * np.sin(2 * np.pi * (FS / 4) * np.arange(20 * SPP) / FS))[None]
    f = _stream(det, s)["features"][0]
    np.testing.assert_allclose(f[0, 4:], a * FS, rtol=1e-9)
    np.testing.assert_allclose(f[1, 4:], a / 2, atol=1e-9)


def test_band_power_of_a_sine_inside_the_band_dwarfs_one_outside():
    t = np.arange(100 * SPP) / FS
    det = _detector(n=3, features=("band_power",), band_hz=(8.0, 20.0))
    det.thresholds = {"band_power": np.full(3, np.inf)}
    x = np.stack([np.sin(2 * np.pi * f * t) for f in (12.0, 2.0, 60.0)])
    bp = _stream(det, x)["features"][:, 0, -1]  # last window, after the filter settled
    assert 0.4 < bp[0] < 0.55  # ~ the sine's mean square, 0.5
    assert bp[0] > 50 * bp[1] and bp[0] > 50 * bp[2]


def test_streaming_equals_features_computed_on_the_concatenated_signal():
    x = _noise(2, 60, seed=3) + np.array([[0.5], [-2.0]])  # with DC: the filter start matters
    x[1, 170:190] = np.nan  # a dropout (two periods) for patient 1
    det = _detector(n=2, window_s=0.1)
    det.calibrate(_noise(2, 100, seed=9))
    f = _stream(det, x)["features"]  # (n, F, periods)
    m = 50
    held = x.copy()  # the filter's input: NaN samples held at the last valid sample
    for k in range(1, held.shape[1]):
        held[:, k] = np.where(np.isnan(held[:, k]), held[:, k - 1], held[:, k])
    zi = signal.sosfilt_zi(det.sos)[:, None, :] * held[None, :, :1]
    y, _ = signal.sosfilt(det.sos, held, axis=1, zi=zi)
    for p in range(60):
        e = (p + 1) * SPP
        if e < m:
            assert np.all(np.isnan(f[:, :, p]))
            continue
        w, yw = x[:, e - m : e], y[:, e - m : e]
        want = np.stack(
            [
                np.sum(np.abs(np.diff(w, axis=1)), axis=1) * FS / (m - 1),
                np.mean(np.abs(w), axis=1),
                np.mean(yw**2, axis=1),
            ],
            axis=1,
        )
        want[np.any(np.isnan(w), axis=1)] = np.nan
        np.testing.assert_allclose(f[:, :, p], want, rtol=1e-10, atol=1e-12)
    assert np.isnan(f[1, 0, 17]) and not np.isnan(f[0, 0, 17])
    # and the batch helper agrees with the stream
    det.reset()
    np.testing.assert_allclose(det.window_features(x).transpose(0, 2, 1), f[:, :, 4:], rtol=1e-10)


def test_a_dropout_adds_no_band_power_transient_and_a_late_start_none_either():
    # A large DC level: fed as zeros during a dropout, the band-pass would ring for ~0.1 s.
    x = 50.0 + 0.1 * _noise(2, 60, seed=6)
    x[0, 200:210] = np.nan  # patient 0: one period lost
    x[1, :30] = np.nan  # patient 1: its first three periods lost
    det = _detector(n=2, features=("band_power",))
    det.calibrate(50.0 + 0.1 * _noise(2, 100, seed=7))
    out = _stream(det, x)
    bp = out["features"][:, 0, :]
    assert not out["detected"].any()
    after = bp[0, 33:]  # the first windows after the dropout that are full again
    assert np.all(np.isfinite(after)) and np.max(after) < 3 * np.median(bp[0, 14:19])
    assert np.all(np.isfinite(bp[1, 15:])) and np.max(bp[1, 15:]) < 3 * np.median(bp[1, 40:])


# ---- calibration -----------------------------------------------------------------------------
def test_thresholds_depend_only_on_the_calibration_recording():
    cal = _noise(3, 200, seed=1, sd=np.array([[1.0], [2.0], [0.5]]))
    cal_copy = cal.copy()
    a, b = _detector(n=3), _detector(n=3)
    ta = a.calibrate(cal)
    b.calibrate(cal)
    before = {k: v.copy() for k, v in b.thresholds.items()}
    _stream(b, 50.0 * _noise(3, 100, seed=2))  # a loud stream, with detections
    for k in FEATURES:
        np.testing.assert_array_equal(b.thresholds[k], before[k])
    b.reset()
    for k in FEATURES:
        np.testing.assert_array_equal(b.thresholds[k], before[k])
    b.calibrate(cal)  # recalibrating after streaming: the same thresholds as a fresh detector
    for k in FEATURES:
        np.testing.assert_array_equal(b.thresholds[k], ta[k])
    np.testing.assert_array_equal(cal, cal_copy)
    # per patient: louder calibration, higher thresholds; other data, other thresholds
    assert np.all(np.diff(ta["area"][[2, 0, 1]]) > 0)
    c = _detector(n=3)
    c.calibrate(_noise(3, 200, seed=5))
    assert not np.array_equal(c.thresholds["area"], ta["area"])


def test_threshold_is_median_plus_k_robust_sd_and_skips_dropout_windows():
    det = _detector(window_s=0.02, features=("area",), threshold_k=3.0)  # one period a window
    cal = _noise(1, 100, seed=4)
    cal[0, 200:230] = np.nan
    thr = det.calibrate(cal)["area"][0]
    a = np.mean(np.abs(cal.reshape(100, SPP)), axis=1)
    a = a[~np.isnan(a)]
    assert a.size == 97
    med = np.median(a)
    assert thr == pytest.approx(med + 3.0 * 1.4826 * np.median(np.abs(a - med)), rel=1e-12)


def test_calibration_with_too_few_valid_windows_is_refused_in_one_line():
    det = _detector(n=2)
    cal = _noise(2, 100, seed=0)
    cal[1, ::7] = np.nan  # every window of patient 1 holds a dropout
    with pytest.raises(ValueError, match=r"patients \[1\]") as e:
        det.calibrate(cal)
    assert "\n" not in str(e.value)
    with pytest.raises(RuntimeError, match="calibrate"):
        det.step(np.zeros((2, SPP)))


# ---- the decision rule -------------------------------------------------------------------------
def _burst_detector(consecutive: int, rule: str = "any") -> SeizureDetector:
    det = SeizureDetector(
        DetectorConfig(
            window_s=0.02, features=("line_length", "area"), rule=rule, consecutive=consecutive
        ),
        1,
        FS,
        DT,
    )
    det.calibrate(_noise(1, 300, seed=11))
    return det


def _with_burst(start: int, length: int, gain: float = 30.0, periods: int = 40) -> np.ndarray:
    x = _noise(1, periods, seed=12)
    x[:, start * SPP : (start + length) * SPP] *= gain
    return x


@pytest.mark.parametrize("consecutive", [1, 3, 5])
def test_a_burst_one_window_short_of_consecutive_never_fires_one_that_lasts_does(consecutive):
    det = _burst_detector(consecutive)
    if consecutive > 1:
        out = _stream(det, _with_burst(10, consecutive - 1))
        assert out["positive"][0].sum() == consecutive - 1
        assert not out["detected"].any() and not out["onset"].any()
    det.reset()
    out = _stream(det, _with_burst(10, consecutive + 2))
    fired = np.flatnonzero(out["detected"][0])
    # fires on the burst's consecutive-th window and stays on while the rule holds
    np.testing.assert_array_equal(fired, np.arange(10 + consecutive - 1, 10 + consecutive + 2))
    np.testing.assert_array_equal(np.flatnonzero(out["onset"][0]), [10 + consecutive - 1])


def test_rule_all_needs_every_feature_any_needs_one():
    # A DC step raises the area but leaves the line length (differences) at its baseline.
    x = _noise(1, 40, seed=12)
    x[:, 100:160] += 40.0  # periods 10..15
    x[:, 300:360] *= 30.0  # periods 30..35: both features up
    det_any, det_all = _burst_detector(2, "any"), _burst_detector(2, "all")
    o_any, o_all = _stream(det_any, x), _stream(det_all, x)
    above = o_any["above"][0]  # (F, periods): line_length, area
    assert above[1, 10:16].all() and not above[0, 11:15].any()
    assert o_any["onset"][0, 11] and o_any["onset"][0, 31]
    assert not o_all["detected"][0, :20].any() and o_all["onset"][0, 31]
    assert o_all["onset"][0].sum() == 1 and o_any["onset"][0].sum() == 2


def test_a_dropout_breaks_the_consecutive_count_and_never_fires():
    x = _with_burst(10, 5)
    det = _burst_detector(3)
    assert _stream(det, x)["onset"][0].sum() == 1  # without the dropout it fires
    x[:, 120:130] = np.nan  # period 12: the burst is now 2 + NaN + 2 windows
    det.reset()
    out = _stream(det, x)
    assert not out["detected"].any()
    assert np.all(np.isnan(out["features"][0, :, 12])) and not out["above"][0, :, 12].any()
    assert not out["valid"][0, 12] and out["valid"][0, 11] and out["valid"][0, 13]
    # a longer window holds the dropout for window_s / dt periods: none of them counts
    det = SeizureDetector(DetectorConfig(window_s=0.1, consecutive=1), 1, FS, DT)
    det.calibrate(_noise(1, 300, seed=11))
    y = 30.0 * _noise(1, 40, seed=12)
    y[:, 120:130] = np.nan
    out = _stream(det, y)
    assert not out["valid"][0, 12:17].any() and out["valid"][0, 17]
    assert not out["detected"][0, 12:17].any() and out["detected"][0, 17]


def test_hop_longer_than_the_period_evaluates_every_hop_and_holds_the_decision():
    det = SeizureDetector(
        DetectorConfig(window_s=0.04, hop_s=0.04, features=("area",), consecutive=1), 1, FS, DT
    )
    det.calibrate(_noise(1, 300, seed=11))
    out = _stream(det, _with_burst(10, 4))
    assert np.isnan(out["features"][0, 0, 0::2]).all()  # no window ends on even-indexed periods
    assert not np.isnan(out["features"][0, 0, 3::2]).any()
    np.testing.assert_array_equal(np.flatnonzero(out["detected"][0]), [11, 12, 13, 14])
    np.testing.assert_array_equal(np.flatnonzero(out["onset"][0]), [11])


# ---- configuration -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("window_s", 0.01),
        ("window_s", 5.0),
        ("window_s", float("nan")),
        ("features", ()),
        ("features", ("line_length", "spikes")),
        ("features", "area"),
        ("band_hz", (20.0, 8.0)),
        ("band_hz", (0.0, 10.0)),
        ("band_hz", 10.0),
        ("threshold_k", 0.0),
        ("threshold_k", -1.0),
        ("rule", "most"),
        ("consecutive", 0),
        ("consecutive", 51),
        ("consecutive", 2.5),
        ("hop_s", 0.0),
    ],
)
def test_config_errors_are_one_line_naming_the_field(field, value):
    with pytest.raises(ValueError) as e:
        DetectorConfig(**{field: value})
    msg = str(e.value)
    assert msg.startswith(field) and "\n" not in msg


@pytest.mark.parametrize(
    ("field", "kw", "rate"),
    [
        ("window_s", {"window_s": 0.02}, 50.0),  # one sample a window
        ("band_hz", {"band_hz": (8.0, 30.0)}, 50.0),  # above Nyquist
        ("hop_s", {"hop_s": 0.03}, 500.0),  # not a whole number of periods
    ],
)
def test_detector_errors_are_one_line_naming_the_field(field, kw, rate):
    with pytest.raises(ValueError) as e:
        SeizureDetector(DetectorConfig(**kw), 1, rate, DT)
    assert str(e.value).startswith(field) and "\n" not in str(e.value)


def test_config_defaults_and_feature_order():
    c = DetectorConfig()
    assert c.features == FEATURES and c.consecutive == 2 and c.rule == "any"
    assert DetectorConfig(features=("band_power", "line_length")).features == (
        "line_length",
        "band_power",
    )


# ---- scoring -----------------------------------------------------------------------------------
def test_detection_quality_on_hand_made_truth_and_detections():
    dt = 0.1
    t = 36000  # one hour at 0.1 s
    sz = np.zeros((2, t), dtype=bool)
    det = np.zeros((2, t), dtype=bool)
    # patient 0: three seizures of 20 s; detected at +1.0 s, in the 1 s tolerance after the
    # end (+20.5 s), and missed; plus two false onsets and one extra onset inside seizure 1.
    for a in (1000, 10000, 20000):
        sz[0, a : a + 200] = True
    det[0, [1010, 1100, 10205, 5000, 30000]] = True
    det[0, 20211] = True  # 1.1 s after the end of seizure 3: outside the tolerance, false
    # patient 1: one seizure in progress at the start (not scored) with a detection in it,
    # one seizure detected 0.5 s after onset
    sz[1, :50] = True
    sz[1, 2000:2100] = True
    det[1, [10, 2005]] = True
    q = detection_quality(det, sz, dt, tolerance_s=1.0)
    np.testing.assert_array_equal(q["n_seizures"], [3, 1])
    np.testing.assert_array_equal(q["n_detected"], [2, 1])
    np.testing.assert_array_equal(q["n_false"], [3, 0])
    np.testing.assert_allclose(q["sensitivity"], [2 / 3, 1.0])
    np.testing.assert_allclose(q["latency_s"], [np.median([1.0, 20.5]), 0.5])
    owned0 = 3 * (20 + 200 + 10)  # the 2 s early window, the seizure, the 1 s tolerance
    h0 = (t - owned0) * dt / 3600
    np.testing.assert_allclose(q["interictal_h"][0], h0)
    np.testing.assert_allclose(q["false_per_hour"], [3 / h0, 0.0])
    # a latency cap makes the late detection a miss (it still is no false detection)
    q = detection_quality(det, sz, dt, tolerance_s=1.0, max_latency_s=5.0)
    np.testing.assert_array_equal(q["n_detected"], [1, 1])
    np.testing.assert_array_equal(q["n_false"], [3, 0])
    np.testing.assert_allclose(q["latency_s"], [1.0, 0.5])
    s = quality_summary(q)
    assert s["n_seizures"] == 4 and s["n_detected"] == 2 and s["n_false"] == 3
    assert s["sensitivity"]["mean"] == pytest.approx(2 / 3)
    lo, hi = s["sensitivity"]["ci95"]
    assert lo < 2 / 3 < hi and s["latency_s"]["n"] == 2


def test_a_detection_just_before_the_truth_onset_is_early_not_false():
    dt = 0.1
    sz = np.zeros((1, 3000), dtype=bool)
    sz[0, 1000:1200] = True  # seizure 1: 100-120 s
    sz[0, 1215:1400] = True  # seizure 2 starts 1.5 s after seizure 1's end
    sz[0, 2000:2200] = True  # seizure 3
    det = np.zeros((1, 3000), dtype=bool)
    det[0, 985] = True  # 1.5 s before seizure 1: early
    det[0, 1212] = True  # after seizure 1's tolerance, 0.3 s before seizure 2: early
    det[0, 1970] = True  # 3 s before seizure 3: outside the 2 s window, false
    q = detection_quality(det, sz, dt, tolerance_s=1.0, early_s=2.0)
    np.testing.assert_array_equal(q["n_detected"], [2])
    np.testing.assert_array_equal(q["n_early"], [2])
    np.testing.assert_array_equal(q["n_false"], [1])
    np.testing.assert_allclose(q["latency_s"], [np.median([-1.5, -0.3])])
    # the early window never reaches back into an earlier seizure's periods
    det2 = np.zeros_like(det)
    det2[0, 1205] = True  # inside seizure 1's tolerance: belongs to seizure 1, not seizure 2
    q2 = detection_quality(det2, sz, dt, tolerance_s=1.0, early_s=2.0)
    assert q2["n_detected"][0] == 1 and q2["n_early"][0] == 0
    # without the early window the same detections are false and seizures missed
    q0 = detection_quality(det, sz, dt, tolerance_s=1.0, early_s=0.0)
    np.testing.assert_array_equal(q0["n_detected"], [0])
    np.testing.assert_array_equal(q0["n_false"], [3])
    assert quality_summary(q)["n_early"] == 2
    with pytest.raises(ValueError, match="early_s"):
        detection_quality(det, sz, dt, early_s=-1.0)


def test_detection_quality_without_seizures_or_detections_is_nan_not_an_error():
    q = detection_quality(np.zeros((1, 100), bool), np.zeros((1, 100), bool), 0.02)
    assert np.isnan(q["sensitivity"][0]) and np.isnan(q["latency_s"][0])
    assert q["false_per_hour"][0] == 0.0 and q["n_seizures"][0] == 0
    with pytest.raises(ValueError, match="same shape"):
        detection_quality(np.zeros((1, 10), bool), np.zeros((2, 10), bool), 0.02)


# ---- smoke test on the Epileptor -------------------------------------------------------------
def test_detects_an_epileptor_seizure_from_the_sensed_lfp():
    import patient_models

    m = patient_models.make("epileptor", n_patients=1, seed=0)
    m.reset()
    lfp, sz = [], []
    for _ in range(1250):  # 25 s: seed 0's first seizure starts ~14 s in
        m.step(np.zeros((1, 1)))
        lfp.append(m.lfp.copy())
        sz.append(m.truth.extra["seizure"].copy())
    x, s = np.concatenate(lfp, axis=1), np.stack(sz, axis=1)
    cal = 400  # 8 s of interictal calibration data
    assert not s[:, :cal].any() and s[:, cal:].any()
    det = SeizureDetector(DetectorConfig(), 1, m.lfp_rate_hz, m.dt_s)
    det.calibrate(x[:, : cal * SPP])
    out = _stream(det, x[:, cal * SPP :])
    q = detection_quality(out["onset"], s[:, cal:], m.dt_s)
    assert q["n_detected"][0] == 1 and q["latency_s"][0] < 1.0
