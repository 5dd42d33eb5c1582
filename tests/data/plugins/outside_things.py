"""Outside models and controllers for tests/test_plugins.py: good ones and broken ones."""

import numpy as np

from patient_models import PatientModel
from patient_models.linear import LinearModel


class NotAModel:
    name = "not_a_model"


class HalfModel(PatientModel):
    """Implements two of the four hooks."""

    name = "half_model"

    def _draw_params(self, rngs, variability, overrides):
        return {}

    def _reset_state(self):
        pass


class CrashingModel(LinearModel):
    """Follows the protocol, then fails to simulate."""

    name = "crashing_model"

    def _advance(self, amplitude_ma):
        raise RuntimeError("the integrator diverged")


class RenamedLinear(LinearModel):
    """A working outside model (the linear one under another name)."""

    name = "renamed_linear"


class HalfController:
    def __init__(self, *, limits, dt_s):
        pass

    def reset(self, n_envs):
        pass


class Constant:
    def __init__(self, *, limits, dt_s, amplitude_ma=1.0):
        self.u = float(amplitude_ma)
        self.c = limits.n_channels

    def reset(self, n_envs):
        pass

    def act(self, obs):
        return np.full((len(obs), self.c), self.u)
