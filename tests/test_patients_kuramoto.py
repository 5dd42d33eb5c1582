"""The spatial Kuramoto model of DBS-Gym env0: construction, dynamics, stimulation, protocol."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

import patient_models
from patient_models import kuramoto as kur
from patient_models.kuramoto import SpatialKuramoto


def _run(model, amplitude, n_steps):
    """Step ``n_steps`` periods; return the true biomarker (steps, n) and clean LFP (n, samples)."""
    bm, lfp = [], []
    for _ in range(n_steps):
        model.step(amplitude)
        bm.append(model.truth.biomarker[:, 0])
        lfp.append(model.truth.lfp)
    return np.array(bm), np.concatenate(lfp, axis=1)


@pytest.fixture(scope="module")
def off_and_on():
    """Nominal patients from 4 initial states, unstimulated and under 3 mA continuous DBS.

    1 s after the burn-in is discarded as transient, then 3 s are recorded.
    """
    ids = [0, 1, 2, 3]
    m = patient_models.make("kuramoto", n_patients=8, seed=0, patient_ids=ids + ids)
    m.reset()
    amp = np.repeat([0.0, SpatialKuramoto.reference_amplitude_ma], 4)[:, None]
    _run(m, amp, round(1.0 / m.dt_s))
    r, r_locus = [], []
    bm, lfp = [], []
    for _ in range(round(3.0 / m.dt_s)):
        m.step(amp)
        bm.append(m.truth.biomarker[:, 0])
        lfp.append(m.truth.lfp)
        r.append(m.truth.extra["order_parameter"])
        r_locus.append(m.truth.extra["locus_order_parameter"])
    return {
        "model": m,
        "beta": np.array(bm),
        "lfp": np.concatenate(lfp, axis=1),
        "R": np.mean(r, axis=0),
        "R_locus": np.mean(r_locus, axis=0),
    }


def test_model_is_registered_with_dbsgym_step_and_low_beta_band():
    assert "kuramoto" in patient_models.available()
    m = patient_models.make("kuramoto", n_patients=2, seed=0, burn_in_s=0.1)
    assert isinstance(m, SpatialKuramoto)
    assert m.dt_s == pytest.approx(0.009)  # one DBS-Gym step: 0.15 + 0.75 units
    assert m.samples_per_period == 9
    assert m.reference_amplitude_ma == 3.0
    np.testing.assert_allclose(m.band_hz(), [[12.5, 21.0]] * 2)
    np.testing.assert_allclose(m.side_effect_threshold_ma, 2.2)
    z = m.reset()
    assert z.shape == (2, 1) and np.all(np.isfinite(z)) and np.all(z > 0)
    assert m.truth.lfp.shape == m.lfp.shape == (2, 9)
    assert m.truth.symptom.shape == (2,)


def test_grid_kernel_and_locus_follow_dbsgym_env0():
    pos = kur.grid_positions()
    assert pos.shape == (512, 3)
    # DBS-Gym's contact [4, 3, 4] is flat index 64*4 + 8*3 + 4 = 284 -> position (3, 4, 4).
    np.testing.assert_array_equal(pos[284], [3, 4, 4])
    np.testing.assert_array_equal(pos[292], [4, 4, 4])  # the locus centre [4, 4, 4]
    w = kur.coupling_matrix()
    assert w.min() == pytest.approx(np.cos(0.7 * np.sqrt(3)))  # opposite corners, d = 1.21
    np.testing.assert_allclose(np.diag(w), 1.0)
    locus = kur.locus_mask()
    assert locus.sum() == 27  # the 3x3x3 block round the centre
    assert np.all(np.abs(pos[locus] - 4).max(axis=1) <= 1)


def test_natural_frequencies_are_a_broadband_population_with_a_beta_locus():
    w = kur.natural_frequencies(seed=7, locus_hz=17.0)
    hz = w / kur.HZ_TO_RAD_PER_UNIT
    locus = kur.locus_mask()
    assert np.all((hz[locus] >= 16.0) & (hz[locus] <= 18.0))
    assert np.all((hz[~locus] > 0.0) & (hz[~locus] <= 30.0))
    # The polynomial density peaks near 2.5 and 20 Hz and dips near 5-8 Hz.
    many = np.concatenate([kur.natural_frequencies(s, 17.0)[~locus] for s in range(20)])
    counts, _ = np.histogram(many / kur.HZ_TO_RAD_PER_UNIT, bins=[0, 3, 6, 9, 18, 21, 30])
    dens = counts / np.diff([0, 3, 6, 9, 18, 21, 30])
    assert dens[4] > dens[3] > dens[1] and dens[0] > dens[1]
    np.testing.assert_array_equal(w, kur.natural_frequencies(seed=7, locus_hz=17.0))


def test_stimulation_conductance_falls_with_distance_from_the_contact():
    m = patient_models.make("kuramoto", n_patients=1, seed=0, burn_in_s=0.0)
    g = m.stim_conductance[0]
    assert g[284] == 1.0  # at the contact
    assert g.min() == pytest.approx(1 - 0.1 * np.sqrt(48))  # DBS-Gym: min 0.307, all 512 driven
    d = np.linalg.norm(kur.grid_positions() - [3, 4, 4], axis=1)
    np.testing.assert_allclose(g, np.maximum(1 - 0.1 * d, 0))
    # 3 mA is DBS-Gym's full action: pulse amplitude 5 times the conductance.
    np.testing.assert_allclose(m._drive_per_ma[0] * 3.0, 5.0 * g)


def test_low_rank_coupling_matches_the_direct_pairwise_sum():
    m = patient_models.make("kuramoto", n_patients=2, seed=0, burn_in_s=0.0)
    theta = np.random.default_rng(1).uniform(0, 2 * np.pi, (2, 512))
    w = kur.coupling_matrix()
    direct = 0.52 / 512 * np.sum(w[None] * np.sin(theta[:, None, :] - theta[:, :, None]), axis=2)
    np.testing.assert_allclose(m._coupling(theta)[0], direct, rtol=0, atol=1e-13)


def test_unstimulated_beta_locus_synchronizes_while_the_population_stays_incoherent(off_and_on):
    r_locus, r = off_and_on["R_locus"][:4], off_and_on["R"][:4]
    # 27 random phases give R ~ 0.17; the locus is partially locked, the broadband is not.
    assert np.all(r_locus > 0.3), r_locus
    assert np.all(r < 0.2), r
    # Stimulation breaks the locus's synchrony.
    assert np.all(off_and_on["R_locus"][4:] < r_locus)


def test_unstimulated_lfp_spectrum_is_dominated_by_low_beta(off_and_on):
    m = off_and_on["model"]
    f, p = signal.welch(off_and_on["lfp"][:4], m.lfp_rate_hz, nperseg=1024)
    peak = f[np.argmax(p, axis=1)]
    assert np.all((peak >= 12.5) & (peak <= 21.0)), peak
    beta = (f >= 12.5) & (f <= 21.0)
    share = p[:, beta].sum(axis=1) / p[:, f > 1].sum(axis=1)
    assert np.all(share > 0.5), share


def test_full_continuous_stimulation_leaves_beta_near_20_percent_of_off(off_and_on):
    beta = off_and_on["beta"].mean(axis=0)
    ratio = beta[4:].sum() / beta[:4].sum()
    assert 0.10 < ratio < 0.35, ratio  # DBS-Gym env0 publishes 19.8 %
    # DBS-Gym's own FFT measure of the same recordings agrees.
    fft = kur.fft_band_power(off_and_on["lfp"], off_and_on["model"].lfp_rate_hz)
    assert 0.05 < fft[4:].sum() / fft[:4].sum() < 0.35
    # ... and so does DBS-Gym's evaluation measure (band-pass 12-30 Hz, smoothed spectrum,
    # summed over 12.5-21 Hz), the one the published 19.8 % is in.
    ev = off_and_on["model"].offline_beta(off_and_on["lfp"])
    assert ev.shape == (8,) and np.all(ev > 0)
    assert 0.05 < ev[4:].sum() / ev[:4].sum() < 0.35
    # The symptom is beta relative to the patient's unstimulated reference.
    sym = off_and_on["model"].truth.symptom
    assert np.all(sym[4:] < 1.0)


def test_halving_the_integration_step_changes_the_biomarker_under_one_percent():
    runs = []
    for h in (0.75, 0.375):
        m = patient_models.make(
            "kuramoto", n_patients=2, seed=3, variability=True, substep_units=h, burn_in_s=1.0
        )
        m.reset()
        amp = np.array([[0.0], [3.0]])
        bm = []
        for k in range(round(2.0 / m.dt_s)):
            m.step(amp * (k % 50 < 25))  # switch stimulation on and off every 225 ms
            bm.append(m.truth.biomarker[:, 0])
        runs.append(np.array(bm))
    coarse, fine = runs
    assert np.max(np.abs(coarse - fine) / fine) < 0.01
    np.testing.assert_allclose(coarse.mean(axis=0), fine.mean(axis=0), rtol=0.01)


def test_same_seed_gives_bit_identical_trajectories():
    out = []
    for _ in range(2):
        m = patient_models.cohort("kuramoto", 2, seed=11, burn_in_s=0.3)
        z0 = m.reset()
        bm, lfp = _run(m, [[1.5], [3.0]], 30)
        out.append((z0, bm, lfp, m.lfp.copy()))
    for a, b in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(a, b)
    m = patient_models.cohort("kuramoto", 2, seed=12, burn_in_s=0.3)
    m.reset()
    assert not np.array_equal(_run(m, [[1.5], [3.0]], 30)[0], out[0][1])


@pytest.mark.parametrize("variability", [False, True])
def test_batch_equals_one_by_one(variability):
    kw = {"variability": variability, "burn_in_s": 0.3}
    batch = patient_models.make("kuramoto", n_patients=3, seed=0, **kw)
    zb = [batch.reset()]
    amp = np.array([[0.0], [1.0], [3.0]])
    for _ in range(20):
        zb.append(batch.step(amp))
    zb = np.array(zb)[:, :, 0]
    for k in range(3):
        one = patient_models.make("kuramoto", n_patients=1, seed=0, patient_ids=[k], **kw)
        zk = [one.reset()]
        for _ in range(20):
            zk.append(one.step(amp[k : k + 1]))
        np.testing.assert_allclose(np.array(zk)[:, 0, 0], zb[:, k], rtol=1e-9)
        np.testing.assert_allclose(one.truth.lfp[0], batch.truth.lfp[k], rtol=1e-9, atol=1e-12)


def test_cohort_patients_differ():
    m = patient_models.cohort("kuramoto", 4, seed=0, burn_in_s=0.0)
    for key in ("K", "locus_hz", "electrode_x", "omega_seed", "side_effect_threshold_ma"):
        assert len(np.unique(m.params[key])) == 4, key
    assert np.all((m.side_effect_threshold_ma >= 1.2) & (m.side_effect_threshold_ma <= 3.5))
    assert not np.allclose(m.omega[0], m.omega[1])
    assert not np.allclose(m.stim_conductance[0], m.stim_conductance[1])
    nominal = patient_models.make("kuramoto", n_patients=2, seed=0, burn_in_s=0.0)
    np.testing.assert_array_equal(nominal.omega[0], nominal.omega[1])
    other = patient_models.cohort("kuramoto", 4, seed=1, burn_in_s=0.0)
    assert not np.allclose(other.params["K"], m.params["K"])


def _pulse_on_time(t_units):
    """Pulse-on time (units) of the 0.15-on / 0.75-off train in [0, t_units]."""
    cycles, rem = divmod(t_units, 0.9)
    return cycles * 0.15 + min(rem, 0.15)


def test_pulse_train_keeps_its_own_clock_for_any_control_period():
    # Uncoupled (K = 0) each phase advances by omega t plus the drive times the pulse-on time.
    for dt_s in (0.009, 0.02, 0.004):
        m = patient_models.make("kuramoto", n_patients=1, seed=0, K=0.0, dt_s=dt_s, burn_in_s=0)
        m.reset()  # one unstimulated period
        theta0 = m._theta.copy()
        n = round(0.18 / dt_s)
        for _ in range(n):
            m.step([[2.0]])
        t0, t1 = dt_s * 100, (n + 1) * dt_s * 100
        on = _pulse_on_time(t1) - _pulse_on_time(t0)
        expect = theta0 + m.omega * (t1 - t0) + m._drive_per_ma * 2.0 * on
        diff = np.angle(np.exp(1j * (m._theta - expect)))
        assert np.max(np.abs(diff)) < 1e-9, dt_s


def test_a_two_cycle_period_equals_two_one_cycle_periods():
    short = patient_models.make("kuramoto", n_patients=1, seed=0, burn_in_s=0.09)
    long = patient_models.make("kuramoto", n_patients=1, seed=0, burn_in_s=0.09, dt_s=0.018)
    short.reset()
    short.step([[0.0]])  # the long model's reset step covers two short periods
    long.reset()
    lfp_short = []
    for _ in range(20):
        short.step([[3.0]])
        lfp_short.append(short.truth.lfp)
    lfp_long = []
    for _ in range(10):
        long.step([[3.0]])
        lfp_long.append(long.truth.lfp)
    np.testing.assert_allclose(
        np.concatenate(lfp_short, axis=1), np.concatenate(lfp_long, axis=1), rtol=0, atol=1e-11
    )


def test_lfp_reference_and_sensed_biomarker_come_from_the_burn_in():
    m = patient_models.make(
        "kuramoto", n_patients=2, seed=0, sensor=patient_models.Sensor(snr_db=10)
    )
    m.reset()
    assert np.all((m.lfp_ref_rms > 0.02) & (m.lfp_ref_rms < 0.2))
    z, x = [], []
    for _ in range(100):
        z.append(m.step([[0.0], [0.0]])[:, 0])
        x.append(m.truth.biomarker[:, 0])
    z, x = np.array(z), np.array(x)
    # Band-limited white noise at 10 dB adds a little power; the two track each other.
    assert np.corrcoef(z[:, 0], x[:, 0])[0, 1] > 0.9
    assert np.all(z.mean(axis=0) > x.mean(axis=0))


def test_one_contact_only_and_validated_options():
    with pytest.raises(ValueError, match="n_channels"):
        patient_models.make("kuramoto", n_channels=2, burn_in_s=0)
    with pytest.raises(ValueError, match="substep"):
        patient_models.make("kuramoto", substep_units=0.0)
    with pytest.raises(ValueError, match="unknown parameter"):
        patient_models.make("kuramoto", burn_in_s=0, not_a_parameter=1.0)


def test_module_imports_only_numpy_scipy_and_patient_models():
    tree = ast.parse(Path(kur.__file__).read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            roots.add(node.module.split(".")[0])
    assert roots <= {
        "__future__",
        "math",
        "functools",
        "typing",
        "numpy",
        "scipy",
        "patient_models",
    }


def test_omega_per_seed_draws_a_realization_per_patient_and_seed_as_dbs_gym_does():
    """DBS-Gym draws new natural frequencies for every seed; with omega_per_seed = 1 a
    nominal patient does too, from (seed, patient) alone (so batches equal single patients),
    while omega_per_seed = 0 keeps the one nominal realization."""
    fixed = [patient_models.make("kuramoto", n_patients=2, seed=s) for s in (0, 1)]
    np.testing.assert_array_equal(fixed[0].omega[0], fixed[1].omega[1])
    drawn = [
        patient_models.make("kuramoto", n_patients=2, seed=s, omega_per_seed=1.0) for s in (0, 1)
    ]
    assert not np.allclose(drawn[0].omega[0], drawn[0].omega[1])
    assert not np.allclose(drawn[0].omega[0], drawn[1].omega[0])
    alone = patient_models.make(
        "kuramoto", n_patients=1, seed=1, patient_ids=[1], omega_per_seed=1.0
    )
    np.testing.assert_array_equal(alone.omega[0], drawn[1].omega[1])


def _duty(m, periods: int = 200) -> float:
    on = total = 0.0
    cyc = 0.0
    for _ in range(periods):
        plan = m._plan(cyc)
        on += sum(h for h, o in zip(plan["h"], plan["on"], strict=True) if o)
        total += sum(plan["h"])
        cyc = plan["next_cyc"]
    return on / total


def test_the_pulse_train_can_follow_dbs_gyms_grid_as_run():
    """pulse_units / pause_units set the train (DBS-Gym as run: 0.1125 of 0.8125 units on
    average): a mean duty of 13.8 % against the configured 16.7 %, so less drive per mA."""
    default = patient_models.make("kuramoto", n_patients=1, seed=0)
    assert _duty(default) == pytest.approx(0.15 / 0.9, abs=1e-3)
    m = patient_models.make("kuramoto", n_patients=1, seed=0, pulse_units=0.1125, pause_units=0.70)
    assert (m.pulse_units, m.pause_units) == (0.1125, 0.70)
    assert _duty(m) == pytest.approx(0.1125 / 0.8125, abs=2e-3)
    with pytest.raises(ValueError, match="pulse_units"):
        patient_models.make("kuramoto", n_patients=1, pulse_units=0.0)
