"""An independent audit of applied commands against the hard limits.

It restates the limits from :class:`~safety.limits.StimulationLimits` directly (window,
charge density, Shannon k, total current, ramps as far as the absolute limits allow) and
never uses the shield's own bounds or records, so reports and benchmarks can count
violations the shield might not know it made.
"""

from __future__ import annotations

import numpy as np

from safety.limits import StimulationLimits
from safety.shield import TOLERANCE_MA


def count_violations(
    limits: StimulationLimits,
    dt_s: float,
    previous_ma: np.ndarray,
    applied_ma: np.ndarray,
    upper_ma: np.ndarray | None = None,
) -> dict[str, int]:
    """Count rows of ``applied_ma`` (n, C) that break each hard limit, given ``previous_ma``.

    Ramps are judged only where the previous command is finite and the ramp is compatible
    with the absolute limits (absolute limits win, see :mod:`safety.shield`).
    ``upper_ma``: each row's programmed upper limit (n, C) or (C,) where the patients are
    programmed; it lowers the window's top (``amplitude_max``) and the ramps' clip alike.
    """
    u = np.atleast_2d(np.asarray(applied_ma, dtype=float))
    prev = np.atleast_2d(np.asarray(previous_ma, dtype=float))
    tol = TOLERANCE_MA
    finite = np.isfinite(u).all(axis=1)
    uu = np.where(np.isfinite(u), u, 0.0)
    with np.errstate(divide="ignore"):
        k = limits.shannon_k(np.maximum(uu, 0.0))
    top = np.asarray(limits.amplitude_ma_max, dtype=float)
    upper = np.asarray(limits.upper_ma, dtype=float)
    if upper_ma is not None:
        top = np.minimum(top, np.asarray(upper_ma, dtype=float))
        upper = np.minimum(upper, np.asarray(upper_ma, dtype=float))
    out = {
        "not_finite": int(np.sum(~finite)),
        "amplitude_min": int(np.sum((uu < limits.lower_ma - tol).any(axis=1))),
        "amplitude_max": int(np.sum((uu > top + tol).any(axis=1))),
        "charge_density": int(
            np.sum(
                (limits.charge_density_uc_cm2(uu) > limits.charge_density_limit_uc_cm2 + 1e-9).any(
                    axis=1
                )
            )
        ),
        "shannon_k": int(np.sum((k > limits.shannon_k_limit + 1e-9).any(axis=1))),
        "total_current": int(np.sum(uu.sum(axis=1) > limits.total_ma + tol)),
    }
    known = np.isfinite(prev).all(axis=1)
    p = np.where(np.isfinite(prev), prev, 0.0)
    ceil = np.clip(p + limits.ramp_up * dt_s, limits.lower_ma, upper)
    floor = np.clip(p - limits.ramp_down * dt_s, limits.lower_ma, upper)
    out["ramp_up"] = int(np.sum(known & (uu > ceil + tol).any(axis=1)))
    floor_ok = floor.sum(axis=1) <= limits.total_ma
    out["ramp_down"] = int(np.sum(known & floor_ok & (uu < floor - tol).any(axis=1)))
    out["total"] = int(sum(out.values()))
    return out
