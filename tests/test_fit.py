"""`neuromod fit`: a LinearModel patient with known parameters, driven by a random
piecewise-constant amplitude, recorded to iEEG-BIDS (mne-bids) and NWB (pynwb); the fit
recovers its parameters within the tolerances docs/fit.md measured, predicts the held-out
segment better than persistence, writes a fit file a scenario names with
``patients.fitted``, and refuses what it cannot fit with one line."""

import datetime as dt
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

mne = pytest.importorskip("mne", reason="the data extra: pip install 'neuromod[data]'")
mne_bids = pytest.importorskip("mne_bids", reason="the data extra: pip install 'neuromod[data]'")
pytest.importorskip("pybv", reason="the data extra: pip install 'neuromod[data]'")

import patient_models  # noqa: E402
from neuromod.cli import app  # noqa: E402
from neuromod.data import RecordingError  # noqa: E402
from neuromod.fit import (  # noqa: E402
    FitError,
    band_power_per_period,
    fit_recording,
    load_fitted,
)
from neuromod.scenario import ScenarioError, loads_scenario  # noqa: E402
from patient_models.features import BandPower  # noqa: E402

runner = CliRunner()
DT = 0.02
SECONDS = 480.0
KNOWN = dict(
    mu=2.5,
    gain_per_ma=0.6,
    tau_stim_s=0.4,
    beta_hz=21.0,
    tau_slow_s=0.5,
    tau_fast_s=0.1,
    stationary_sd=0.5,
)
# Tolerances: measured over seeds 1-8 (docs/fit.md), with margin.
TOL_GAIN = 0.15  # measured |rel err| <= 0.074
TOL_TAU_STIM = 0.45  # measured |rel err| <= 0.36 (trades off with the AR(2) poles)
TOL_SD = 0.20  # measured |rel err| <= 0.09
TOL_MU = 0.15  # measured offset -0.09 .. +0.04 ln(uV^2): the band-power feature's bias
TOL_BETA_HZ = 0.2  # measured |err| <= 0.04 Hz


def _simulate(seed: int, seconds: float, stim: bool = True):
    """The sensed LFP (uV, 500 Hz) and the amplitude at the LFP rate (mA), and the noise."""
    model = patient_models.make("linear", n_patients=1, seed=seed, variability=False, **KNOWN)
    rng = np.random.default_rng(seed)
    n = int(round(seconds / DT))
    u = np.zeros(n)
    k = int(5.0 / DT)  # 5 s off first
    while stim and k < n:
        length = int(rng.uniform(1.0, 3.0) / DT)
        u[k : k + length] = rng.uniform(0.0, 3.0)
        k += length
    model.reset(seed=seed)
    lfp, amp, noise = [model.lfp[0].copy()], [0.0], []
    for k in range(n):
        model.step(np.array([[u[k]]]))
        lfp.append(model.lfp[0].copy())
        noise.append(model.lfp[0] - model.truth.lfp[0])
        amp.append(u[k])
    spp = model.samples_per_period
    ref = float(model.lfp_ref_rms[0])
    return np.concatenate(lfp), np.repeat(amp, spp), np.concatenate(noise), ref


def _write_bids(root: Path, lfp_uv: np.ndarray, amp_ma: np.ndarray | None) -> Path:
    names, types, rows = ["LFP"], ["dbs"], [lfp_uv[None, :] * 1e-6]  # volts
    if amp_ma is not None:
        names.append("stimulation_amplitude")
        types.append("misc")
        rows.append(amp_ma[None, :])
    raw = mne.io.RawArray(np.vstack(rows), mne.create_info(names, 500.0, types), verbose="error")
    bp = mne_bids.BIDSPath(subject="01", task="dbs", run=1, datatype="ieeg", root=root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mne_bids.write_raw_bids(
            raw, bp, format="BrainVision", allow_preload=True, overwrite=True, verbose="error"
        )
    return root


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    lfp, amp, noise, ref = _simulate(seed=3, seconds=SECONDS)
    root = _write_bids(tmp_path_factory.mktemp("bids"), lfp, amp)
    return root, lfp, amp, noise, ref


@pytest.fixture(scope="module")
def fitted(recording):
    return fit_recording(recording[0])


def test_the_simulated_recording_has_the_sensor_snr(recording):
    _, lfp, amp, noise, ref = recording
    snr_db = 10 * np.log10(ref**2 / np.mean(noise**2))
    assert abs(snr_db - 20.0) < 0.5  # the default sensor: 20 dB over the reference RMS
    assert amp.min() == 0.0 and 2.5 < amp.max() <= 3.0 and len(lfp) == len(amp)


def test_band_power_per_period_is_the_device_band_power():
    rng = np.random.default_rng(0)
    x = np.sin(2 * np.pi * 21 * np.arange(2000) / 500.0) + 0.3 * rng.standard_normal(2000)
    dev = BandPower(np.array([[18.5, 23.5]]), 500.0)
    want = np.log([dev(x[None, k : k + 10])[0, 0] for k in range(0, 2000, 10)])
    got = band_power_per_period(x, 500.0, (18.5, 23.5), 10)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_fit_recovers_the_known_patient(fitted):
    o = fitted.overrides
    assert fitted.model == "linear"
    assert abs(o["gain_per_ma"] / KNOWN["gain_per_ma"] - 1) < TOL_GAIN, o
    assert abs(o["tau_stim_s"] / KNOWN["tau_stim_s"] - 1) < TOL_TAU_STIM, o
    assert abs(o["stationary_sd"] / KNOWN["stationary_sd"] - 1) < TOL_SD, o
    assert abs(o["mu"] - KNOWN["mu"]) < TOL_MU, o
    assert abs(o["beta_hz"] - KNOWN["beta_hz"]) < TOL_BETA_HZ, o
    lo, hi = fitted.meta["band_hz"]
    assert hi - lo == pytest.approx(5.0) and lo < KNOWN["beta_hz"] < hi
    # every value inside the model's documented range, so a scenario accepts it
    patient_models.make("linear", n_patients=1, seed=0, **o)


def test_fit_beats_persistence_on_the_holdout(fitted):
    q = fitted.quality
    assert q["ratio_0.5s"] < 0.95 and q["ratio_2s"] < 0.8, q  # measured 0.78 and 0.55-0.62
    assert q["ratio_1step"] < 1.0, q  # measured 0.63-0.65
    for k, v in q.items():
        assert np.isfinite(v) and v >= 0, k


def test_fit_reads_nwb_too(recording, fitted, tmp_path):
    pynwb = pytest.importorskip("pynwb")
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
    from pynwb.ecephys import ElectricalSeries

    _, lfp, amp, _, _ = recording
    nwb = NWBFile(
        session_description="synthetic",
        identifier="fit",
        session_start_time=dt.datetime(2026, 1, 1, tzinfo=dt.UTC),
    )
    device = nwb.create_device(name="lead")
    group = nwb.create_electrode_group(name="stn", description="DBS", location="STN", device=device)
    nwb.add_electrode(location="STN", group=group)
    region = nwb.create_electrode_table_region(region=[0], description="lead")
    nwb.add_acquisition(
        ElectricalSeries(
            name="lfp", data=lfp[:, None], electrodes=region, rate=500.0, conversion=1e-6
        )
    )
    nwb.add_acquisition(TimeSeries(name="stimulation_amplitude", data=amp, unit="mA", rate=500.0))
    path = tmp_path / "fit.nwb"
    with NWBHDF5IO(str(path), "w") as io:
        io.write(nwb)
    assert pynwb is not None
    res = fit_recording(path)
    assert res.meta["format"] == "nwb"
    for k in ("gain_per_ma", "tau_stim_s", "mu", "beta_hz"):
        assert res.overrides[k] == pytest.approx(fitted.overrides[k], rel=0.02), k


def test_cli_writes_a_fit_file_that_a_scenario_names(recording, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = runner.invoke(app, ["fit", str(recording[0]), "--out", "patients/p01.toml"])
    assert out.exit_code == 0, out.output
    assert "fitted linear patient: mu = " in out.output
    assert "held-out RMSE    2s:" in out.output and "persistence" in out.output
    data = tomllib.loads(Path("patients/p01.toml").read_text())
    assert data["patients"]["model"] == "linear"
    assert set(data["patients"]["overrides"]) >= {"mu", "gain_per_ma", "tau_stim_s", "beta_hz"}
    fit = data["fit"]
    assert fit["kind"] == "neuromod-fit" and fit["lfp_channel"] == "LFP"
    assert fit["stim_channels"] == ["stimulation_amplitude"] and fit["holdout"] == 0.25
    assert fit["neuromod_version"] and fit["date"] and fit["source"].endswith(".vhdr")
    assert fit["quality"]["ratio_2s"] < 0.8
    model, over = load_fitted("patients/p01.toml")
    assert model == "linear" and over == data["patients"]["overrides"]

    base = 'name = "fit"\n[patients]\nmodel = "linear"\nfitted = "patients/p01.toml"\n'
    s = loads_scenario(base)
    assert dict(s.patients.overrides) == over
    s = loads_scenario(base + "overrides = { gain_per_ma = 1.0 }\n")
    assert s.patients.overrides["gain_per_ma"] == 1.0  # explicit overrides win
    assert s.patients.overrides["mu"] == over["mu"]
    # a run's scenario.toml (resolved, overrides written out) loads back to the same
    assert loads_scenario(s.resolved().to_toml()).patients.overrides == s.patients.overrides

    Path("not_fit.toml").write_text('[patients]\nmodel = "linear"\n')
    for fitted_path, model_name, want in [
        ("nope.toml", "linear", "patients.fitted: nope.toml: no such file"),
        ("not_fit.toml", "linear", "patients.fitted: not_fit.toml: not a fit file"),
        ("patients/p01.toml", "pavlides", "a fit of model 'linear', not 'pavlides'"),
    ]:
        text = f'name = "fit"\n[patients]\nmodel = "{model_name}"\nfitted = "{fitted_path}"\n'
        with pytest.raises(ScenarioError) as e:
            loads_scenario(text)
        assert any(want in line for line in e.value.lines()), e.value.lines()


def _one_line_error(args: list[str]) -> str:
    out = runner.invoke(app, ["fit", *args])
    assert out.exit_code == 2, out.output
    lines = out.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.output
    return lines[0]


def test_fit_refuses_a_recording_without_stimulation(tmp_path):
    lfp, _, _, _ = _simulate(seed=1, seconds=40.0, stim=False)
    root = _write_bids(tmp_path / "bids", lfp, None)
    with pytest.raises(RecordingError, match="no stimulation"):
        fit_recording(root)
    assert "no stimulation" in _one_line_error([str(root), "--out", str(tmp_path / "p.toml")])
    assert not (tmp_path / "p.toml").exists()


def test_fit_refuses_a_recording_too_short_for_the_holdout(tmp_path):
    lfp, amp, _, _ = _simulate(seed=1, seconds=30.0)
    root = _write_bids(tmp_path / "bids", lfp, amp)
    with pytest.raises(FitError, match="too short for a 0.25 holdout"):
        fit_recording(root)
    line = _one_line_error([str(root), "--out", str(tmp_path / "p.toml"), "--holdout", "0.5"])
    assert "too short for a 0.5 holdout" in line


def test_fit_refuses_other_models_and_bad_options(recording, tmp_path):
    root, out = str(recording[0]), str(tmp_path / "p.toml")
    line = _one_line_error([root, "--out", out, "--model", "pavlides"])
    assert line == "error: --model: 'pavlides': only linear is supported for now"
    assert "--holdout: 1.5 is not allowed" in _one_line_error(
        [root, "--out", out, "--holdout", "1.5"]
    )
    assert "--dt: 0.003 s is not a whole number of samples" in _one_line_error(
        [root, "--out", out, "--dt", "0.003"]
    )
    assert "no channel 'X'" in _one_line_error([root, "--out", out, "--lfp-channel", "X"])
