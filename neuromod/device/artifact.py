"""The policy as files a stimulator can load with numpy alone: ``policy.npz`` and
``manifest.json``.

``policy.npz`` (``np.savez``, no pickles) holds, in the dtypes the controller computes with:

- ``steps``: the MLP's steps in order (unicode strings, :data:`~neuromod.device.policy.STEPS`);
- ``w0, b0, w1, b1, ...``: each linear layer's weight ``(in, out)`` (the transpose of
  ``nn.Linear.weight``, as the controller multiplies by it) and bias ``(out,)``, float32;
- ``squash``: ``"tanh"`` or ``"clip"``; ``low``, ``range``, ``high``: the action box's lower
  bound, width and upper bound, float32 (mA);
- ``precision``: ``"float64"`` or ``"float32"``, the controller's arithmetic, which the
  runtime repeats;
- ``obs_mean``, ``obs_var`` (float64, ``(obs_dim,)``), present only with a normaliser, and
  ``obs_clip`` (float64 scalar).

``manifest.json``: the format and its version, the neuromod and numpy versions that wrote it,
the source run (whatever the exporter was given), the sha256 of ``policy.npz``, and every
array's name, shape and dtype. :func:`load_policy` checks the format version and the checksum
before reading an array. Loading imports numpy and the standard library only; exporting reads
a :class:`~neuromod.controllers.learned.LearnedController` and so needs torch (imported
there, not at module level).
"""

from __future__ import annotations

import hashlib
import json
import os
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from neuromod.device.policy import LINEAR, RELU, SIGMOID_TANH, TANH, NumpyPolicy

if TYPE_CHECKING:
    from neuromod.controllers.learned import LearnedController

FORMAT = "neuromod-device-policy"
FORMAT_VERSION = 1
POLICY_FILE = "policy.npz"
MANIFEST_FILE = "manifest.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _version(dist: str, fallback: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return fallback


def policy_arrays(controller: LearnedController) -> dict[str, np.ndarray]:
    """The controller's policy as the arrays of ``policy.npz``: copies of what its forward
    pass multiplies by (its ``_layers``), in its dtypes. ValueError for a step numpy does not
    reproduce (an MLP module other than Linear, the learners' Tanh, nn.Tanh and nn.ReLU)."""
    import torch

    from neuromod.learn.ensemble import tanh_

    arrays: dict[str, np.ndarray] = {}
    steps: list[str] = []
    n = 0
    # The controller's own view of its MLP (detached parameters, the activation functions it
    # calls): reading it rather than rebuilding it from the actor keeps the two in step.
    for step in controller._layers:
        if step[0] == "linear":
            bias, weight_t = step[1], step[2]
            arrays[f"w{n}"] = np.ascontiguousarray(weight_t.detach().cpu().numpy())
            arrays[f"b{n}"] = bias.detach().cpu().numpy().copy()
            steps.append(LINEAR)
            n += 1
        elif step[0] is tanh_:
            steps.append(SIGMOID_TANH)
        elif step[0] is torch.tanh:
            steps.append(TANH)
        elif step[0] is torch.relu:
            steps.append(RELU)
        else:
            what = type(step[1]).__name__ if step[0] == "module" else repr(step[0])
            raise ValueError(f"cannot export the MLP step {what}: numpy has no equivalent here")
    arrays["steps"] = np.array(steps)
    arrays["squash"] = np.array(str(controller._squash))
    arrays["low"] = np.asarray(controller._low).copy()
    arrays["range"] = np.asarray(controller._range).copy()
    arrays["high"] = np.asarray(controller._high).copy()
    arrays["precision"] = np.array(str(controller.precision))
    if controller.obs_mean is not None:
        arrays["obs_mean"] = np.array(controller.obs_mean, dtype=np.float64)
        arrays["obs_var"] = np.array(controller.obs_var, dtype=np.float64)
    arrays["obs_clip"] = np.array(controller.obs_clip, dtype=np.float64)
    return arrays


def export_policy(controller: LearnedController, out_dir: str | Path, *, source: dict) -> Path:
    """Write ``policy.npz`` and ``manifest.json`` for ``controller`` into ``out_dir``
    (created); ``source``: plain JSON data on where the policy came from (run folder,
    checkpoint, algorithm, step...), copied into the manifest. Returns ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = policy_arrays(controller)
    npz = out / POLICY_FILE
    tmp = out / f".{POLICY_FILE}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)
    os.replace(tmp, npz)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "neuromod_version": _version("neuromod", "unknown"),
        "numpy_version": np.__version__,
        "source": dict(source),
        "obs_dim": int(arrays["w0"].shape[0]),
        "n_channels": int(arrays["low"].shape[0]),
        "squash": str(arrays["squash"]),
        "precision": str(arrays["precision"]),
        "steps": arrays["steps"].tolist(),
        "normalizer": "obs_mean" in arrays,
        "files": {POLICY_FILE: {"sha256": _sha256(npz)}},
        "arrays": {
            k: {"shape": list(v.shape), "dtype": v.dtype.str} for k, v in sorted(arrays.items())
        },
    }
    (out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out


CONTROLLER_FORMAT = "neuromod-device-controller"
CONTROLLER_FORMAT_VERSION = 2
"""A whole controller's export (:mod:`neuromod.device.controller`), whose ``policy.npz`` is
the same file as a policy export's. Version 2 adds what a version-1 runtime cannot run: a
policy acting into the shield's box (``action_map`` kind ``feasible_box``) and the
observation's memory of the device's own delivery; an export needing neither is written as
version 1, which every runtime reads."""
FORMATS = {FORMAT: FORMAT_VERSION, CONTROLLER_FORMAT: CONTROLLER_FORMAT_VERSION}
"""The manifests this runtime reads, each with the newest version it reads."""
READS = {FORMAT: (FORMAT_VERSION,), CONTROLLER_FORMAT: (1, CONTROLLER_FORMAT_VERSION)}
"""Every version of each manifest this runtime reads."""


def read_manifest(art_dir: str | Path, formats: tuple[str, ...] = tuple(FORMATS)) -> dict[str, Any]:
    """The manifest, checked for its format (one of ``formats``) and that format's version
    (one-line ValueError otherwise)."""
    path = Path(art_dir) / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (allowed: an export directory)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a manifest (not JSON: {e.msg})") from None
    fmt = manifest.get("format") if isinstance(manifest, dict) else None
    if fmt not in formats:
        raise ValueError(f"{path}: not a {' or '.join(formats)} manifest")
    if manifest.get("format_version") not in READS[fmt]:
        raise ValueError(
            f"{path}: format version {manifest.get('format_version')!r} is unknown "
            f"(this runtime reads version {' or '.join(str(v) for v in READS[fmt])})"
        )
    return manifest


def read_arrays(
    art_dir: Path, manifest: dict[str, Any], name: str, declared: dict[str, Any]
) -> dict[str, np.ndarray]:
    """The arrays of ``art_dir / name`` after checking its sha256 against the manifest and
    every declared array's shape and dtype (one-line ValueError when anything differs)."""
    npz = Path(art_dir) / name
    try:
        expected = manifest["files"][name]["sha256"]
    except (KeyError, TypeError):
        raise ValueError(f"{Path(art_dir) / MANIFEST_FILE}: no sha256 for {name}") from None
    if not npz.is_file():
        raise ValueError(f"{npz}: no such file (the manifest lists it)")
    actual = _sha256(npz)
    if actual != expected:
        raise ValueError(
            f"{npz}: checksum mismatch (sha256 {actual[:16]}..., the manifest says "
            f"{str(expected)[:16]}...): the file is damaged or was changed after export"
        )
    with np.load(npz, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    for key, meta in declared.items():
        a = arrays.get(key)
        if a is None or list(a.shape) != meta["shape"] or a.dtype.str != meta["dtype"]:
            raise ValueError(f"{npz}: array {key!r} does not match the manifest")
    return arrays


def policy_from_arrays(arrays: dict[str, np.ndarray]) -> NumpyPolicy:
    """A :class:`NumpyPolicy` from the arrays of ``policy.npz``."""
    steps = [str(s) for s in arrays["steps"].tolist()]
    n_linear = steps.count(LINEAR)
    return NumpyPolicy(
        steps,
        [arrays[f"w{i}"] for i in range(n_linear)],
        [arrays[f"b{i}"] for i in range(n_linear)],
        str(arrays["squash"]),
        arrays["low"],
        arrays["range"],
        arrays.get("obs_mean"),
        arrays.get("obs_var"),
        float(arrays["obs_clip"]),
        high=arrays.get("high"),
        precision=str(arrays["precision"]) if "precision" in arrays else "float32",
    )


def load_policy(art_dir: str | Path) -> NumpyPolicy:
    """The exported policy as a :class:`NumpyPolicy`, after checking the manifest's format
    version and ``policy.npz``'s sha256 (one-line ValueError when either does not match).
    Reads a policy export or a whole controller's."""
    art_dir = Path(art_dir)
    manifest = read_manifest(art_dir)
    declared = manifest.get("arrays", {})
    if manifest["format"] != FORMAT:
        declared = declared.get(POLICY_FILE, {})
    return policy_from_arrays(read_arrays(art_dir, manifest, POLICY_FILE, declared))
