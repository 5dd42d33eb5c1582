"""The protocol every patient model keeps: shapes, truth, sensor, seeding, errors, the doc example.

Parametrized over the built-in models; a model not (yet) present is skipped.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import patient_models
from patient_models import Sensor

ROOT = Path(__file__).resolve().parents[1]
BUILTIN = ("epileptor", "kuramoto", "linear", "pavlides")
MODELS = sorted(set(BUILTIN) | set(patient_models.available()))
INFO_KEYS = {
    "name",
    "description",
    "biomarker_names",
    "biomarker_unit",
    "dt_s",
    "lfp_rate_hz",
    "samples_per_period",
    "n_patients",
    "n_channels",
    "band_hz",
}
N = 3  # patients per model: enough for batch behaviour, cheap for the slow models
RATE_STEPS = 1200  # periods for the sensor-rate test (x N patients draws)


@pytest.fixture(params=MODELS)
def name(request) -> str:
    if request.param not in patient_models.available():
        pytest.skip(f"model {request.param!r} not present")
    return request.param


def _amplitudes(model, n_steps: int) -> np.ndarray:
    """A fixed on/off pattern at the model's reference amplitude, (steps, n, channels)."""
    on = (np.arange(n_steps) // 7) % 3 == 0
    a = np.zeros((n_steps, model.n_patients, model.n_channels))
    a[on] = model.reference_amplitude_ma
    return a


def _trace(model, n_steps: int) -> dict[str, list]:
    """Reset and step under ``_amplitudes``; collect z, sensed LFP and every truth field."""
    out = {"z": [model.reset()], "lfp": [model.lfp.copy()], "truth": [model.truth]}
    for a in _amplitudes(model, n_steps):
        out["z"].append(model.step(a))
        out["lfp"].append(model.lfp.copy())
        out["truth"].append(model.truth)
    return out


def _truth_equal(t1, t2) -> None:
    np.testing.assert_array_equal(t1.biomarker, t2.biomarker)
    np.testing.assert_array_equal(t1.lfp, t2.lfp)
    if t1.symptom is None:
        assert t2.symptom is None
    else:
        np.testing.assert_array_equal(t1.symptom, t2.symptom)
    assert sorted(t1.extra) == sorted(t2.extra)
    for k in t1.extra:
        np.testing.assert_array_equal(t1.extra[k], t2.extra[k])


_RUNS: dict[str, dict] = {}
NOISY = Sensor(snr_db=0.0, dropout=0.3, artifact_rate=0.3, artifact_gain=1.0)


def _runs(name: str) -> dict:
    """Three cohort runs of one model, shared by the tests below (resets are slow for some).

    ``a`` and ``again``: the same seed and sensor; ``noisy``: the same seed, a bad sensor.
    """
    if name not in _RUNS:
        kw = dict(n_patients=N, seed=3, variability=True)
        runs = {
            "a": patient_models.make(name, **kw),
            "again": patient_models.make(name, **kw),
            "noisy": patient_models.make(name, sensor=NOISY, **kw),
        }
        _RUNS[name] = {k: (m, _trace(m, 40)) for k, m in runs.items()}
    return _RUNS[name]


def test_step_shapes_truth_fields_and_info(name):
    m, run = _runs(name)["a"]
    nb, spp = m.n_biomarkers, m.samples_per_period
    assert spp == round(m.dt_s * m.lfp_rate_hz)
    for z, lfp, t in zip(run["z"], run["lfp"], run["truth"], strict=True):
        assert z.shape == (N, nb) and np.all(np.isfinite(z))
        assert lfp.shape == (N, spp) and np.all(np.isfinite(lfp))
        assert t.biomarker.shape == (N, nb) and np.all(np.isfinite(t.biomarker))
        assert t.lfp.shape == (N, spp) and np.all(np.isfinite(t.lfp))
        assert t.symptom is None or np.shape(t.symptom) == (N,)
        assert t.dropout.shape == t.artifact.shape == (N,)
        assert t.dropout.dtype == t.artifact.dtype == bool
        for key, v in t.extra.items():
            assert np.shape(v)[0] == N, key
    info = m.info()
    assert INFO_KEYS <= set(info)
    assert info["name"] == name and info["n_patients"] == N
    assert len(info["biomarker_names"]) == nb
    assert np.shape(info["band_hz"]) == (N, 2)
    assert m.side_effect_threshold_ma.shape == (N,)
    assert m.lfp_ref_rms.shape == (N,) and np.all(m.lfp_ref_rms > 0)
    assert m.reference_amplitude_ma > 0
    np.testing.assert_array_equal(m.patient_ids, np.arange(N))


def test_dropouts_and_artifacts_appear_at_the_sensor_rates(name):
    sensor = Sensor(dropout=0.1, artifact_rate=0.05)
    m = patient_models.make(name, n_patients=N, seed=1, sensor=sensor)
    m.reset()
    z, drop, art, dev = [], [], [], []
    for _ in range(RATE_STEPS):
        z.append(m.step(np.zeros((N, m.n_channels))))
        t = m.truth
        drop.append(t.dropout)
        art.append(t.artifact)
        # How far the sensed LFP strays from the clean one, in reference RMS.
        dev.append(np.max(np.abs(m.lfp - t.lfp), axis=1) / m.lfp_ref_rms)
    z, drop, art, dev = np.array(z), np.array(drop), np.array(art), np.array(dev)
    n = drop.size
    nan_rows = np.all(np.isnan(z), axis=2)
    np.testing.assert_array_equal(nan_rows, drop)  # NaN exactly where the period was lost
    assert not np.any(np.isnan(z[~drop]))
    assert np.isnan(z).mean() == pytest.approx(0.1, abs=4 * np.sqrt(0.1 * 0.9 / n))
    assert art.mean() == pytest.approx(0.05, abs=4 * np.sqrt(0.05 * 0.95 / n))
    seen = ~drop
    # Transients stand far above the measurement noise (sd 0.1 reference RMS at 20 dB).
    assert np.median(dev[art & seen]) > 5 * np.percentile(dev[~art & seen], 99)


def test_truth_never_contains_sensor_noise(name):
    (_, a), (_, b) = _runs(name)["a"], _runs(name)["noisy"]
    for t1, t2 in zip(a["truth"], b["truth"], strict=True):
        _truth_equal(t1, t2)
    assert not np.allclose(np.nan_to_num(a["lfp"]), np.nan_to_num(b["lfp"]))


def test_same_seed_same_run_bit_for_bit_and_reset_seed_reproduces(name):
    (_, a), (_, b) = _runs(name)["a"], _runs(name)["again"]
    np.testing.assert_array_equal(np.array(a["z"]), np.array(b["z"]))
    np.testing.assert_array_equal(np.array(a["lfp"]), np.array(b["lfp"]))
    for t1, t2 in zip(a["truth"], b["truth"], strict=True):
        _truth_equal(t1, t2)
    other = patient_models.cohort(name, 1, seed=4, patient_ids=[0])
    c = _trace(other, 40)
    assert not np.array_equal(np.array(a["lfp"])[:, :1], np.array(c["lfp"]))
    first = [other.reset(seed=9)] + [other.step(0.0) for _ in range(20)]
    again = [other.reset(seed=9)] + [other.step(0.0) for _ in range(20)]
    np.testing.assert_array_equal(np.array(first), np.array(again))


def test_a_patient_alone_equals_the_same_patient_in_a_batch(name):
    batch, a = _runs(name)["a"]
    k = N - 1
    alone = patient_models.cohort(name, 1, seed=3, patient_ids=[k])
    b = _trace(alone, 40)
    for ta, tb in zip(a["truth"], b["truth"], strict=True):
        np.testing.assert_allclose(tb.lfp[0], ta.lfp[k], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(tb.biomarker[0], ta.biomarker[k], rtol=1e-9, atol=1e-12)
    for pname, v in batch.params.items():
        np.testing.assert_array_equal(alone.params[pname][0], v[k], err_msg=pname)


def test_bad_amplitudes_raise(name):
    m, _ = _runs(name)["a"]
    c = m.n_channels
    for bad in (np.zeros((N + 1, c)), np.zeros((N, c + 1)), np.zeros((N, c, 1))):
        with pytest.raises(ValueError, match="shape"):
            m.step(bad)
    for value in (np.nan, np.inf, -1.0):
        a = np.zeros((N, c))
        a[0, 0] = value
        with pytest.raises(ValueError, match="finite and non-negative"):
            m.step(a)
    with pytest.raises(ValueError, match="unknown parameter"):
        patient_models.make(name, not_a_parameter=1.0)


def test_unknown_model_names_the_available_ones():
    with pytest.raises(ValueError, match="available"):
        patient_models.make("no_such_model")


# ---- the worked example in docs/patient_models.md ----------------------------------------
def _doc_example() -> str:
    """The first python code block under "Adding your own model" in the docs."""
    text = (ROOT / "docs" / "patient_models.md").read_text()
    section = text.split("## Adding your own model", 1)
    assert len(section) == 2, "docs/patient_models.md lost its 'Adding your own model' section"
    m = re.search(r"```python\n(.*?)```", section[1], re.S)
    assert m, "no python code block in the 'Adding your own model' section"
    return m.group(1)


def test_the_doc_example_model_runs_and_follows_the_protocol(monkeypatch):
    # Register into a copy, so the example does not leak into other tests' available().
    monkeypatch.setattr(patient_models, "_REGISTRY", dict(patient_models._REGISTRY))
    namespace: dict = {"__name__": "doc_example"}
    exec(compile(_doc_example(), "docs/patient_models.md", "exec"), namespace)
    assert "damped_beta" in patient_models.available()
    m = patient_models.make("damped_beta", n_patients=N, seed=0)
    a = _trace(m, 40)
    assert np.array(a["z"]).shape == (41, N, m.n_biomarkers)
    assert np.all(np.isfinite(np.array(a["z"])))
    b = _trace(patient_models.make("damped_beta", n_patients=N, seed=0), 40)
    np.testing.assert_array_equal(np.array(a["z"]), np.array(b["z"]))
    c = patient_models.cohort("damped_beta", N, seed=1)
    assert np.ptp(c.band_hz()[:, 0]) > 0
    # Stimulation lowers its beta power, as the doc says.
    power = {}
    for amp in (0.0, m.reference_amplitude_ma):
        m.reset(seed=1)
        power[amp] = np.mean([m.step(amp) for _ in range(150)][25:])
    assert power[m.reference_amplitude_ma] < 0.5 * power[0.0]


def test_param_scale_moves_every_patient_and_keeps_the_cohorts_spread():
    """A shifted population for robustness checks: each patient's drawn value times the
    factor; unknown names and non-positive factors are refused."""
    import patient_models

    base = patient_models.make("pavlides", n_patients=4, seed=3, variability=True)
    moved = patient_models.make(
        "pavlides", n_patients=4, seed=3, variability=True, param_scale={"C": 1.3}
    )
    np.testing.assert_allclose(moved.params["C"], 1.3 * base.params["C"])
    assert np.std(base.params["C"]) > 0
    np.testing.assert_array_equal(moved.params["Str"], base.params["Str"])
    with pytest.raises(ValueError, match="unknown parameter"):
        patient_models.make("pavlides", n_patients=1, param_scale={"nope": 2.0})
    with pytest.raises(ValueError, match="param_scale.C"):
        patient_models.make("pavlides", n_patients=1, param_scale={"C": 0.0})
