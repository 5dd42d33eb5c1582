"""What a stimulator runs: the exported controller, with numpy and the standard library only.

:func:`export_policy` writes a :class:`~neuromod.controllers.learned.LearnedController`'s
policy as plain arrays and a manifest (it reads the controller, so it needs torch, imported
only when called); :func:`load_policy` reads them back as a :class:`NumpyPolicy` after
checking the format version and the checksum. Importing this package imports neither torch
nor gymnasium nor cvxpy.
"""

from __future__ import annotations

from neuromod.device.artifact import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_FILE,
    POLICY_FILE,
    export_policy,
    load_policy,
    read_manifest,
)
from neuromod.device.policy import NumpyPolicy

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_FILE",
    "POLICY_FILE",
    "NumpyPolicy",
    "export_policy",
    "load_policy",
    "read_manifest",
]
