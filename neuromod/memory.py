"""The device's memory of its own delivery: what the observation's memory entries are made of
(``memory = true``; :class:`neuromod.loop.PatientLoop` computes them in the simulation, the
device runtime (:mod:`neuromod.device.runtime`) from the same formulas on the device). Every
entry is a function of what the device itself commanded and detected, never of the patient.

No imports beyond the standard library and numpy: the torch-free runtime reads it.
"""

from __future__ import annotations

import math

import numpy as np

MEMORY_DOSE_TAU_S = (10.0, 60.0)
"""Horizons of the memory's dose entries, s: the applied total over the window's top total,
exponentially averaged (about the pathological rhythm's slow benefit, 40 s in the Epileptor
cohort's calibration, and a minute's budget)."""
MEMORY_DETECT_TAU_S = 30.0
"""Horizon of the memory's detection-rate entry, s."""
MEMORY_SINCE_CAP_S = 60.0
"""The memory's "time since" entries count periods up to this many seconds, and read
``min(t / MEMORY_SINCE_CAP_S, 1)``: 1 means "a minute or more ago" (also at an episode's start)."""
MEMORY_SINCE_CAP_PERIODS = 1e9
"""The period counters' own cap (the entry saturates at ``MEMORY_SINCE_CAP_S`` long before)."""
MEMORY_NAMES = ("dose_10s", "dose_60s", "since_stim_on")
"""The memory's entries without a detector (with one: ``MEMORY_DETECTOR_NAMES`` follow)."""
MEMORY_DETECTOR_NAMES = ("detect_rate_30s", "since_detect_onset")


def memory_rate(dt_s: float, tau_s: float) -> float:
    """The exponential average's weight per period, ``1 - exp(-dt / tau)``."""
    return -math.expm1(-float(dt_s) / float(tau_s))


def since_entry(periods, dt_s: float):
    """Period counters as the observation's "time since" entry: ``min(k dt / cap, 1)``."""
    return np.minimum(np.asarray(periods, float) * float(dt_s) / MEMORY_SINCE_CAP_S, 1.0)
