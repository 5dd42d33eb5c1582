"""The plan. The cross product of ``seeds`` and every ``--set PATH=V1,V2`` is one run each, named
``seed0__budgets.energy=0.3`` and run by :func:`neuromod.runner.run` into its own directory
under the sweep directory. A setting's path is a dotted scenario path (``learner.env_steps``,
``learner.config.actor_lr``, ``limits.ramp_up_ma_per_s``); a value is read as TOML
(``0.3``, ``true``, ``"text"``, ``[0, 2]``; a bare word is a string; a whole float such as
``1e5`` becomes the integer 100000 where the field asks for an integer). Every combination is
validated through the scenario model (and the learner's config) before anything runs; the
problems raise :class:`~neuromod.sweep.common.SweepError`, one line each.
"""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from neuromod.runner import RunError, learner_config
from neuromod.scenario import LEARNED, Scenario, ScenarioError, validate
from neuromod.sweep.common import SweepError
from neuromod.sweep.parse import _settings_list


@dataclass(frozen=True)
class RunSpec:
    """One run of the sweep: its directory name, seed, settings and validated scenario."""

    name: str
    seed: int
    settings: dict[str, Any]
    scenario: Scenario

    @property
    def group(self) -> str:
        """The settings part of the name (the runs of one combination share it)."""
        return "__".join(f"{k}={_fmt_value(v)}" for k, v in self.settings.items())


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v
    if isinstance(v, int | float):
        return repr(v)
    return json.dumps(v, separators=(",", ""))


def _safe(text: str) -> str:
    """A directory name: letters, digits and ``._=+-``; anything else becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", text)


def run_name(seed: int, settings: dict[str, Any]) -> str:
    """``seed0__learner.env_steps=100000__budgets.energy=0.3``."""
    parts = [f"seed{seed}"] + [f"{k}={_fmt_value(v)}" for k, v in settings.items()]
    name = _safe("__".join(parts))
    if len(name) > 180:  # keep under file-name limits, still unique
        import hashlib

        name = name[:165] + "-" + hashlib.sha1(name.encode()).hexdigest()[:12]
    return name


def _set_path(data: dict[str, Any], path: str, value: Any) -> str | None:
    """Set ``data[a][b][c] = value`` for ``a.b.c``; a problem's text if a parent is no table."""
    parts = path.split(".")
    node = data
    for i, p in enumerate(parts[:-1]):
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        elif not isinstance(nxt, dict):
            return f"{'.'.join(parts[: i + 1])} is not a table (allowed: a path to a field)"
        node = nxt
    node[parts[-1]] = value
    return None


def _attributed(problem_path: str, setting_paths: Iterable[str]) -> str | None:
    for p in setting_paths:
        if (
            problem_path == p
            or problem_path.startswith((p + ".", p + "["))
            or p.startswith(problem_path + ".")
        ):
            return p
    return None


def plan(
    s: Scenario,
    seeds: Sequence[int] | None = None,
    settings: Iterable[str | tuple[str, Sequence[Any]]] = (),
    source: str | None = None,
) -> list[RunSpec]:
    """Every (seed, settings) combination as a validated :class:`RunSpec`, in order (seeds
    outermost); :class:`SweepError` with every problem, one line each, if any is invalid."""
    import itertools

    seeds = list(seeds) if seeds is not None else [s.seed]
    if not seeds:
        raise SweepError(["--seeds: empty (allowed: at least one seed)"])
    sets = _settings_list(settings)
    base = s.model_dump(mode="json", exclude_unset=True)
    src = source or s.name
    specs: list[RunSpec] = []
    lines: list[str] = []
    for seed in seeds:
        for values in itertools.product(*(v for _, v in sets)):
            combo = dict(zip((p for p, _ in sets), values, strict=True))
            sc, problems = _validate_combo(base, seed, combo, src)
            lines += problems
            if sc is not None:
                specs.append(RunSpec(run_name(seed, combo), seed, combo, sc))
    if lines:
        raise SweepError(list(dict.fromkeys(lines)))
    names = [sp.name for sp in specs]
    if len(set(names)) != len(names):  # two values that make the same directory name
        raise SweepError(["--set: two values give the same run directory name (allowed: distinct)"])
    return specs


def _validate_combo(
    base: dict[str, Any], seed: int, combo: dict[str, Any], src: str
) -> tuple[Scenario | None, list[str]]:
    """The scenario for one combination, or the problems (``combo`` is updated where a whole
    float such as ``1e5`` had to become the integer an integer field asks for)."""
    for _attempt in range(2):
        data = copy.deepcopy(base)
        data["seed"] = seed
        bad = [f"--set {p}: {b}" for p, v in combo.items() if (b := _set_path(data, p, v))]
        if bad:
            return None, bad
        label = ", ".join(f"{k}={_fmt_value(v)}" for k, v in combo.items())
        try:
            sc = validate(data, src)
        except ScenarioError as e:
            found = [(pr, _attributed(pr.path, combo)) for pr in e.problems]
            msgs = [(at, str(pr)) for pr, at in found]
        else:
            msgs = _learner_problems(sc, combo)
            if not msgs:
                return sc, []
        if not _to_int(combo, msgs):
            return None, [
                f"--set {m}" if at else f"{src}: {m}" + (f" (with {label})" if label else "")
                for at, m in msgs
            ]
    raise AssertionError("unreachable")


def _to_int(combo: dict[str, Any], msgs: list[tuple[str | None, str]]) -> bool:
    """Turn the whole floats that integer fields refused into integers; True if any was."""
    changed = False
    for at, m in msgs:
        v = combo.get(at) if at else None
        if isinstance(v, float) and v.is_integer() and "integer" in m:
            combo[at] = int(v)
            changed = True
    return changed


def _learner_problems(s: Scenario, combo: dict[str, Any]) -> list[tuple[str | None, str]]:
    """The learner's config values, checked now (the runner checks them when it trains)."""
    if not (s.has_learner and LEARNED in s.controllers() and not s.compare.checkpoint):
        return []
    try:
        learner_config(s)
    except RunError as e:
        msg = str(e)
        for p in combo:
            key = p.removeprefix("learner.config.")
            if p.startswith("learner.config.") and msg.startswith(f"learner.{key}:"):
                return [(p, f"{p}:{msg.split(':', 1)[1]}")]
        return [(None, msg)]
    return []
