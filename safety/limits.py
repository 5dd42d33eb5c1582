"""`StimulationLimits`: the validated, immutable hard limits of one stimulator.

Charge per phase, charge density and the Shannon criterion (Shannon 1992, IEEE Trans Biomed
Eng 39:424; McCreery et al. 1990):

    Q = I * pw                  charge per phase, uC   (I in mA, pw in ms: mA*us*1e-3 = uC)
    D = Q / A                   charge density, uC/cm^2/phase
    k = log10(D) + log10(Q)     Shannon's k; tissue damage was reported for k >= 1.85

A stimulator may only deliver amplitudes with D <= ``charge_density_limit_uc_cm2`` (30 by
default: the usual device warning) and k <= ``shannon_k_limit`` (1.75 by default, the usual
conservative bound). Since both grow with I, each gives an upper bound on the amplitude:

    I_D = D_max * A / pw,        I_k = sqrt(10^k_max * A) / pw.

Energy (TEED, Koss et al. 2005) per second for current-controlled pulses: I^2 * R * f * pw.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SHANNON_DAMAGE_K = 1.85
"""Shannon's k at which tissue damage was reported (Shannon 1992); limits must stay below."""
DEVICE_CHARGE_DENSITY_UC_CM2 = 30.0
"""The usual device warning for charge density, uC/cm^2/phase."""


class LimitsError(ValueError):
    """A limit a user set is invalid: names the field path, the value and what is allowed."""

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}: {value!r} is not allowed (allowed: {allowed})")


def _is_real(x: Any) -> bool:
    """A real number: Python or numpy ints and floats, never a boolean or a complex number."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def _reject_bool_complex(name: str, value: Any, allowed: str) -> None:
    """LimitsError if ``value`` (a number or nested sequence) holds a boolean or a complex
    number: numpy would take True as 1 and drop an imaginary part with only a warning."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "bc":
            raise LimitsError(name, value.tolist(), allowed)
        if value.dtype.kind != "O":
            return
        value = value.tolist()
    if isinstance(value, bool | np.bool_ | complex | np.complexfloating):
        raise LimitsError(name, value, allowed)
    if isinstance(value, list | tuple):
        for v in value:
            _reject_bool_complex(name, v, allowed)


def _frozen_copy(value: Any) -> Any:
    """An immutable copy of a field as given: sequences and arrays become tuples of floats,
    so a caller mutating their list afterwards cannot change what :meth:`as_dict` reports."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return tuple(_frozen_copy(v) for v in value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def _finite_array(name: str, value: Any, n: int, allowed: str) -> np.ndarray:
    """A scalar or per-channel value as a float array of shape (n,), or LimitsError."""
    _reject_bool_complex(name, value, allowed)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise LimitsError(name, value, allowed) from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise LimitsError(name, value, f"a number or a list of {n} numbers (one per channel)")
    for i, v in enumerate(arr):
        if not math.isfinite(v):
            raise LimitsError(name if n == 1 else f"{name}[{i}]", float(v), allowed)
    return arr


_USER_FIELDS = (
    "n_channels",
    "amplitude_ma",
    "total_current_ma",
    "pulse_width_us",
    "frequency_hz",
    "contact_area_cm2",
    "charge_density_limit_uc_cm2",
    "shannon_k_limit",
    "ramp_up_ma_per_s",
    "ramp_down_ma_per_s",
    "safe_default_ma",
    "impedance_ohm",
)
"""The fields a user sets, in the order ``as_dict`` writes them."""


@dataclass(frozen=True)
class StimulationLimits:
    """Hard limits of one stimulator; per-channel fields take a scalar or one value per channel.

    Amplitudes are current magnitudes (mA) of charge-balanced biphasic pulses.
    """

    n_channels: int = 1
    amplitude_ma: Sequence[float] | Sequence[Sequence[float]] = (0.0, 3.0)
    """(min, max) amplitude window in mA, or one (min, max) pair per channel."""
    total_current_ma: float | None = None
    """Cap on the sum of channel amplitudes, mA (None: the sum of the channel maxima)."""
    pulse_width_us: float | Sequence[float] = 60.0
    frequency_hz: float | Sequence[float] = 130.0
    contact_area_cm2: float | Sequence[float] = 0.06
    """Medtronic 3387/3389 contact: 1.27 mm x 1.5 mm = 0.060 cm^2."""
    charge_density_limit_uc_cm2: float = DEVICE_CHARGE_DENSITY_UC_CM2
    shannon_k_limit: float = 1.75
    ramp_up_ma_per_s: float | Sequence[float] = 5.0
    ramp_down_ma_per_s: float | Sequence[float] = 10.0
    safe_default_ma: float | Sequence[float] | None = None
    """The clinician's safe default amplitude the fallback may ramp to (None: the minimum)."""
    impedance_ohm: float = 1000.0
    """Electrode impedance for TEED (about 1 kOhm for DBS leads)."""
    _arrays: dict[str, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.n_channels
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= 256:
            raise LimitsError("n_channels", n, "an integer from 1 to 256")
        n = int(n)
        object.__setattr__(self, "n_channels", n)
        for f in _USER_FIELDS[1:]:
            object.__setattr__(self, f, _frozen_copy(getattr(self, f)))
        a: dict[str, np.ndarray] = {}

        _reject_bool_complex("amplitude_ma", self.amplitude_ma, "[min, max] in mA")
        try:
            win = np.asarray(self.amplitude_ma, dtype=float)
        except (TypeError, ValueError):
            raise LimitsError("amplitude_ma", self.amplitude_ma, "[min, max] in mA") from None
        if win.shape == (2,):
            win = np.tile(win, (n, 1))
        if win.shape != (n, 2):
            raise LimitsError(
                "amplitude_ma", self.amplitude_ma, f"[min, max] or {n} such pairs, in mA"
            )
        for i in range(n):
            path = "amplitude_ma" if n == 1 else f"amplitude_ma[{i}]"
            lo, hi = win[i]
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise LimitsError(path, [float(lo), float(hi)], "finite numbers in mA")
            if lo < 0:
                raise LimitsError(f"{path}.min", float(lo), ">= 0 mA (amplitudes are magnitudes)")
            if lo > hi:
                raise LimitsError(path, [float(lo), float(hi)], "min <= max")
        a["amp_min"], a["amp_max"] = win[:, 0].copy(), win[:, 1].copy()

        pos = "a finite number > 0"
        a["pw_us"] = _finite_array("pulse_width_us", self.pulse_width_us, n, pos)
        a["freq_hz"] = _finite_array("frequency_hz", self.frequency_hz, n, pos)
        a["area_cm2"] = _finite_array("contact_area_cm2", self.contact_area_cm2, n, pos)
        a["ramp_up"] = _finite_array("ramp_up_ma_per_s", self.ramp_up_ma_per_s, n, pos)
        a["ramp_down"] = _finite_array("ramp_down_ma_per_s", self.ramp_down_ma_per_s, n, pos)
        for key, name in (
            ("pw_us", "pulse_width_us"),
            ("freq_hz", "frequency_hz"),
            ("area_cm2", "contact_area_cm2"),
            ("ramp_up", "ramp_up_ma_per_s"),
            ("ramp_down", "ramp_down_ma_per_s"),
        ):
            bad = np.flatnonzero(a[key] <= 0)
            if bad.size:
                i = int(bad[0])
                raise LimitsError(name if n == 1 else f"{name}[{i}]", float(a[key][i]), pos)
        # A biphasic pulse (two phases) must fit in one period.
        duty = 2 * a["pw_us"] * 1e-6 * a["freq_hz"]
        if np.any(duty >= 1):
            i = int(np.flatnonzero(duty >= 1)[0])
            raise LimitsError(
                "frequency_hz" if n == 1 else f"frequency_hz[{i}]",
                float(a["freq_hz"][i]),
                f"< {1e6 / (2 * a['pw_us'][i]):.6g} Hz so a biphasic pulse of "
                f"{a['pw_us'][i]:g} us per phase fits in one period",
            )

        dlim = self.charge_density_limit_uc_cm2
        if not (_is_real(dlim) and math.isfinite(dlim)) or not (
            0 < dlim <= DEVICE_CHARGE_DENSITY_UC_CM2
        ):
            raise LimitsError(
                "charge_density_limit_uc_cm2",
                dlim,
                f"> 0 and <= {DEVICE_CHARGE_DENSITY_UC_CM2:g} uC/cm^2/phase",
            )
        k = self.shannon_k_limit
        if not (_is_real(k) and math.isfinite(k)) or k >= SHANNON_DAMAGE_K:
            raise LimitsError(
                "shannon_k_limit",
                k,
                f"a finite number < {SHANNON_DAMAGE_K} (damage reported there)",
            )
        imp = self.impedance_ohm
        if not (_is_real(imp) and math.isfinite(imp) and imp > 0):
            raise LimitsError("impedance_ohm", imp, pos)

        pw_ms = a["pw_us"] * 1e-3
        a["charge_max_ma"] = np.minimum(
            dlim * a["area_cm2"] / pw_ms, np.sqrt(10.0**k * a["area_cm2"]) / pw_ms
        )
        for i in range(n):
            top = a["amp_max"][i]
            path = "amplitude_ma" if n == 1 else f"amplitude_ma[{i}]"
            q = top * pw_ms[i]
            d = q / a["area_cm2"][i]
            # What sets the bound, so the user knows which of three numbers to change.
            at = (
                f"at pulse_width_us = {a['pw_us'][i]:g} and contact_area_cm2 = {a['area_cm2'][i]:g}"
            )
            # A top exactly at the bound (30 uC/cm^2, say) passes: rounding of Q/A is no excess.
            if d > dlim * (1 + 1e-12):
                raise LimitsError(
                    f"{path}.max",
                    float(top),
                    f"<= {dlim * a['area_cm2'][i] / pw_ms[i]:.6g} mA {at}: at the top of the "
                    f"window the charge density is {d:.4g} uC/cm^2/phase, over the "
                    f"{dlim:g} limit",
                )
            if q > 0 and math.log10(d) + math.log10(q) > k + 1e-12:
                raise LimitsError(
                    f"{path}.max",
                    float(top),
                    f"<= {math.sqrt(10.0**k * a['area_cm2'][i]) / pw_ms[i]:.6g} mA {at}: at "
                    f"the top of the window Shannon's k is {math.log10(d) + math.log10(q):.4f}, "
                    f"over the {k:g} limit",
                )
        a["upper"] = np.minimum(a["amp_max"], a["charge_max_ma"])

        tot = self.total_current_ma
        if tot is None:
            a["total"] = np.array(float(np.sum(a["upper"])))
        else:
            if not (_is_real(tot) and math.isfinite(tot)):
                raise LimitsError("total_current_ma", tot, "a finite number in mA, or omitted")
            tot = float(tot)
            if tot < np.sum(a["amp_min"]) - 1e-9:  # rounding of the sum is no user error
                raise LimitsError(
                    "total_current_ma",
                    tot,
                    f">= {float(np.sum(a['amp_min'])):g} mA (the sum of the channel minima)",
                )
            a["total"] = np.array(max(float(tot), float(np.sum(a["amp_min"]))))

        if self.safe_default_ma is None:
            a["safe_default"] = a["amp_min"].copy()
        else:
            sd = _finite_array("safe_default_ma", self.safe_default_ma, n, "finite numbers in mA")
            for i in range(n):
                if not a["amp_min"][i] <= sd[i] <= a["upper"][i]:
                    raise LimitsError(
                        "safe_default_ma" if n == 1 else f"safe_default_ma[{i}]",
                        float(sd[i]),
                        f"inside the amplitude window [{a['amp_min'][i]:g}, {a['upper'][i]:g}] mA",
                    )
            if np.sum(sd) > a["total"]:
                raise LimitsError(
                    "safe_default_ma", sd.tolist(), f"a sum <= total_current_ma ({a['total']:g})"
                )
            a["safe_default"] = sd
        for arr in a.values():
            arr.setflags(write=False)
        object.__setattr__(self, "_arrays", a)

    # ---- per-channel arrays the shield uses --------------------------------------------
    @property
    def lower_ma(self) -> np.ndarray:
        """(n_channels,): the bottom of each amplitude window, mA."""
        return self._arrays["amp_min"]

    @property
    def amplitude_ma_max(self) -> np.ndarray:
        """(n_channels,): the top of each amplitude window as written, mA."""
        return self._arrays["amp_max"]

    @property
    def upper_ma(self) -> np.ndarray:
        """(n_channels,): the effective top: min(window max, charge-density and Shannon bounds)."""
        return self._arrays["upper"]

    @property
    def charge_bound_ma(self) -> np.ndarray:
        """(n_channels,): the largest amplitude that keeps D and k within their limits, mA."""
        return self._arrays["charge_max_ma"]

    @property
    def total_ma(self) -> float:
        """Cap on the sum of the channel amplitudes, mA."""
        return float(self._arrays["total"])

    @property
    def ramp_up(self) -> np.ndarray:
        """(n_channels,): the fastest allowed rise, mA/s."""
        return self._arrays["ramp_up"]

    @property
    def ramp_down(self) -> np.ndarray:
        """(n_channels,): the fastest allowed fall, mA/s."""
        return self._arrays["ramp_down"]

    @property
    def safe_default(self) -> np.ndarray:
        """(n_channels,): the fallback's target amplitude, mA."""
        return self._arrays["safe_default"]

    # ---- derived values ----------------------------------------------------------------
    def charge_per_phase_uc(self, amplitude_ma: Any = None) -> np.ndarray:
        """Q = I * pw (uC/phase) at ``amplitude_ma`` (default: the top of the window)."""
        i = self.upper_ma if amplitude_ma is None else np.abs(np.asarray(amplitude_ma, float))
        return i * self._arrays["pw_us"] * 1e-3

    def charge_density_uc_cm2(self, amplitude_ma: Any = None) -> np.ndarray:
        """D = Q / A (uC/cm^2/phase) at ``amplitude_ma`` (default: the top of the window)."""
        return self.charge_per_phase_uc(amplitude_ma) / self._arrays["area_cm2"]

    def shannon_k(self, amplitude_ma: Any = None) -> np.ndarray:
        """Shannon's k = log10(D) + log10(Q) at ``amplitude_ma`` (-inf at zero amplitude)."""
        q = self.charge_per_phase_uc(amplitude_ma)
        d = self.charge_density_uc_cm2(amplitude_ma)
        with np.errstate(divide="ignore"):
            return np.log10(d) + np.log10(q)

    def teed_uj_per_s(self, amplitude_ma: Any) -> np.ndarray:
        """Total electrical energy delivered per second, uJ/s: I^2 R f pw (Koss et al. 2005).

        Sums over channels: ``amplitude_ma`` of shape (..., n_channels) gives shape (...).
        """
        i_a = np.asarray(amplitude_ma, float) * 1e-3
        per = i_a**2 * self.impedance_ohm * self._arrays["freq_hz"] * self._arrays["pw_us"] * 1e-6
        return np.sum(per, axis=-1) * 1e6

    def as_dict(self) -> dict[str, Any]:
        """The limits as plain data (for scenario files, reports and logs)."""

        def plain(v: Any) -> Any:
            if isinstance(v, np.ndarray):
                return v.tolist()
            if isinstance(v, tuple | list):
                return [plain(x) for x in v]
            return v

        return {f: plain(getattr(self, f)) for f in _USER_FIELDS}


@dataclass(frozen=True)
class ActionLimits:
    """Hard limits of a generic actuator (a walker's joint torques, say), for the same shield.

    A box ``[low, high]`` per channel, an optional rate limit (units per second, up and down
    alike; None: none), and an optional cap on the sum of the channels. It exposes the same
    per-channel arrays as :class:`StimulationLimits` (``lower_ma``, ``upper_ma``, ...; there in
    action units, not mA), so a :class:`~safety.shield.Shield` takes either.
    """

    n_channels: int
    low: float | Sequence[float] = -1.0
    high: float | Sequence[float] = 1.0
    rate_limit_per_s: float | Sequence[float] | None = None
    total: float | None = None
    default_action: float | Sequence[float] | None = None
    """The fallback's target (None: 0 clipped into the box)."""
    _arrays: dict[str, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.n_channels
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= 256:
            raise LimitsError("n_channels", n, "an integer from 1 to 256")
        n = int(n)
        object.__setattr__(self, "n_channels", n)
        for f in ("low", "high", "rate_limit_per_s", "total", "default_action"):
            object.__setattr__(self, f, _frozen_copy(getattr(self, f)))
        low = _finite_array("low", self.low, n, "finite numbers")
        high = _finite_array("high", self.high, n, "finite numbers")
        bad = np.flatnonzero(low > high)
        if bad.size:
            i = int(bad[0])
            raise LimitsError(f"high[{i}]", float(high[i]), f">= low[{i}] = {low[i]:g}")
        if self.rate_limit_per_s is None:
            rate = np.full(n, np.inf)
        else:
            rate = _finite_array("rate_limit_per_s", self.rate_limit_per_s, n, "finite numbers > 0")
            if np.any(rate <= 0):
                raise LimitsError("rate_limit_per_s", self.rate_limit_per_s, "finite numbers > 0")
        if self.total is None:
            total = float(np.sum(high))
        else:
            if not (_is_real(self.total) and math.isfinite(self.total)):
                raise LimitsError("total", self.total, "a finite number, or omitted")
            if self.total < np.sum(low) - 1e-9:
                raise LimitsError(
                    "total", self.total, f">= {float(np.sum(low)):g} (the sum of the lows)"
                )
            total = max(float(self.total), float(np.sum(low)))
        if self.default_action is None:
            default = np.clip(0.0, low, high)
        else:
            default = _finite_array("default_action", self.default_action, n, "finite numbers")
            if np.any(default < low) or np.any(default > high) or default.sum() > total:
                raise LimitsError(
                    "default_action", self.default_action, "inside the box and under the total"
                )
        a = {
            "low": low,
            "high": high,
            "rate": rate,
            "total": np.array(total),
            "default": np.asarray(default, dtype=float),
        }
        for arr in a.values():
            arr.setflags(write=False)
        object.__setattr__(self, "_arrays", a)

    @property
    def lower_ma(self) -> np.ndarray:
        """(n_channels,): the bottom of the box (action units)."""
        return self._arrays["low"]

    @property
    def upper_ma(self) -> np.ndarray:
        """(n_channels,): the top of the box (action units)."""
        return self._arrays["high"]

    @property
    def ramp_up(self) -> np.ndarray:
        """(n_channels,): the rate limit, action units per second (inf: none)."""
        return self._arrays["rate"]

    @property
    def ramp_down(self) -> np.ndarray:
        """(n_channels,): the rate limit, action units per second (inf: none)."""
        return self._arrays["rate"]

    @property
    def total_ma(self) -> float:
        """Cap on the sum of the channels (action units)."""
        return float(self._arrays["total"])

    @property
    def safe_default(self) -> np.ndarray:
        """(n_channels,): the fallback's target."""
        return self._arrays["default"]

    @classmethod
    def from_box(cls, space: Any, rate_limit_per_s: float | None = None) -> ActionLimits:
        """Limits from a gymnasium ``Box`` action space (its bounds, optional rate limit)."""
        low = np.asarray(space.low, dtype=float).reshape(-1)
        high = np.asarray(space.high, dtype=float).reshape(-1)
        return cls(n_channels=len(low), low=low, high=high, rate_limit_per_s=rate_limit_per_s)
