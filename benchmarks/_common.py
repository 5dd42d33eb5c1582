"""What every benchmark reports beside its figures: the machine and the date."""

from __future__ import annotations

import datetime as dt
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from neuromod.runner import machine  # noqa: E402

__all__ = ["machine", "today"]


def today() -> str:
    return dt.date.today().isoformat()
