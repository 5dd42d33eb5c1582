"""The command line's ``--seeds`` and ``--set PATH=V1,V2``: a value is read as TOML (``0.3``,
``true``, ``"text"``, ``[0, 2]``; a bare word is a string)."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable, Sequence
from typing import Any

from neuromod.sweep.common import SweepError


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"``, ``"0-4,10"``: the seeds, in order, each once."""
    seeds: list[int] = []
    bad = SweepError(
        [f"--seeds: {text!r} is not allowed (allowed: integers and ranges, e.g. 0-9 or 0,2,5)"]
    )
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise bad
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise bad
        if hi > 2**31 - 1:
            raise SweepError(
                [f"--seeds: {hi} is not allowed (allowed: integers from 0 to {2**31 - 1})"]
            )
        seeds += [k for k in range(lo, hi + 1) if k not in seeds]
    return seeds


def parse_value(text: str) -> Any:
    """One ``--set`` value, read as TOML (a bare word is a string)."""
    text = text.strip()
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text
    if not isinstance(v, str | int | float | bool | list | dict):
        return text  # a TOML date or time: the text as written
    return v


def _split_values(text: str) -> list[str]:
    """Split on commas outside quotes, brackets and braces."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return out


_PATH = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)*$")


def parse_setting(text: str) -> tuple[str, list[Any]]:
    """``"budgets.energy=0.3,0.5"`` -> ``("budgets.energy", [0.3, 0.5])``."""
    path, eq, values = text.partition("=")
    path = path.strip()
    if not eq or not _PATH.match(path):
        raise SweepError(
            [
                f"--set: {text!r} is not allowed (allowed: PATH=VALUE[,VALUE...], e.g. budgets.energy=0.3,0.5)"
            ]
        )
    if path == "seed":
        raise SweepError(["--set seed: not allowed (allowed: --seeds, e.g. --seeds 0-9)"])
    parts = _split_values(values)
    if any(not p.strip() for p in parts):
        raise SweepError([f"--set {path}: {values!r} is not allowed (allowed: non-empty values)"])
    vals = [parse_value(p) for p in parts]
    uniq: list[Any] = []
    for v in vals:
        if not any(v == u and type(v) is type(u) for u in uniq):
            uniq.append(v)
    return path, uniq


def _settings_list(settings: Iterable[str | tuple[str, Sequence[Any]]]) -> list[tuple[str, list]]:
    out: list[tuple[str, list]] = []
    for item in settings:
        path, vals = parse_setting(item) if isinstance(item, str) else (item[0], list(item[1]))
        if any(p == path for p, _ in out):
            raise SweepError([f"--set {path}: given twice (allowed: once, with every value)"])
        out.append((path, vals))
    return out
