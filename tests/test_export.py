"""`neuromod export`: a run's logged episodes as iEEG-BIDS and NWB that mne-bids and pynwb
read back with the same values; user errors are one line and exit 2."""

import csv
import json
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_report import LFP_RATE_HZ, make_run  # a real episodes.mcap through RunRecorder
from typer.testing import CliRunner

from neuromod.cli import app
from neuromod.data import (
    EpisodesError,
    RecordingError,
    export_bids,
    export_nwb,
    load_episodes,
    read_recording,
)
from neuromod.telemetry import RunRecorder

mne_bids = pytest.importorskip("mne_bids", reason="the data extra: pip install 'neuromod[data]'")
pynwb = pytest.importorskip("pynwb", reason="the data extra: pip install 'neuromod[data]'")
pytest.importorskip("pybv", reason="the data extra: pip install 'neuromod[data]'")

runner = CliRunner()
STEPS = 60
SPP = 10  # LFP samples per 20 ms control period at LFP_RATE_HZ


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """Six controllers x two patients x one episode of 60 steps: a sensed LFP in uV,
    dropouts (NaN measured and LFP), non-finite proposals (shield fallbacks) and
    interventions."""
    return make_run(
        tmp_path_factory.mktemp("runs") / "synthetic", n_patients=2, steps=STEPS, lfp=True
    )


@pytest.fixture(scope="module")
def episodes(run_dir):
    return load_episodes(run_dir)


@pytest.fixture(scope="module")
def bids_root(run_dir, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("export") / "bids"
    export_bids(run_dir, root)
    return root


@pytest.fixture(scope="module")
def nwb_path(run_dir, tmp_path_factory) -> Path:
    return export_nwb(run_dir, tmp_path_factory.mktemp("export") / "nwb").out


def _bids_path(root: Path, controller: str, patient: int, episode: int):
    return mne_bids.BIDSPath(
        subject=f"{patient:02d}",
        task=controller.replace("_", ""),
        run=episode,
        datatype="ieeg",
        root=root,
    )


def _read_raw(bp):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mne_bids.read_raw_bids(bp, verbose="error")


def _tsv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f, delimiter="\t"))


def test_the_log_holds_what_the_export_needs(episodes):
    assert len(episodes) == 12 and {ep.n_steps for ep in episodes} == {STEPS}
    assert all(ep.dt_s == pytest.approx(0.02) for ep in episodes)
    assert any(np.isnan(ep.measured).any() for ep in episodes)  # dropouts
    assert any(f == "proposal_not_finite" for ep in episodes for f in ep.fallback)
    assert sum(int(ep.intervened.sum()) for ep in episodes) > 0
    for ep in episodes:
        assert ep.lfp.shape == (1, STEPS * SPP) and ep.lfp_rate_hz == LFP_RATE_HZ
        assert ep.lfp_unit == "uV"
        # a dropout loses the period's LFP and its measurement together
        lost = np.isnan(ep.lfp[0]).reshape(STEPS, SPP).all(axis=1)
        np.testing.assert_array_equal(lost, np.isnan(ep.measured))


def test_bids_export_reads_back_with_mne_bids_with_the_same_values(bids_root, episodes):
    for ep in episodes:
        raw = _read_raw(_bids_path(bids_root, ep.controller, ep.patient, ep.episode))
        c = ep.n_channels
        names = ["biomarker_measured", "biomarker_estimate", "biomarker_true"]
        names += [f"stimulation_amplitude_ch{i}" for i in range(c)]
        names += [f"stimulation_proposed_ch{i}" for i in range(c)]
        assert raw.ch_names == ["lfp", *names]
        assert raw.get_channel_types() == ["dbs"] + ["misc"] * len(names)
        assert raw.info["sfreq"] == LFP_RATE_HZ and raw.n_times == ep.n_steps * SPP
        # The sensed LFP, every sample (uV as logged, volts to MNE; BrainVision float32).
        lfp = raw.get_data(picks=["lfp"])[0]
        np.testing.assert_array_equal(np.isnan(lfp), np.isnan(ep.lfp[0]))
        np.testing.assert_allclose(lfp * 1e6, ep.lfp[0], rtol=1e-6, atol=1e-6, equal_nan=True)
        # The per-period channels, each value held over its period's samples.
        want = np.vstack(
            [ep.measured, ep.estimate, ep.biomarker_true, ep.applied_ma.T, ep.proposed_ma.T]
        )
        got = raw.get_data(picks=names)
        np.testing.assert_array_equal(got, np.repeat(got[:, ::SPP], SPP, axis=1))
        got = got[:, ::SPP]
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        # BrainVision float32: the values to float32 precision.
        np.testing.assert_allclose(got, want, rtol=2e-7, atol=1e-7, equal_nan=True)
        steps = np.flatnonzero(ep.intervened)
        assert list(raw.annotations.description) == ["intervention"] * len(steps)
        np.testing.assert_allclose(raw.annotations.onset, steps * 0.02, atol=1e-9)
        np.testing.assert_allclose(raw.annotations.duration, 0.02, atol=1e-9)
        if len(steps):
            events = _tsv(
                _bids_path(bids_root, *ep.key).update(suffix="events", extension=".tsv").fpath
            )
            assert [int(r["sample"]) for r in events] == (steps * SPP).tolist()
            assert [r["fallback"] for r in events] == [ep.fallback[k] or "n/a" for k in steps]
            for r, k in zip(events, steps, strict=True):
                assert float(r["distance_ma"]) == pytest.approx(ep.distance_ma[k], rel=1e-9)


def test_bids_export_says_what_each_channel_is(bids_root):
    channels = _tsv(next(bids_root.rglob("sub-00_task-ppolag_run-0_channels.tsv")))
    types = {r["name"]: r["type"] for r in channels}
    assert types.pop("lfp") == "DBS" and set(types.values()) == {"MISC"}
    units = {r["name"]: r["units"] for r in channels}
    assert units["lfp"] == "µV"  # a voltage, as logged
    assert units["biomarker_measured"] == "n/a" and units["stimulation_amplitude_ch0"] == "mA"
    lfp = next(r for r in channels if r["name"] == "lfp")
    assert "sensed LFP" in lfp["description"] and "a voltage" in lfp["description"]
    measured = next(r for r in channels if r["name"] == "biomarker_measured")
    assert "held over its 20 ms" in measured["description"]
    sidecar = json.loads(next(bids_root.rglob("sub-00_task-ppolag_run-0_ieeg.json")).read_text())
    assert sidecar["MiscChannelCount"] == 5 and sidecar["SEEGChannelCount"] == 0
    assert sidecar["SamplingFrequency"] == LFP_RATE_HZ
    assert "'ppo_lag'" in sidecar["TaskDescription"] and "sensed LFP" in sidecar["TaskDescription"]
    assert "simulated" in sidecar["Manufacturer"]
    description = json.loads((bids_root / "dataset_description.json").read_text())
    assert description["GeneratedBy"][0]["Name"] == "neuromod"
    assert "holds the sensed LFP" in (bids_root / "README").read_text()
    tasks = sorted(p.name for p in bids_root.rglob("*_ieeg.vhdr"))
    assert len(tasks) == 12 and "sub-01_task-dualthreshold_run-0_ieeg.vhdr" in tasks


def test_the_bids_export_reads_through_read_recording_as_a_recording_with_stimulation(
    bids_root, episodes
):
    ep = episodes[-1]
    rec = read_recording(_bids_path(bids_root, *ep.key).fpath)  # the LFP found by its type
    assert rec.ch_names == ("lfp",) and rec.lfp_units == ("V",) and rec.sfreq == LFP_RATE_HZ
    np.testing.assert_allclose(rec.lfp[0] * 1e6, ep.lfp[0], rtol=1e-6, atol=1e-6, equal_nan=True)
    assert rec.stim_names == ("stimulation_amplitude_ch0",)  # by the naming convention
    np.testing.assert_allclose(
        rec.stim_ma[0], np.repeat(ep.applied_ma[:, 0], SPP), rtol=2e-7, atol=1e-7
    )


def test_an_export_without_a_logged_lfp_is_at_the_control_rate_and_says_so(tmp_path):
    run_dir = _two_episode_run(tmp_path / "run")
    root = export_bids(run_dir, tmp_path / "bids").out
    bp = mne_bids.BIDSPath(subject="03", task="dualthreshold", run=0, datatype="ieeg", root=root)
    raw = _read_raw(bp)
    assert "lfp" not in raw.ch_names and set(raw.get_channel_types()) == {"misc"}
    assert raw.info["sfreq"] == 50.0 and raw.n_times == 5
    assert (
        "no LFP logged"
        in json.loads(bp.copy().update(suffix="ieeg", extension=".json").fpath.read_text())[
            "TaskDescription"
        ]
    )
    assert "2 of 2 recordings have no LFP" in (root / "README").read_text()
    with pytest.raises(RecordingError, match="no LFP channel .*biomarker_measured \\(MISC\\)"):
        read_recording(bp.fpath)  # honest: no channel is an LFP
    rec = read_recording(bp.fpath, lfp_channels=["biomarker_true"])
    assert rec.sfreq == 50.0 and rec.lfp_units == ("n/a",)
    np.testing.assert_allclose(rec.lfp[0], 0.9, rtol=2e-7)
    with pynwb.NWBHDF5IO(str(export_nwb(run_dir, tmp_path / "nwb").out), "r") as io:
        assert "lfp" not in io.read().acquisition


def test_nwb_export_reads_back_with_pynwb_with_the_same_values(nwb_path, episodes):
    with pynwb.NWBHDF5IO(str(nwb_path), "r") as io:
        nwb = io.read()
        measured = nwb.acquisition["biomarker_measured"]
        applied = nwb.stimulus["stimulation_amplitude"]
        proposed = nwb.processing["control"]["stimulation_proposed"]
        estimate = nwb.processing["control"]["biomarker_estimate"]
        truth = nwb.processing["ground_truth"]["biomarker_true"]
        assert applied.unit == "mA" and proposed.unit == "mA" and measured.rate == 50.0
        table = nwb.intervals["episodes"].to_dataframe()
        inter = nwb.intervals["interventions"].to_dataframe()
        series = {
            "measured": measured.data[:],
            "estimate": estimate.data[:],
            "biomarker_true": truth.data[:],
            "applied_ma": applied.data[:],
            "proposed_ma": proposed.data[:],
        }
        lfp = nwb.acquisition["lfp"]  # a voltage on a (simulated) electrode
        assert isinstance(lfp, pynwb.ecephys.ElectricalSeries) and lfp.rate == LFP_RATE_HZ
        assert lfp.conversion == 1e-6 and lfp.electrodes.table["location"][0].startswith("sim")
        lfp_data = lfp.data[:, 0]
    assert len(lfp_data) == SPP * sum(ep.n_steps for ep in episodes)
    assert len(table) == len(episodes)
    for (_, row), ep in zip(table.iterrows(), episodes, strict=True):
        assert (row.controller, row.patient, row.episode) == ep.key
        assert row.n_steps == ep.n_steps and row.first_t_s == ep.t_s[0]
        j0 = round(row.start_time * 50.0)
        assert round(row.stop_time * 50.0) - j0 == ep.n_steps
        for attr, data in series.items():
            np.testing.assert_array_equal(data[j0 : j0 + ep.n_steps], getattr(ep, attr))  # float64
        # the LFP on the same timeline, at its rate
        np.testing.assert_array_equal(lfp_data[j0 * SPP : (j0 + ep.n_steps) * SPP], ep.lfp[0])
        mine = inter[(inter.controller == ep.controller) & (inter.patient == ep.patient)]
        assert mine.step.tolist() == np.flatnonzero(ep.intervened).tolist()
        assert mine.fallback.tolist() == [ep.fallback[k] or "" for k in mine.step]
        np.testing.assert_allclose(mine.start_time, (j0 + mine.step) / 50.0)
    assert len(inter) == sum(int(ep.intervened.sum()) for ep in episodes)


def _two_episode_run(run_dir: Path) -> Path:
    """A run log with two episodes and the shield's reasons, through RunRecorder."""
    with RunRecorder(run_dir, rerun=False) as rec:
        for episode in (0, 1):
            for k in range(5):
                rec.log_step(
                    "dual_threshold",
                    patient=3,
                    episode=episode,
                    t_s=(k + 1) * 0.02,
                    measured=1.0 + k,
                    estimate=1.0,
                    biomarker_true=0.9,
                    proposed_ma=[2.0 + k, 0.5],
                    applied_ma=[2.0, 0.5],
                    costs={"energy": 0.1},
                    intervened=k > 0,
                    distance_ma=float(k),
                    fallback=None,
                    lambdas=None,
                    reasons=["ramp_up", "upper"] if k > 0 else [],
                )
    return run_dir


def test_episodes_are_runs_and_patients_subjects_and_every_channel_is_exported(tmp_path):
    run_dir = _two_episode_run(tmp_path / "run")
    out = runner.invoke(app, ["export", str(run_dir), "--format", "bids"])
    assert out.exit_code == 0, out.output
    root = run_dir / "export" / "bids"
    assert out.stdout.strip().splitlines()[-1] == str(root)
    for episode in (0, 1):
        bp = mne_bids.BIDSPath(
            subject="03", task="dualthreshold", run=episode, datatype="ieeg", root=root
        )
        raw = _read_raw(bp)
        assert raw.ch_names[3:] == [
            "stimulation_amplitude_ch0",
            "stimulation_amplitude_ch1",
            "stimulation_proposed_ch0",
            "stimulation_proposed_ch1",
        ]
        np.testing.assert_allclose(
            raw.get_data(picks=["stimulation_proposed_ch0"])[0], 2.0 + np.arange(5)
        )
        events = _tsv(bp.copy().update(suffix="events", extension=".tsv").fpath)
        assert [r["reasons"] for r in events] == ["ramp_up;upper"] * 4
    out = runner.invoke(app, ["export", str(run_dir), "--format", "nwb"])
    assert out.exit_code == 0, out.output
    nwb_file = run_dir / "export" / "nwb" / "episodes.nwb"
    assert out.stdout.strip().splitlines()[-1] == str(nwb_file)
    with pynwb.NWBHDF5IO(str(nwb_file), "r") as io:
        nwb = io.read()
        assert nwb.stimulus["stimulation_amplitude"].data.shape == (10, 2)
        inter = nwb.intervals["interventions"].to_dataframe()
        assert inter.reasons.tolist() == ["ramp_up;upper"] * 8
        assert nwb.intervals["episodes"].to_dataframe().episode.tolist() == [0, 1]


def _one_error(out, *parts: str) -> str:
    assert out.exit_code == 2, out.output
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.stderr
    assert "Traceback" not in out.output
    for p in parts:
        assert p in lines[0], lines[0]
    return lines[0]


def test_user_errors_are_one_line_and_exit_2(tmp_path, run_dir):
    _one_error(
        runner.invoke(app, ["export", str(run_dir), "--format", "edf"]),
        "--format: 'edf' is not allowed (allowed: bids, nwb)",
    )
    _one_error(
        runner.invoke(app, ["export", str(tmp_path / "nope"), "--format", "nwb"]),
        "no such run directory",
    )
    _one_error(
        runner.invoke(app, ["export", str(tmp_path), "--format", "nwb"]),
        f"{tmp_path / 'episodes.mcap'}: no such file",
    )
    not_mcap = tmp_path / "bad"
    not_mcap.mkdir()
    (not_mcap / "episodes.mcap").write_text("hello")
    _one_error(runner.invoke(app, ["export", str(not_mcap), "--format", "bids"]), "not an MCAP")
    no_steps = tmp_path / "walker"
    with RunRecorder(no_steps, rerun=False) as rec:
        rec.log_episode("ppo_lag", 0, 0, {"return": 1.0})
    _one_error(
        runner.invoke(app, ["export", str(no_steps), "--format", "bids"]),
        "no logged evaluation steps",
    )
    out_dir = tmp_path / "taken"
    out_dir.mkdir()
    (out_dir / "mine.txt").write_text("keep me")
    _one_error(
        runner.invoke(app, ["export", str(run_dir), "--format", "bids", "--out", str(out_dir)]),
        "exists and is not empty (pass --overwrite",
    )
    _one_error(
        runner.invoke(
            app, ["export", str(run_dir), "--format", "bids", "--out", str(out_dir), "--overwrite"]
        ),
        "not a neuromod BIDS export",
    )
    assert (out_dir / "mine.txt").read_text() == "keep me"
    _one_error(runner.invoke(app, ["export", str(run_dir)]), "--format")
    with pytest.raises(EpisodesError, match="no such file"):
        load_episodes(tmp_path)


def test_an_export_is_replaced_only_with_overwrite(tmp_path):
    run_dir = _two_episode_run(tmp_path / "run")
    args = ["export", str(run_dir), "--format", "nwb"]
    assert runner.invoke(app, args).exit_code == 0
    _one_error(runner.invoke(app, args), "episodes.nwb: exists (pass --overwrite")
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0
    bids = ["export", str(run_dir), "--format", "bids"]
    assert runner.invoke(app, bids).exit_code == 0
    assert runner.invoke(app, [*bids, "--overwrite"]).exit_code == 0


@pytest.mark.parametrize(("fmt", "missing"), [("bids", "mne_bids"), ("nwb", "pynwb")])
def test_without_the_data_extra_the_error_says_how_to_install_it(
    fmt, missing, run_dir, tmp_path, monkeypatch
):
    monkeypatch.setitem(sys.modules, missing, None)  # import now raises ImportError
    out = tmp_path / "unused"
    _one_error(
        runner.invoke(app, ["export", str(run_dir), "--format", fmt, "--out", str(out)]),
        f"--format {fmt} needs {missing.replace('_', '-')}",
        "pip install 'neuromod[data]'",
    )


PY_NM_CONFLICT = (
    "py-neuromodulation is not installed: its release for Python 3.11 (0.1.3) imports "
    "pydantic.fields._FieldInfoInputs, which pydantic 2.14 removed, so it cannot share the "
    "dev environment (pydantic 2.14); .ci/run runs this test in an environment of its own "
    "(pip install 'neuromod[interop]')"
)


def _py_neuromodulation():
    """py-neuromodulation, or a skip that names why it cannot be imported here."""
    try:
        import py_neuromodulation
    except ImportError as e:
        import pydantic

        why = f"{PY_NM_CONFLICT} (here: pydantic {pydantic.VERSION}; {e})"
        if os.environ.get("NEUROMOD_REQUIRE_INTEROP"):  # .ci/run's interop stage: no skipping
            pytest.fail(why)
        pytest.skip(why)
    return py_neuromodulation


def test_py_neuromodulation_computes_features_on_the_exported_lfp(bids_root, episodes, tmp_path):
    """The Charité toolbox's own stream reads the exported LFP at its rate, as a DBS channel,
    and its Hjorth activity is the variance of each 200 ms window of that LFP."""
    nm = _py_neuromodulation()
    ep = next(e for e in episodes if e.controller == "cdbs")
    raw = _read_raw(_bids_path(bids_root, *ep.key))
    data = raw.get_data(picks=["lfp"])
    settings = nm.NMSettings.get_fast_compute()
    settings.features.disable_all()
    settings.features.raw_hjorth = True
    settings.features.fft = True
    settings.fft_settings.windowlength_ms = 200  # one feature window
    settings.preprocessing = []  # 500 Hz as exported: no resampling, no notch
    settings.postprocessing.feature_normalization = False
    settings.sampling_rate_features_hz = 10
    settings.segment_length_features_ms = 200  # 100 samples at 500 Hz
    channels = nm.utils.set_channels(
        ch_names=["lfp"],
        ch_types=raw.get_channel_types(picks=["lfp"]),
        reference=None,
        used_types=("dbs",),
        target_keywords=None,
    )
    stream = nm.Stream(
        sfreq=raw.info["sfreq"], channels=channels, data=data, settings=settings, verbose=False
    )
    features = stream.run(out_dir=str(tmp_path), save_csv=False, return_df=True)
    assert len(features) >= 8
    activity = features["lfp_RawHjorth_Activity"].to_numpy()
    ends = np.arange(len(features)) * 50 + 100  # each feature's window ends here (10 Hz)
    windows = [data[0, e - 100 : e] for e in ends if e <= data.shape[1]]
    clean = [k for k, w in enumerate(windows) if np.isfinite(w).all()]
    assert len(clean) >= 3  # windows without a dropout
    for k in clean:
        np.testing.assert_allclose(activity[k], np.var(windows[k]), rtol=1e-5)
    beta = [c for c in features.columns if c.startswith("lfp_fft_") and "beta" in c]
    assert beta and np.all(np.isfinite(features.loc[clean, beta].to_numpy()))


RUNNER_SCENARIO = """name = "lfp_log"
seed = 5
[patients]
model = "linear"
train = 2
held_out = 2
[sensor]
dropout = 0.1
[estimator]
calibration_s = 4.0
[evaluation]
episodes = 1
episode_s = 5.5
[outputs]
rerun = false
report = false
log_patients = 2
"""


def test_the_runner_logs_the_sensed_lfp_of_every_logged_step_and_export_writes_it(tmp_path):
    from neuromod.runner import run
    from neuromod.scenario import loads_scenario
    from neuromod.telemetry import LFP_TOPIC, STEP_TOPIC, read_mcap

    out = run(loads_scenario(RUNNER_SCENARIO), tmp_path / "run").run_dir
    msgs = list(read_mcap(out / "episodes.mcap", topics=[STEP_TOPIC, LFP_TOPIC]))
    steps = [m for t, m in msgs if t == STEP_TOPIC]
    lfps = [m for t, m in msgs if t == LFP_TOPIC]
    key = ("controller", "patient", "episode", "step")
    assert [tuple(m[k] for k in key) for m in lfps] == [tuple(m[k] for k in key) for m in steps]
    assert {m["unit"] for m in lfps} == {"a.u."}  # the linear model's own units
    episodes = load_episodes(out)
    for ep in episodes:
        spp = round(ep.dt_s * ep.lfp_rate_hz)
        assert ep.lfp.shape == (1, ep.n_steps * spp)
        lost = np.isnan(ep.lfp[0]).reshape(ep.n_steps, spp).all(axis=1)
        np.testing.assert_array_equal(lost, np.isnan(ep.measured))  # a dropout loses both
    assert any(np.isnan(ep.measured).any() for ep in episodes)
    root = export_bids(out, tmp_path / "bids").out
    channels = _tsv(next(root.rglob("sub-00_task-cdbs_run-0_channels.tsv")))
    lfp = next(r for r in channels if r["name"] == "lfp")
    assert lfp["type"] == "DBS" and lfp["units"] == "n/a" and "not volts" in lfp["description"]
    with pynwb.NWBHDF5IO(str(export_nwb(out, tmp_path / "nwb").out), "r") as io:
        series = io.read().acquisition["lfp"]
        assert type(series) is pynwb.TimeSeries and series.unit == "a.u."  # not a voltage
    # Read back, the model-unit LFP stays in its units (mne-bids calls a DBS channel volts).
    ep = next(e for e in episodes if e.key == ("dual_threshold", 0, 0))
    vhdr = next(root.rglob("sub-00_task-dualthreshold_run-0_ieeg.vhdr"))
    rec = read_recording(vhdr)
    assert rec.lfp_units == ("n/a",)
    np.testing.assert_allclose(rec.lfp[0], ep.lfp[0], rtol=1e-6, atol=1e-6, equal_nan=True)
    # ... and replays: the run's own sensed LFP through the device side again, open loop.
    scenario = tmp_path / "lfp_log.toml"
    scenario.write_text(RUNNER_SCENARIO)
    replayed = tmp_path / "replayed"
    args = ["replay", str(vhdr), "--scenario", str(scenario), "--out", str(replayed)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    summary = json.loads((replayed / "summary.json").read_text())
    assert summary["recording"]["replay_unit"] == "n/a" and not summary["outcome_observed"]
    assert summary["recording"]["channel_types"] == ["dbs"]

    quiet = RUNNER_SCENARIO.replace("log_patients = 2", "log_patients = 2\nlog_lfp = false")
    out = run(loads_scenario(quiet), tmp_path / "quiet").run_dir
    assert not list(read_mcap(out / "episodes.mcap", topics=[LFP_TOPIC]))
    assert all(ep.lfp is None for ep in load_episodes(out))


def _lfp_run(run_dir: Path, steps: int, lfp_steps) -> Path:
    with RunRecorder(run_dir, rerun=False) as rec:
        for k in range(steps):
            rec.log_step("pi", 0, 0, (k + 1) * 0.02, 1.0, 1.0, 1.0, [1.0], [1.0], {}, False, 0.0)
            if k in lfp_steps:
                rec.log_lfp("pi", 0, 0, k * 0.02, np.full(10, float(k)), 500.0)
    return run_dir


def test_a_killed_runs_last_step_without_its_lfp_is_cut_and_a_gap_is_an_error(tmp_path):
    (ep,) = load_episodes(_lfp_run(tmp_path / "killed", 6, range(5)))
    assert ep.n_steps == 5 and ep.lfp.shape == (1, 50) and ep.t_s[-1] == pytest.approx(0.1)
    np.testing.assert_array_equal(ep.lfp[0], np.repeat(np.arange(5.0), 10))
    with pytest.raises(EpisodesError, match="LFP does not cover its steps .*sample 20 of 60"):
        load_episodes(_lfp_run(tmp_path / "gap", 6, [0, 1, 3, 4, 5]))
