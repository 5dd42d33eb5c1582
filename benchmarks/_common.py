"""What every benchmark reports beside its figures: the machine and the date."""

from __future__ import annotations

import datetime as dt
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from neuromod.runner import machine  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["commit", "machine", "today"]


def today() -> str:
    return dt.date.today().isoformat()


def commit() -> str | None:
    """The checked-out commit, "-dirty" when tracked files differ from it; None without git."""
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        )
    except OSError:
        return None
    sha = out.stdout.strip() or None
    return f"{sha}-dirty" if sha and dirty.stdout.strip() else sha
