"""The Epileptor: recurring seizures, the acute and chronic stimulation effects, line length, seeding."""

from __future__ import annotations

import numpy as np
import pytest

import patient_models
from patient_models.epileptor import Epileptor

WINDOW_STEPS = 6000  # 120 s at 20 ms: >= 2 seizure cycles from any starting phase
N = 5
DETECT = 20.0  # line-length detection threshold (LFP units / s): baseline ~6, onset ~30+
BURST = 10  # periods of stimulation per detection (200 ms, as responsive devices do)


def _run(model, responsive: bool, n_steps: int = WINDOW_STEPS, amp: float = 2.0) -> dict:
    """Run with no stimulation, or a responsive detector: a burst after each detection."""
    n = model.n_patients
    z = model.reset()
    left = np.zeros(n, dtype=int)
    out = {k: np.zeros((n_steps, n)) for k in ("z", "truth", "seizure", "amp")}
    for i in range(n_steps):
        a = np.where(left > 0, amp, 0.0) if responsive else np.zeros(n)
        left = np.maximum(left - 1, 0)
        z = model.step(a[:, None])
        detected = np.nan_to_num(z[:, 0]) > DETECT
        left = np.where(detected & (left == 0), BURST, left)
        out["z"][i], out["truth"][i] = z[:, 0], model.truth.biomarker[:, 0]
        out["seizure"][i], out["amp"][i] = model.truth.extra["seizure"], a
    out["seizure"] = out["seizure"].astype(bool)
    return out


def _episodes(seizure: np.ndarray, dt_s: float = 0.02) -> list[list[tuple[float, float]]]:
    """Per patient, (onset_s, duration_s) of each seizure that starts and ends in the window."""
    eps = []
    for k in range(seizure.shape[1]):
        d = np.diff(np.r_[0, seizure[:, k].astype(int), 0])
        on, off = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        eps.append([(a * dt_s, (b - a) * dt_s) for a, b in zip(on, off, strict=True) if a > 0])
    return eps


@pytest.fixture(scope="module")
def off():
    return _run(patient_models.make("epileptor", n_patients=N, seed=0), responsive=False)


def test_seizures_recur_and_last_tens_of_seconds_at_default_parameters(off):
    for k, eps in enumerate(_episodes(off["seizure"])):
        onsets = [t for t, _ in eps]
        assert len(onsets) >= 2, (k, eps)
        full = [d for t, d in eps if t + d < WINDOW_STEPS * 0.02 - 0.1]
        assert all(10.0 < d < 60.0 for d in full), (k, eps)
        assert all(20.0 < b - a < 120.0 for a, b in zip(onsets[:-1], onsets[1:], strict=True)), (
            k,
            eps,
        )
    burden = off["seizure"].mean()
    assert 0.3 < burden < 0.7


def test_line_length_rises_during_seizures_in_truth_and_in_the_measurement(off):
    sz = off["seizure"]
    early = np.zeros_like(sz)
    for k, eps in enumerate(_episodes(sz)):
        for t, _ in eps:
            i = int(round(t / 0.02))
            early[i : i + 150, k] = True  # the first 3 s, when a detector must fire
    for key in ("truth", "z"):
        x = off[key]
        assert np.nanmean(x[early & sz]) > 3.0 * np.nanmean(x[~sz]), key
        assert np.nanmean(x[sz]) > 1.5 * np.nanmean(x[~sz]), key
    assert np.percentile(off["z"][~sz], 99) < DETECT < np.nanmean(off["z"][early & sz])


def test_the_acute_effect_shortens_seizures_without_ending_them(off):
    """Chronic effect off: responsive bursts shorten each seizure, they do not abort it."""
    acute = _run(patient_models.make("epileptor", n_patients=N, seed=0, chronic_x0_shift=0.0), True)
    dur_off = [np.median([d for _, d in e]) for e in _episodes(off["seizure"])]
    dur_on = [np.median([d for _, d in e]) for e in _episodes(acute["seizure"])]
    for k in range(N):
        assert 0.4 * dur_off[k] < dur_on[k] < 0.9 * dur_off[k], (k, dur_on, dur_off)
    # It came early: each seizure is first stimulated within 2 s of its onset.
    for k, eps in enumerate(_episodes(acute["seizure"])):
        for t, _ in eps:
            i = int(round(t / 0.02))
            assert acute["amp"][i : i + 100, k].any(), (k, t)


def test_the_chronic_effect_grows_with_time_and_never_abolishes_seizures():
    """Continuous stimulation: the burden falls over minutes as the excitability x0 falls."""
    kw = dict(n_patients=6, seed=11, variability=True)
    n_steps = 12_000  # 240 s
    m = patient_models.make("epileptor", **kw)
    a = _run(patient_models.make("epileptor", **kw), responsive=False, n_steps=n_steps)
    m.reset()
    plast, seizure = np.zeros((n_steps, 6)), np.zeros((n_steps, 6), dtype=bool)
    for i in range(n_steps):
        m.step(2.0)
        plast[i], seizure[i] = m.truth.extra["plasticity"], m.truth.extra["seizure"]
    assert np.all(np.diff(plast, axis=0) >= 0) and np.all(plast[-1] > 0.95)
    tau_steps = int(round(m.params["chronic_tau_s"][0] / m.dt_s))
    assert np.all(np.abs(plast[tau_steps] - (1 - np.exp(-1))) < 0.15), plast[tau_steps]
    np.testing.assert_allclose(
        m.truth.extra["excitability"], m.params["x0"] - m.params["chronic_x0_shift"] * plast[-1]
    )
    half = n_steps // 2
    early = 1.0 - seizure[:3000].mean() / a["seizure"][:3000].mean()  # first minute
    late = 1.0 - seizure[half:].mean() / a["seizure"][half:].mean()  # last two minutes
    assert 0.1 < early < late < 0.95, (early, late)
    assert seizure[half:].mean(axis=0).mean() > 0.03  # the cohort still has seizures


def test_a_low_duty_cycle_reaches_most_of_the_chronic_effect():
    """The dose-response saturates: 1 s on in 4 s reaches >= 90 % of continuous plasticity."""
    m_cont = patient_models.make("epileptor", n_patients=2, seed=5)
    m_duty = patient_models.make("epileptor", n_patients=2, seed=5)
    m_cont.reset(), m_duty.reset()
    for i in range(10_000):
        m_cont.step(2.0)
        m_duty.step(2.0 if i % 200 < 50 else 0.0)
    p_cont, p_duty = m_cont.truth.extra["plasticity"], m_duty.truth.extra["plasticity"]
    assert np.all(p_duty >= 0.9 * p_cont) and np.all(p_duty < p_cont)
    # Below the recruitment threshold there is no dose at all.
    m_sub = patient_models.make("epileptor", n_patients=2, seed=5)
    m_sub.reset()
    for _ in range(500):
        m_sub.step(0.9 * m_sub.params["stim_threshold_ma"][0])
    np.testing.assert_array_equal(m_sub.truth.extra["plasticity"], [0.0, 0.0])


def test_stimulation_of_a_resting_patient_acts_only_through_the_chronic_effect():
    def pair(**kw):
        m_off = patient_models.make("epileptor", n_patients=6, seed=2, **kw)
        m_on = patient_models.make("epileptor", n_patients=6, seed=2, **kw)
        m_off.reset(), m_on.reset()
        return m_off, m_on

    m_off, m_on = pair(chronic_x0_shift=0.0)
    rest = m_off.truth.extra["z"] > 3.3  # far from onset: stays on the rest branch for > 1 s
    assert rest.any()
    for _ in range(50):
        m_off.step(0.0), m_on.step(3.0)
        np.testing.assert_array_equal(m_on.truth.lfp[rest], m_off.truth.lfp[rest])
    m_off, m_on = pair()
    for _ in range(50):
        m_off.step(0.0), m_on.step(3.0)
    assert np.all(m_on.truth.extra["plasticity"] > 0)
    assert np.all(m_on.truth.extra["excitability"] < m_off.truth.extra["excitability"])
    assert np.all(np.abs(m_on.truth.lfp[rest] - m_off.truth.lfp[rest]) < 0.05)


def test_same_seed_same_trajectory_and_other_seeds_differ():
    def trace(seed):
        m = patient_models.make("epileptor", n_patients=3, seed=seed, variability=True)
        m.reset()
        return np.array([m.step(np.full((3, 1), 2.0 * (i % 7 == 0))) for i in range(200)])

    np.testing.assert_array_equal(trace(4), trace(4))
    assert not np.allclose(trace(4), trace(5))


def test_a_patient_alone_behaves_as_inside_the_batch():
    batch = patient_models.cohort("epileptor", 3, seed=7)
    alone = [patient_models.cohort("epileptor", 1, seed=7, patient_ids=[k]) for k in range(3)]
    batch.reset()
    for m in alone:
        m.reset()
    amps = np.array([0.0, 1.0, 2.5])
    for i in range(150):
        a = amps * (i % 20 < 5)
        zb = batch.step(a[:, None])
        for k, m in enumerate(alone):
            zk = m.step([[a[k]]])
            np.testing.assert_array_equal(m.truth.lfp[0], batch.truth.lfp[k])
            np.testing.assert_array_equal(m.truth.extra["z"][0], batch.truth.extra["z"][k])
            np.testing.assert_allclose(zk[0], zb[k], rtol=1e-12, atol=1e-12)


def test_parameters_side_effect_threshold_and_info():
    m = patient_models.make("epileptor", n_patients=2, seed=0)
    assert isinstance(m, Epileptor)
    assert m.params["r"][0] == 0.00035 and m.params["x0"][0] == -1.6
    assert m.params["I_ext1"][0] == 3.1 and m.params["I_ext2"][0] == 0.45
    np.testing.assert_array_equal(m.side_effect_threshold_ma, [2.2, 2.2])
    info = m.info()
    assert info["biomarker_names"] == ["line_length"] and info["samples_per_period"] == 10
    assert np.all(np.isnan(info["band_hz"]))
    c = patient_models.cohort("epileptor", 300, seed=1)
    th = c.side_effect_threshold_ma
    assert th.min() >= 1.2 and th.max() <= 3.5
    assert th.mean() == pytest.approx(2.2, abs=0.06) and th.std() == pytest.approx(0.3, abs=0.05)
    assert np.ptp(c.params["x0"]) > 0.1 and np.all(np.abs(c.params["x0"] + 1.6) <= 0.2)
    with pytest.raises(ValueError, match="unknown parameter"):
        patient_models.make("epileptor", x_0=-1.5)


def test_time_scale_sets_the_seizure_length_in_seconds():
    m = patient_models.make("epileptor", n_patients=2, seed=0, time_scale=80.0)
    eps = _episodes(_run(m, responsive=False, n_steps=2000)["seizure"])
    for e in eps:
        assert len(e) >= 2
        assert all(5.0 < d < 20.0 for t, d in e if t + d < 39.0), e


def test_any_amplitude_keeps_the_dynamics_finite():
    m = patient_models.make("epileptor", n_patients=3, seed=0, variability=True)
    m.reset()
    for i in range(300):
        z = m.step(np.full((3, 1), 1e6 if i % 40 < 20 else 0.0))
        assert np.all(np.isfinite(z)) and np.all(np.isfinite(m.truth.lfp))
