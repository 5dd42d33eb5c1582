"""TOML text from plain data: what ``neuromod`` writes (resolved scenarios, fit files).

Python's ``tomllib`` reads TOML but does not write it; :func:`dumps_toml` writes the subset
the project needs (nested tables of scalars, lists and inline tables), and ``tomllib`` reads
it back to the same data (``tests/test_scenarios.py``). A leaf module: it imports nothing from
``neuromod``, so the scenario schema and the fitter can both use it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return (
            "{ "
            + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items() if x is not None)
            + " }"
        )
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(data: Mapping[str, Any]) -> str:
    """TOML text for nested dicts of scalars and lists (None values are left out)."""
    lines: list[str] = []

    def table(d: Mapping[str, Any], prefix: tuple[str, ...]) -> None:
        scalars = {k: v for k, v in d.items() if v is not None and not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and (scalars or not subs):
            lines.append("")
            lines.append("[" + ".".join(_key(p) for p in prefix) + "]")
        for k, v in scalars.items():
            lines.append(f"{_key(str(k))} = {_value(v)}")
        for k, v in subs.items():
            table(v, (*prefix, str(k)))

    table(dict(data), ())
    return "\n".join(lines).lstrip("\n") + "\n"
