"""An event-triggered action for responsive stimulation (``learner.action = "burst"``): the
policy decides a burst, its amplitude and its length, only when the device's seizure
detector fires, the way a responsive neurostimulator works (Morrell 2011; Geller et al. 2017:
a programmed burst on each detection, a refractory time after it).

The policy acts every period, but its action is read only at a **decision**: a period whose
detection flag is up while no burst runs and the refractory time after the last one has
passed (and fewer than ``max_per_day`` bursts started in the last day). The action
``a = (a_1..a_C, a_d)`` in ``[-1, 1]^(C+1)`` is read around the clinic's responsive
program, so that ``a = 0`` is exactly the programmed burst:

    amplitude_c = top_c (c + a_c (1 - c))   if a_c >= 0,   top_c c (1 + a_c)   otherwise,
    duration    = D + a_d (D_max - D)       if a_d >= 0,   D + a_d (D - D_min) otherwise,

with ``top_c`` the patient's programmed upper limit (the window's top without programs),
``c`` the programmed amplitude's fraction of it (``amplitude_centre``, 1: RNS practice
programs the burst at the highest tolerated amplitude) and ``D`` the programmed burst length.
Between decisions the burst runs (its amplitude for its length) and then stimulation is off;
the stimulator's ramps shape both edges (the command moves toward the target inside the box
the shield allows, :func:`safety.feasible.within_bounds`). A decision is a
semi-Markov step (Sutton, Precup & Singh 1999, options): PPO-Lag takes its policy gradient
at the decision periods only (``info["decision"]``), while the critics learn every period.

numpy only: the env wrapper, the learned controller and the torch-free device runtime share
:class:`BurstSchedule`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

BURST = "burst"
"""The ``action_map`` kind of a policy acting on bursts at detections."""
DAY_S = 86_400.0


@dataclass(frozen=True)
class BurstConfig:
    """The programmed burst the action is read around, and its allowed range."""

    duration_s: float = 1.0
    """The programmed burst length D, s (``a_d = 0``)."""
    min_s: float = 0.2
    """The shortest burst the policy may ask for, s (``a_d = -1``)."""
    max_s: float = 4.0
    """The longest, s (``a_d = +1``)."""
    refractory_s: float = 2.0
    """After a burst ends, no decision (and no burst) for this long, s."""
    amplitude_centre: float = 1.0
    """The programmed amplitude as a fraction of the patient's upper limit (``a_c = 0``)."""
    max_per_day: int = 2000
    """At most this many bursts in any 24 h of device time."""

    def __post_init__(self) -> None:
        if not (0.0 < self.min_s <= self.duration_s <= self.max_s <= 60.0):
            raise ValueError(
                "burst: need 0 < min_s <= duration_s <= max_s <= 60 s, got "
                f"{self.min_s}, {self.duration_s}, {self.max_s}"
            )
        if not (0.0 <= self.refractory_s <= 3600.0):
            raise ValueError(f"burst.refractory_s: {self.refractory_s} (allowed: 0-3600 s)")
        if not (0.0 < self.amplitude_centre <= 1.0):
            raise ValueError(f"burst.amplitude_centre: {self.amplitude_centre} (allowed: (0, 1])")
        if not (1 <= int(self.max_per_day) <= 1_000_000):
            raise ValueError(f"burst.max_per_day: {self.max_per_day} (allowed: 1-1000000)")

    def as_dict(self) -> dict:
        return asdict(self)


def decode(
    action: np.ndarray, top_ma: np.ndarray, lower_ma: np.ndarray, cfg: BurstConfig, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(amplitude (n, C) mA, periods (n,) int)`` of the bursts the actions ask for (see the
    module docstring); a non-finite entry reads as 0 (the programmed burst)."""
    a = np.atleast_2d(np.asarray(action, dtype=np.float64))
    a = np.clip(np.where(np.isfinite(a), a, 0.0), -1.0, 1.0)
    amp_a, dur_a = a[:, :-1], a[:, -1]
    c = float(cfg.amplitude_centre)
    frac = np.where(amp_a >= 0.0, c + amp_a * (1.0 - c), c * (1.0 + amp_a))
    top = np.atleast_2d(np.asarray(top_ma, dtype=np.float64))
    lo = np.asarray(lower_ma, dtype=np.float64)
    amp = np.maximum(lo, frac * top)
    d = float(cfg.duration_s)
    dur = np.where(dur_a >= 0.0, d + dur_a * (cfg.max_s - d), d + dur_a * (d - cfg.min_s))
    periods = np.maximum(1, np.rint(dur / float(dt_s))).astype(np.int64)
    return amp, periods


class BurstSchedule:
    """Per patient: the burst running, its refractory time, the bursts of the last day."""

    def __init__(self, cfg: BurstConfig, dt_s: float, n_channels: int) -> None:
        self.cfg = cfg
        self.dt_s = float(dt_s)
        self.n_channels = int(n_channels)
        self.refractory_periods = int(round(cfg.refractory_s / self.dt_s))
        self.day_periods = int(round(DAY_S / self.dt_s))
        self.reset(1)

    def reset(self, n: int) -> None:
        """A new episode for ``n`` patients: nothing running, no refractory time."""
        self.remaining = np.zeros(n, dtype=np.int64)
        self.refractory = np.zeros(n, dtype=np.int64)
        self.amplitude = np.zeros((n, self.n_channels))
        self.t = 0
        self.starts: list[list[int]] = [[] for _ in range(n)]

    def reset_rows(self, rows: np.ndarray) -> None:
        """A new episode for the patients ``rows`` marks (an autoreset)."""
        rows = np.asarray(rows, dtype=bool)
        self.remaining[rows] = 0
        self.refractory[rows] = 0
        for k in np.flatnonzero(rows):
            self.starts[k] = []

    def step(
        self,
        detected: np.ndarray,
        action: np.ndarray,
        top_ma: np.ndarray,
        lower_ma: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One period: ``(target (n, C) mA, decision (n,) bool)``. ``detected``: this
        period's detection flags (the observation's); ``action``: the policy's action for
        this period, read where ``decision`` is set."""
        det = np.asarray(detected, dtype=bool).reshape(-1)
        lo = np.asarray(lower_ma, dtype=np.float64)
        if self.t > 0:  # a period has passed
            ended = self.remaining == 1
            self.remaining = np.maximum(self.remaining - 1, 0)
            self.refractory = np.where(
                ended, self.refractory_periods, np.maximum(self.refractory - 1, 0)
            )
        free = det & (self.remaining == 0) & (self.refractory == 0)
        decision = np.zeros(len(det), dtype=bool)
        if free.any():
            amp, periods = decode(action, top_ma, lo, self.cfg, self.dt_s)
            for k in np.flatnonzero(free):
                recent = [b for b in self.starts[k] if self.t - b < self.day_periods]
                self.starts[k] = recent
                if len(recent) < self.cfg.max_per_day:
                    recent.append(self.t)
                    decision[k] = True
                    self.remaining[k] = periods[k]
                    self.amplitude[k] = amp[k]
        self.t += 1
        running = (self.remaining > 0)[:, None]
        target = np.where(running, self.amplitude, np.broadcast_to(lo, self.amplitude.shape))
        return target, decision
