"""Simulated patients for closed-loop neuromodulation: dynamics, stimulation, sensor, cohorts.

Depends on numpy and scipy only; never imports ``neuromod`` or ``safety``.

    >>> import patient_models
    >>> m = patient_models.make("linear", n_patients=4, seed=0)
    >>> z = m.reset(); z = m.step([[1.0]] * 4)
"""

from __future__ import annotations

from typing import Any

from patient_models import _plugins
from patient_models._plugins import PluginError
from patient_models.base import NoiseBank, PatientModel, Truth, apply_overrides, per_patient
from patient_models.sensor import Sensor

_REGISTRY: dict[str, type[PatientModel]] = {}


def register(cls: type[PatientModel]) -> type[PatientModel]:
    """Register a model class under ``cls.name`` (usable as a decorator)."""
    if not cls.name:
        raise ValueError("a patient model needs a non-empty class attribute `name`")
    _REGISTRY[cls.name] = cls
    return cls


def _load_builtin() -> None:
    # Imported lazily so a broken optional model cannot break the others.
    import importlib

    for mod in ("linear", "pavlides", "kuramoto", "epileptor"):
        try:
            importlib.import_module(f"patient_models.{mod}")
        except ModuleNotFoundError as e:
            if e.name != f"patient_models.{mod}":
                raise


ENTRY_POINT_GROUP = "neuromod.patient_models"
"""Python entry points of this group name outside patient models (``name = "pkg.mod:Class"``)."""

HOOKS = ("_draw_params", "_reset_state", "_advance", "_make_feature")
"""What a model must implement (see ``docs/bring_your_own.md``)."""


def available() -> list[str]:
    """Names of the registered patient models and of the installed entry points."""
    _load_builtin()
    return sorted(set(_REGISTRY) | set(_plugins.entry_points(ENTRY_POINT_GROUP)))


def check_model_class(cls: Any, spec: str) -> type[PatientModel]:
    """``cls`` if it follows the protocol, else :class:`PluginError` naming what is missing."""
    if not (isinstance(cls, type) and issubclass(cls, PatientModel)):
        raise PluginError(
            f"{spec!r}: {getattr(cls, '__qualname__', cls)!r} is not a patient model (allowed: "
            "a subclass of patient_models.PatientModel)"
        )
    missing = [h for h in HOOKS if getattr(cls, h) is getattr(PatientModel, h)]
    if missing:
        raise PluginError(
            f"{spec!r}: {cls.__qualname__} does not meet the protocol: it does not implement "
            f"{', '.join(missing)} (docs/bring_your_own.md)"
        )
    if not cls.name:
        raise PluginError(f"{spec!r}: {cls.__qualname__} needs a non-empty class attribute `name`")
    return cls


def resolve(name: str) -> type[PatientModel]:
    """The model class ``name`` stands for: a registered name (the built-ins, or one a
    package registered with :func:`register`), an entry point of :data:`ENTRY_POINT_GROUP`,
    or an import path ``"package.module:Class"``. :class:`PluginError` (a ValueError, one
    line) when it is none of these or does not follow the protocol."""
    _load_builtin()
    if name in _REGISTRY:
        return _REGISTRY[name]
    if not _plugins.is_import_path(name) and name not in _plugins.entry_points(ENTRY_POINT_GROUP):
        raise PluginError(
            f"unknown patient model {name!r} (allowed: one of the available models "
            f"{', '.join(available())}, an entry point of group {ENTRY_POINT_GROUP}, or an "
            "import path 'package.module:Class')"
        )
    cls, _ = _plugins.load(name, ENTRY_POINT_GROUP, "patient model")
    return check_model_class(cls, name)


def origin(name: str) -> dict[str, Any]:
    """Where model ``name`` comes from: ``{"spec", "name", "module", "qualname",
    "distribution", "version", "via"}`` (for summaries, reports and logs)."""
    cls = resolve(name)
    via = "built-in" if cls.__module__.startswith("patient_models.") else "registered"
    if _plugins.is_import_path(name) or name in _plugins.entry_points(ENTRY_POINT_GROUP):
        via = (
            "import path" if _plugins.is_import_path(name) else f"entry point ({ENTRY_POINT_GROUP})"
        )
    out = _plugins.origin_of(cls, name, cls.__module__, via)
    return {"spec": name, "name": cls.name, **{k: v for k, v in out.items() if k != "spec"}}


def make(name: str, n_patients: int = 1, seed: int = 0, **overrides: Any) -> PatientModel:
    """Build ``n_patients`` patients of model ``name`` (see :func:`resolve`; nominal
    parameters unless ``variability=True``); ``overrides`` set model parameters or
    ``dt_s``, ``sensor``, ..."""
    return resolve(name)(n_patients=n_patients, seed=seed, **overrides)


def cohort(name: str, n: int, seed: int, **overrides: Any) -> PatientModel:
    """A cohort of ``n`` virtual patients whose key parameters vary (see each model's docs).

    Training and held-out cohorts should use different seeds: patient ``k`` of seed ``s`` is
    drawn from ``default_rng([s, k])``.
    """
    return make(name, n_patients=n, seed=seed, variability=True, **overrides)


__all__ = [
    "ENTRY_POINT_GROUP",
    "NoiseBank",
    "PatientModel",
    "PluginError",
    "Sensor",
    "Truth",
    "apply_overrides",
    "available",
    "cohort",
    "check_model_class",
    "make",
    "origin",
    "per_patient",
    "register",
    "resolve",
]
