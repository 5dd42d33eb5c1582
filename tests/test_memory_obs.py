"""The observation's memory of the device's own delivery (``learner.memory``): computed from
what the device commanded and detected only, never from the patient's ground truth; the same
in the simulation and in the exported runtime."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from neuromod.loop import PatientLoop
from neuromod.memory import MEMORY_SINCE_CAP_S, memory_rate


def _commands(n: int, steps: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    on = rng.random((steps, n, 1)) < 0.3
    return rng.uniform(0.0, 2.0, (steps, n, 1)) * on


def _run(model: str, tamper: bool, steps: int = 250, **kw) -> list[np.ndarray]:
    """The observations of a loop under fixed commands; with ``tamper`` every period's ground
    truth is replaced by nonsense before the device computes anything from the period."""
    loop = PatientLoop(
        model, n_patients=3, seed=4, cohort=True, memory=True, calibration_s=10, **kw
    )
    if tamper:
        step = loop.patients.step
        rng = np.random.default_rng(99)

        def lying_step(u):
            z = step(u)
            t = loop.patients.truth
            extra = {k: ~np.asarray(v, bool) for k, v in t.extra.items()}
            loop.patients.truth = dataclasses.replace(
                t,
                biomarker=rng.uniform(0, 50, t.biomarker.shape),
                lfp=rng.normal(0, 9, t.lfp.shape),
                symptom=None if t.symptom is None else rng.uniform(0, 5, t.symptom.shape),
                extra=extra,
            )
            return z

        loop.patients.step = lying_step
    out = [loop.reset(seed=7)]
    for u in _commands(3, steps):
        obs, *_ = loop.step(u)
        out.append(obs)
    return out


@pytest.mark.parametrize(
    ("model", "kw"), [("pavlides", {}), ("epileptor", {"detector": {}})], ids=["pd", "epilepsy"]
)
def test_the_observation_is_unchanged_when_the_ground_truth_changes(model, kw):
    honest = _run(model, tamper=False, **kw)
    lied = _run(model, tamper=True, **kw)
    for a, b in zip(honest, lied, strict=True):
        assert np.array_equal(a, b)
    # A test that can fail: the memory entries move (dose rises and falls).
    mem = np.stack([o[:, -(3 if not kw else 5) :] for o in honest])
    assert np.ptp(mem[..., 0]) > 0.01 and np.ptp(mem[..., 2]) > 0.01


def test_the_dose_is_the_exponential_average_of_the_applied_total():
    loop = PatientLoop("pavlides", n_patients=1, seed=0, memory=True, calibration_s=10)
    loop.reset(seed=1)
    top = float(np.sum(loop.limits.upper_ma))
    a10, a60 = memory_rate(loop.dt_s, 10.0), memory_rate(loop.dt_s, 60.0)
    m10 = m60 = 0.0
    since = 1e9
    for u in _commands(1, 400, seed=3):
        obs, *_ = loop.step(u)
        x = float(u.sum()) / top
        m10, m60 = m10 + a10 * (x - m10), m60 + a60 * (x - m60)
        since = 0.0 if u.sum() > 0 else since + 1
        want = [m10, m60, min(since * loop.dt_s / MEMORY_SINCE_CAP_S, 1.0)]
        assert np.allclose(obs[0, -3:], want, rtol=0, atol=1e-6)


def test_memory_off_leaves_the_observation_as_it_was():
    a = PatientLoop("pavlides", n_patients=2, seed=0, calibration_s=10)
    b = PatientLoop("pavlides", n_patients=2, seed=0, memory=True, calibration_s=10)
    assert b.obs_dim == a.obs_dim + 3
    oa, ob = a.reset(seed=2), b.reset(seed=2)
    assert np.array_equal(oa, ob[:, : a.obs_dim])
