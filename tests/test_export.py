"""`neuromod export`: a run's logged episodes as iEEG-BIDS and NWB that mne-bids and pynwb
read back with the same values; user errors are one line and exit 2."""

import csv
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_report import make_run  # a real episodes.mcap through RunRecorder, in ~1 s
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


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """Six controllers x two patients x one episode of 60 steps: dropouts (NaN measured),
    non-finite proposals (shield fallbacks) and interventions."""
    return make_run(tmp_path_factory.mktemp("runs") / "synthetic", n_patients=2, steps=STEPS)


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


def test_bids_export_reads_back_with_mne_bids_with_the_same_values(bids_root, episodes):
    for ep in episodes:
        raw = _read_raw(_bids_path(bids_root, ep.controller, ep.patient, ep.episode))
        c = ep.n_channels
        names = ["biomarker_measured", "biomarker_estimate", "biomarker_true"]
        names += [f"stimulation_amplitude_ch{i}" for i in range(c)]
        names += [f"stimulation_proposed_ch{i}" for i in range(c)]
        assert raw.ch_names == names and set(raw.get_channel_types()) == {"misc"}
        assert raw.info["sfreq"] == 50.0 and raw.n_times == ep.n_steps
        want = np.vstack(
            [ep.measured, ep.estimate, ep.biomarker_true, ep.applied_ma.T, ep.proposed_ma.T]
        )
        got = raw.get_data()
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        # BrainVision float32: the values to float32 precision.
        np.testing.assert_allclose(got, want, rtol=2e-7, atol=1e-7, equal_nan=True)
        steps = np.flatnonzero(ep.intervened)
        assert list(raw.annotations.description) == ["intervention"] * len(steps)
        np.testing.assert_allclose(raw.annotations.onset, steps / 50.0, atol=1e-9)
        np.testing.assert_allclose(raw.annotations.duration, 0.02, atol=1e-9)
        if len(steps):
            events = _tsv(
                _bids_path(bids_root, *ep.key).update(suffix="events", extension=".tsv").fpath
            )
            assert [int(r["sample"]) for r in events] == steps.tolist()
            assert [r["fallback"] for r in events] == [ep.fallback[k] or "n/a" for k in steps]
            for r, k in zip(events, steps, strict=True):
                assert float(r["distance_ma"]) == pytest.approx(ep.distance_ma[k], rel=1e-9)


def test_bids_export_says_what_each_channel_is(bids_root):
    channels = _tsv(next(bids_root.rglob("sub-00_task-ppolag_run-0_channels.tsv")))
    assert {r["type"] for r in channels} == {"MISC"}
    units = {r["name"]: r["units"] for r in channels}
    assert units["biomarker_measured"] == "n/a" and units["stimulation_amplitude_ch0"] == "mA"
    measured = next(r for r in channels if r["name"] == "biomarker_measured")
    assert "Not the raw LFP" in measured["description"]
    sidecar = json.loads(next(bids_root.rglob("sub-00_task-ppolag_run-0_ieeg.json")).read_text())
    assert sidecar["MiscChannelCount"] == 5 and sidecar["SEEGChannelCount"] == 0
    assert "'ppo_lag'" in sidecar["TaskDescription"]
    description = json.loads((bids_root / "dataset_description.json").read_text())
    assert description["GeneratedBy"][0]["Name"] == "neuromod"
    assert "raw LFP is not logged" in (bids_root / "README").read_text()
    tasks = sorted(p.name for p in bids_root.rglob("*_ieeg.vhdr"))
    assert len(tasks) == 12 and "sub-01_task-dualthreshold_run-0_ieeg.vhdr" in tasks


def test_the_bids_export_reads_through_read_recording_only_with_the_signal_named(
    bids_root, episodes
):
    ep = episodes[-1]
    vhdr = _bids_path(bids_root, *ep.key).fpath
    with pytest.raises(RecordingError, match="no LFP channel .*biomarker_measured \\(MISC\\)"):
        read_recording(vhdr)  # honest: no channel is an LFP
    rec = read_recording(vhdr, lfp_channels=["biomarker_true"])
    assert rec.sfreq == 50.0 and rec.lfp_units == ("n/a",)
    np.testing.assert_allclose(rec.lfp[0], ep.biomarker_true, rtol=2e-7)
    assert rec.stim_names == ("stimulation_amplitude_ch0",)  # by the naming convention
    np.testing.assert_allclose(rec.stim_ma[0], ep.applied_ma[:, 0], rtol=2e-7, atol=1e-7)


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
    assert len(table) == len(episodes)
    for (_, row), ep in zip(table.iterrows(), episodes, strict=True):
        assert (row.controller, row.patient, row.episode) == ep.key
        assert row.n_steps == ep.n_steps and row.first_t_s == ep.t_s[0]
        j0 = round(row.start_time * 50.0)
        assert round(row.stop_time * 50.0) - j0 == ep.n_steps
        for attr, data in series.items():
            np.testing.assert_array_equal(data[j0 : j0 + ep.n_steps], getattr(ep, attr))  # float64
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
    "py-neuromodulation is not in the dev extra: its latest release (0.1.3) imports "
    "pydantic.fields._FieldInfoInputs, which pydantic 2.14 removed, so it needs pydantic < 2.14 "
    "(undeclared: it asks for pydantic >= 2.7.3), which neuromod does not pin"
)


def _py_neuromodulation():
    """py-neuromodulation, or a skip that names why it cannot be imported here."""
    try:
        import py_neuromodulation
    except ImportError as e:
        import pydantic

        pytest.skip(f"{PY_NM_CONFLICT} (here: pydantic {pydantic.VERSION}; {e})")
    return py_neuromodulation


def test_py_neuromodulation_computes_features_on_the_bids_export(bids_root, episodes, tmp_path):
    nm = _py_neuromodulation()
    ep = episodes[0]
    raw = _read_raw(_bids_path(bids_root, *ep.key))
    picks = ["biomarker_estimate", "biomarker_true"]  # no dropouts (NaN) in these
    data = raw.get_data(picks=picks)
    settings = nm.NMSettings.get_fast_compute()
    settings.features.disable_all()
    settings.features.raw_hjorth = True
    settings.preprocessing = []  # 50 Hz: no resampling to 1 kHz, no notch at the line
    settings.postprocessing.feature_normalization = False
    settings.sampling_rate_features_hz = 10
    settings.segment_length_features_ms = 200  # 10 samples at the control rate
    channels = nm.utils.set_channels(
        ch_names=picks,
        ch_types=["misc", "misc"],
        reference=None,
        used_types=("misc",),
        target_keywords=None,
    )
    stream = nm.Stream(
        sfreq=raw.info["sfreq"], channels=channels, data=data, settings=settings, verbose=False
    )
    features = stream.run(out_dir=str(tmp_path), save_csv=False, return_df=True)
    assert len(features) >= 4
    activity = features["biomarker_true_RawHjorth_Activity"].to_numpy()
    assert np.all(np.isfinite(activity))
    # Hjorth activity is the variance of the window that ends at the feature's time.
    np.testing.assert_allclose(activity[-1], np.var(data[1, -10:]), rtol=1e-5)
