"""What every part of a sweep shares: the error a user sees, the layouts' version, and the
one-line form of an exception."""

from __future__ import annotations

from collections.abc import Iterable

SWEEP_SCHEMA = 1
"""Version of the ``sweep.json`` and ``cohort.json`` layouts (``docs/scaling.md``)."""


class SweepError(ValueError):
    """A sweep a user asked for cannot start; ``lines`` says why, one problem per line."""

    def __init__(self, lines: Iterable[str]) -> None:
        self.lines = list(lines)
        super().__init__("\n".join(self.lines))


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0]}" if msg else type(e).__name__
