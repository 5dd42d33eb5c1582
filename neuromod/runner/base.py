"""What every step of a run shares: its constants, :class:`RunError` and the
:class:`Progress` it reports long work to."""

from __future__ import annotations

from typing import Any, Protocol

STIM_ON_FRACTION = 0.1
"""A period counts as stimulating when an applied amplitude exceeds this x the cDBS amplitude."""

EVAL_SEED_BASE = 10_000
"""Evaluation episode ``e`` resets the patients with ``seed=EVAL_SEED_BASE + e``."""
SUMMARY_SCHEMA = 1
"""Version of the ``summary.json`` layout (docs/outputs.md)."""
REFERENCE = "off"


class RunError(RuntimeError):
    """A run cannot go on for a reason the user can fix (a missing learner, a bad checkpoint)."""


# ---- progress ----------------------------------------------------------------------------------
class Progress(Protocol):
    """What the runner reports long work to (the CLI passes rich bars; tests pass nothing)."""

    def start(self, key: str, description: str, total: float, unit: str) -> None: ...

    def advance(self, key: str, amount: float = 1.0, **fields: Any) -> None: ...

    def update(self, key: str, completed: float, **fields: Any) -> None: ...

    def finish(self, key: str) -> None: ...

    def note(self, message: str) -> None: ...


class QuietProgress:
    """A :class:`Progress` that shows nothing."""

    def start(self, key: str, description: str, total: float, unit: str) -> None:
        pass

    def advance(self, key: str, amount: float = 1.0, **fields: Any) -> None:
        pass

    def update(self, key: str, completed: float, **fields: Any) -> None:
        pass

    def finish(self, key: str) -> None:
        pass

    def note(self, message: str) -> None:
        pass
