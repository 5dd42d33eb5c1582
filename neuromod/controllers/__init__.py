"""Controllers: the clinical baselines and the learned policy, behind one small protocol.

A controller sees only the device's observation ``(n, obs_dim)`` and proposes an amplitude
``(n, C)`` in mA; the env's shield projects the proposal, for baselines and learned policies
alike. ``make_controller(name, ...)`` builds any of them by name:

    >>> from safety import StimulationLimits
    >>> c = make_controller("dual_threshold", {"lower": 0.7}, limits=StimulationLimits(), dt_s=0.02)
    >>> c.reset(4)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from neuromod.controllers.baselines import BASELINES, PARAMS, make_baseline
from safety import StimulationLimits

LEARNED = "learned"
"""The name a scenario's ``[compare].controllers`` uses for the policy its learner trains."""
CONTROLLER_NAMES = (*BASELINES, LEARNED)


@runtime_checkable
class Controller(Protocol):
    """What the runner drives: reset per episode, then one proposal per control period."""

    name: str

    def reset(self, n_envs: int) -> None:
        """Start an episode for ``n_envs`` patients."""
        ...

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Observation ``(n, obs_dim)`` -> proposed amplitude ``(n, C)``, mA."""
        ...


class LearnerMissingError(RuntimeError):
    """The learned controller was asked for but ``neuromod.controllers.learned`` is absent."""


def load_learned(checkpoint: str | Path, *, name: str | None = None) -> Controller:
    """The learned policy from a checkpoint file (``neuromod.controllers.learned``)."""
    try:
        from neuromod.controllers.learned import LearnedController
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("neuromod"):
            raise LearnerMissingError(
                "the learned controller needs neuromod.controllers.learned, which is not "
                "installed in this checkout"
            ) from None
        raise
    ctrl = LearnedController.from_checkpoint(Path(checkpoint))
    if name is not None:
        try:
            ctrl.name = name
        except AttributeError:  # a read-only name is fine
            pass
    return ctrl


ENTRY_POINT_GROUP = "neuromod.controllers"
"""Python entry points of this group name outside controllers (``name = "pkg.mod:Class"``)."""


def is_plugin(name: str) -> bool:
    """Whether ``name`` is not a built-in controller (an import path or an entry point)."""
    return name not in CONTROLLER_NAMES


def resolve_controller(spec: str) -> tuple[Any, dict[str, Any]]:
    """``(factory, origin)`` for an outside controller: an import path
    ``"package.module:Class"`` or an entry point of :data:`ENTRY_POINT_GROUP`. The factory
    is called as ``factory(limits=..., dt_s=..., **params)`` and must return an object with
    ``reset(n_envs)`` and ``act(obs) -> (n, C)`` (:class:`Controller`)."""
    from patient_models import _plugins

    if not _plugins.is_import_path(spec) and spec not in _plugins.entry_points(ENTRY_POINT_GROUP):
        raise _plugins.PluginError(
            f"unknown baseline or controller {spec!r}: it is not a controller (allowed: "
            f"{', '.join(CONTROLLER_NAMES)}, an entry point of group {ENTRY_POINT_GROUP}, or "
            "an import path 'package.module:Class')"
        )
    factory, origin = _plugins.load(spec, ENTRY_POINT_GROUP, "controller")
    if not callable(factory):
        raise _plugins.PluginError(
            f"{spec!r}: {origin['qualname']} is not a controller class or factory"
        )
    return factory, origin


def _build_plugin(spec: str, params: Any, limits: StimulationLimits, dt_s: float) -> Controller:
    from patient_models._plugins import PluginError

    factory, _ = resolve_controller(spec)
    try:
        ctrl = factory(limits=limits, dt_s=dt_s, **dict(params or {}))
    except TypeError as e:
        raise PluginError(
            f"{spec!r}: building it as {factory.__qualname__}(limits=..., dt_s=..., **params) "
            f"failed: {e}"
        ) from None
    missing = [m for m in ("reset", "act") if not callable(getattr(ctrl, m, None))]
    if missing:
        raise PluginError(
            f"{spec!r}: {type(ctrl).__qualname__} does not meet the protocol: no "
            f"{' and no '.join(m + '()' for m in missing)} (allowed: reset(n_envs) and "
            "act(obs) -> amplitudes (n, C) in mA)"
        )
    if not isinstance(getattr(ctrl, "name", None), str):
        try:
            ctrl.name = spec
        except AttributeError:
            pass
    return ctrl


def make_controller(
    name: str,
    params: Any = None,
    *,
    limits: StimulationLimits,
    dt_s: float,
    checkpoint: str | Path | None = None,
    program: Any = None,
) -> Controller:
    """Build controller ``name``: a baseline with ``params`` (a dict or its parameter model,
    None for the defaults), ``"learned"`` from ``checkpoint``, or an outside controller
    (:func:`resolve_controller`) with ``params`` as keyword arguments. ``program``: the
    patients' :class:`~neuromod.programming.Program`, whose per-patient settings a clinical
    baseline takes (an outside controller reads the window from the observation)."""
    if name == LEARNED:
        if checkpoint is None:
            raise ValueError("the learned controller needs a checkpoint")
        return load_learned(checkpoint)
    if is_plugin(name):
        return _build_plugin(name, params, limits, dt_s)
    return make_baseline(name, params, limits=limits, dt_s=dt_s, program=program)


__all__ = [
    "BASELINES",
    "CONTROLLER_NAMES",
    "ENTRY_POINT_GROUP",
    "LEARNED",
    "PARAMS",
    "Controller",
    "LearnerMissingError",
    "is_plugin",
    "load_learned",
    "make_controller",
    "resolve_controller",
]
