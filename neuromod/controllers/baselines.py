"""The clinical baseline controllers: off, continuous DBS, single- and dual-threshold aDBS, PI.

Every baseline reads only the device's observation (see :meth:`neuromod.loop.PatientLoop.
observation`): ``obs[:, 0]`` is the Kalman biomarker level relative to the untreated measured
level (1.0 = untreated), ``obs[:, 5:5 + C]`` the last applied amplitude per channel relative
to the window top. Thresholds and set-points are therefore fractions of the untreated level.
A baseline returns the proposed amplitude ``(n, C)`` in mA; the env's shield projects it like
any other proposal, so the comparison with a learned policy is fair.

The last command. A baseline keeps its own last proposal in float64 and compares it with the
applied amplitude the observation reports; where they differ by more than
:data:`RESYNC_TOLERANCE_MA` (the shield changed it, or an episode began) it continues from
the applied amplitude. That keeps a ramp programmed at exactly the shield's rate from looking
like a tiny intervention through the observation's float32 rounding.

Ramps. Each ramping baseline has its own rise and fall rates (mA/s). :func:`make_baseline`
lowers a rate that is faster than the stimulator's hard ramp limit to that limit, as a
clinician's programmer would (the resolved rates are in the run's ``summary.json``).

Programmed per patient. With a program (``make_baseline(..., program=)``, from
:mod:`neuromod.programming`) every setting a clinician programs per patient comes from it,
one value per patient (row): cDBS's amplitude, single threshold's threshold and on
amplitude, dual threshold's thresholds and amplitude window, PI's set-point and output top,
responsive's burst amplitude. The ``[baselines]`` table still sets everything else (ramps,
counts, blanking, gains). Without one, the table's single setting serves every patient.

Defaults and sources:

- ``cdbs``: 2.5 mA at the stimulator's 130 Hz, 60 us (Fleming et al. 2020, Front Neurosci
  14:166, cDBS), soft-started at the ramp limit.
- ``single_threshold``: Little et al. 2013 (Ann Neurol 74:449): stimulation switched on when
  smoothed beta exceeded a threshold, ramped up over 250 ms, and ramped down when it fell
  below. Little set the threshold at the 75th percentile of the patient's beta amplitude;
  here it is a fraction of the untreated level (default 1.1, near that percentile of the
  untreated Kalman level in the Pavlides cohort).
- ``dual_threshold``: the Percept PC / Summit RC+S scheme (Medtronic's aDBS; Stanslaski et
  al. 2018, Gilron et al. 2021): ramp up towards the upper amplitude limit after ``onset``
  consecutive periods above the upper threshold, down towards the lower limit after
  ``termination`` consecutive periods below the lower threshold, hold in between, and ignore
  the sensor for ``blanking_s`` after a change of direction.
- ``pi``: Fleming et al. 2020: e = (y - SP) / SP, u = Kp e + (Kp / Ti) integral(e), Kp = 0.23,
  Ti = 0.2 s, 20 ms period, output 0-3 mA, with anti-windup.
- ``responsive``: responsive neurostimulation (the NeuroPace RNS System; Sun & Morrell 2014,
  Expert Rev Med Devices 11:563): a burst when the device's seizure detector
  (``neuromod.detection``, the scenario's ``[detector]``) fires, then a refractory time, and a
  daily cap on the number of bursts. RNS bursts are programmable from tens of milliseconds
  to seconds; the 1 s default suits the Epileptor's compressed seizures (docs/detection.md).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from safety import StimulationLimits

RESYNC_TOLERANCE_MA = 1e-3
"""A baseline continues from the observed applied amplitude where it differs from its own
last proposal by more than this (mA); float32 rounding of the observation is ~1e-7 mA."""


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def _at_least(value: float, info: ValidationInfo, other: str) -> float:
    """A field that must not be below an earlier one (``upper`` >= ``lower``, ...)."""
    low = info.data.get(other)
    if low is not None and value < low:
        raise ValueError(f"{value!r} is not allowed (allowed: >= {other} = {low!r})")
    return value


# ---- parameters (validated; scenarios use these models under [baselines.<name>]) ---------
class OffParams(_Params):
    """No parameters: the window minimum (0 mA by default) at every step."""


class CdbsParams(_Params):
    """Continuous DBS: one constant amplitude (frequency and pulse width are the stimulator's)."""

    amplitude_ma: float = Field(2.5, ge=0.0, le=20.0)
    """Constant amplitude, mA (Fleming et al. 2020: 2.5 mA at 130 Hz, 60 us)."""
    ramp_up_ma_per_s: float | None = Field(None, gt=0.0)
    """Soft-start rate, mA/s (None: the stimulator's ramp limit)."""


class SingleThresholdParams(_Params):
    """Single-threshold (on/off) aDBS after Little et al. 2013."""

    threshold: float = Field(1.1, gt=0.0, le=100.0)
    """Beta level, as a fraction of the untreated level, above which stimulation is on."""
    on_ma: float = Field(2.5, ge=0.0, le=20.0)
    """Amplitude while on, mA (off is the window minimum)."""
    ramp_s: float = Field(0.25, gt=0.0, le=60.0)
    """Time to ramp between off and on, s (Little et al.: 250 ms); rate = on_ma / ramp_s."""


class DualThresholdParams(_Params):
    """Dual-threshold aDBS (Percept PC / RC+S style)."""

    lower: float = Field(0.8, gt=0.0, le=100.0)
    """Lower beta threshold, fraction of untreated: below it (for ``termination``) ramp down."""
    upper: float = Field(1.0, gt=0.0, le=100.0)
    """Upper beta threshold, fraction of untreated: above it (for ``onset``) ramp up."""
    amplitude_min_ma: float = Field(0.0, ge=0.0, le=20.0)
    """The aDBS window's lower amplitude limit, mA."""
    amplitude_max_ma: float = Field(2.5, ge=0.0, le=20.0)
    """The aDBS window's upper amplitude limit, mA."""
    ramp_up_ma_per_s: float = Field(2.5, gt=0.0)
    """Rise rate, mA/s (RC+S examples: 0.03; our short episodes need faster)."""
    ramp_down_ma_per_s: float = Field(2.5, gt=0.0)
    """Fall rate, mA/s (RC+S examples: 0.12)."""
    onset: int = Field(2, ge=1, le=100_000)
    """Consecutive periods above ``upper`` before ramping up."""
    termination: int = Field(5, ge=1, le=100_000)
    """Consecutive periods below ``lower`` before ramping down."""
    blanking_s: float = Field(0.2, ge=0.0, le=600.0)
    """After a change of direction the sensor is ignored for this long, s."""

    _upper = field_validator("upper")(lambda v, info: _at_least(v, info, "lower"))
    _amax = field_validator("amplitude_max_ma")(
        lambda v, info: _at_least(v, info, "amplitude_min_ma")
    )


class PIParams(_Params):
    """PI control of the beta level (Fleming et al. 2020)."""

    setpoint: float = Field(0.6, gt=0.0, le=100.0)
    """SP, the target beta level as a fraction of the untreated level."""
    kp: float = Field(0.23, ge=0.0, le=1000.0)
    """Proportional gain, mA per unit of relative error (Fleming et al.: 0.23)."""
    ti_s: float = Field(0.2, gt=0.0, le=1e6)
    """Integral time Ti, s (Fleming et al.: 0.2 s); Ki = Kp / Ti."""
    output_min_ma: float = Field(0.0, ge=0.0, le=20.0)
    """Lower output limit, mA (Fleming et al.: 0)."""
    output_max_ma: float = Field(3.0, ge=0.0, le=20.0)
    """Upper output limit, mA (Fleming et al.: 3)."""
    anti_windup: Literal["clamping", "back_calculation"] = "clamping"
    """Clamping: no integration while the output is limited in the error's direction;
    back-calculation: the integral is pulled back by (u - v) / Tt (Astrom & Hagglund 2006)."""
    tt_s: float | None = Field(None, gt=0.0)
    """Tracking time constant Tt for back-calculation, s (None: Ti)."""
    ramp_up_ma_per_s: float | None = Field(None, gt=0.0)
    """Output rise rate, mA/s (None: the stimulator's ramp limit)."""
    ramp_down_ma_per_s: float | None = Field(None, gt=0.0)
    """Output fall rate, mA/s (None: the stimulator's ramp limit)."""

    _omax = field_validator("output_max_ma")(lambda v, info: _at_least(v, info, "output_min_ma"))


class ResponsiveParams(_Params):
    """Responsive stimulation (RNS style): a burst when the device's seizure detector fires.

    Needs the scenario's ``[detector]`` (the observation then carries the detection flag)."""

    amplitude_ma: float = Field(2.0, ge=0.0, le=20.0)
    """Burst amplitude, mA."""
    burst_s: float = Field(1.0, gt=0.0, le=60.0)
    """Burst length, s (time at ``amplitude_ma``; the ramps are the stimulator's)."""
    refractory_s: float = Field(2.0, ge=0.0, le=3600.0)
    """After a burst ends no new burst starts for this long, s."""
    max_per_day: int = Field(2000, ge=1, le=1_000_000)
    """At most this many bursts per 24 h of device time (counted from the episode's start)."""


PARAMS: dict[str, type[_Params]] = {
    "off": OffParams,
    "cdbs": CdbsParams,
    "single_threshold": SingleThresholdParams,
    "dual_threshold": DualThresholdParams,
    "pi": PIParams,
    "responsive": ResponsiveParams,
}
"""Each baseline's name and its parameter model."""


# ---- the controllers ---------------------------------------------------------------------
def _rate(requested: float | None, limit: np.ndarray) -> np.ndarray:
    """A ramp rate per channel: the requested one (None: the limit), never above the limit."""
    lim = np.asarray(limit, dtype=float)
    if requested is None:
        return lim.copy()
    return np.minimum(np.asarray(requested, dtype=float), lim)


class _Baseline:
    """Shared machinery: the limits, the period and the last command (see the module doc)."""

    name: ClassVar[str] = ""

    def __init__(self, limits: StimulationLimits, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.limits = limits
        self.dt_s = float(dt_s)
        self.n_channels = limits.n_channels
        self._top = np.maximum(np.asarray(limits.upper_ma, dtype=float), 1e-9)
        self._u: np.ndarray | None = None

    def reset(self, n_envs: int) -> None:
        """Start a new episode for ``n_envs`` patients (stimulation off)."""
        self._u = np.tile(np.asarray(self.limits.lower_ma, dtype=float), (n_envs, 1))
        self._reset_state(n_envs)

    def _reset_state(self, n_envs: int) -> None:
        pass

    def _read(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(level (n,), last command (n, C)) from the observation."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] < 5 + self.n_channels:
            raise ValueError(f"obs must have shape (n, >= {5 + self.n_channels}), got {obs.shape}")
        n = obs.shape[0]
        if self._u is None or self._u.shape[0] != n:
            self.reset(n)
        applied = obs[:, 5 : 5 + self.n_channels] * self._top
        moved = np.abs(applied - self._u) > RESYNC_TOLERANCE_MA
        self._u = np.where(moved, applied, self._u)
        return obs[:, 0], self._u

    def _ramp(self, target: np.ndarray, up: np.ndarray, down: np.ndarray) -> np.ndarray:
        """Move the last command towards ``target`` by at most up*dt / down*dt; remember it."""
        u = np.clip(target, self._u - down * self.dt_s, self._u + up * self.dt_s)
        self._u = u
        return u.copy()

    def params(self) -> dict[str, Any]:
        """The resolved parameters (rates after the limits), for summaries."""
        return {}

    def apply_program(self, settings: dict[str, np.ndarray]) -> None:
        """Take per-patient settings (arrays with one row per patient); see the module doc."""
        for k, v in settings.items():
            self._set_programmed(k, np.array(v, dtype=float))

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        raise ValueError(f"{self.name} takes no programmed {key!r}")


class Off(_Baseline):
    """No stimulation: the window minimum (0 mA by default) every period."""

    name = "off"

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._read(obs)
        self._u = np.tile(np.asarray(self.limits.lower_ma, dtype=float), (len(obs), 1))
        return self._u.copy()


class ContinuousDBS(_Baseline):
    """Continuous DBS: a constant amplitude, reached from off at ``ramp_up_ma_per_s``."""

    name = "cdbs"

    def __init__(self, limits: StimulationLimits, dt_s: float, p: CdbsParams) -> None:
        super().__init__(limits, dt_s)
        self.amplitude_ma = float(p.amplitude_ma)
        self.up = _rate(p.ramp_up_ma_per_s, limits.ramp_up)
        self._inf = np.full(self.n_channels, np.inf)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self._read(obs)
        target = np.broadcast_to(self.amplitude_ma, self._u.shape)
        return self._ramp(target, self.up, self._inf)

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        if key != "amplitude_ma":
            super()._set_programmed(key, value)
        self.amplitude_ma = value

    def params(self) -> dict[str, Any]:
        return {"amplitude_ma": _plain(self.amplitude_ma), "ramp_up_ma_per_s": self.up.tolist()}


class SingleThreshold(_Baseline):
    """On/off aDBS (Little et al. 2013): target ``on_ma`` while y > threshold, else off.

    u_t = clip(target_t, u_{t-1} - r dt, u_{t-1} + r dt),  r = on_ma / ramp_s (<= the limits).
    """

    name = "single_threshold"

    def __init__(self, limits: StimulationLimits, dt_s: float, p: SingleThresholdParams) -> None:
        super().__init__(limits, dt_s)
        self.threshold = float(p.threshold)
        self.ramp_s = float(p.ramp_s)
        self._set_on(float(p.on_ma))

    def _set_on(self, on_ma: float | np.ndarray) -> None:
        self.on_ma = on_ma
        r = np.asarray(on_ma, dtype=float) / self.ramp_s
        self.up = _rate(r, self.limits.ramp_up)
        self.down = _rate(r, self.limits.ramp_down)
        # A patient whose on amplitude is the window's bottom ramps at the limit (r = 0
        # would freeze the command).
        self.up = np.where(self.up > 0, self.up, self.limits.ramp_up)
        self.down = np.where(self.down > 0, self.down, self.limits.ramp_down)

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        if key == "threshold":
            self.threshold = value
        elif key == "on_ma":
            self._set_on(value)
        else:
            super()._set_programmed(key, value)

    def act(self, obs: np.ndarray) -> np.ndarray:
        y, u = self._read(obs)
        off = np.broadcast_to(np.asarray(self.limits.lower_ma, dtype=float), u.shape)
        target = np.where((y > self.threshold)[:, None], self.on_ma, off)
        return self._ramp(target, self.up, self.down)

    def params(self) -> dict[str, Any]:
        return {
            "threshold": _plain(self.threshold),
            "on_ma": _plain(self.on_ma),
            "ramp_up_ma_per_s": self.up.tolist(),
            "ramp_down_ma_per_s": self.down.tolist(),
        }


HOLD, UP, DOWN = 0, 1, -1


class DualThreshold(_Baseline):
    """Dual-threshold aDBS (Percept PC / RC+S style); see the module docstring.

    Each period, unless blanking: count consecutive periods with y > upper and y < lower;
    after ``onset`` above, the direction becomes UP; after ``termination`` below, DOWN;
    between the thresholds it becomes HOLD at once. A change to UP or DOWN starts
    ``blanking_s`` of blanking (no sensing, direction kept, counts frozen). UP ramps towards
    ``amplitude_max_ma`` at the rise rate, DOWN towards ``amplitude_min_ma`` at the fall rate,
    HOLD keeps the last command.
    """

    name = "dual_threshold"

    def __init__(self, limits: StimulationLimits, dt_s: float, p: DualThresholdParams) -> None:
        super().__init__(limits, dt_s)
        self.p = p
        self.up = _rate(p.ramp_up_ma_per_s, limits.ramp_up)
        self.down = _rate(p.ramp_down_ma_per_s, limits.ramp_down)
        self.blanking_steps = int(round(p.blanking_s / self.dt_s))
        self.lower: float | np.ndarray = float(p.lower)
        self.upper: float | np.ndarray = float(p.upper)
        self.amplitude_min_ma: float | np.ndarray = float(p.amplitude_min_ma)
        self.amplitude_max_ma: float | np.ndarray = float(p.amplitude_max_ma)

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        if key not in ("lower", "upper", "amplitude_min_ma", "amplitude_max_ma"):
            super()._set_programmed(key, value)
        setattr(self, key, value)

    def _reset_state(self, n_envs: int) -> None:
        self.state = np.full(n_envs, HOLD)
        self.n_above = np.zeros(n_envs, dtype=int)
        self.n_below = np.zeros(n_envs, dtype=int)
        self.blank = np.zeros(n_envs, dtype=int)

    def act(self, obs: np.ndarray) -> np.ndarray:
        y, u = self._read(obs)
        p = self.p
        sensing = self.blank == 0
        self.blank = np.maximum(self.blank - 1, 0)
        above, below = y > self.upper, y < self.lower
        self.n_above = np.where(sensing, np.where(above, self.n_above + 1, 0), self.n_above)
        self.n_below = np.where(sensing, np.where(below, self.n_below + 1, 0), self.n_below)
        new = np.where(
            self.n_above >= p.onset,
            UP,
            np.where(
                self.n_below >= p.termination, DOWN, np.where(~above & ~below, HOLD, self.state)
            ),
        )
        new = np.where(sensing, new, self.state)
        changed = (new != self.state) & (new != HOLD)
        self.blank = np.where(changed, self.blanking_steps, self.blank)
        self.state = new
        s = self.state[:, None]
        target = np.where(
            s == UP, self.amplitude_max_ma, np.where(s == DOWN, self.amplitude_min_ma, u)
        )
        return self._ramp(target, self.up, self.down)

    def params(self) -> dict[str, Any]:
        d = self.p.model_dump()
        for k in ("lower", "upper", "amplitude_min_ma", "amplitude_max_ma"):
            d[k] = _plain(getattr(self, k))
        d["ramp_up_ma_per_s"] = self.up.tolist()
        d["ramp_down_ma_per_s"] = self.down.tolist()
        return d


class PIControl(_Baseline):
    """PI control of the beta level (Fleming et al. 2020), positional form, period T = dt_s.

        e_k = (y_k - SP) / SP
        I_k = I_{k-1} + (Kp T / Ti) e_k                        (clamping: only if not winding up)
        v_k = Kp e_k + I_k                                     unlimited output, mA
        u_k = clip(clip(v_k, u_min, u_max), u_{k-1} - r_down T, u_{k-1} + r_up T)

    Anti-windup, clamping (conditional integration): the integral keeps I_{k-1} when the
    output is limited (u_k != v_k) and e_k pushes further into the limit. Back-calculation
    (Astrom & Hagglund 2006, sec. 3.5): I_k = I_{k-1} + (Kp T / Ti) e_k + (T / Tt)(u_k - v_k).
    """

    name = "pi"

    def __init__(self, limits: StimulationLimits, dt_s: float, p: PIParams) -> None:
        super().__init__(limits, dt_s)
        self.p = p
        self.up = _rate(p.ramp_up_ma_per_s, limits.ramp_up)
        self.down = _rate(p.ramp_down_ma_per_s, limits.ramp_down)
        self.tt_s = float(p.tt_s if p.tt_s is not None else p.ti_s)
        self.setpoint: float | np.ndarray = float(p.setpoint)
        self.output_max_ma: float | np.ndarray = float(p.output_max_ma)

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        if key == "setpoint":
            self.setpoint = value
        elif key == "output_max_ma":
            # One output for every channel: the lowest programmed top (the shield holds each).
            top = value.min(axis=1) if value.ndim == 2 else value
            self.output_max_ma = np.maximum(top, self.p.output_min_ma)
        else:
            super()._set_programmed(key, value)

    def _reset_state(self, n_envs: int) -> None:
        self.integral = np.zeros(n_envs)

    def act(self, obs: np.ndarray) -> np.ndarray:
        y, u_prev = self._read(obs)
        p, T = self.p, self.dt_s
        e = (y - self.setpoint) / self.setpoint
        step = p.kp * T / p.ti_s * e
        i_try = self.integral + step
        v = p.kp * e + i_try
        out = np.clip(v, p.output_min_ma, self.output_max_ma)[:, None]
        u = self._ramp(np.broadcast_to(out, u_prev.shape), self.up, self.down)
        u0 = u[:, 0]
        if p.anti_windup == "clamping":
            winding = (u0 != v) & (np.sign(v - u0) == np.sign(e))
            self.integral = np.where(winding, self.integral, i_try)
        else:
            self.integral = i_try + T / self.tt_s * (u0 - v)
        return u

    def params(self) -> dict[str, Any]:
        d = self.p.model_dump()
        d["ramp_up_ma_per_s"] = self.up.tolist()
        d["ramp_down_ma_per_s"] = self.down.tolist()
        d["tt_s"] = self.tt_s
        d["setpoint"] = _plain(self.setpoint)
        d["output_max_ma"] = _plain(self.output_max_ma)
        return d


DETECTED_OBS = 6
"""Where the detection flag sits in the observation: ``obs[:, DETECTED_OBS + C]`` (after the
applied amplitudes and the estimator's used flag; present only with a ``[detector]``)."""
DAY_S = 86_400.0


class Responsive(_Baseline):
    """Responsive stimulation: a burst of ``amplitude_ma`` for ``burst_s`` when the detector
    reports a detection, then ``refractory_s`` without a new burst, at most ``max_per_day``
    bursts per day.

    The detection flag is the device's (``obs[:, 6 + C]``, :data:`DETECTED_OBS`), never the
    ground truth. A burst starts on any period the flag is up outside a burst and its
    refractory time, while the day's count is under the cap; the amplitude ramps at the
    stimulator's limits (the shield's rate), up at the start and down at the end. The count
    of bursts restarts with each episode (an episode is shorter than a day).
    """

    name = "responsive"

    def __init__(self, limits: StimulationLimits, dt_s: float, p: ResponsiveParams) -> None:
        super().__init__(limits, dt_s)
        self.p = p
        self.amplitude_ma = float(p.amplitude_ma)
        self.burst_periods = max(1, int(round(p.burst_s / self.dt_s)))
        self.refractory_periods = int(round(p.refractory_s / self.dt_s))
        self.max_per_day = int(p.max_per_day)
        self.day_periods = int(round(DAY_S / self.dt_s))
        self.up = _rate(None, limits.ramp_up)
        self.down = _rate(None, limits.ramp_down)

    def _set_programmed(self, key: str, value: np.ndarray) -> None:
        if key != "amplitude_ma":
            super()._set_programmed(key, value)
        self.amplitude_ma = value

    def _reset_state(self, n_envs: int) -> None:
        self.remaining = np.zeros(n_envs, dtype=int)  # periods left in the burst
        self.refractory = np.zeros(n_envs, dtype=int)  # periods left before a new burst
        self.t = 0  # periods since the episode began
        self.bursts: list[list[int]] = [[] for _ in range(n_envs)]  # start periods, last day

    def act(self, obs: np.ndarray) -> np.ndarray:
        _, u = self._read(obs)
        o = np.asarray(obs, dtype=np.float64)
        i = DETECTED_OBS + self.n_channels
        if o.shape[1] <= i:
            raise ValueError(
                "responsive needs the device's seizure detector: add a [detector] section to "
                f"the scenario (obs has {o.shape[1]} entries, no detection flag at {i})"
            )
        detected = o[:, i] > 0.5
        # A period has passed: a burst whose last period it was ends, its refractory begins.
        if self.t > 0:
            ended = self.remaining == 1
            self.remaining = np.maximum(self.remaining - 1, 0)
            self.refractory = np.where(
                ended, self.refractory_periods, np.maximum(self.refractory - 1, 0)
            )
        for k in np.flatnonzero(detected & (self.remaining == 0) & (self.refractory == 0)):
            recent = [b for b in self.bursts[k] if self.t - b < self.day_periods]
            self.bursts[k] = recent
            if len(recent) < self.max_per_day:
                recent.append(self.t)
                self.remaining[k] = self.burst_periods
        self.t += 1
        off = np.broadcast_to(np.asarray(self.limits.lower_ma, dtype=float), u.shape)
        target = np.where((self.remaining > 0)[:, None], self.amplitude_ma, off)
        return self._ramp(target, self.up, self.down)

    def burst_counts(self) -> list[int]:
        """Bursts started per patient in the last day (for tests and summaries)."""
        return [len(b) for b in self.bursts]

    def params(self) -> dict[str, Any]:
        d = self.p.model_dump()
        d["amplitude_ma"] = _plain(self.amplitude_ma)
        d["ramp_up_ma_per_s"] = self.up.tolist()
        d["ramp_down_ma_per_s"] = self.down.tolist()
        return d


def _plain(x: float | np.ndarray) -> float | list:
    """A setting for ``summary.json``: a number, or per patient (and channel) a list."""
    return x.tolist() if isinstance(x, np.ndarray) else float(x)


BASELINES: dict[str, type[_Baseline]] = {
    "off": Off,
    "cdbs": ContinuousDBS,
    "single_threshold": SingleThreshold,
    "dual_threshold": DualThreshold,
    "pi": PIControl,
    "responsive": Responsive,
}


def make_baseline(
    name: str,
    params: _Params | dict[str, Any] | None,
    *,
    limits: StimulationLimits,
    dt_s: float,
    program: Any = None,
) -> _Baseline:
    """Build baseline ``name`` with ``params`` (a parameter model, its fields, or None);
    with ``program`` (a :class:`~neuromod.programming.Program`) the per-patient settings
    come from it."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r} (allowed: {', '.join(BASELINES)})")
    model = PARAMS[name]
    if params is None:
        p = model()
    elif isinstance(params, model):
        p = params
    else:
        p = model(**dict(params))
    cls = BASELINES[name]
    if name == "off":
        return cls(limits, dt_s)
    ctrl = cls(limits, dt_s, p)
    settings = None if program is None else program.baseline_params(name)
    if settings:
        ctrl.apply_program(settings)
    return ctrl
