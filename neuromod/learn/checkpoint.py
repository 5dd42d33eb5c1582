"""Checkpoints: one file with everything a run needs to continue bit for bit.

Written atomically (to a temporary file in the same folder, flushed to disk, then
``os.replace``), so a crash mid-write leaves the previous checkpoint intact. The content is
plain data and tensors, readable with ``torch.load(weights_only=True)``; the env, when the
run pickles it (``LearnerConfig.env_state``), travels as opaque bytes that only ``resume``
unpickles (load checkpoints you trust).
"""

from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_NAME = "checkpoint.pt"
FORMAT = 1


class CheckpointError(ValueError):
    """A file that is not a checkpoint this code wrote (empty, cut short, another format):
    the message names the file and why."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, **state}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint (a file, or a run folder holding ``checkpoint.pt``) onto the CPU;
    :class:`CheckpointError` (a ValueError naming the file) where the file is not one."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except EOFError:
        raise CheckpointError(f"{path}: not a checkpoint (the file is empty)") from None
    except RuntimeError:  # torch's zip reader: a file cut short or damaged
        raise CheckpointError(
            f"{path}: not a complete checkpoint (cut short or damaged: not a whole torch archive)"
        ) from None
    except OSError:
        raise
    except Exception:  # noqa: BLE001 - not torch's format at all (the unpickler raises
        # UnpicklingError, KeyError, ValueError... on text), or objects we never save
        raise CheckpointError(f"{path}: not a checkpoint (not a torch checkpoint file)") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a checkpoint (it holds a {type(state).__name__})")
    if state.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: checkpoint format {state.get('format')!r}, expected {FORMAT}"
        )
    return state


def rng_state() -> dict[str, Any]:
    """The global random states (torch, CUDA, numpy, python) as plain data."""
    # The legacy global numpy stream is saved on purpose: code we do not own may draw from it.
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": [name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
