"""A proportional beta controller: amplitude = gain * (estimated level - target), clipped.

neuromod builds it as ``BetaProportional(limits=..., dt_s=..., **params)`` with the
scenario's ``compare.params.beta_proportional`` table; it sees only the device's
observation (column 0: the estimated biomarker level relative to untreated).
"""

from __future__ import annotations

import numpy as np


class BetaProportional:
    name = "beta_proportional"

    def __init__(self, *, limits, dt_s: float, gain_ma: float = 3.0, target: float = 0.5):
        self.lo = np.asarray(limits.lower_ma, float)
        self.hi = np.asarray(limits.upper_ma, float)
        self.gain_ma, self.target = float(gain_ma), float(target)

    def reset(self, n_envs: int) -> None:
        self.n = n_envs

    def act(self, obs: np.ndarray) -> np.ndarray:
        level = np.asarray(obs, float)[:, :1]
        u = self.gain_ma * (level - self.target)
        return np.clip(np.broadcast_to(u, (len(level), len(self.hi))), self.lo, self.hi)

    def params(self) -> dict:
        return {"gain_ma": self.gain_ma, "target": self.target}
