"""`neuromod replay`: a recorded LFP (written here as iEEG-BIDS with mne-bids and as NWB with
pynwb) goes through the device side open loop. Every controller's applied commands stay
inside the limits, cDBS holds its amplitude, the threshold controllers stimulate during the
recording's beta bursts and not in its quiet stretches, the same recording gives the same
numbers, and every output says the outcome under stimulation is not observed."""

import csv
import datetime as dt
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

mne = pytest.importorskip("mne", reason="the data extra: pip install 'neuromod[data]'")
mne_bids = pytest.importorskip("mne_bids", reason="the data extra: pip install 'neuromod[data]'")
pynwb = pytest.importorskip("pynwb", reason="the data extra: pip install 'neuromod[data]'")
pytest.importorskip("pybv", reason="the data extra: pip install 'neuromod[data]'")

from typer.testing import CliRunner  # noqa: E402

from neuromod.cli import app  # noqa: E402
from neuromod.replay import ReplayError, replay  # noqa: E402
from neuromod.scenario import loads_scenario  # noqa: E402
from safety.audit import count_violations  # noqa: E402

SFREQ = 250.0
SECONDS = 30.0
N = int(SFREQ * SECONDS)
BURSTS = [(a, a + 1.5) for a in np.arange(1.0, SECONDS - 1.5, 5.0)]
"""High-beta bursts (s): 1.5 s every 5 s, from 1 s on (the calibration sees them too)."""
CALIBRATION_S = 6.0
NWB_START_S = 5.0

SCENARIO = f"""
name = "replay_tiny"
[patients]
model = "linear"
held_out = 1
[estimator]
calibration_s = {CALIBRATION_S}
[limits]
amplitude_ma = [0.0, 3.0]
ramp_up_ma_per_s = 10.0
ramp_down_ma_per_s = 10.0
[learner]
algo = "ppo_lag"
[outputs]
rerun = false
[compare]
controllers = ["off", "cdbs", "single_threshold", "dual_threshold", "learned"]
[baselines.single_threshold]
threshold = 2.0
[baselines.dual_threshold]
lower = 1.5
upper = 2.5
ramp_up_ma_per_s = 10.0
ramp_down_ma_per_s = 10.0
"""


def _lfp() -> np.ndarray:
    """Volts: a 20 Hz beta rhythm, 8 uV, 4x in the bursts (smooth 0.1 s edges), plus noise."""
    rng = np.random.default_rng(3)
    t = np.arange(N) / SFREQ
    env = np.ones(N)
    for a, b in BURSTS:
        env[(t >= a) & (t < b)] = 4.0
    env = np.convolve(env, np.ones(25) / 25, mode="same")
    phase = 2 * np.pi * 20.0 * t + 0.5 * np.cumsum(rng.standard_normal(N)) / np.sqrt(SFREQ)
    return 8e-6 * env * np.sin(phase) + 2e-6 * rng.standard_normal(N)


def _write_bids(root: Path) -> Path:
    """An iEEG-BIDS dataset written by mne-bids: one DBS channel LFP (250 Hz, 30 s)."""
    raw = mne.io.RawArray(
        _lfp()[None, :], mne.create_info(["LFP"], SFREQ, ["dbs"]), verbose="error"
    )
    bp = mne_bids.BIDSPath(subject="01", task="rest", datatype="ieeg", root=root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mne_bids.write_raw_bids(
            raw, bp, format="BrainVision", allow_preload=True, overwrite=True, verbose="error"
        )
    return root


def _retype_all(root: Path, new_type: str) -> None:
    """Another tool's channels.tsv may type every channel as something other than iEEG."""
    tsv = next(root.rglob("*_channels.tsv"))
    with tsv.open(newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields, rows = reader.fieldnames, list(reader)
    for r in rows:
        r["type"] = new_type
    with tsv.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, delimiter="\t", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _write_nwb(path: Path, seconds: float = SECONDS) -> Path:
    from pynwb import NWBHDF5IO, NWBFile
    from pynwb.ecephys import ElectricalSeries

    nwb = NWBFile(
        session_description="synthetic beta bursts",
        identifier="replay",
        session_start_time=dt.datetime(2026, 1, 1, tzinfo=dt.UTC),
    )
    device = nwb.create_device(name="lead")
    group = nwb.create_electrode_group(name="stn", description="DBS", location="STN", device=device)
    nwb.add_electrode_column(name="label", description="channel name")
    nwb.add_electrode(location="STN", group=group, label="LFP")
    region = nwb.create_electrode_table_region(region=[0], description="lfp")
    n = int(SFREQ * seconds)
    nwb.add_acquisition(
        ElectricalSeries(
            name="lfp",
            data=(_lfp()[:n] * 1e6)[:, None],
            electrodes=region,
            rate=SFREQ,
            starting_time=NWB_START_S,
            conversion=1e-6,
        )
    )
    with NWBHDF5IO(str(path), "w") as io:
        io.write(nwb)
    return path


@pytest.fixture(scope="module")
def scenario():
    return loads_scenario(SCENARIO)


@pytest.fixture(scope="module")
def bids_root(tmp_path_factory) -> Path:
    return _write_bids(tmp_path_factory.mktemp("bids"))


@pytest.fixture(scope="module")
def bids_run(bids_root, scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("replay_bids")
    return replay(bids_root, scenario, out)


def _commands(run_dir: Path) -> dict[str, np.ndarray]:
    with (run_dir / "commands.csv").open() as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _in_bursts(t_rel: np.ndarray, margin_in: float, margin_out: float):
    """(inside the bursts, margin_in from their edges; outside them, margin_out away)."""
    inside = np.zeros(t_rel.shape, bool)
    near = np.zeros(t_rel.shape, bool)
    for a, b in BURSTS:
        inside |= (t_rel >= a + margin_in) & (t_rel < b - margin_in * 0.2)
        near |= (t_rel >= a - margin_out) & (t_rel < b + margin_out)
    return inside, ~near


def test_every_applied_command_is_inside_the_limits_and_audited(bids_run, scenario):
    s = bids_run.summary
    limits = scenario.stimulation_limits()
    assert set(s["controllers"]) == {"off", "cdbs", "single_threshold", "dual_threshold"}
    assert "learned" in s["skipped"] and "checkpoint" in s["skipped"]["learned"]
    cmd = _commands(bids_run.run_dir)
    dt_s = s["replay"]["dt_s"]
    for name, m in s["controllers"].items():
        assert m["hard_limit_violations"]["total"] == 0, name
        applied = cmd[f"{name}.applied_ma[0]"][:, None]
        prev = np.vstack([limits.safe_default[None, :], applied[:-1]])
        # The CSV keeps 6 significant digits: judge with that much slack on the ramps.
        assert applied.min() >= 0.0 and applied.max() <= 3.0 + 1e-9, name
        assert np.all(np.diff(applied[:, 0]) <= 10.0 * dt_s + 1e-4), name
        assert np.all(np.diff(applied[:, 0]) >= -10.0 * dt_s - 1e-4), name
        audit = count_violations(limits, dt_s, prev[1:], applied[1:])
        assert audit["amplitude_min"] == audit["amplitude_max"] == 0, name
    assert s["controllers"]["off"]["mean_amplitude_ma"] == 0.0


def test_cdbs_holds_its_amplitude_after_the_ramp(bids_run):
    a = _commands(bids_run.run_dir)["cdbs.applied_ma[0]"]
    ramp = int(np.ceil(2.5 / (10.0 * bids_run.summary["replay"]["dt_s"])))  # 2.5 mA at 10 mA/s
    np.testing.assert_allclose(a[ramp - 1 :], 2.5, atol=1e-6)
    assert np.all(np.diff(a[:ramp]) > 0) and a[0] > 0
    m = bids_run.summary["controllers"]["cdbs"]
    assert m["stim_on_periods"]["count"] == 1
    assert 95.0 < m["teed_pct_of_cdbs"]["mean"] <= 100.0
    assert m["stimulation_time_pct"]["mean"] > 99.0


def test_threshold_controllers_stimulate_in_the_bursts_not_in_the_quiet(bids_run):
    cmd = _commands(bids_run.run_dir)
    inside, quiet = _in_bursts(cmd["t_s"], margin_in=0.6, margin_out=0.6)
    assert inside.sum() > 100 and quiet.sum() > 100
    assert cmd["feature_norm"][inside].mean() > 5 * cmd["feature_norm"][quiet].mean()
    n_bursts = sum(1 for a, _ in BURSTS if a > bids_run.summary["replay"]["from_s"])
    for name in ("single_threshold", "dual_threshold"):
        a = cmd[f"{name}.applied_ma[0]"]
        assert a[inside].mean() > 2.0, name
        assert a[quiet].mean() < 0.3, name
        m = bids_run.summary["controllers"][name]
        assert n_bursts - 1 <= m["stim_on_periods"]["count"] <= 3 * n_bursts, name
        assert 10.0 < m["teed_pct_of_cdbs"]["mean"] < 80.0, name


def test_the_outcome_is_said_to_be_not_observed_and_truth_fields_are_absent(bids_run):
    run_dir = bids_run.run_dir
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["command"] == "replay" and s["outcome_observed"] is False
    assert "NOT observed" in s["outcome_note"]
    assert s["recording"]["format"] == "bids" and s["recording"]["channels"] == ["LFP"]
    assert abs(s["sensing"]["beta_peak_hz"] - 20.0) <= 0.5
    assert s["calibration"]["seconds"] >= CALIBRATION_S
    assert s["calibration"]["arx_steady_gain_per_ma"] == 0.0  # nothing delivered: no gain
    for m in s["controllers"].values():
        for key in ("biomarker_pct_of_off", "symptom_pct_of_off", "time_in_window_pct"):
            assert key not in m
        assert "reward" not in m and "budget_verdicts" not in m
    assert "NOT observed" in (run_dir / "replay.md").read_text()
    # The standard report reads the run: every controller's hard limits re-audited, PASS.
    assert bids_run.report is not None and bids_run.report_error is None
    md = (run_dir / "report.md").read_text()
    assert "re-audit of" in md and "FAIL" not in md
    from neuromod.telemetry import STEP_TOPIC, read_mcap

    steps = [m for _, m in read_mcap(run_dir / "episodes.mcap", topics=[STEP_TOPIC])]
    assert len(steps) == 4 * s["replay"]["steps"]
    assert all(m["biomarker_true"] is None for m in steps)  # null: no truth, not a number
    # Every controller saw the same recorded samples, whatever it commanded.
    seen = {}
    for m in steps:
        seen.setdefault(m["controller"], []).append(m["measured"])
    assert len(seen) == 4 and all(v == seen["off"] for v in seen.values())


def test_the_cli_replays_the_same_numbers_and_says_so(bids_root, bids_run, tmp_path):
    scen = tmp_path / "tiny.toml"
    scen.write_text(SCENARIO)
    out = tmp_path / "cli_run"
    r = CliRunner().invoke(
        app, ["replay", str(bids_root), "--scenario", str(scen), "--out", str(out), "-q"]
    )
    assert r.exit_code == 0, r.output
    lines = r.stdout.strip().splitlines()
    assert lines[-1] == str(out) and "NOT observed" in lines[-2]
    again = json.loads((out / "summary.json").read_text())
    first = bids_run.summary
    assert again["controllers"] == json.loads(json.dumps(first["controllers"]))
    assert (out / "commands.csv").read_text() == (bids_run.run_dir / "commands.csv").read_text()


def test_nwb_recording_replays_on_its_own_clock(tmp_path, scenario):
    path = _write_nwb(tmp_path / "rec.nwb")
    res = replay(path, scenario, tmp_path / "run", report=False)
    s = res.summary
    assert s["recording"]["format"] == "nwb" and s["recording"]["start_s"] == NWB_START_S
    assert s["replay"]["from_s"] >= NWB_START_S + CALIBRATION_S
    cmd = _commands(res.run_dir)
    inside, quiet = _in_bursts(cmd["t_s"] - NWB_START_S, margin_in=0.6, margin_out=0.6)
    a = cmd["single_threshold.applied_ma[0]"]
    assert a[inside].mean() > 2.0 and a[quiet].mean() < 0.3
    assert all(m["hard_limit_violations"]["total"] == 0 for m in s["controllers"].values())


def _cli_error(args: list[str]) -> str:
    r = CliRunner().invoke(app, ["replay", *args])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def test_errors_are_one_line_with_exit_2(tmp_path, scenario):
    scen = tmp_path / "tiny.toml"
    scen.write_text(SCENARIO)
    no_lfp = _write_bids(tmp_path / "misc_only")
    _retype_all(no_lfp, "MISC")
    msg = _cli_error([str(no_lfp), "--scenario", str(scen), "--out", str(tmp_path / "a")])
    assert "no LFP channel" in msg
    assert not (tmp_path / "a").exists()
    short = _write_nwb(tmp_path / "short.nwb", seconds=6.5)
    msg = _cli_error([str(short), "--scenario", str(scen), "--out", str(tmp_path / "b")])
    assert "too short" in msg and "calibration" in msg
    with pytest.raises(ReplayError, match="too short"):
        replay(short, scenario, tmp_path / "c")
    msg = _cli_error([str(short), "--scenario", "bipedal_walker", "--out", str(tmp_path / "d")])
    assert "walker" in msg
    msg = _cli_error(
        [str(short), "--scenario", str(scen), "--lfp-channel", "NOPE", "--out", str(tmp_path / "e")]
    )
    assert "NOPE" in msg


def test_shield_interventions_are_counted_by_reason(bids_root, tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent / "data" / "plugins"))
    name = "outside_things:Constant"
    text = SCENARIO.replace(
        '["off", "cdbs", "single_threshold", "dual_threshold", "learned"]', f'["{name}"]'
    )
    text += f'[compare.params."{name}"]\namplitude_ma = 5.0\n'  # above the 3 mA window
    res = replay(bids_root, loads_scenario(text), tmp_path / "run", report=False)
    m = res.summary["controllers"][name]
    steps = res.summary["replay"]["steps"]
    assert m["shield_interventions"]["total"] == steps
    assert m["shield_reasons"] == {"projection": steps}
    assert m["hard_limit_violations"]["total"] == 0
    a = _commands(res.run_dir)[f"{name}.applied_ma[0]"]
    np.testing.assert_allclose(a[:15], np.minimum(0.2 * np.arange(1, 16), 3.0), atol=1e-6)
    assert a.max() <= 3.0 + 1e-9


def test_a_dropout_in_the_recording_is_a_nan_feature_and_the_replay_goes_on():
    from neuromod.replay import RecordedPatient, ReplayLoop, calibration_periods
    from safety import StimulationLimits

    rng = np.random.default_rng(0)
    t = np.arange(int(20 * SFREQ)) / SFREQ
    x = 10 * np.sin(2 * np.pi * 20 * t) + 2 * rng.standard_normal(t.size)
    x[int(3 * SFREQ) : int(3.2 * SFREQ)] = np.nan  # in the calibration
    x[int(12 * SFREQ) : int(12.3 * SFREQ)] = np.nan  # in the replay: 15 periods of 20 ms
    patient = RecordedPatient(x, SFREQ, (17.5, 22.5), dt_s=0.02)
    limits = StimulationLimits(amplitude_ma=[0.0, 3.0])
    loop = ReplayLoop(patient, limits=limits, calibration_s=6.0)
    patient.start_period = calibration_periods(6.0, 0.02)
    loop.reset(seed=0)
    z = []
    for _ in range(patient.n_periods - patient.start_period - 1):
        obs, _, _, info = loop.step(np.full((1, 1), 2.0))  # ignored by the recording
        z.append(info["measured"][0])
        assert np.isfinite(obs).all()
    z = np.asarray(z)
    assert np.isnan(z).sum() == 15
    assert abs(np.nanmedian(z) / loop.level_off[0] - 1.0) < 0.1
    assert loop.arx.b[0].tolist() == [0.0, 0.0]  # nothing was delivered: no stimulation gain


def test_a_replay_under_a_program_holds_its_window_and_takes_its_settings(bids_root, tmp_path):
    """``--program``: the shield enforces the patient's upper limit for every controller and
    cDBS runs at the programmed amplitude, whatever the scenario's cohort setting (2.5 mA)."""
    record = {"window_ma": [[0.5, 1.6]], "cdbs_ma": [1.2], "single_threshold": 1.5,
              "dual_thresholds": [0.8, 1.4], "pi_setpoint": 0.9}  # fmt: skip
    path = tmp_path / "program.json"
    path.write_text(json.dumps(record))
    scen = tmp_path / "tiny.toml"
    scen.write_text(SCENARIO)
    out = tmp_path / "programmed"
    r = CliRunner().invoke(
        app,
        ["replay", str(bids_root), "--scenario", str(scen), "--out", str(out), "-q",
         "--program", str(path)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["programming"]["window_ma"][0][1] == pytest.approx(1.6, abs=1e-6)
    cmd = _commands(out)
    for name in s["controllers"]:
        assert cmd[f"{name}.applied_ma[0]"].max() <= 1.6 + 1e-6, name
        assert s["controllers"][name]["hard_limit_violations"]["total"] == 0, name
    a = cmd["cdbs.applied_ma[0]"]
    np.testing.assert_allclose(a[20:], 1.2, atol=1e-6)  # the program's, not 2.5
    assert s["controllers"]["single_threshold"]["params"]["threshold"] == [1.5]


def test_a_bad_program_is_one_line(bids_root, tmp_path):
    scen = tmp_path / "tiny.toml"
    scen.write_text(SCENARIO)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"window_ma": [[2.0, 1.0]]}))
    msg = _cli_error([str(bids_root), "--scenario", str(scen), "--program", str(bad)])
    assert "program.window_ma" in msg and "allowed" in msg
    msg = _cli_error(
        [str(bids_root), "--scenario", str(scen), "--program", str(tmp_path / "none.json")]
    )
    assert "--program" in msg
    summary = tmp_path / "summary.json"
    summary.write_text(
        json.dumps({"programming": {"patients": [{"patient": 3, "window_ma": [[0, 1]]}]}})
    )
    msg = _cli_error([str(bids_root), "--scenario", str(scen), "--program", f"{summary}#9"])
    assert "patient '9'" in msg and "[3]" in msg
