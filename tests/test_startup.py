"""No start-up artefact: an episode starts where the calibration left the patient.

A sensing stimulator's filters run before an episode starts, so the first periods' biomarker
estimate is the untreated level the calibration measured, not a band-power filter rising from
zero or an identified model's stationary level; no controller then reacts to the first
periods.
"""

import numpy as np
import pytest

from neuromod.loop import PatientLoop
from patient_models import Sensor

FIRST = 4  # periods: the length of the old start-up transient


@pytest.mark.parametrize("model", ["pavlides", "kuramoto", "epileptor", "linear"])
def test_first_estimates_lie_in_the_calibrations_range(model):
    sensor = Sensor(snr_db=10.0, dropout=0.05, artifact_gain=0.2)
    loop = PatientLoop(model, n_patients=4, seed=3, cohort=True, sensor=sensor, calibration_s=20.0)
    lo, hi = loop.calibration_range.T
    assert np.all(np.isfinite(lo)) and np.all(hi > lo)
    for episode_seed in (1000, 1001):
        est = [loop.reset(seed=episode_seed)[:, 0]]
        meas = []
        for _ in range(FIRST - 1):
            obs, _, _, info = loop.step(np.zeros((loop.n, loop.limits.n_channels)))
            est.append(obs[:, 0])
            meas.append(info["measured"] / loop.level_off)
        est = np.asarray(est)  # (periods, n), in units of the untreated level
        assert np.all((est >= lo) & (est <= hi)), (model, est.min(axis=0), lo, est.max(axis=0), hi)
        # ... and it follows what the device measures from the first period on, rather than
        # sitting at a prior while the measurement says otherwise.
        gap = np.abs(est[1:] - np.asarray(meas))
        assert np.nanmedian(gap) < 0.25, (model, gap)


def test_scoring_starts_from_the_untreated_level():
    """The ground truth's band power is settled too: a patient's first periods are scored at
    its untreated beta, not as suppression by a filter rising from zero (it was near 0)."""
    loop = PatientLoop("pavlides", n_patients=6, seed=0, cohort=True, calibration_s=8.0)
    loop.reset(seed=1000)
    first = []
    for _ in range(3):
        _, _, _, info = loop.step(np.zeros((loop.n, loop.limits.n_channels)))
        first.append(info["biomarker_norm"])
    assert 0.6 < float(np.mean(first)) < 1.6, np.mean(first, axis=0)
