"""The optional ``[data]`` extra: import its packages, or say in one line how to install them."""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL = "pip install 'neuromod[data]'"

# module -> the distribution's name on PyPI
_DIST = {"mne": "mne", "mne_bids": "mne-bids", "pybv": "pybv", "pynwb": "pynwb", "pandas": "pandas"}


class MissingExtraError(ImportError):
    """A package of the ``[data]`` extra is not installed; the message is one line that says
    what needs it and how to install it."""


def require(what: str, *modules: str) -> list[ModuleType]:
    """Import ``modules`` (for ``what``, e.g. "reading NWB"), or raise MissingExtraError."""
    out, missing = [], []
    for name in modules:
        try:
            out.append(importlib.import_module(name))
        except ImportError:
            missing.append(_DIST.get(name, name))
    if missing:
        raise MissingExtraError(
            f"{what} needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
            f"not installed (the data extra: {INSTALL})"
        )
    return out
