"""The independent audit: the applied commands checked against the hard limits, apart from
the shield that produced them (:func:`safety.audit.count_violations` for neuromodulation, the
box and its rate limit for walkers)."""

from __future__ import annotations

from typing import Any

import numpy as np

from neuromod.runner.metrics import Accumulator


def _audit_rows(
    limits: Any,
    dt_s: float,
    prev: np.ndarray,
    applied: np.ndarray,
    acc: Accumulator,
    upper_ma: np.ndarray | None = None,
) -> None:
    """Count the hard-limit violations of ``applied`` (n, C) into ``acc``; ``upper_ma``:
    each patient's programmed upper limit (n, C), audited as the window's top."""
    from safety.audit import count_violations

    total = count_violations(limits, dt_s, prev, applied, upper_ma)
    if total["total"] == 0:
        return
    for kind, v in total.items():
        if kind != "total" and v:
            acc.violation_kinds[kind] = acc.violation_kinds.get(kind, 0) + int(v)
    for i in range(applied.shape[0]):  # rare: attribute to patients
        top = None if upper_ma is None else upper_ma[i : i + 1]
        row = count_violations(limits, dt_s, prev[i : i + 1], applied[i : i + 1], top)
        acc.violations[i] += row["total"]


def _box_violations(shield: Any, prev: np.ndarray | None, applied: np.ndarray) -> int:
    """1 if the applied action leaves the box (or breaks a finite rate limit), else 0."""
    if shield is None:
        return 0
    lim, tol = shield.limits, 1e-9
    bad = not np.all(np.isfinite(applied))
    bad |= bool(np.any(applied < lim.lower_ma - tol) or np.any(applied > lim.upper_ma + tol))
    if prev is not None and np.all(np.isfinite(lim.ramp_up)):
        step = lim.ramp_up * shield.dt_s
        bad |= bool(np.any(np.abs(applied - prev) > step + tol))
    return int(bad)
