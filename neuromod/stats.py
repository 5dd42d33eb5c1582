"""Pure statistics across patients: the 95 % interval every metric reports and the verdict a
budget gets on it. A leaf module (numpy, scipy, the standard library): the runner, the
report, detection and sweeps all import from here.

Interval: Student-t, mean +- t(0.975, n - 1) s / sqrt(n) over the n held-out patients (each
patient's value is one sample); with one patient the interval is the point. Budgets are judged
on the one-sided 95 % upper bound mean + t(0.95, n - 1) s / sqrt(n).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def mean_ci95(values: Any) -> dict[str, Any]:
    """``{"mean", "ci95": [lo, hi], "ucb95", "n"}``: the two-sided Student-t 95 % interval
    across the values (patients) and the one-sided 95 % upper confidence bound
    mean + t(0.95, n - 1) s / sqrt(n) that budgets are judged on."""
    from scipy import stats

    x = np.asarray(values, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci95": [None, None], "ucb95": None, "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "ci95": [m, m], "ucb95": m, "n": 1}
    se = float(x.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    return {
        "mean": m,
        "ci95": [m - half, m + half],
        "ucb95": m + float(stats.t.ppf(0.95, n - 1)) * se,
        "n": n,
    }


BUDGET_PASS, BUDGET_UNCERTAIN, BUDGET_FAIL = "pass", "uncertain", "fail"


def budget_verdict(stat: dict[str, Any] | None, budget: float) -> str:
    """``pass`` when the one-sided 95 % upper bound across patients is within the budget,
    ``uncertain`` when only the mean is, ``fail`` when the mean is over (or nothing was
    measured)."""
    stat = stat or {}
    mean, ucb = stat.get("mean"), stat.get("ucb95", stat.get("mean"))
    if mean is None or mean > budget + 1e-12:
        return BUDGET_FAIL
    return BUDGET_PASS if ucb is not None and ucb <= budget + 1e-12 else BUDGET_UNCERTAIN


def _add_budgets(m: dict[str, Any], budgets: dict[str, float]) -> None:
    """Each budget against the controller's cost across patients, judged on the one-sided
    95 % upper bound (``budget_verdicts``); met only where that bound is within it."""
    verdicts = {c: budget_verdict(m.get(c), b) for c, b in budgets.items()}
    m["budget_verdicts"] = verdicts
    m["budgets_met"] = {c: v == BUDGET_PASS for c, v in verdicts.items()}
    m["budgets_pass"] = all(m["budgets_met"].values())
