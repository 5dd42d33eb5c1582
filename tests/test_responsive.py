"""Responsive stimulation behind the device's seizure detector: the baseline's burst,
refractory time and daily cap; the detector in the loop (calibrated without the truth,
blanked while stimulating, in the observation); and a run that scores seizures and
detections, logs the detector's flag and exports its detections."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from neuromod.controllers.baselines import DETECTED_OBS, ResponsiveParams, make_baseline
from neuromod.detection import DetectorConfig
from neuromod.loop import PatientLoop
from neuromod.scenario import ScenarioError, loads_scenario
from safety import StimulationLimits

DT = 0.02
LIMITS = StimulationLimits(amplitude_ma=(0.0, 3.0), ramp_up_ma_per_s=10.0, ramp_down_ma_per_s=10.0)


def _obs(detected: np.ndarray, applied_ma: np.ndarray) -> np.ndarray:
    """Observations with the detector's entries: (n, 6 + C + 2 + 3)."""
    n = len(detected)
    o = np.zeros((n, DETECTED_OBS + 1 + 2 + 3), dtype=np.float32)
    o[:, 0] = 1.0
    o[:, 5] = applied_ma / 3.0
    o[:, DETECTED_OBS + 1] = detected.astype(float)
    return o


def _drive(ctrl, flags: np.ndarray) -> np.ndarray:
    """Run the controller over per-period detection flags (T, n), feeding back its own
    command as applied (the shield passes it: it ramps at the limits). Returns (T, n) mA."""
    T, n = flags.shape
    ctrl.reset(n)
    u = np.zeros(n)
    out = np.empty((T, n))
    for t in range(T):
        u = ctrl.act(_obs(flags[t], u))[:, 0]
        out[t] = u
    return out


def test_a_detection_starts_one_burst_of_its_length_then_the_refractory_time_holds():
    p = ResponsiveParams(amplitude_ma=2.0, burst_s=0.4, refractory_s=1.0)
    ctrl = make_baseline("responsive", p, limits=LIMITS, dt_s=DT)
    flags = np.zeros((200, 1), dtype=bool)
    flags[10:150] = True  # a long detection: bursts are spaced by burst + refractory
    u = _drive(ctrl, flags)[:, 0]
    assert np.all(u[:10] == 0.0)
    # up at 10 mA/s: 0.2 mA a period to 2 mA; 20 periods (0.4 s) of target, then down
    np.testing.assert_allclose(u[10:14], [0.2, 0.4, 0.6, 0.8], atol=1e-9)
    # the command's rises from 0: the bursts' starts
    starts = [t for t in range(len(u)) if u[t] > 0 and (t == 0 or u[t - 1] == 0.0)]
    # a burst is 20 periods (0.4 s) at its target, then 50 (1.0 s) without a new one
    assert starts == [10, 80]  # the next would be at 150, where the detection has ended
    assert np.all(u[32:80] < 2.0) and u[29] == pytest.approx(2.0) and u[30] < 2.0
    assert ctrl.burst_counts() == [2]
    assert np.all(u <= 2.0 + 1e-12) and u.max() == pytest.approx(2.0)


def test_no_burst_without_a_detection_and_none_over_the_daily_cap():
    p = ResponsiveParams(amplitude_ma=1.0, burst_s=0.1, refractory_s=0.0, max_per_day=3)
    ctrl = make_baseline("responsive", p, limits=LIMITS, dt_s=DT)
    flags = np.zeros((400, 2), dtype=bool)
    flags[:, 0] = True  # patient 0 detects all the time; patient 1 never
    u = _drive(ctrl, flags)
    assert np.all(u[:, 1] == 0.0)
    assert ctrl.burst_counts() == [3, 0]  # capped at 3 a day
    assert np.all(u[200:, 0] == 0.0)  # and nothing after the third burst


def test_responsive_without_the_detector_in_the_observation_says_what_to_add():
    ctrl = make_baseline("responsive", None, limits=LIMITS, dt_s=DT)
    ctrl.reset(1)
    with pytest.raises(ValueError, match="add a \\[detector\\] section"):
        ctrl.act(np.zeros((1, 7), dtype=np.float32))


SCENARIO = """name = "rns"
[patients]
model = "epileptor"
train = 1
held_out = 2
[sensor]
dropout = 0.02
[estimator]
calibration_s = 20.0
{detector}
[limits]
amplitude_ma = [0.0, 3.0]
ramp_up_ma_per_s = 10.0
ramp_down_ma_per_s = 10.0
[objective]
over_suppression_floor = 0.0
therapeutic_window = [0.0, 1.5]
[budgets]
stimulations_per_hour = 1000.0
[evaluation]
episodes = 1
episode_s = 40.0
[compare]
controllers = {controllers}
[outputs]
rerun = false
report = false
log_patients = 2
"""


def test_responsive_needs_a_detector_and_is_compared_by_default_with_one():
    with pytest.raises(ScenarioError, match="compare.controllers.*add a \\[detector\\] section"):
        loads_scenario(SCENARIO.format(detector="", controllers='["off", "responsive"]'))
    with_detector = SCENARIO.format(detector="[detector]", controllers='["off"]').replace(
        '[compare]\ncontrollers = ["off"]\n', ""
    )
    assert "responsive" in loads_scenario(with_detector).controllers()
    without = with_detector.replace("[detector]\n", "")
    assert "responsive" not in loads_scenario(without).controllers()
    with pytest.raises(ScenarioError, match="detector.band_hz"):
        loads_scenario(
            SCENARIO.format(detector="[detector]\nband_hz = [20.0, 8.0]", controllers='["off"]')
        )


def test_the_loop_calibrates_the_detector_blanks_it_while_stimulating_and_observes_it():
    loop = PatientLoop(
        "epileptor",
        n_patients=2,
        seed=3,
        limits=LIMITS,
        calibration_s=20.0,
        detector=DetectorConfig(),
    )
    plain = PatientLoop("epileptor", n_patients=2, seed=3, limits=LIMITS, calibration_s=20.0)
    assert loop.obs_dim == plain.obs_dim + 2 + 3
    thr = {k: v.copy() for k, v in loop.detector.thresholds.items()}
    assert all(np.all(np.isfinite(v) & (v > 0)) for v in thr.values())
    obs = loop.reset(seed=5)
    i = DETECTED_OBS + 1
    valid_seen = False
    for t in range(150):
        u = np.full((2, 1), 2.0 if 50 <= t < 100 else 0.0)
        obs, _, _, info = loop.step(u)
        assert set(info) >= {"detected", "detection_onset", "seizure"}
        if 50 <= t < 100:  # stimulating: the detector is blanked
            assert np.all(obs[:, i + 1 :] == 0.0) and not info["detected"].any()
        elif t > 70 and t >= 100 + 13:  # a full window after the stimulation: valid again
            valid_seen |= bool(np.all(obs[:, i + 1] == 1.0))
        np.testing.assert_array_equal(obs[:, i], info["detected"].astype(np.float32))
    assert valid_seen
    for k, v in loop.detector.thresholds.items():  # stepping never moves the thresholds
        np.testing.assert_array_equal(v, thr[k])


def test_thresholds_come_from_the_calibration_recording_not_the_truth(monkeypatch):
    """The detector is calibrated on what the device sensed: changing the simulator's
    ground-truth seizure marker changes nothing."""
    import patient_models.epileptor as ep

    a = PatientLoop("epileptor", seed=1, limits=LIMITS, calibration_s=20.0, detector={})
    monkeypatch.setattr(ep, "X1_ICTAL", 5.0)  # the truth now never calls it a seizure
    b = PatientLoop("epileptor", seed=1, limits=LIMITS, calibration_s=20.0, detector={})
    for k in a.detector.thresholds:
        np.testing.assert_array_equal(a.detector.thresholds[k], b.detector.thresholds[k])


@pytest.fixture(scope="module")
def rns_run(tmp_path_factory):
    from neuromod.runner import run

    text = SCENARIO.format(detector="[detector]", controllers='["off", "cdbs", "responsive"]')
    return run(loads_scenario(text), tmp_path_factory.mktemp("runs") / "rns").run_dir


def test_a_run_scores_seizures_detections_and_stimulations(rns_run):
    s = json.loads((rns_run / "summary.json").read_text())
    off, cdbs, resp = (s["controllers"][c] for c in ("off", "cdbs", "responsive"))
    for m in (off, resp):
        for key in (
            "seizure_burden_pct",
            "seizures_per_hour",
            "mean_seizure_duration_s",
            "stimulations_per_hour",
            "detection_sensitivity",
            "false_detections_per_hour",
            "detection_latency_s",
        ):
            assert key in m, key
    assert off["stimulations_per_hour"]["mean"] == 0.0
    assert off["detection_counts"]["n_seizures"] >= 1  # 40 s of an Epileptor holds a seizure
    assert off["detection_sensitivity"]["mean"] > 0.5
    assert resp["stimulations_per_hour"]["mean"] > 0
    assert resp["seizure_burden_pct"]["mean"] < off["seizure_burden_pct"]["mean"]
    assert resp["teed_pct_of_cdbs"]["mean"] < 50.0
    assert cdbs["stimulations_per_hour"]["mean"] == pytest.approx(3600.0 / 40.0)  # on once
    assert resp["hard_limit_violations"]["total"] == 0
    # the stimulation budget: a cost channel whose per-step mean is the rate per hour
    assert s["cost_names"][-1] == "stimulation"
    assert s["budgets"]["stimulation"] == pytest.approx(1000.0 * DT / 3600.0)
    for m in (off, cdbs, resp):
        per_hour = m["stimulation"]["mean"] * 3600.0 / DT
        assert per_hour == pytest.approx(m["stimulations_per_hour"]["mean"], rel=1e-9)
        assert "stimulation" in m["budget_verdicts"]
    doc = (Path(__file__).resolve().parents[1] / "docs" / "outputs.md").read_text()
    for key in resp:  # every field written is documented
        assert f"`{key}`" in doc, key


def test_the_log_carries_the_detector_flag_and_the_export_its_detections(rns_run, tmp_path):
    mne_bids = pytest.importorskip("mne_bids")
    from neuromod.data import export_bids, load_episodes

    episodes = {ep.key: ep for ep in load_episodes(rns_run)}
    off = episodes[("off", 0, 0)]
    assert off.detected is not None and off.detected.any()
    runs = off.detection_runs()
    assert runs and all(off.detected[a : a + d].all() for a, d in runs)
    root = export_bids(rns_run, tmp_path / "bids").out
    bp = mne_bids.BIDSPath(subject="00", task="off", run=0, datatype="ieeg", root=root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raw = mne_bids.read_raw_bids(bp, verbose="error")
    det = [
        (o, d)
        for o, d, x in zip(
            raw.annotations.onset,
            raw.annotations.duration,
            raw.annotations.description,
            strict=True,
        )
        if x == "detection"
    ]
    np.testing.assert_allclose(det, [(a * off.dt_s, d * off.dt_s) for a, d in runs], atol=1e-6)


def test_the_rerun_view_plots_the_detector_flag_on_its_own_axis(tmp_path):
    from test_telemetry import _series, _static_names, _step_message

    from neuromod.telemetry.rerun_view import RerunView

    rrd = tmp_path / "episodes.rrd"
    view = RerunView(rrd)
    flags = [False] * 5 + [True] * 4 + [False] * 3
    for i, on in enumerate(flags):
        view.add_step({**_step_message(0, 0, i), "detected": on})
    view.add_step(_step_message(1, 0, 0))  # a step without a detector: no detector entity
    view.close()
    _, rows, _ = _series(rrd, "/cdbs/detector/patient_0")
    assert rows == [[float(on)] for on in flags]
    assert _static_names(rrd, "/cdbs/detector/patient_0") == ["detected"]
    with pytest.raises(AssertionError, match="no SeriesLines"):
        _static_names(rrd, "/cdbs/detector/patient_1")


def test_a_replay_with_a_detector_says_what_it_would_have_detected(rns_run, tmp_path):
    pytest.importorskip("mne_bids")
    from typer.testing import CliRunner

    from neuromod.cli import app
    from neuromod.data import export_bids

    root = export_bids(rns_run, tmp_path / "bids").out
    vhdr = next(root.rglob("sub-00_task-off_run-0_ieeg.vhdr"))
    scenario = tmp_path / "rns.toml"
    scenario.write_text(SCENARIO.format(detector="[detector]", controllers='["off", "responsive"]'))
    out = tmp_path / "replayed"
    res = CliRunner().invoke(
        app, ["replay", str(vhdr), "--scenario", str(scenario), "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    off, resp = s["controllers"]["off"], s["controllers"]["responsive"]
    assert off["detections"]["count"] >= 1 and off["detections"]["time_pct"] > 0
    assert resp["stim_on_periods"]["count"] >= 1  # it bursts on the recorded seizure
    # open loop: while it stimulates the detector is blanked, so it flags less of the time
    assert resp["detections"]["time_pct"] < off["detections"]["time_pct"]


def test_a_cohort_in_chunks_scores_seizures_and_detections_as_one_batch():
    from neuromod.sweep import evaluate_cohort

    s = loads_scenario(
        SCENARIO.format(detector="[detector]", controllers='["off", "responsive"]').replace(
            "episode_s = 40.0", "episode_s = 20.0"
        )
    )
    chunked = evaluate_cohort(s, "responsive", n_patients=2, chunk=1, backend="local", workers=1)
    whole = evaluate_cohort(s, "responsive", n_patients=2, chunk=2, backend="local", workers=1)
    for name in ("off", "responsive"):
        a, b = chunked["controllers"][name], whole["controllers"][name]
        for key in ("seizure_burden_pct", "stimulations_per_hour", "detection_counts"):
            assert key in a and a[key] == b[key], (name, key)


def test_the_stimulation_channel_counts_each_time_stimulation_comes_on():
    loop = PatientLoop("linear", n_patients=2, seed=0, limits=LIMITS, stimulation_on_ma=0.25)
    assert loop.cost_names[-1] == "stimulation" and len(loop.cost_names) == 4
    loop.reset(seed=1)
    u = np.zeros((12, 2))
    u[2:5, 0] = 1.0  # on once
    u[3, 1], u[6:8, 1], u[9, 1] = 1.0, 0.5, 0.2  # on twice; 0.2 is below the threshold
    got = np.array([loop.step(u[t][:, None])[2][:, 3] for t in range(12)])
    np.testing.assert_array_equal(got[:, 0], [0, 0, 1] + [0] * 9)
    np.testing.assert_array_equal(got[:, 1], [0, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 0])
    plain = PatientLoop("linear", n_patients=1, seed=0, limits=LIMITS)
    assert plain.cost_names == ("energy", "side_effect", "over_suppression")


def test_a_stimulation_budget_is_per_hour_in_the_scenario_and_per_step_for_the_learner():
    text = SCENARIO.format(detector="[detector]", controllers='["off", "responsive"]')
    s = loads_scenario(text)
    assert s.budget_map()["stimulation"] == pytest.approx(1000.0 * DT / 3600.0)
    again = loads_scenario(s.resolved().to_toml())  # the run's scenario.toml loads back
    assert again.budgets.stimulations_per_hour == 1000.0
    assert again.resolved() == s.resolved()
    with pytest.raises(ScenarioError, match="budgets.stimulations_per_hour"):
        loads_scenario(text.replace("1000.0", "-1.0"))
    walker = """name = "w"
[patients]
model = "walker2d"
[budgets]
stimulations_per_hour = 10.0
"""
    with pytest.raises(ScenarioError, match="budgets.stimulations_per_hour.*walker"):
        loads_scenario(walker)
