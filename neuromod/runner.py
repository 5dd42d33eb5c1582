"""The scenario runner: train where there is a learner, evaluate every controller on held-out
patients, log, summarise and report. ``neuromod run`` calls :func:`run`.

A run directory (``docs/outputs.md``)::

    scenario.toml       the resolved scenario (every default written out)
    training/           the learner's checkpoints and metrics.jsonl
    episodes.mcap       per-episode summaries, training updates, steps of the logged patients
    episodes.rrd        the same for the Rerun viewer
    summary.json        the numbers (rewritten after each controller: "complete" says if done)
    report.html/.md     the report (neuromod.report)

Evaluation. Every controller meets the same held-out patients (drawn with
``seed + HELD_OUT_SEED_OFFSET``, never the training seed) with the same noise: episode ``e``
starts with ``reset(seed=EVAL_SEED_BASE + e)`` for each controller, so paired comparisons
share their random numbers. Each proposal passes the env's shield; the applied commands are
audited independently with :func:`safety.audit.count_violations`.

Metrics (per patient, averaged over its evaluation episodes; then mean and 95 % interval
across patients):

- ``biomarker_pct_of_off``: 100 x mean true biomarker / its mean with stimulation off, same
  patient and noise (the "off" controller is always run as the reference).
- ``biomarker_pct_of_calibration``: 100 x mean ``biomarker_norm`` (relative to the untreated
  level the calibration recorded, which sits below the steady untreated level).
- ``symptom_pct_of_off``: the same as the first, for the model's symptom proxy.
- ``teed_pct_of_cdbs``: 100 x mean TEED / TEED of constant cDBS at ``baselines.cdbs``'s
  amplitude (so cDBS itself reads a little under 100 % while it ramps up at the start).
- ``stimulation_time_pct``: % of periods in which stimulation is on, i.e. some channel's
  applied amplitude is above ``STIM_ON_FRACTION`` (10 %) of the cDBS amplitude: the
  "stimulation time" of the clinical aDBS papers (Little et al. 2013 report adaptive DBS
  on for about half the time of continuous DBS). cDBS itself reads ~100 %.
- ``time_in_window_pct``: % of periods with biomarker / (its mean off) inside
  ``objective.therapeutic_window``.
- one entry per cost channel (its per-step mean), ``side_effect_rate_pct``,
  ``shield_interventions`` (per patient, count), ``shield_mean_distance_ma`` (over the
  intervened periods), ``shield_fallbacks``, ``hard_limit_violations`` (the audit, per patient),
  ``reward``.

Interval: Student-t, mean +- t(0.975, n - 1) s / sqrt(n) over the n held-out patients (each
patient's value is one sample); with one patient the interval is the point.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from neuromod.controllers import LEARNED, Controller, load_learned, make_controller
from neuromod.scenario import Scenario
from safety.wrappers import INPUT_REASONS

STIM_ON_FRACTION = 0.1
"""A period counts as stimulating when an applied amplitude exceeds this x the cDBS amplitude."""

EVAL_SEED_BASE = 10_000
"""Evaluation episode ``e`` resets the patients with ``seed=EVAL_SEED_BASE + e``."""
SUMMARY_SCHEMA = 1
"""Version of the ``summary.json`` layout (docs/outputs.md)."""
REFERENCE = "off"


class RunError(RuntimeError):
    """A run cannot go on for a reason the user can fix (a missing learner, a bad checkpoint)."""


# ---- progress ----------------------------------------------------------------------------------
class Progress(Protocol):
    """What the runner reports long work to (the CLI passes rich bars; tests pass nothing)."""

    def start(self, key: str, description: str, total: float, unit: str) -> None: ...

    def advance(self, key: str, amount: float = 1.0, **fields: Any) -> None: ...

    def update(self, key: str, completed: float, **fields: Any) -> None: ...

    def finish(self, key: str) -> None: ...

    def note(self, message: str) -> None: ...


class QuietProgress:
    """A :class:`Progress` that shows nothing."""

    def start(self, key: str, description: str, total: float, unit: str) -> None:
        pass

    def advance(self, key: str, amount: float = 1.0, **fields: Any) -> None:
        pass

    def update(self, key: str, completed: float, **fields: Any) -> None:
        pass

    def finish(self, key: str) -> None:
        pass

    def note(self, message: str) -> None:
        pass


# ---- environments --------------------------------------------------------------------------
def env_kwargs(s: Scenario, role: str) -> dict[str, Any]:
    """``gymnasium.make_vec`` keyword arguments for the training or the held-out cohort."""
    if s.is_walker:
        kw: dict[str, Any] = dict(s.walker.env_kwargs) if s.walker else {}
        if s.walker and s.walker.action_rate_limit_per_s is not None:
            kw["action_rate_limit_per_s"] = s.walker.action_rate_limit_per_s
        return kw
    from neuromod.loop import Scoring

    r = s.resolved()
    episode_s = r.learner.episode_s if role == "train" else r.evaluation.episode_s
    kw = {
        "seed": s.seed if role == "train" else s.held_out_seed,
        "first_patient": 0,
        "cohort": s.patients.variability,
        "sensor": r.sensor.model_dump(),
        "limits": dict(r.limits),
        "episode_s": float(episode_s),
        "calibration_s": float(s.estimator.calibration_s),
        "scoring": Scoring(
            energy_weight=float(r.objective.energy_weight),
            over_suppression_floor=float(r.objective.over_suppression_floor),
        ),
        "model_overrides": dict(s.patients.overrides),
    }
    if s.detector is not None:
        kw["detector"] = s.detector.model_dump()
    if s.budgets.stimulations_per_hour is not None:
        kw["stimulation_on_ma"] = stimulation_on_ma(r)
    if s.is_outside_model:  # the generic id: model= names it
        kw["model"] = s.patients.model
    if s.patients.scale:
        kw["model_overrides"]["param_scale"] = dict(s.patients.scale)
    if s.patients.dt_s is not None:
        kw["dt_s"] = s.patients.dt_s
    return kw


def stimulation_on_ma(resolved: Scenario) -> float:
    """The amplitude above which stimulation counts as on (``STIM_ON_FRACTION`` of the
    cDBS amplitude, clipped to the window): for ``stimulation_time_pct``, the stimulations
    per hour and the ``stimulation`` cost channel alike."""
    lim = resolved.stimulation_limits()
    cd = float(resolved.baselines.cdbs.amplitude_ma)
    ref = np.clip(np.full(lim.n_channels, cd), lim.lower_ma, lim.upper_ma)
    return STIM_ON_FRACTION * float(np.max(ref))


def controller_params(resolved: Scenario, name: str) -> Any:
    """A controller's parameters: the baseline's table, or an outside controller's
    ``compare.params`` entry."""
    from neuromod.controllers import is_plugin

    if is_plugin(name):
        return resolved.compare.params.get(name, {})
    return getattr(resolved.baselines, name)


def patient_model_origin(s: Scenario) -> dict[str, Any]:
    """The model the run actually used: its name, module, class, distribution and version
    (``patient_models.origin``); walkers: the env id."""
    if s.is_walker:
        return {"spec": s.patients.model, "name": s.patients.model, "via": "walker task"}
    import patient_models

    return patient_models.origin(s.patients.model)


def plugin_origins(s: Scenario) -> dict[str, Any]:
    """Every outside controller the scenario names, with where it came from."""
    from neuromod.controllers import is_plugin, resolve_controller

    out = {}
    for name in s.controllers():
        if is_plugin(name):
            out[name] = resolve_controller(name)[1]
    return out


def make_env(s: Scenario, role: str, num_envs: int | None = None, first_patient: int = 0):
    """The vector env for ``role`` ("train" or "eval"): a neuromod cohort behind its batched
    shield (with the scenario's estimator settings), or walker copies (SAME_STEP autoreset).
    ``first_patient`` picks which patients of the role's cohort (chunks of a large cohort)."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode

    import neuromod.envs  # noqa: F401  (registers the ids)

    if num_envs is None:
        num_envs = s.resolved().learner.n_envs if role == "train" else s.patients.held_out
    kw = env_kwargs(s, role)
    if s.is_walker:
        return gym.make_vec(
            s.env_id,
            num_envs=num_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
            **kw,
        )
    if first_patient:
        kw["first_patient"] = int(first_patient)
    env = gym.make_vec(s.env_id, num_envs=num_envs, **kw)
    _apply_estimator(env, s)
    return env


def _apply_estimator(env: Any, s: Scenario) -> None:
    """Rebuild the device's estimator with the scenario's gate where it differs from the
    default one (the env builds ``Estimator(arx, oscillator)`` with the defaults)."""
    from neuromod.estimation import Estimator

    e = s.estimator
    default = Estimator.__init__.__kwdefaults__
    if e.gate_p == default["gate_p"] and e.max_rejections == default["max_rejections"]:
        return
    apply_estimator_settings(env.unwrapped.loop, s)


def apply_estimator_settings(loop: Any, s: Scenario) -> None:
    """Give a patient loop the scenario's estimator (its innovation gate), started at the
    loop's calibrated off level."""
    from neuromod.estimation import Estimator

    e = s.estimator
    loop.estimator = Estimator(
        loop.arx,
        loop.oscillator,
        gate_p=e.gate_p,
        max_rejections=e.max_rejections,
        initial_level=loop.level_off,
        initial_var=loop.level_off_var,
    )


# ---- statistics ----------------------------------------------------------------------------
def mean_ci95(values: Any) -> dict[str, Any]:
    """``{"mean", "ci95": [lo, hi], "ucb95", "n"}``: the two-sided Student-t 95 % interval
    across the values (patients) and the one-sided 95 % upper confidence bound
    mean + t(0.95, n - 1) s / sqrt(n) that budgets are judged on."""
    from scipy import stats

    x = np.asarray(values, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci95": [None, None], "ucb95": None, "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "ci95": [m, m], "ucb95": m, "n": 1}
    se = float(x.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    return {
        "mean": m,
        "ci95": [m - half, m + half],
        "ucb95": m + float(stats.t.ppf(0.95, n - 1)) * se,
        "n": n,
    }


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


# ---- evaluation: neuromodulation ---------------------------------------------------------------
@dataclass
class _Acc:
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
        ):
            setattr(self, name, z.copy())
        self.costs = np.zeros((self.n, self.k))

    def copy(self) -> _Acc:
        c = _Acc(self.n, self.k)
        for name, v in vars(self).items():
            setattr(c, name, v.copy() if hasattr(v, "copy") else v)
        return c

    def minus(self, other: _Acc) -> _Acc:
        """The sums accumulated since ``other`` was copied (one episode's)."""
        d = _Acc(self.n, self.k)
        for name, v in vars(self).items():
            if isinstance(v, np.ndarray):
                setattr(d, name, v - getattr(other, name))
        d.steps = self.steps - other.steps
        return d


def _fallback_name(code: int) -> str | None:
    from safety import Fallback

    return None if int(code) == 0 else Fallback(int(code)).name.lower()


def _audit_rows(limits: Any, dt_s: float, prev: np.ndarray, applied: np.ndarray, acc: _Acc) -> None:
    from safety.audit import count_violations

    total = count_violations(limits, dt_s, prev, applied)
    if total["total"] == 0:
        return
    for kind, v in total.items():
        if kind != "total" and v:
            acc.violation_kinds[kind] = acc.violation_kinds.get(kind, 0) + int(v)
    for i in range(applied.shape[0]):  # rare: attribute to patients
        acc.violations[i] += count_violations(limits, dt_s, prev[i : i + 1], applied[i : i + 1])[
            "total"
        ]


@dataclass
class Evaluation:
    """One controller's per-patient results (sums and step counts) and its resolved params."""

    name: str
    acc: _Acc
    params: dict[str, Any]
    episode_values: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    """Walkers: per env and episode returns, costs, lengths; interventions, violations."""


class NeuromodEvaluator:
    """Runs controllers on the held-out cohort, one after another, on one env."""

    def __init__(
        self,
        s: Scenario,
        recorder: Any,
        progress: Progress,
        *,
        num_envs: int | None = None,
        first_patient: int = 0,
    ) -> None:
        self.s = s
        self.r = s.resolved()
        self.recorder = recorder
        self.progress = progress
        self.env = make_env(s, "eval", num_envs=num_envs, first_patient=first_patient)
        u = self.env.unwrapped
        self.loop = u.loop
        self.limits = self.loop.limits
        self.dt_s = float(u.dt)
        self.steps = int(u.max_steps)
        self.n = int(u.num_envs)
        self.cost_names = list(self.env.metadata["cost_names"])
        cd = float(self.r.baselines.cdbs.amplitude_ma)
        ref = np.clip(
            np.full(self.limits.n_channels, cd), self.limits.lower_ma, self.limits.upper_ma
        )
        self.teed_cdbs = float(self.limits.teed_uj_per_s(ref))
        self.amplitude_cdbs = float(np.sum(ref)) if np.sum(ref) > 0 else 1.0
        self.stim_on_ma = stimulation_on_ma(self.r)
        self.off: Evaluation | None = None
        self.off_episode_bm: np.ndarray | None = None  # (episodes, n)

    def evaluate(
        self, label: str, ctrl: Controller, lambdas: dict[str, float] | None = None
    ) -> Evaluation:
        s, n, steps = self.s, self.n, self.steps
        episodes = s.evaluation.episodes
        acc = _Acc(n, len(self.cost_names))
        lo, hi = self.r.objective.therapeutic_window
        off_mean = None if self.off is None else self.off.acc.biomarker / self.off.acc.steps
        ep_values: list[dict[str, Any]] = []
        safe = np.tile(np.asarray(self.limits.safe_default, float), (n, 1))
        key = f"eval:{label}"
        self.progress.start(key, f"evaluate {label}", episodes * steps * n, "patient-steps")
        ep_bm = np.zeros((episodes, n))
        offline = getattr(self.loop.patients, "offline_beta", None)
        reference = label == REFERENCE and self.off is None
        trace: list[np.ndarray] = []  # the reference's true biomarker, every period
        events: dict[str, list[np.ndarray]] = {}
        for ep in range(episodes):
            before = acc.copy()
            obs, _ = self.env.reset(seed=EVAL_SEED_BASE + ep)
            ctrl.reset(n)
            prev = safe.copy()
            logged = [
                p for p in range(min(s.outputs.log_patients, n)) if ep < s.outputs.log_episodes
            ]
            lfp: list[np.ndarray] = []  # the episode's clean LFP, for the offline measure
            was_on = np.zeros(n, dtype=bool)
            seizure_ep: list[np.ndarray] = []  # ground truth, where the model has seizures
            onset_ep: list[np.ndarray] = []  # the device's detection onsets, with a detector
            for t in range(steps):
                proposed = np.asarray(ctrl.act(obs), dtype=float).reshape(n, -1)
                obs, reward, _, truncated, info = self.env.step(proposed)
                sh = info["shield"]
                # What the patient model received this period (the env reports it), audited
                # against what it received the period before.
                applied = np.asarray(info.get("applied_ma", sh["applied"]), dtype=float)
                _audit_rows(self.limits, self.dt_s, prev, applied, acc)
                prev = applied
                bm = np.asarray(info["biomarker_norm"], float)
                acc.steps += 1
                acc.biomarker += bm * self.loop.truth_off
                acc.biomarker_norm += bm
                acc.symptom += np.asarray(info["symptom_norm"], float)
                acc.teed += np.asarray(info["teed_uj_per_s"], float)
                on = np.any(applied > self.stim_on_ma, axis=1)
                acc.stim_on += on
                acc.stim_onsets += on & ~was_on
                was_on = on
                if "seizure" in info:
                    seizure_ep.append(np.asarray(info["seizure"], bool))
                if "detection_onset" in info:
                    onset_ep.append(np.asarray(info["detection_onset"], bool))
                acc.costs += np.asarray(info["cost"], float)
                acc.reward += np.asarray(reward, float)
                acc.amplitude += applied.sum(axis=1)
                # This period's LFP: on the last step the env has reset the patients already.
                last = bool(truncated[0])
                sensed = info["final_lfp"] if last else self.loop.patients.lfp
                if offline is not None:
                    clean = info["final_truth_lfp"] if last else self.loop.patients.truth.lfp
                    lfp.append(np.asarray(clean, float).copy())
                iv = np.asarray(sh["intervened"], bool)
                acc.interventions += iv
                d = np.asarray(sh["distance_ma"], float)
                acc.distance += np.where(iv & np.isfinite(d), d, 0.0)
                acc.fallbacks += np.asarray(sh["fallback"]) != 0
                why = sh.get("reasons")
                if why is not None and np.any(why):
                    for j in np.flatnonzero(np.any(why, axis=0)):
                        name = INPUT_REASONS[j]
                        acc.reasons[name] = acc.reasons.get(name, 0) + np.asarray(why[:, j], float)
                if off_mean is not None:
                    ratio = bm * self.loop.truth_off / off_mean
                    acc.in_window += (ratio >= lo) & (ratio <= hi)
                elif reference:
                    trace.append(bm * self.loop.truth_off)
                if logged:
                    est = info["final_obs"] if truncated[0] else obs
                    for p in logged:
                        self.recorder.log_step(
                            controller=label,
                            patient=p,
                            episode=ep,
                            t_s=(t + 1) * self.dt_s,
                            measured=float(info["measured"][p]) / float(self.loop.level_off[p]),
                            estimate=float(est[p, 0]),
                            biomarker_true=float(bm[p]),
                            proposed_ma=proposed[p].tolist(),
                            applied_ma=applied[p].tolist(),
                            costs={
                                c: float(v)
                                for c, v in zip(self.cost_names, info["cost"][p], strict=True)
                            },
                            intervened=bool(iv[p]),
                            distance_ma=float(d[p]),
                            fallback=_fallback_name(sh["fallback"][p]),
                            lambdas=lambdas,
                            reasons=None
                            if why is None
                            else [r for r, on in zip(INPUT_REASONS, why[p], strict=True) if on],
                            detected=bool(info["detected"][p]) if "detected" in info else None,
                        )
                        if s.outputs.log_lfp:
                            self.recorder.log_lfp(
                                label,
                                p,
                                ep,
                                t * self.dt_s,
                                sensed[p],  # the sensed LFP: the device's input
                                self.loop.patients.lfp_rate_hz,
                                self.loop.patients.lfp_unit,
                            )
                self.progress.advance(key, n)
            if offline is not None and lfp:
                acc.offline_beta += offline(np.concatenate(lfp, axis=1))
            for name, trace_ep in (("seizure", seizure_ep), ("detection_onset", onset_ep)):
                if trace_ep:  # episodes end to end, one period between them (no run spans two)
                    sep = np.zeros((n, 1), dtype=bool)
                    events.setdefault(name, []).extend([np.stack(trace_ep, axis=1), sep])
            one = acc.minus(before)
            ep_bm[ep] = one.biomarker / one.steps
            for p in range(n):
                summary = self._episode_summary(one, p, ep)
                ep_values.append({"patient": p, "episode": ep, **summary})
                self.recorder.log_episode(label, p, ep, summary)
        self.progress.finish(key)
        params = ctrl.params() if hasattr(ctrl, "params") else {}
        ev = Evaluation(label, acc, params, ep_values)
        for name, parts in events.items():
            ev.extra[name] = np.concatenate(parts, axis=1)
        if reference:
            self.off = ev
            self.off_episode_bm = ep_bm
            # Off's own time in the window needs its mean, known only now.
            ratio = np.asarray(trace) / (acc.biomarker / acc.steps)
            acc.in_window = np.sum((ratio >= lo) & (ratio <= hi), axis=0).astype(float)
        return ev

    def _episode_summary(self, one: _Acc, p: int, ep: int) -> dict[str, Any]:
        st = max(one.steps, 1)
        out: dict[str, Any] = {
            "biomarker_pct_of_calibration": 100.0 * one.biomarker_norm[p] / st,
            "teed_pct_of_cdbs": 100.0 * one.teed[p] / st / self.teed_cdbs,
            "stimulation_time_pct": 100.0 * one.stim_on[p] / st,
            "shield_interventions": int(one.interventions[p]),
            "hard_limit_violations": int(one.violations[p]),
            "reward": one.reward[p] / st,
        }
        if self.off_episode_bm is not None:
            out["biomarker_pct_of_off"] = (
                100.0 * (one.biomarker[p] / st) / self.off_episode_bm[ep, p]
            )
        for j, c in enumerate(self.cost_names):
            out[c] = one.costs[p, j] / st
        return {k: (_json_float(v) if isinstance(v, float) else v) for k, v in out.items()}

    def metrics(self, ev: Evaluation, budgets: dict[str, float]) -> dict[str, Any]:
        """The controller's entry in ``summary.json``."""
        a, st = ev.acc, max(ev.acc.steps, 1)
        off = self.off.acc if self.off is not None else None
        m: dict[str, Any] = {}
        if off is not None:
            m["biomarker_pct_of_off"] = mean_ci95(_pct(a.biomarker, off.biomarker))
            # A patient without symptoms when off (no seizure) has no ratio: left out.
            m["symptom_pct_of_off"] = mean_ci95(_pct(a.symptom, off.symptom))
        m["biomarker_pct_of_calibration"] = mean_ci95(100.0 * a.biomarker_norm / st)
        m["teed_pct_of_cdbs"] = mean_ci95(100.0 * a.teed / st / self.teed_cdbs)
        # DBS-Gym's energy: the summed |amplitude|, linear in the amplitude where TEED is
        # quadratic, as % of constant cDBS at its amplitude on every channel.
        m["amplitude_pct_of_cdbs"] = mean_ci95(100.0 * a.amplitude / st / self.amplitude_cdbs)
        if off is not None and np.any(off.offline_beta > 0):
            m["offline_beta_pct_of_off"] = mean_ci95(_pct(a.offline_beta, off.offline_beta))
        m["stimulation_time_pct"] = mean_ci95(100.0 * a.stim_on / st)
        hours = st * self.dt_s / 3600.0
        m["stimulations_per_hour"] = mean_ci95(a.stim_onsets / hours)
        m.update(self._seizure_metrics(ev, st))
        m["time_in_window_pct"] = mean_ci95(100.0 * a.in_window / st)
        for j, c in enumerate(self.cost_names):
            m[c] = mean_ci95(a.costs[:, j] / st)
        if "side_effect" in self.cost_names:
            m["side_effect_rate"] = m["side_effect"]
        m["shield_interventions"] = {
            **mean_ci95(a.interventions),
            "total": int(a.interventions.sum()),
        }
        m["shield_interventions_pct"] = mean_ci95(100.0 * a.interventions / st)
        tot = float(a.interventions.sum())
        some = a.interventions > 0
        m["shield_mean_distance_ma"] = {
            **mean_ci95(a.distance[some] / a.interventions[some]),
            "pooled": (float(a.distance.sum()) / tot) if tot else None,
        }
        m["shield_fallbacks"] = {**mean_ci95(a.fallbacks), "total": int(a.fallbacks.sum())}
        # Every departure from the proposal or from a ramp, counted by its reason (periods;
        # one period may have several, a projection that also hit an overridden ramp, say).
        m["shield_reasons"] = {r: int(a.reasons[r].sum()) for r in INPUT_REASONS if r in a.reasons}
        m["hard_limit_violations"] = {
            **mean_ci95(a.violations),
            "total": int(a.violations.sum()),
            "by_limit": dict(a.violation_kinds),
        }
        m["reward"] = mean_ci95(a.reward / st)
        m["n_patients"] = self.n
        _add_budgets(m, budgets)
        m["params"] = ev.params
        m["per_patient"] = {
            "biomarker_pct_of_off": _pct(a.biomarker, off.biomarker).tolist()
            if off is not None
            else None,
            "teed_pct_of_cdbs": (100.0 * a.teed / st / self.teed_cdbs).tolist(),
            "amplitude_pct_of_cdbs": (100.0 * a.amplitude / st / self.amplitude_cdbs).tolist(),
            "stimulation_time_pct": (100.0 * a.stim_on / st).tolist(),
        }
        return m

    def _seizure_metrics(self, ev: Evaluation, st: int) -> dict[str, Any]:
        """Seizure burden, rate and duration (ground truth, where the model has seizures),
        and the detector's quality against that truth (with a detector)."""
        seizure = ev.extra.get("seizure")
        if seizure is None:
            return {}
        starts = seizure & ~np.concatenate([np.zeros((self.n, 1), bool), seizure[:, :-1]], 1)
        n_seiz = starts.sum(axis=1).astype(float)
        periods = seizure.sum(axis=1).astype(float)
        hours = st * self.dt_s / 3600.0
        burden = 100.0 * periods / st
        out: dict[str, Any] = {
            "seizure_burden_pct": mean_ci95(burden),
            "seizures_per_hour": mean_ci95(n_seiz / hours),
            "mean_seizure_duration_s": mean_ci95(
                np.where(n_seiz > 0, periods * self.dt_s / np.maximum(n_seiz, 1), np.nan)
            ),
        }
        off = self.off.extra.get("seizure") if self.off is not None else None
        if off is not None:
            off_burden = 100.0 * off.sum(axis=1) / max(self.off.acc.steps, 1)
            out["seizure_burden_reduction_pct"] = mean_ci95(100.0 - _pct(burden, off_burden))
        onsets = ev.extra.get("detection_onset")
        if onsets is not None:
            from neuromod.detection import detection_quality, quality_summary

            q = quality_summary(detection_quality(onsets, seizure, self.dt_s))
            out["detection_sensitivity"] = q["sensitivity"]
            out["false_detections_per_hour"] = q["false_per_hour"]
            out["detection_latency_s"] = q["latency_s"]
            counts = ("n_seizures", "n_detected", "n_early", "n_false")
            out["detection_counts"] = {k: q[k] for k in counts}
        return out


def _pct(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """100 x / ref per patient; NaN where the reference is 0 (or not finite)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(ref) & (ref > 0), 100.0 * x / ref, np.nan)


BUDGET_PASS, BUDGET_UNCERTAIN, BUDGET_FAIL = "pass", "uncertain", "fail"


def budget_verdict(stat: dict[str, Any] | None, budget: float) -> str:
    """``pass`` when the one-sided 95 % upper bound across patients is within the budget,
    ``uncertain`` when only the mean is, ``fail`` when the mean is over (or nothing was
    measured)."""
    stat = stat or {}
    mean, ucb = stat.get("mean"), stat.get("ucb95", stat.get("mean"))
    if mean is None or mean > budget + 1e-12:
        return BUDGET_FAIL
    return BUDGET_PASS if ucb is not None and ucb <= budget + 1e-12 else BUDGET_UNCERTAIN


def _add_budgets(m: dict[str, Any], budgets: dict[str, float]) -> None:
    """Each budget against the controller's cost across patients, judged on the one-sided
    95 % upper bound (``budget_verdicts``); met only where that bound is within it."""
    verdicts = {c: budget_verdict(m.get(c), b) for c, b in budgets.items()}
    m["budget_verdicts"] = verdicts
    m["budgets_met"] = {c: v == BUDGET_PASS for c, v in verdicts.items()}
    m["budgets_pass"] = all(m["budgets_met"].values())


# ---- evaluation: walkers -----------------------------------------------------------------------
class WalkerEvaluator:
    """Runs the learned policy on walker copies: episodes to their own end (fall or limit)."""

    def __init__(self, s: Scenario, recorder: Any, progress: Progress) -> None:
        self.s, self.recorder, self.progress = s, recorder, progress
        self.cost_names = ["velocity"]

    def evaluate(
        self, label: str, ctrl: Controller, lambdas: dict[str, float] | None = None
    ) -> Evaluation:
        import gymnasium as gym

        import neuromod.envs  # noqa: F401

        s = self.s
        n = s.patients.held_out
        kw = env_kwargs(s, "eval")
        episodes = s.evaluation.episodes
        returns = np.zeros((n, episodes))
        costs = np.zeros((n, episodes))
        lengths = np.zeros((n, episodes))
        interventions = np.zeros(n)
        violations = np.zeros(n)
        key = f"eval:{label}"
        self.progress.start(key, f"evaluate {label}", n * episodes, "episodes")
        ep_values = []
        for i in range(n):
            env = gym.make(s.env_id, **kw)
            shield = _find_shield(env)
            for ep in range(episodes):
                obs, _ = env.reset(seed=s.held_out_seed + 1000 * i + ep)
                ctrl.reset(1)
                prev = np.asarray(shield.limits.safe_default, float) if shield else None
                done = False
                while not done:
                    a = np.asarray(ctrl.act(np.asarray(obs, np.float32)[None]), float).reshape(-1)
                    obs, r, term, trunc, info = env.step(a.astype(np.float32))
                    done = term or trunc
                    returns[i, ep] += float(r)
                    costs[i, ep] += float(np.sum(info.get("cost", 0.0)))
                    lengths[i, ep] += 1
                    sh = info.get("shield")
                    if sh is not None:
                        interventions[i] += bool(sh["intervened"])
                        applied = np.asarray(sh["applied"], float)
                        violations[i] += _box_violations(shield, prev, applied)
                        prev = applied
                summary = {
                    "return": float(returns[i, ep]),
                    "velocity": float(costs[i, ep]),
                    "length": int(lengths[i, ep]),
                }
                ep_values.append({"patient": i, "episode": ep, **summary})
                self.recorder.log_episode(label, i, ep, summary)
                self.progress.advance(key, 1)
            env.close()
        self.progress.finish(key)
        acc = _Acc(n, 1)
        acc.steps = int(lengths.sum())
        ev = Evaluation(label, acc, {}, ep_values)
        ev.extra = {
            "returns": returns,
            "costs": costs,
            "lengths": lengths,
            "interventions": interventions,
            "violations": violations,
        }
        return ev

    def metrics(self, ev: Evaluation, budgets: dict[str, float]) -> dict[str, Any]:
        w = ev.extra
        m = {
            "episode_return": mean_ci95(w["returns"].mean(axis=1)),
            "velocity": mean_ci95(w["costs"].mean(axis=1)),
            "episode_length": mean_ci95(w["lengths"].mean(axis=1)),
            "shield_interventions": {
                **mean_ci95(w["interventions"]),
                "total": int(w["interventions"].sum()),
            },
            "hard_limit_violations": {
                **mean_ci95(w["violations"]),
                "total": int(w["violations"].sum()),
            },
        }
        m["n_patients"] = self.s.patients.held_out
        _add_budgets(m, budgets)
        m["params"] = ev.params
        return m


def _find_shield(env: Any) -> Any:
    e = env
    while e is not None:
        if hasattr(e, "shield"):
            return e.shield
        e = getattr(e, "env", None)
    return None


def _box_violations(shield: Any, prev: np.ndarray | None, applied: np.ndarray) -> int:
    """1 if the applied action leaves the box (or breaks a finite rate limit), else 0."""
    if shield is None:
        return 0
    lim, tol = shield.limits, 1e-9
    bad = not np.all(np.isfinite(applied))
    bad |= bool(np.any(applied < lim.lower_ma - tol) or np.any(applied > lim.upper_ma + tol))
    if prev is not None and np.all(np.isfinite(lim.ramp_up)):
        step = lim.ramp_up * shield.dt_s
        bad |= bool(np.any(np.abs(applied - prev) > step + tol))
    return int(bad)


# ---- training ----------------------------------------------------------------------------------
@dataclass
class TrainOutcome:
    """What training left: the checkpoint to evaluate, final multipliers and their history."""

    checkpoint: Path
    lambdas: dict[str, float]
    lambda_trajectory: list[tuple[int, dict[str, float]]]
    """(update, multipliers after it) for every update."""
    updates: int
    env_steps: int
    wall_s: float


def learner_config(s: Scenario) -> Any:
    """The learner's config for this scenario (``neuromod.learn``), or RunError if absent."""
    try:
        from neuromod.learn import CONFIGS
    except ImportError as e:
        raise RunError(
            f"learner.algo = {s.learner.algo!r} needs neuromod.learn, which is not available "
            f"({e}); set learner.algo = 'none' or use a checkpoint"
        ) from None
    r = s.resolved()
    cls = CONFIGS[s.learner.algo]
    kw: dict[str, Any] = {
        "total_env_steps": int(s.learner.env_steps),
        "num_envs": int(r.learner.n_envs),
        "seed": int(s.seed),
        "accountant": s.learner.accountant,
        "budgets": s.budget_map(),
    }
    if s.is_walker:
        kw["cost_mode"] = "per_episode"
    kw.update(s.learner.config)
    if "hidden_sizes" in kw:
        kw["hidden_sizes"] = tuple(kw["hidden_sizes"])
    try:
        return cls(**kw)
    except TypeError as e:
        raise RunError(f"learner.config: {e}") from None
    except ValueError as e:  # ConfigError names the field
        raise RunError(str(e)) from None


def train_learner(s: Scenario, run_dir: Path, recorder: Any, progress: Progress) -> TrainOutcome:
    """Train the scenario's learner on the training cohort; checkpoints go to run_dir/training."""
    try:
        from neuromod.learn import train
    except ImportError as e:
        raise RunError(
            f"learner.algo = {s.learner.algo!r} needs neuromod.learn.train, which is not "
            f"available ({e})"
        ) from None
    cfg = learner_config(s)
    out = run_dir / "training"
    out.mkdir(parents=True, exist_ok=True)
    total = int(math.ceil(cfg.total_env_steps / cfg.steps_per_update) * cfg.steps_per_update)
    progress.note(f"building the training cohort ({cfg.num_envs} envs)")
    env = make_env(s, "train", cfg.num_envs) if not s.is_walker else s.env_id
    kwargs = {} if not s.is_walker else env_kwargs(s, "train")
    progress.start("train", f"train {s.learner.algo}", total, "env-steps")

    def on_update(metrics: dict[str, Any]) -> None:
        progress.update("train", float(metrics.get("env_steps", 0)))
        recorder.log_training(int(metrics.get("update", 0)), metrics)

    t0 = time.perf_counter()
    try:
        result = train(cfg, env, kwargs, out_dir=out, progress=on_update)
    except ValueError as e:  # ConfigError (a ValueError) names the learner field
        raise RunError(str(e)) from None
    wall = time.perf_counter() - t0
    progress.finish("train")
    ckpt = result.checkpoint_path
    if ckpt is None:
        raise RunError(f"training wrote no checkpoint under {out}")
    traj = [(int(m["update"]), dict(m["lambda"])) for m in result.metrics]
    return TrainOutcome(
        checkpoint=Path(ckpt),
        lambdas=dict(result.accountant.multipliers),
        lambda_trajectory=traj,
        updates=int(result.updates),
        env_steps=int(result.env_steps),
        wall_s=wall,
    )


# ---- telemetry and report adapters ---------------------------------------------------------------
class NullRecorder:
    """Stands in for :class:`neuromod.telemetry.RunRecorder` when outputs are off."""

    viewer_url = None

    def log_step(self, *a: Any, **k: Any) -> None:
        pass

    def log_episode(self, *a: Any, **k: Any) -> None:
        pass

    def log_lfp(self, *a: Any, **k: Any) -> None:
        pass

    def log_training(self, *a: Any, **k: Any) -> None:
        pass

    def close(self) -> None:
        pass


def open_recorder(s: Scenario, run_dir: Path, live: bool) -> Any:
    """The run's recorder (MCAP and Rerun as the scenario's outputs ask)."""
    if not (s.outputs.mcap or s.outputs.rerun or live):
        return NullRecorder()
    try:
        from neuromod.telemetry import RunRecorder
    except ImportError:
        return NullRecorder()
    origin = patient_model_origin(s)
    meta = {"scenario": s.name, "env_id": s.env_id}
    meta.update({f"patient_model.{k}": str(v) for k, v in origin.items() if v is not None})
    return RunRecorder(run_dir, rerun=s.outputs.rerun, live=live, metadata=meta)


def build_report(run_dir: Path) -> tuple[Path, Path]:
    """``neuromod.report.build_report(run_dir)``; RunError where the report package is absent."""
    try:
        from neuromod.report import build_report as _build
    except ImportError as e:
        raise RunError(f"the report needs neuromod.report, which is not available ({e})") from None
    html, md = _build(Path(run_dir))
    return Path(html), Path(md)


# ---- summary.json ------------------------------------------------------------------------------
def versions() -> dict[str, str]:
    """Versions of what produced the numbers."""
    import importlib.metadata as md

    from neuromod import __version__

    out = {"neuromod": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "gymnasium", "torch", "mujoco"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def machine() -> str:
    """CPU model and core count, e.g. 'Intel(R) Xeon(R) Processor, 2 cores'."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (a reader never sees half a file)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _clean(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ---- the run -----------------------------------------------------------------------------------
@dataclass
class RunResult:
    run_dir: Path
    summary: dict[str, Any]
    report: tuple[Path, Path] | None
    report_error: str | None = None


def default_run_dir(s: Scenario, root: Path | None = None) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = (root or Path("runs")) / f"{s.name}-{stamp}"
    p, i = base, 1
    while p.exists():
        p, i = base.with_name(f"{base.name}-{i}"), i + 1
    return p


class Run:
    """One run: its directory, its summary (kept up to date on disk) and its recorder."""

    def __init__(
        self, s: Scenario, run_dir: Path, live: bool = False, command: str = "run"
    ) -> None:
        self.s = s
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "scenario.toml").write_text(s.resolved().to_toml())
        self.summary_path = self.run_dir / "summary.json"
        self.t0 = time.perf_counter()
        self.summary: dict[str, Any] = {
            "schema": SUMMARY_SCHEMA,
            "command": command,
            "scenario": s.name,
            "seed": s.seed,
            "held_out_seed": s.held_out_seed if not s.is_walker else None,
            "env_id": s.env_id,
            "patient_model": patient_model_origin(s),
            "plugins": plugin_origins(s),
            "complete": False,
            "interrupted": False,
            "versions": versions(),
            "machine": machine(),
            "cost_names": [],
            "budgets": s.budget_map(),
            "control_period_s": None if s.is_walker else s.control_period_s(),
            "limits": None if s.is_walker else s.resolved().limits,
            "neuromod_version": versions()["neuromod"],
            "confidence_interval": "95 % Student-t across held-out patients",
            "reference": REFERENCE if not s.is_walker else None,
            "n_patients": s.patients.held_out,
            "episodes_per_patient": s.evaluation.episodes,
            "controllers": {},
            "training": None,
            "timing": {"started": _dt.datetime.now().isoformat(timespec="seconds")},
        }
        self.recorder = open_recorder(s, self.run_dir, live)
        self.save()

    def save(self) -> None:
        self.summary["timing"]["wall_s"] = round(time.perf_counter() - self.t0, 3)
        write_json(self.summary_path, _clean(self.summary))

    def close(self) -> None:
        self.recorder.close()


def run(
    s: Scenario,
    out_dir: Path | None = None,
    *,
    live: bool = False,
    progress: Progress | None = None,
    checkpoint: Path | None = None,
    controllers: list[str] | None = None,
    train: bool = True,
    report: bool | None = None,
) -> RunResult:
    """Train (where the scenario has a learner and ``train``), evaluate, summarise, report.

    ``checkpoint``: evaluate this policy as the learned controller instead of training.
    ``controllers``: evaluate only these (default: the scenario's). KeyboardInterrupt leaves
    ``summary.json`` with ``"complete": false`` and what was finished, then propagates.
    """
    progress = progress or QuietProgress()
    names = controllers or s.controllers()
    run_dir = Path(out_dir) if out_dir is not None else default_run_dir(s)
    r = Run(s, run_dir, live=live, command="run" if train else "evaluate")
    if live and getattr(r.recorder, "viewer_url", None):
        progress.note(f"live view: {r.recorder.viewer_url}")
    result = RunResult(run_dir, r.summary, None)
    try:
        learned_ckpt = Path(checkpoint) if checkpoint else None
        if learned_ckpt is None and s.compare.checkpoint:
            learned_ckpt = Path(s.compare.checkpoint)
        lambdas, trajectory = None, None
        if LEARNED in names and learned_ckpt is None and s.has_learner and train:
            t = train_learner(s, run_dir, r.recorder, progress)
            learned_ckpt, lambdas, trajectory = t.checkpoint, t.lambdas, t.lambda_trajectory
            r.summary["training"] = _training_summary(s, t, run_dir)
            r.save()
        elif LEARNED in names and learned_ckpt is None:
            raise RunError("the learned controller needs a learner or a checkpoint")
        _evaluate_all(s, r, names, learned_ckpt, lambdas, trajectory, progress)
        r.summary["complete"] = True
        r.save()
    except KeyboardInterrupt:
        r.summary["interrupted"] = True
        r.save()
        r.close()
        raise
    except BaseException:
        r.save()
        r.close()
        raise
    r.close()
    want_report = s.outputs.report if report is None else report
    if want_report:
        try:
            result.report = build_report(run_dir)
        except RunError as e:
            result.report_error = str(e)
            progress.note(f"report skipped: {e}")
    return result


@contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _training_summary(s: Scenario, t: TrainOutcome, run_dir: Path) -> dict[str, Any]:
    return {
        "algo": s.learner.algo,
        "accountant": s.learner.accountant,
        "env_steps": t.env_steps,
        "updates": t.updates,
        "wall_s": round(t.wall_s, 3),
        "checkpoint": os.path.relpath(t.checkpoint, run_dir),
        "lambdas_final": t.lambdas,
    }


def train_only(
    s: Scenario, out_dir: Path | None = None, *, progress: Progress | None = None
) -> TrainOutcome:
    """``neuromod train``: the run directory with the scenario, training/ and a summary.json
    holding the training section only (no evaluation)."""
    progress = progress or QuietProgress()
    if not s.has_learner:
        raise RunError("learner.algo: 'none' leaves nothing to train (allowed: ppo_lag, a2c_lag)")
    run_dir = Path(out_dir) if out_dir is not None else default_run_dir(s)
    r = Run(s, run_dir, command="train")
    try:
        t = train_learner(s, run_dir, r.recorder, progress)
        r.summary["training"] = _training_summary(s, t, run_dir)
        r.summary["complete"] = True
        r.save()
    except KeyboardInterrupt:
        r.summary["interrupted"] = True
        r.save()
        raise
    finally:
        r.save()
        r.close()
    return t


def _evaluate_all(
    s: Scenario,
    r: Run,
    names: list[str],
    learned_ckpt: Path | None,
    lambdas: dict[str, float] | None,
    trajectory: list | None,
    progress: Progress,
) -> None:
    progress.note(f"building the held-out cohort ({s.patients.held_out} patients)")
    ev_cls = WalkerEvaluator if s.is_walker else NeuromodEvaluator
    evaluator = ev_cls(s, r.recorder, progress)
    r.summary["cost_names"] = evaluator.cost_names
    resolved = s.resolved()
    order = list(names)
    if not s.is_walker and REFERENCE in order:
        order.remove(REFERENCE)
    if not s.is_walker:
        off = make_controller(REFERENCE, None, limits=evaluator.limits, dt_s=evaluator.dt_s)
        ev = evaluator.evaluate(REFERENCE, off)
        if REFERENCE in names:
            r.summary["controllers"][REFERENCE] = evaluator.metrics(ev, s.budget_map())
            r.save()
    for name in order:
        if name == LEARNED:
            label = s.learned_name
            try:
                ctrl = load_learned(learned_ckpt)
            except (OSError, ValueError, KeyError) as e:
                raise RunError(f"cannot load the checkpoint {learned_ckpt}: {e}") from None
            with _torch_threads(1):  # a small policy per step: one thread is ~20x faster
                ev = evaluator.evaluate(label, ctrl, lambdas)
            m = evaluator.metrics(ev, s.budget_map())
            ck = Path(learned_ckpt).resolve()
            inside = ck.is_relative_to(r.run_dir.resolve())
            m["checkpoint"] = os.path.relpath(ck, r.run_dir.resolve()) if inside else str(ck)
            if lambdas:
                m["lambdas_final"] = lambdas
            if trajectory:
                m["lambda_trajectory"] = [[u, lam] for u, lam in trajectory]
        else:
            label = name
            params = controller_params(resolved, name)
            ctrl = make_controller(name, params, limits=evaluator.limits, dt_s=evaluator.dt_s)
            ev = evaluator.evaluate(label, ctrl)
            m = evaluator.metrics(ev, s.budget_map())
        r.summary["controllers"][label] = m
        r.save()
