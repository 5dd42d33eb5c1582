"""What a stimulator runs: the exported controller, with numpy and the standard library only.

:func:`load_controller` reads an export directory (``neuromod export-controller``; written by
:func:`neuromod.device.export.export_controller`, which needs the training stack) and gives
one patient's :class:`DeviceController`: estimate, detect, observe, act, shield, one control
period per call (``docs/device.md``). :func:`export_policy` / :func:`load_policy` write and
read the policy alone (:class:`NumpyPolicy`). Importing this package imports neither torch
nor gymnasium nor cvxpy nor scipy.
"""

from __future__ import annotations

from neuromod.device.artifact import (
    CONTROLLER_FORMAT,
    CONTROLLER_FORMAT_VERSION,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_FILE,
    POLICY_FILE,
    export_policy,
    load_policy,
    read_manifest,
)
from neuromod.device.controller import (
    CONTROLLER_FILE,
    ExportError,
    load_controller,
    read_controller_manifest,
)
from neuromod.device.policy import NumpyPolicy
from neuromod.device.runtime import DeviceController

__all__ = [
    "CONTROLLER_FILE",
    "CONTROLLER_FORMAT",
    "CONTROLLER_FORMAT_VERSION",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_FILE",
    "POLICY_FILE",
    "DeviceController",
    "ExportError",
    "NumpyPolicy",
    "export_policy",
    "load_controller",
    "load_policy",
    "read_controller_manifest",
    "read_manifest",
]
