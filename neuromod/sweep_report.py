"""Deprecated: the sweep's aggregate report moved to :mod:`neuromod.sweep.report`; this module
re-exports its names and warns."""

from __future__ import annotations

import warnings
from typing import Any

from neuromod.sweep import report as _report
from neuromod.sweep.report import (  # noqa: F401  (re-exported)
    CLINICAL,
    KEY_METRICS,
    PAIRED_METRIC,
    SKIP_METRICS,
    _paired_of,
    _points_of,
    _stats_of,
    aggregate,
    figure_png,
    learned_name,
    paired_comparison,
    render_html,
    write_html,
    write_json,
)

warnings.warn(
    "neuromod.sweep_report moved to neuromod.sweep.report", DeprecationWarning, stacklevel=2
)


def __getattr__(name: str) -> Any:
    """Every other name of :mod:`neuromod.sweep.report` (its private helpers too)."""
    try:
        return getattr(_report, name)
    except AttributeError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


__all__ = ["aggregate", "render_html", "write_html", "write_json"]
