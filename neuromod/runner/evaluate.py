"""Evaluation on the held-out neuromodulation cohort: :class:`NeuromodEvaluator` runs every
controller on the same patients with the same noise, logs the chosen patients' steps and
turns the sums into the controller's ``summary.json`` entry (the metrics of
:mod:`neuromod.runner`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from neuromod.controllers import Controller
from neuromod.runner.audit import _audit_rows
from neuromod.runner.base import EVAL_SEED_BASE, REFERENCE, Progress
from neuromod.runner.build import make_env, stimulation_on_ma
from neuromod.runner.metrics import Accumulator, Evaluation, _json_float, _pct
from neuromod.scenario import Scenario
from neuromod.stats import _add_budgets, mean_ci95
from safety.wrappers import INPUT_REASONS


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
        self.program = self.loop.program
        """Each held-out patient's program (None: cohort programming)."""

    @classmethod
    def for_scoring(
        cls,
        n: int,
        *,
        off: Evaluation,
        teed_cdbs: float,
        amplitude_cdbs: float,
        cost_names: list[str],
        dt_s: float,
    ) -> NeuromodEvaluator:
        """An evaluator that only scores (:meth:`metrics`): no env, no patients. For
        evaluations made elsewhere and put together, such as a large cohort evaluated in
        chunks (``neuromod.sweep.cohort``): ``n`` patients, the reference ``off`` over all
        of them, and the quantities every chunk shares."""
        ev = cls.__new__(cls)
        ev.n = int(n)
        ev.off = off
        ev.teed_cdbs = float(teed_cdbs)
        ev.amplitude_cdbs = float(amplitude_cdbs)
        ev.cost_names = list(cost_names)
        ev.dt_s = float(dt_s)
        return ev

    def evaluate(
        self, label: str, ctrl: Controller, lambdas: dict[str, float] | None = None
    ) -> Evaluation:
        s, n, steps = self.s, self.n, self.steps
        episodes = s.evaluation.episodes
        acc = Accumulator(n, len(self.cost_names))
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
                tops = None if self.program is None else self.program.upper_ma
                _audit_rows(self.limits, self.dt_s, prev, applied, acc, tops)
                if tops is not None:
                    _count_above_program(tops, proposed, acc)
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

    def _episode_summary(self, one: Accumulator, p: int, ep: int) -> dict[str, Any]:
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
        if getattr(self, "program", None) is not None:
            m["above_program_pct"] = mean_ci95(100.0 * a.above_program / st)
        m["reward"] = mean_ci95(a.reward / st)
        m["n_patients"] = self.n
        _add_budgets(m, budgets)
        m["params"] = ev.params
        m["per_patient"] = {
            "biomarker_pct_of_off": _pct(a.biomarker, off.biomarker).tolist()
            if off is not None
            else None,
            "symptom_pct_of_off": _pct(a.symptom, off.symptom).tolist()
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


def _count_above_program(upper_ma: np.ndarray, proposed: np.ndarray, acc: Accumulator) -> None:
    """Periods in which a proposal asked for more than the patient's programmed upper limit
    (``above_program``: what the shield projected for that reason; the applied amplitude
    is audited against the limit by :func:`~neuromod.runner.audit._audit_rows`)."""
    with np.errstate(invalid="ignore"):
        acc.above_program += np.any(~(proposed <= upper_ma + 1e-9), axis=1)


def _fallback_name(code: int) -> str | None:
    from safety import Fallback

    return None if int(code) == 0 else Fallback(int(code)).name.lower()
