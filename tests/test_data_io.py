"""Reading recordings: iEEG-BIDS (mne-bids) and NWB (pynwb) files made here with those
libraries read back as a Recording with the same samples, rate, channel types and
stimulation; a recording without what is asked for is one RecordingError line."""

import csv
import datetime as dt
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

mne = pytest.importorskip("mne", reason="the data extra: pip install 'neuromod[data]'")
mne_bids = pytest.importorskip("mne_bids", reason="the data extra: pip install 'neuromod[data]'")
pynwb = pytest.importorskip("pynwb", reason="the data extra: pip install 'neuromod[data]'")
pytest.importorskip("pybv", reason="the data extra: pip install 'neuromod[data]'")

from neuromod.data import (  # noqa: E402
    MissingExtraError,
    RecordingError,
    read_bids,
    read_nwb,
    read_recording,
)

SFREQ = 1000.0
SECONDS = 20
N = int(SFREQ * SECONDS)


def _lfp() -> np.ndarray:
    """Two channels, volts: a 20 Hz beta rhythm (~20 uV) plus noise."""
    rng = np.random.default_rng(0)
    t = np.arange(N) / SFREQ
    beta = 20e-6 * np.sin(2 * np.pi * 20.0 * t)
    return np.vstack([beta, 0.5 * beta]) + 5e-6 * rng.standard_normal((2, N))


def _stim_ma() -> np.ndarray:
    """2.5 mA in the odd 2-s blocks, 0 else."""
    return np.where((np.arange(N) // 2000) % 2 == 1, 2.5, 0.0)


def _write_bids(
    root: Path,
    *,
    subject: str = "01",
    task: str = "rest",
    run: int = 1,
    stim_name: str | None = "stimulation_amplitude",
    events: bool = True,
) -> Path:
    """An iEEG-BIDS recording written by mne-bids: LFP_L, LFP_R (DBS, 1 kHz, 20 s), a
    stimulation amplitude channel in mA (MISC) and 'stimulation' events with their amplitude."""
    names, types, rows = ["LFP_L", "LFP_R"], ["dbs", "dbs"], [_lfp()]
    if stim_name is not None:
        names.append(stim_name)
        types.append("misc")
        rows.append(_stim_ma()[None, :])
    raw = mne.io.RawArray(np.vstack(rows), mne.create_info(names, SFREQ, types), verbose="error")
    kwargs = {}
    if events:
        onsets = np.arange(2.0, SECONDS, 4.0)
        raw.set_annotations(mne.Annotations(onsets, 2.0, ["stimulation"] * len(onsets)))
        import pandas as pd

        kwargs = dict(
            event_metadata=pd.DataFrame(
                {"trial_type": ["stimulation"] * len(onsets), "amplitude_ma": 2.5}
            ),
            extra_columns_descriptions={
                "trial_type": "stimulation on",
                "amplitude_ma": "stimulation amplitude, mA",
            },
        )
    bp = mne_bids.BIDSPath(subject=subject, task=task, run=run, datatype="ieeg", root=root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mne_bids.write_raw_bids(
            raw,
            bp,
            format="BrainVision",
            allow_preload=True,
            overwrite=True,
            verbose="error",
            **kwargs,
        )
    return bp.fpath


@pytest.fixture(scope="module")
def bids_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bids")
    _write_bids(root)
    return root


def test_bids_reader_reads_the_lfp_its_rate_types_and_the_stimulation(bids_root):
    rec = read_recording(bids_root)
    assert rec.format == "bids"
    assert rec.ch_names == ("LFP_L", "LFP_R") and rec.ch_types == ("dbs", "dbs")
    assert rec.lfp_units == ("V", "V") and rec.sfreq == SFREQ
    assert rec.lfp.shape == (2, N) and rec.n_times == N and rec.duration_s == SECONDS
    # BrainVision float32 at 0.1 uV resolution: well below a nanovolt here.
    np.testing.assert_allclose(rec.lfp, _lfp(), rtol=0, atol=1e-10)
    assert rec.stim_names == ("stimulation_amplitude",)
    np.testing.assert_allclose(rec.stim_ma, _stim_ma()[None, :], atol=1e-6)
    np.testing.assert_allclose(rec.stim_times_s, rec.times_s)
    assert [e.onset_s for e in rec.stim_events] == [2.0, 6.0, 10.0, 14.0, 18.0]
    assert {(e.duration_s, e.amplitude_ma, e.description) for e in rec.stim_events} == {
        (2.0, 2.5, "stimulation")
    }
    assert rec.info["subject"] == "01" and rec.info["task"] == "rest" and rec.has_stimulation
    np.testing.assert_allclose(rec.stimulation_ma(), rec.stim_ma)


def test_bids_reader_finds_the_recording_from_any_path_inside_the_dataset(bids_root):
    vhdr = next(bids_root.rglob("*_ieeg.vhdr"))
    sidecar = next(bids_root.rglob("*_channels.tsv"))
    bp = mne_bids.BIDSPath(subject="01", task="rest", run=1, datatype="ieeg", root=bids_root)
    for source in (bids_root, bids_root / "sub-01", vhdr, sidecar, bp):
        rec = read_recording(source)
        assert rec.ch_names == ("LFP_L", "LFP_R"), source
        np.testing.assert_allclose(rec.lfp, _lfp(), atol=1e-10)


def test_channels_can_be_named_explicitly(tmp_path):
    _write_bids(tmp_path, stim_name="AMP", events=False)  # a name outside the convention
    auto = read_bids(tmp_path)
    assert not auto.has_stimulation and auto.stim_ma is None
    rec = read_bids(tmp_path, lfp_channels=["LFP_R"], stim_channel="AMP", require_stim=True)
    assert rec.ch_names == ("LFP_R",)
    np.testing.assert_allclose(rec.lfp[0], _lfp()[1], atol=1e-10)
    np.testing.assert_allclose(rec.stim_ma[0], _stim_ma(), atol=1e-6)
    with pytest.raises(RecordingError, match=r"no channel 'LFP_X' \(found: LFP_L \(DBS\)"):
        read_bids(tmp_path, lfp_channels=["LFP_X"])


def _retype(channels_tsv: Path, **types: str) -> None:
    with channels_tsv.open(newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields, rows = reader.fieldnames, list(reader)
    for r in rows:
        r["type"] = types.get(r["name"], r["type"])
    with channels_tsv.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, delimiter="\t", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def _one_line(e: pytest.ExceptionInfo) -> str:
    text = str(e.value)
    assert "\n" not in text
    return text


def test_a_recording_without_an_lfp_channel_is_one_line_naming_what_was_found(tmp_path):
    # mne-bids writes an ieeg recording only with an iEEG channel; another tool's
    # channels.tsv may type every channel otherwise.
    vhdr = _write_bids(tmp_path)
    _retype(next(tmp_path.rglob("*_channels.tsv")), LFP_L="EEG", LFP_R="MISC")
    with pytest.raises(RecordingError) as e:
        read_recording(vhdr)
    line = _one_line(e)
    assert line.startswith(str(vhdr)) and "no LFP channel" in line
    assert "SEEG, ECOG or DBS" in line and "LFP_L (EEG), LFP_R (MISC)" in line


def test_required_stimulation_that_is_missing_is_one_line(tmp_path):
    _write_bids(tmp_path, stim_name=None, events=False)
    rec = read_bids(tmp_path)  # fine when not required
    assert not rec.has_stimulation
    with pytest.raises(ValueError, match="no stimulation channel or events"):
        rec.stimulation_ma()
    with pytest.raises(RecordingError) as e:
        read_bids(tmp_path, require_stim=True)
    line = _one_line(e)
    assert "no stimulation (required" in line and "found channels: LFP_L (DBS), LFP_R (DBS)" in line


def test_several_recordings_must_be_told_apart(tmp_path):
    _write_bids(tmp_path, run=1)
    _write_bids(tmp_path, run=2, subject="02")
    with pytest.raises(RecordingError, match="2 iEEG recordings .* name one"):
        read_bids(tmp_path)
    assert read_bids(tmp_path, subject="02").info["subject"] == "02"
    assert read_bids(tmp_path / "sub-01").info["run"] == "1"
    with pytest.raises(RecordingError, match="no iEEG recording .*subject=03"):
        read_bids(tmp_path, subject="03")


def test_what_is_not_a_recording_is_one_line(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    fake = tmp_path / "fake.nwb"
    fake.write_bytes(b"not hdf5 at all")
    cases = [
        (text, "not a recording (allowed: an .nwb file, a BIDS root or a file inside one"),
        (tmp_path, "not a recording"),
        (fake, "not an NWB file pynwb can read"),
        (tmp_path / "missing.nwb", "no such file"),
        (tmp_path / "missing", "no such file or directory"),
    ]
    for path, text_ in cases:
        with pytest.raises(RecordingError) as e:
            read_recording(path)
        line = _one_line(e)
        assert line.startswith(str(path)) and text_ in line, line
    # An EEG dataset is BIDS, but holds no iEEG recording.
    eeg = tmp_path / "eeg"
    raw = mne.io.RawArray(np.zeros((1, 100)), mne.create_info(["Cz"], 100.0, "eeg"), verbose=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mne_bids.write_raw_bids(
            raw,
            mne_bids.BIDSPath(subject="01", task="x", datatype="eeg", root=eeg),
            format="BrainVision",
            allow_preload=True,
            verbose="error",
        )
    with pytest.raises(RecordingError, match="no iEEG recording"):
        read_recording(eeg)


# ---- NWB -------------------------------------------------------------------------------------
STIM_RATE = 100.0


def _write_nwb(
    path: Path,
    *,
    where: str = "acquisition",
    stim: str | None = "stimulation_amplitude",
    stim_unit: str = "mA",
    intervals: bool = True,
    extra_series: bool = False,
) -> Path:
    """An NWB file written by pynwb: an ElectricalSeries (2 electrodes, 1 kHz, 20 s, stored
    in uV with conversion 1e-6), a stimulation amplitude TimeSeries at 100 Hz in mA, and a
    'stimulation' TimeIntervals table with amplitude_ma."""
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
    from pynwb.ecephys import LFP, ElectricalSeries
    from pynwb.epoch import TimeIntervals

    nwb = NWBFile(
        session_description="synthetic",
        identifier="test",
        session_start_time=dt.datetime(2026, 1, 1, tzinfo=dt.UTC),
    )
    device = nwb.create_device(name="lead")
    group = nwb.create_electrode_group(
        name="stn", description="DBS lead", location="STN", device=device
    )
    nwb.add_electrode_column(name="label", description="channel name")
    nwb.add_electrode_column(name="type", description="BIDS channel type")
    for label in ("LFP_L", "LFP_R"):
        nwb.add_electrode(location="STN", group=group, label=label, type="DBS")
    region = nwb.create_electrode_table_region(region=[0, 1], description="both")

    def es(name: str) -> ElectricalSeries:
        return ElectricalSeries(
            name=name,
            data=(_lfp() * 1e6).T,
            electrodes=region,
            rate=SFREQ,
            starting_time=5.0,
            conversion=1e-6,
        )

    if where == "acquisition":
        nwb.add_acquisition(es("lfp"))
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # hdmf: the region's table joins the file below
            nwb.create_processing_module("ecephys", "LFP").add(LFP(electrical_series=es("lfp")))
    if extra_series:
        nwb.add_acquisition(es("raw_lfp"))
    if stim is not None:
        amp = _stim_ma()[:: int(SFREQ / STIM_RATE)]
        nwb.add_stimulus(
            TimeSeries(
                name=stim,
                data=amp,
                unit=stim_unit,
                rate=STIM_RATE,
                starting_time=5.0,
                description="stimulation amplitude",
            )
        )
    if intervals:
        table = TimeIntervals(name="stimulation", description="stimulation on")
        table.add_column(name="amplitude_ma", description="mA")
        for onset in np.arange(2.0, SECONDS, 4.0):
            table.add_interval(start_time=5.0 + onset, stop_time=7.0 + onset, amplitude_ma=2.5)
        nwb.add_time_intervals(table)
    with NWBHDF5IO(str(path), "w") as io:
        io.write(nwb)
    return path


def test_nwb_reader_reads_the_electrical_series_and_the_stimulation(tmp_path):
    path = _write_nwb(tmp_path / "rec.nwb")
    rec = read_recording(path)
    assert rec.format == "nwb" and rec.sfreq == SFREQ and rec.start_s == 5.0
    assert rec.ch_names == ("LFP_L", "LFP_R") and rec.ch_types == ("dbs", "dbs")
    assert rec.lfp_units == ("V", "V") and rec.info["lfp_series"] == "acquisition/lfp"
    np.testing.assert_allclose(rec.lfp, _lfp(), rtol=1e-12, atol=0)  # float64: exact
    assert rec.stim_names == ("stimulation_amplitude",)
    np.testing.assert_allclose(rec.stim_ma[0], _stim_ma()[::10])
    np.testing.assert_allclose(rec.stim_times_s, 5.0 + np.arange(2000) / STIM_RATE)
    # Held onto the LFP's clock: each 100 Hz sample covers ten LFP samples.
    np.testing.assert_allclose(rec.stimulation_ma()[0], _stim_ma())
    assert [(e.onset_s, e.duration_s, e.amplitude_ma) for e in rec.stim_events][:2] == [
        (7.0, 2.0, 2.5),
        (11.0, 2.0, 2.5),
    ]


def test_nwb_reader_takes_the_lfp_from_processing_ecephys_and_channels_by_name(tmp_path):
    path = _write_nwb(tmp_path / "rec.nwb", where="processing", stim=None, intervals=False)
    rec = read_nwb(path, lfp_channels=["LFP_R"])
    assert rec.info["lfp_series"] == "processing/ecephys/LFP/lfp" and rec.ch_names == ("LFP_R",)
    np.testing.assert_allclose(rec.lfp[0], _lfp()[1], rtol=1e-12)
    assert not rec.has_stimulation
    with pytest.raises(RecordingError) as e:
        read_nwb(path, require_stim=True)
    line = _one_line(e)
    assert "no stimulation (required" in line and "processing/ecephys/LFP/lfp" in line
    with pytest.raises(RecordingError, match=r"no channel 'C3' in .* \(found: LFP_L, LFP_R\)"):
        read_nwb(path, lfp_channels=["C3"])


def test_nwb_reader_asks_which_of_several_series_and_checks_units(tmp_path):
    path = _write_nwb(tmp_path / "two.nwb", extra_series=True)
    with pytest.raises(RecordingError, match="2 ElectricalSeries .* lfp_series='NAME'"):
        read_nwb(path)
    assert read_nwb(path, lfp_series="raw_lfp").info["lfp_series"] == "acquisition/raw_lfp"
    volts = _write_nwb(tmp_path / "volts.nwb", stim_unit="volts", intervals=False)
    with pytest.raises(RecordingError, match="'stimulus/stimulation_amplitude' is in volts, not"):
        read_nwb(volts)
    # Explicitly named: any TimeSeries, in its own unit; a TimeIntervals table as events.
    rec = read_nwb(
        path, lfp_series="stimulation_amplitude", stim_channel="stimulation", require_stim=True
    )
    assert rec.ch_types == ("misc",) and rec.lfp_units == ("mA",) and rec.stim_ma is None
    assert len(rec.stim_events) == 5


def test_an_nwb_file_without_lfp_is_one_line_naming_what_was_found(tmp_path):
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries

    nwb = NWBFile(
        session_description="x", identifier="x", session_start_time=dt.datetime.now(dt.UTC)
    )
    nwb.add_acquisition(TimeSeries(name="accel", data=np.zeros(10), unit="m/s^2", rate=10.0))
    path = tmp_path / "no_lfp.nwb"
    with NWBHDF5IO(str(path), "w") as io:
        io.write(nwb)
    with pytest.raises(RecordingError) as e:
        read_recording(path)
    line = _one_line(e)
    assert line.startswith(str(path)) and "no LFP (allowed: an ElectricalSeries" in line
    assert "found: acquisition/accel (TimeSeries)" in line


def test_a_missing_extra_says_how_to_install_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pynwb", None)  # import pynwb now raises ImportError
    with pytest.raises(MissingExtraError, match=r"reading NWB needs pynwb, .*neuromod\[data\]"):
        read_nwb(tmp_path / "x.nwb")
    monkeypatch.setitem(sys.modules, "mne_bids", None)
    with pytest.raises(MissingExtraError, match=r"needs mne-bids, which is not installed"):
        read_bids(tmp_path)
