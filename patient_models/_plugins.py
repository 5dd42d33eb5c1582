"""Loading an outside object by name: an import path ``"package.module:Class"`` or the name
of a Python entry point in a group (``neuromod.patient_models``, ``neuromod.controllers``).

Shared by the patient-model registry and by ``neuromod.controllers``; depends on the
standard library only.
"""

from __future__ import annotations

import importlib
import importlib.metadata as md
from typing import Any


class PluginError(ValueError):
    """An outside model or controller could not be used: one line naming it and why."""


def entry_points(group: str) -> dict[str, md.EntryPoint]:
    """The entry points of ``group`` by name (installed distributions only)."""
    return {ep.name: ep for ep in md.entry_points(group=group)}


def is_import_path(spec: str) -> bool:
    return isinstance(spec, str) and ":" in spec


def load(spec: str, group: str, kind: str) -> tuple[Any, dict[str, Any]]:
    """``(object, origin)`` for ``spec``: an import path ``module:attr`` or an entry point
    name of ``group``. ``origin`` says where it came from: ``{"spec", "module", "qualname",
    "distribution", "version", "via"}``. Raises :class:`PluginError` (one line)."""
    if is_import_path(spec):
        module_name, _, attr = spec.partition(":")
        if not module_name or not attr:
            raise PluginError(f"{spec!r}: an import path is 'package.module:Name'")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as e:
            raise PluginError(
                f"{spec!r}: module {e.name!r} not found (is the package installed in this "
                "environment, or on PYTHONPATH?)"
            ) from None
        except Exception as e:  # noqa: BLE001 - an import that fails is the plugin's error
            raise PluginError(
                f"{spec!r}: importing {module_name} failed: {type(e).__name__}: {e}"
            ) from None
        obj: Any = module
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise PluginError(f"{spec!r}: {module_name} has no attribute {attr!r}")
            obj = getattr(obj, part)
        via = "import path"
    else:
        eps = entry_points(group)
        if spec not in eps:
            known = ", ".join(sorted(eps)) or "none installed"
            raise PluginError(
                f"{spec!r}: no {kind} of that name (entry points of group {group}: {known}; "
                "or give an import path 'package.module:Name')"
            )
        try:
            obj = eps[spec].load()
        except Exception as e:  # noqa: BLE001
            raise PluginError(
                f"{spec!r}: loading entry point {eps[spec].value} failed: {type(e).__name__}: {e}"
            ) from None
        module_name = eps[spec].module
        via = f"entry point ({group})"
    return obj, origin_of(obj, spec, module_name, via)


def origin_of(obj: Any, spec: str, module_name: str, via: str) -> dict[str, Any]:
    """Where ``obj`` comes from: its module, qualified name, distribution and version."""
    top = module_name.split(".")[0]
    dist = version = None
    try:
        names = md.packages_distributions().get(top) or []
        if names:
            dist = names[0]
            version = md.version(dist)
    except Exception:  # noqa: BLE001 - metadata is best effort
        pass
    if version is None:
        mod = importlib.import_module(top) if top else None
        version = getattr(mod, "__version__", None)
    return {
        "spec": spec,
        "module": getattr(obj, "__module__", module_name),
        "qualname": getattr(obj, "__qualname__", getattr(obj, "__name__", repr(obj))),
        "distribution": dist,
        "version": None if version is None else str(version),
        "via": via,
    }
