"""What an evaluation accumulates: the per-patient sums (:class:`Accumulator`), a controller's
:class:`Evaluation`, and the small helpers the metrics are computed with."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _pct(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """100 x / ref per patient; NaN where the reference is 0 (or not finite)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(ref) & (ref > 0), 100.0 * x / ref, np.nan)


@dataclass
class Accumulator:
    """Per-patient sums over one controller's evaluation (arrays of shape (n,))."""

    n: int
    k: int
    steps: int = 0
    biomarker: np.ndarray = field(init=False)
    biomarker_norm: np.ndarray = field(init=False)
    symptom: np.ndarray = field(init=False)
    teed: np.ndarray = field(init=False)
    stim_on: np.ndarray = field(init=False)
    costs: np.ndarray = field(init=False)
    in_window: np.ndarray = field(init=False)
    interventions: np.ndarray = field(init=False)
    distance: np.ndarray = field(init=False)
    fallbacks: np.ndarray = field(init=False)
    violations: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)
    amplitude: np.ndarray = field(init=False)
    """Sum over periods of the applied amplitude, summed over channels (mA)."""
    offline_beta: np.ndarray = field(init=False)
    """Sum over episodes of the model's offline beta measure of the episode (where it has one:
    DBS-Gym's evaluation measure for the Kuramoto model)."""
    stim_onsets: np.ndarray = field(init=False)
    """Periods in which stimulation came on (above the on-threshold after a period below it,
    or in an episode's first period): the number of stimulations."""
    above_program: np.ndarray = field(init=False)
    """Periods in which the proposal asked for more than the patient's programmed upper
    limit (the shield projected it to the limit); 0 without programs."""
    violation_kinds: dict[str, int] = field(default_factory=dict)
    reasons: dict[str, np.ndarray] = field(default_factory=dict)
    """Per reason of :data:`safety.wrappers.INPUT_REASONS`: periods per patient it applied."""

    def __post_init__(self) -> None:
        z = np.zeros(self.n)
        for name in (
            "biomarker",
            "biomarker_norm",
            "symptom",
            "teed",
            "stim_on",
            "in_window",
            "interventions",
            "distance",
            "fallbacks",
            "violations",
            "reward",
            "amplitude",
            "offline_beta",
            "stim_onsets",
            "above_program",
        ):
            setattr(self, name, z.copy())
        self.costs = np.zeros((self.n, self.k))

    def copy(self) -> Accumulator:
        c = Accumulator(self.n, self.k)
        for name, v in vars(self).items():
            setattr(c, name, v.copy() if hasattr(v, "copy") else v)
        return c

    @classmethod
    def concat(cls, accs: list[Accumulator]) -> Accumulator:
        """Per-patient sums of consecutive chunks of a cohort (in patient order) as one
        cohort's: the arrays joined along patients, the violation kinds added up."""
        out = cls(sum(a.n for a in accs), accs[0].k)
        out.steps = accs[0].steps
        for name, v in vars(accs[0]).items():
            if isinstance(v, np.ndarray):
                setattr(out, name, np.concatenate([getattr(a, name) for a in accs], axis=0))
        kinds: dict[str, int] = {}
        for a in accs:
            for k, v in a.violation_kinds.items():
                kinds[k] = kinds.get(k, 0) + int(v)
        out.violation_kinds = kinds
        seen = {r for a in accs for r in a.reasons}
        out.reasons = {
            r: np.concatenate([a.reasons.get(r, np.zeros(a.n)) for a in accs]) for r in seen
        }
        return out

    def minus(self, other: Accumulator) -> Accumulator:
        """The sums accumulated since ``other`` was copied (one episode's)."""
        d = Accumulator(self.n, self.k)
        for name, v in vars(self).items():
            if isinstance(v, np.ndarray):
                setattr(d, name, v - getattr(other, name))
        d.steps = self.steps - other.steps
        return d


@dataclass
class Evaluation:
    """One controller's per-patient results (sums and step counts) and its resolved params."""

    name: str
    acc: Accumulator
    params: dict[str, Any]
    episode_values: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Walkers: per env and episode returns, costs, lengths; interventions, violations."""

    @classmethod
    def concat(cls, parts: list[Evaluation]) -> Evaluation:
        """One controller's evaluations on consecutive chunks of a cohort (in patient order)
        as the cohort's; a per-patient trace in ``extra`` is kept where every chunk has it."""
        extras = [p.extra for p in parts]
        keys = set(extras[0]).intersection(*extras[1:]) if extras else set()
        return cls(
            parts[0].name,
            Accumulator.concat([p.acc for p in parts]),
            parts[0].params,
            extra={k: np.concatenate([e[k] for e in extras], axis=0) for k in sorted(keys)},
        )


_Acc = Accumulator
"""The accumulator's former private name, kept for code that imported it."""
