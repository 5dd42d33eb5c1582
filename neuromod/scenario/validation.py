"""Validation: every problem of a scenario with its field path and what is allowed, at once."""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import (
    BaseModel,
    ValidationError,
)

from neuromod.scenario.constants import DETECTOR_BASELINES, LEARNED, NEUROMOD_SECTIONS
from neuromod.scenario.model import Scenario, _limits_kwargs


# ---- errors --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    """One thing wrong with a scenario: where, what was given, what is allowed."""

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class ScenarioError(ValueError):
    """A scenario a user wrote is invalid; ``problems`` lists each one with its field path."""

    def __init__(self, problems: Iterable[Problem], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """One line per problem, prefixed with the file when known."""
        pre = f"{self.source}: " if self.source else ""
        return [f"{pre}{p}" for p in self.problems]


def _fmt(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict | list):
        s = json.dumps(value, default=str)
        return s if len(s) <= 60 else s[:57] + "..."
    return repr(value)


_NOUNS = {
    "int": "an integer",
    "float": "a number",
    "bool": "true or false",
    "string": "a string",
    "str": "a string",
    "dict": "a table",
    "model": "a table",
    "list": "a list",
    "tuple": "a list",
}


_UNION_TAGS = {"float", "int", "str", "bool", "list", "dict", "tuple", "none"}
"""Location parts pydantic adds for the members of a union (no field has these names)."""


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The pydantic model a location points into (for listing its allowed keys)."""
    model: Any = Scenario
    for part in loc:
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        field = model.model_fields.get(str(part))
        if field is None:
            return None
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        cand = [a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)]
        model = cand[0] if cand else None
    return model if isinstance(model, type) and issubclass(model, BaseModel) else None


def _pydantic_problems(err: ValidationError) -> list[Problem]:
    out = []
    for e in err.errors(include_url=False):
        loc = tuple(e["loc"])
        # Unions add the member type as a location part ("float", "list[float]"): drop it.
        loc = tuple(p for p in loc if not (isinstance(p, str) and ("[" in p or p in _UNION_TAGS)))
        path = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in loc).replace(".[", "[")
        t, ctx = e["type"], e.get("ctx", {})
        given = e.get("input")
        if t == "extra_forbidden":
            model = _model_at(loc[:-1])
            allowed = ", ".join(model.model_fields) if model else "none"
            out.append(Problem(path, f"unknown key (allowed: {allowed})"))
            continue
        if t == "missing":
            out.append(Problem(path, "missing (required)"))
            continue
        if t in ("greater_than_equal", "greater_than", "less_than_equal", "less_than"):
            op = {
                "greater_than_equal": ">=",
                "greater_than": ">",
                "less_than_equal": "<=",
                "less_than": "<",
            }[t]
            bound = next(iter(ctx.values()))
            allowed = f"{op} {bound}"
            if isinstance(given, float) and not math.isfinite(given):  # nan, inf
                allowed = f"a finite number {op} {bound}"
        elif t == "literal_error":
            allowed = f"one of {ctx.get('expected')}"
        elif t == "string_pattern_mismatch":
            allowed = "letters, digits, '_', '.', '-' (up to 64, starting with a letter or digit)"
        elif t.endswith("_type") or t.endswith("_parsing"):
            noun = t.split("_")[0]
            allowed = _NOUNS.get(noun, noun)
        elif t in ("too_short", "too_long"):
            allowed = f"a list of {ctx.get('min_length', ctx.get('max_length'))}"
            if "min_length" in ctx and "max_length" in ctx:
                allowed = f"a list of {ctx['min_length']} to {ctx['max_length']} items"
            elif t == "too_short":
                allowed = f"a list of at least {ctx.get('min_length')}"
            else:
                allowed = f"a list of at most {ctx.get('max_length')}"
        elif t == "value_error":
            # Our validators write whole sentences: "<given> is not allowed (allowed: ...)".
            out.append(Problem(path, str(ctx.get("error", e["msg"]))))
            continue
        else:
            allowed = e["msg"]
        out.append(Problem(path, f"{_fmt(given)} is not allowed (allowed: {allowed})"))
    # A union reports once per member; keep the first of each path.
    seen: set[str] = set()
    uniq = []
    for p in out:
        if p.path not in seen:
            seen.add(p.path)
            uniq.append(p)
    return uniq


# ---- semantic checks (after the structure is valid) ----------------------------------------
def _limits_problems(table: Any) -> tuple[list[Problem], Any]:
    from safety import LimitsError, StimulationLimits

    if not isinstance(table, dict):
        return [], None
    known = [f for f in StimulationLimits.__dataclass_fields__ if not f.startswith("_")]
    unknown = [k for k in table if k not in known]
    if unknown:
        return [
            Problem(f"limits.{k}", f"unknown key (allowed: {', '.join(known)})") for k in unknown
        ], None
    try:
        return [], StimulationLimits(**_limits_kwargs(table))
    except LimitsError as e:
        return [
            Problem(f"limits.{e.field}", f"{_fmt(e.value)} is not allowed (allowed: {e.allowed})")
        ], None
    except (TypeError, ValueError) as e:
        return [Problem("limits", str(e))], None


def _semantic_problems(s: Scenario, limits: Any) -> list[Problem]:
    out: list[Problem] = []
    walker = s.is_walker
    fields = s.model_fields_set
    if walker:
        for sec in NEUROMOD_SECTIONS:
            if sec in fields:
                out.append(Problem(sec, "does not apply to walker tasks (allowed: leave it out)"))
        for k in ("energy", "side_effect", "over_suppression", "stimulations_per_hour"):
            if getattr(s.budgets, k) is not None:
                out.append(
                    Problem(f"budgets.{k}", "does not apply to walker tasks (allowed: velocity)")
                )
        if s.patients.overrides:
            out.append(Problem("patients.overrides", "does not apply to walker tasks"))
        if s.patients.dt_s is not None:
            out.append(Problem("patients.dt_s", "does not apply to walker tasks"))
        for name in s.compare.controllers or []:
            if name != LEARNED:
                out.append(
                    Problem(
                        "compare.controllers",
                        f"{name!r}: baselines do not apply to walker tasks (allowed: 'learned')",
                    )
                )
    else:
        if s.walker is not None:
            out.append(Problem("walker", "only for walker models (allowed: leave it out)"))
        if s.budgets.velocity is not None:
            out.append(
                Problem(
                    "budgets.velocity",
                    "only for walker models (allowed: energy, side_effect, over_suppression)",
                )
            )
        out += _overrides_problems(s)
        out += _sensor_problems(s)
        if s.detector is None:
            for name in s.compare.controllers or []:
                if name in DETECTOR_BASELINES:
                    out.append(
                        Problem(
                            "compare.controllers",
                            f"{name!r} acts on the seizure detector, and the scenario has none "
                            "(allowed: add a [detector] section)",
                        )
                    )
        if limits is not None:
            out += _amplitude_problems(s, limits)
            out += _outside_model_problems(s, limits)
            out += _outside_controller_problems(s, limits)
    ctrl = s.compare.controllers
    wants_learned = ctrl is None or LEARNED in ctrl
    if ctrl is not None and LEARNED in ctrl and not (s.has_learner or s.compare.checkpoint):
        out.append(
            Problem(
                "compare.controllers",
                "'learned' needs a learner (learner.algo ppo_lag or a2c_lag) or compare.checkpoint",
            )
        )
    if walker and not s.has_learner and not s.compare.checkpoint:
        out.append(
            Problem(
                "learner.algo",
                "'none' leaves a walker task nothing to run (allowed: ppo_lag, a2c_lag)",
            )
        )
    if s.compare.checkpoint and wants_learned and not Path(s.compare.checkpoint).exists():
        out.append(Problem("compare.checkpoint", f"{s.compare.checkpoint}: no such file"))
    out += _learner_config_problems(s)
    if s.learner.action == "window_fraction" and not s.programming.per_patient and not walker:
        out.append(
            Problem(
                "learner.action",
                "'window_fraction' needs per-patient programming (allowed: feasible_box or "
                "ma, or programming.mode = 'per_patient')",
            )
        )
    if s.learner.action == "burst" and s.detector is None and not walker:
        out.append(
            Problem(
                "learner.action",
                "'burst' acts on the seizure detector, and the scenario has none (allowed: "
                "add a [detector] section, or feasible_box)",
            )
        )
    if s.learner.burst:
        from neuromod.burst import BurstConfig

        known = set(BurstConfig.__dataclass_fields__)
        for k in s.learner.burst:
            if k not in known:
                out.append(
                    Problem(
                        f"learner.burst.{k}", f"unknown key (allowed: {', '.join(sorted(known))})"
                    )
                )
        if all(k in known for k in s.learner.burst):
            try:
                burst_config(s)
            except ValueError as e:
                out.append(Problem("learner.burst", str(e).removeprefix("burst: ")))
    if s.learner.action == "ma" and s.programming.per_patient:
        out.append(
            Problem(
                "learner.action",
                "'ma' cannot serve patients with different programmed windows (allowed: "
                "feasible_box or window_fraction)",
            )
        )
    return out


def _overrides_problems(s: Scenario) -> list[Problem]:
    if not s.patients.overrides and not s.patients.scale:
        return []
    import patient_models

    try:
        patient_models.make(
            s.patients.model,
            n_patients=1,
            seed=0,
            param_scale=dict(s.patients.scale) or None,
            **s.patients.overrides,
        )
    except ValueError as e:
        msg = str(e)
        m = re.match(r"unknown parameter\(s\) for '\w+': \[(.*)\]; known: \[(.*)\]", msg)
        if m:
            names = [x.strip(" '") for x in m.group(1).split(",")]
            known = ", ".join(x.strip(" '") for x in m.group(2).split(","))
            return [
                Problem(
                    f"patients.{'scale' if n in s.patients.scale else 'overrides'}.{n}",
                    f"unknown parameter (allowed: {known})",
                )
                for n in names
            ]
        return [Problem("patients.overrides", msg)]
    return []


def _outside_model_problems(s: Scenario, limits: Any) -> list[Problem]:
    """An outside model is built and stepped once, unstimulated and stimulated, up front:
    a model that cannot simulate one patient is a scenario error, not a crash mid-run."""
    if not s.is_outside_model:
        return []
    import numpy as np

    import patient_models

    try:
        m = patient_models.make(
            s.patients.model, n_patients=1, seed=0, n_channels=limits.n_channels
        )
        m.reset(seed=0)
        z = m.step(np.asarray(limits.upper_ma, float)[None, :])
        if np.shape(z) != (1, m.n_biomarkers):
            raise ValueError(f"step returned shape {np.shape(z)}, not (1, {m.n_biomarkers})")
    except Exception as e:  # noqa: BLE001 - whatever the outside model raises
        return [
            Problem(
                "patients.model",
                f"{s.patients.model!r}: one patient could not be simulated "
                f"({type(e).__name__}: {e})",
            )
        ]
    return []


def _outside_controller_problems(s: Scenario, limits: Any) -> list[Problem]:
    """Outside controllers are built once with their params, up front."""
    from neuromod.controllers import is_plugin, make_controller

    names = s.compare.controllers or []
    out = [
        Problem(f"compare.params.{k}", f"not an outside controller in compare.controllers ({k!r})")
        for k in s.compare.params
        if k not in names or not is_plugin(k)
    ]
    dt = s.patients.dt_s or 0.02
    for name in names:
        if not is_plugin(name):
            continue
        try:
            ctrl = make_controller(name, s.compare.params.get(name), limits=limits, dt_s=dt)
            ctrl.reset(1)
        except Exception as e:  # noqa: BLE001 - whatever the outside controller raises
            msg = str(e) if isinstance(e, ValueError) else f"{type(e).__name__}: {e}"
            out.append(Problem("compare.controllers", msg if name in msg else f"{name!r}: {msg}"))
    return out


def _sensor_problems(s: Scenario) -> list[Problem]:
    import patient_models

    try:
        patient_models.Sensor(**{k: v for k, v in s.sensor.model_dump().items() if v is not None})
    except ValueError as e:
        return [Problem("sensor", str(e))]
    return []


def _amplitude_problems(s: Scenario, limits: Any) -> list[Problem]:
    """Baseline amplitudes must lie inside the stimulator's window (else the shield would
    rewrite every command: a configuration error, not a test of the shield)."""
    lo = float(min(limits.lower_ma))
    hi = float(max(limits.upper_ma))
    b = s.baselines
    checks = [
        ("cdbs.amplitude_ma", b.cdbs.amplitude_ma),
        ("single_threshold.on_ma", b.single_threshold.on_ma),
        ("dual_threshold.amplitude_min_ma", b.dual_threshold.amplitude_min_ma),
        ("dual_threshold.amplitude_max_ma", b.dual_threshold.amplitude_max_ma),
        ("pi.output_min_ma", b.pi.output_min_ma),
        ("pi.output_max_ma", b.pi.output_max_ma),
    ]
    return [
        Problem(
            f"baselines.{path}",
            f"{v!r} is not allowed (allowed: inside the stimulator's window [{lo:g}, {hi:.4g}] mA)",
        )
        for path, v in checks
        if not (lo - 1e-12 <= v <= hi + 1e-12)
    ]


def _learner_config_problems(s: Scenario) -> list[Problem]:
    if not s.learner.config or not s.has_learner:
        return []
    cls = learner_config_class(s.learner.algo)
    if cls is None:
        return []  # the learner is not installed: the runner says so when it is needed
    known = _config_fields(cls)
    return [
        Problem(f"learner.config.{k}", f"unknown key (allowed: {', '.join(sorted(known))})")
        for k in s.learner.config
        if k not in known
    ]


def learner_config_class(algo: str) -> type | None:
    """``PPOLagConfig`` / ``A2CLagConfig`` from ``neuromod.learn``, or None if absent."""
    try:
        import neuromod.learn as learn
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("neuromod"):
            return None
        raise
    return {
        "ppo_lag": getattr(learn, "PPOLagConfig", None),
        "a2c_lag": getattr(learn, "A2CLagConfig", None),
    }.get(algo)


def _config_fields(cls: type) -> set[str]:
    if hasattr(cls, "__dataclass_fields__"):
        return set(cls.__dataclass_fields__)
    if hasattr(cls, "model_fields"):
        return set(cls.model_fields)
    return set()


# ---- loading -------------------------------------------------------------------------------
def validate(data: Mapping[str, Any], source: str | None = None) -> Scenario:
    """A scenario from parsed TOML data; raises :class:`ScenarioError` listing every problem."""
    problems: list[Problem] = []
    lim_problems, limits = _limits_problems(data.get("limits", {}))
    try:
        s = Scenario.model_validate(dict(data))
    except ValidationError as e:
        problems = _pydantic_problems(e)
        have = {p.path for p in problems}
        problems += [p for p in lim_problems if p.path not in have]
        raise ScenarioError(problems, source) from None
    problems = lim_problems + _semantic_problems(s, limits)
    if problems:
        raise ScenarioError(problems, source)
    return s


def loads_scenario(text: str, source: str | None = None) -> Scenario:
    """A scenario from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError([Problem("", f"not valid TOML ({e})")], source) from None
    return validate(data, source)


def load_scenario(path: str | Path) -> Scenario:
    """A scenario from a TOML file (raises :class:`ScenarioError`, never a traceback's worth)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError([Problem("", "no such file")], str(p)) from None
    except IsADirectoryError:
        raise ScenarioError([Problem("", "is a directory, not a scenario file")], str(p)) from None
    except UnicodeDecodeError:
        raise ScenarioError([Problem("", "not a UTF-8 text file")], str(p)) from None
    except OSError as e:
        raise ScenarioError([Problem("", f"cannot be read ({e.strerror})")], str(p)) from None
    return loads_scenario(text, str(p))


def burst_config(s: Scenario):
    """The scenario's :class:`neuromod.burst.BurstConfig`: ``learner.burst`` over the
    responsive baseline's programmed burst (its length, refractory time and daily cap)."""
    from neuromod.burst import BurstConfig

    r = s.baselines.responsive
    kw = {
        "duration_s": float(r.burst_s),
        "refractory_s": float(r.refractory_s),
        "max_per_day": int(r.max_per_day),
    }
    kw.update(s.learner.burst)
    if "max_per_day" in kw:
        kw["max_per_day"] = int(kw["max_per_day"])
    return BurstConfig(**kw)
