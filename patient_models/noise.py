"""Per-patient random streams (:class:`NoiseBank`): what the models and the sensor draw their
noise from.

Its own module so that ``base`` (the models) and ``sensor`` (the sensing front end) both
import it and neither imports the other for it.
"""

from __future__ import annotations

import numpy as np


class NoiseBank:
    """Per-patient random streams, drawn in blocks so the batch needs no per-step loop.

    Each patient owns a ``Generator``; a named stream pre-draws ``block`` steps of noise for
    every patient at once (one short loop over patients per block), so patient ``k``'s draws
    do not depend on which other patients share the batch.
    """

    def __init__(self, rngs: list[np.random.Generator], block: int = 256) -> None:
        self._rngs = rngs
        self._block = block
        self._buffers: dict[str, tuple[np.ndarray, int]] = {}

    def _draw(self, name: str, shape: tuple[int, ...], kind: str) -> np.ndarray:
        buf, i = self._buffers.get(name, (None, self._block))
        if buf is None or i >= self._block or buf.shape[2:] != shape:
            if kind == "normal":
                blocks = [g.standard_normal((self._block, *shape)) for g in self._rngs]
            else:
                blocks = [g.random((self._block, *shape)) for g in self._rngs]
            buf, i = np.stack(blocks), 0
        self._buffers[name] = (buf, i + 1)
        return buf[:, i]

    def normal(self, name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Standard normal draws of shape ``(n_patients, *shape)`` from stream ``name``."""
        return self._draw(name, tuple(shape), "normal")

    def uniform(self, name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
        """Uniform [0, 1) draws of shape ``(n_patients, *shape)`` from stream ``name``."""
        return self._draw(name, tuple(shape), "uniform")
