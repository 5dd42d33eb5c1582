"""The evidence a safety report shows, gathered from a run directory.

Sources, each optional except where the report says otherwise:

    summary.json            cohort metrics per controller (the runner's numbers)
    episodes.mcap           logged steps: example episodes, shield interventions, and an
                            independent re-audit of every logged applied command
    scenario.toml           the resolved scenario, shown verbatim
    training/metrics.jsonl  one line per learner update (lambda, constraint_cost, episode_return)

Every verdict is derived here, in one place, so the HTML and Markdown agree: a controller
passes the hard limits only if the runner's independent count is zero AND the re-audit of
its logged steps (``safety.audit.count_violations``, which restates the limits instead of
trusting the shield) finds nothing.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from neuromod.scenario import STIMULATION_CHANNEL
from neuromod.stats import budget_verdict  # the runner's rule, one place
from neuromod.telemetry import MCAP_NAME, STEP_TOPIC, is_complete, read_mcap
from safety.audit import count_violations
from safety.limits import LimitsError, StimulationLimits

PASS, FAIL, NO_DATA, UNCERTAIN = "PASS", "FAIL", "NO DATA", "UNCERTAIN"

METRICS: tuple[tuple[str, str], ...] = (
    ("biomarker_pct_of_off", "biomarker (% of off)"),
    ("teed_pct_of_cdbs", "TEED (% of cDBS)"),
    ("stimulation_time_pct", "stimulation time (%)"),
    ("time_in_window_pct", "time in window (%)"),
    ("hard_limit_violations", "hard-limit violations (count)"),
    ("shield_interventions_pct", "shield interventions (% of periods)"),
    ("shield_mean_distance_ma", "shield mean distance (mA)"),
    ("stimulations_per_hour", "stimulations per hour"),
    ("seizure_burden_pct", "seizure burden (% of time)"),
    ("seizure_burden_reduction_pct", "seizure burden reduction vs off (%)"),
    ("seizures_per_hour", "seizures per hour"),
    ("mean_seizure_duration_s", "mean seizure duration (s)"),
    ("detection_sensitivity", "detection sensitivity"),
    ("false_detections_per_hour", "false detections per hour"),
    ("detection_latency_s", "detection latency (s)"),
)
"""Cohort-table columns in order (cost channels without a budget follow), with headings."""

PERCENT_CHANNELS: dict[str, str] = {
    "energy": "% of cDBS",
    "side_effect": "% of periods",
    "over_suppression": "% of periods",
}
"""Cost channels that are per-step fractions, and the unit the report shows them in (x 100):
energy is TEED relative to the model's reference continuous DBS, the others indicators."""


def channel_unit(channel: str, control_period_s: float | None = None) -> tuple[float, str]:
    """(scale, unit) the report shows a cost channel in: fractions as %, the stimulation
    channel (1 per stimulation onset, per step) per hour when the control period is known,
    others as stored."""
    unit = PERCENT_CHANNELS.get(channel)
    if unit:
        return 100.0, unit
    if channel == STIMULATION_CHANNEL and control_period_s:
        return 3600.0 / control_period_s, "per hour"
    return 1.0, ""


def unit_suffix(unit: str) -> str:
    """What follows a number in a budget cell: " %" for the percentage units, else the unit."""
    return " %" if unit.startswith("%") else (f" {unit}" if unit else "")


AUDIT_LIMITS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("amplitude window", ("amplitude_min", "amplitude_max")),
    ("charge density", ("charge_density",)),
    ("Shannon k", ("shannon_k",)),
    ("ramp up", ("ramp_up",)),
    ("ramp down", ("ramp_down",)),
    ("total current", ("total_current",)),
    ("finite command", ("not_finite",)),
)
"""The hard limits the re-audit checks, as report rows, and the audit keys behind each."""


@dataclass(frozen=True)
class Metric:
    """A cohort mean and its 95 % confidence interval (None where the summary lacks it)."""

    mean: float | None
    lo: float | None = None
    hi: float | None = None
    ucb: float | None = None
    """The one-sided 95 % upper bound budgets are judged on."""

    @classmethod
    def parse(cls, value: Any) -> Metric | None:
        if isinstance(value, dict) and "mean" in value:
            ci = value.get("ci95") or [None, None]
            return cls(
                _float(value["mean"]), _float(ci[0]), _float(ci[1]), _float(value.get("ucb95"))
            )
        if isinstance(value, int | float) and not isinstance(value, bool):
            return cls(_float(value))
        return None


@dataclass
class Check:
    """One line of the checklist: what was checked, the verdict, and the numbers behind it."""

    name: str
    status: str
    detail: str


@dataclass
class Example:
    """One logged episode of one patient: arrays over its steps."""

    patient: int
    episode: int
    t_s: np.ndarray
    biomarker_true: np.ndarray
    measured: np.ndarray
    estimate: np.ndarray
    proposed_ma: np.ndarray
    """(steps, channels)"""
    applied_ma: np.ndarray
    """(steps, channels)"""


@dataclass
class ControllerEvidence:
    """Everything the report says about one controller."""

    name: str
    metrics: dict[str, Metric] = field(default_factory=dict)
    n_patients: int | None = None
    budgets_met: dict[str, bool] = field(default_factory=dict)
    budget_verdicts: dict[str, str] = field(default_factory=dict)
    """channel -> the runner's ``pass``, ``uncertain`` or ``fail``."""
    lambda_trajectory: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    in_summary: bool = False
    steps_logged: int = 0
    patients_logged: set[int] = field(default_factory=set)
    episodes_logged: int = 0
    interventions: int = 0
    distances_ma: list[float] = field(default_factory=list)
    reasons: Counter = field(default_factory=Counter)
    """Logged periods by the reason the command departed (the report's names)."""
    reasons_all: dict[str, int] = field(default_factory=dict)
    """Every evaluated period by reason, from ``summary.json``'s ``shield_reasons``."""
    audit: dict[str, int] | None = None
    example: Example | None = None
    hard_limits: Check | None = None
    budgets: list[Check] = field(default_factory=list)


@dataclass
class RunEvidence:
    """A run directory, read and judged."""

    run_dir: Path
    summary: dict | None
    complete: bool
    scenario: str | None
    seed: int | None
    neuromod_version: str | None
    cost_names: list[str]
    budget_values: dict[str, float]
    control_period_s: float | None
    """The control period (s), for showing per-step channels per hour; None if not recorded."""
    limits: StimulationLimits | None
    limits_error: str | None
    scenario_text: str | None
    scenario_sha256: str | None
    training: list[dict]
    mcap_present: bool
    mcap_complete: bool
    controllers: dict[str, ControllerEvidence]
    notes: list[str]
    """What is missing or partial, in plain words, for the report's banner."""

    @property
    def limit_rows(self) -> list[Check]:
        """The configured limits themselves, each checked against the rule it must obey."""
        return limit_checks(self.limits, self.limits_error)

    @property
    def hard_limits_pass(self) -> str:
        """PASS if every controller passed, FAIL if any failed, else NO DATA."""
        return _combine([c.hard_limits.status for c in self.controllers.values() if c.hard_limits])

    @property
    def budgets_pass(self) -> str:
        return _combine([b.status for c in self.controllers.values() for b in c.budgets])

    def budget_standing(self) -> dict[str, list[str]]:
        """Controllers by their budget verdict over every channel: ``PASS`` (every upper
        bound within), ``UNCERTAIN`` (no mean over, some bound over), ``FAIL`` (some mean
        over), ``NO DATA``; each list in evaluation order. The headline names them."""
        out: dict[str, list[str]] = {PASS: [], UNCERTAIN: [], FAIL: [], NO_DATA: []}
        for c in self.controllers.values():
            if c.budgets and c.in_summary:
                out[_combine([b.status for b in c.budgets])].append(c.name)
        return out


def _combine(statuses: list[str]) -> str:
    if FAIL in statuses:
        return FAIL
    if statuses and all(s == PASS for s in statuses):
        return PASS
    if UNCERTAIN in statuses and all(s in (PASS, UNCERTAIN) for s in statuses):
        return UNCERTAIN
    return NO_DATA


def _float(v: Any) -> float | None:
    if v is None or isinstance(v, bool):
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# ---- the limits ------------------------------------------------------------------------
def _fmt_list(values: Any, spec: str = ".4g", unit: str = "") -> str:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    text = ", ".join(format(float(v), spec) for v in arr)
    text = text if arr.size == 1 else f"[{text}]"
    return f"{text} {unit}".strip()


def limit_checks(limits: StimulationLimits | None, error: str | None) -> list[Check]:
    """The configured hard limits, with derived values at the top of each window."""
    if limits is None:
        return [Check("stimulation limits", FAIL if error else NO_DATA, error or "not recorded")]
    lo, top = limits.lower_ma, limits.upper_ma
    d_top = limits.charge_density_uc_cm2(top)
    k_top = limits.shannon_k(top)
    d_ok = bool(np.all(d_top <= limits.charge_density_limit_uc_cm2 + 1e-9))
    k_ok = bool(np.all(k_top <= limits.shannon_k_limit + 1e-9))
    window = ", ".join(f"{a:.4g}-{b:.4g}" for a, b in zip(lo, limits.amplitude_ma_max, strict=True))
    return [
        Check(
            "amplitude window",
            PASS,
            f"{window} mA; effective top {_fmt_list(top, unit='mA')} "
            f"(charge bound {_fmt_list(limits.charge_bound_ma, unit='mA')})",
        ),
        Check(
            "pulse",
            PASS,
            f"{_fmt_list(limits.pulse_width_us, unit='us')} per phase at "
            f"{_fmt_list(limits.frequency_hz, unit='Hz')}, contact "
            f"{_fmt_list(limits.contact_area_cm2, unit='cm^2')}; charge per phase at the top "
            f"{_fmt_list(limits.charge_per_phase_uc(top), unit='uC')}",
        ),
        Check(
            "charge density at the window top",
            PASS if d_ok else FAIL,
            f"{_fmt_list(d_top)} uC/cm^2/phase <= {limits.charge_density_limit_uc_cm2:g}",
        ),
        Check(
            "Shannon k at the window top",
            PASS if k_ok else FAIL,
            f"{_fmt_list(k_top, '.3f')} <= {limits.shannon_k_limit:g} "
            "(damage reported at 1.85; Shannon 1992)",
        ),
        Check(
            "ramp rates",
            PASS,
            f"up {_fmt_list(limits.ramp_up, unit='mA/s')}, "
            f"down {_fmt_list(limits.ramp_down, unit='mA/s')}",
        ),
        Check("total current", PASS, f"<= {limits.total_ma:.4g} mA over all channels"),
    ]


# ---- the MCAP ---------------------------------------------------------------------------
@dataclass
class _Track:
    """The logged steps of one (controller, patient, episode), as columns."""

    t: list[float] = field(default_factory=list)
    true: list[float] = field(default_factory=list)
    measured: list[float] = field(default_factory=list)
    estimate: list[float] = field(default_factory=list)
    proposed: list[list[float]] = field(default_factory=list)
    applied: list[list[float]] = field(default_factory=list)


def _nan(v: Any) -> float:
    return float("nan") if v is None else float(v)


REASON_LABELS = {
    "projection": "projection (limits, ramps or cap)",
    "proposal_not_finite": "fallback: proposal_not_finite",
    "previous_not_finite": "fallback: previous_not_finite",
    "solver_error": "fallback: solver_error",
    "solver_status": "fallback: solver_status",
    "output_violates_limits": "fallback: output_violates_limits",
    "window_over_ramp_up": "window over ramp-up (limit change)",
    "window_over_ramp_down": "window over ramp-down (limit change)",
    "cap_over_ramp_down": "cap over ramp floors",
    "dtype_hold": "held: the env's dtype cannot carry it",
}
"""How the report names each reason the shield records (safety.wrappers.INPUT_REASONS)."""


def _why(proposed: np.ndarray, limits: StimulationLimits | None) -> str:
    """An intervention without fallback, named by the limit the proposal broke."""
    if limits is None or not np.all(np.isfinite(proposed)):
        return "projection"
    tol = 1e-9
    if np.any(proposed > limits.upper_ma + tol):
        return "window top"
    if np.any(proposed < limits.lower_ma - tol):
        return "window bottom"
    if proposed.sum() > limits.total_ma + tol:
        return "total current"
    return "ramp rate"


def _scan_mcap(
    path: Path, limits: StimulationLimits | None, order: list[str]
) -> dict[str, ControllerEvidence]:
    """One pass over the ``/step`` messages: counts, distances, reasons, tracks per episode."""
    out: dict[str, ControllerEvidence] = {}
    tracks: dict[tuple[str, int, int], _Track] = {}
    for _topic, m in read_mcap(path, topics=[STEP_TOPIC]):
        c = str(m["controller"])
        ev = out.get(c)
        if ev is None:
            ev = out[c] = ControllerEvidence(name=c)
        key = (c, int(m["patient"]), int(m["episode"]))
        tr = tracks.get(key)
        if tr is None:
            tr = tracks[key] = _Track()
        proposed = [_nan(v) for v in m["proposed_ma"]]
        tr.t.append(float(m["t_s"]))
        tr.true.append(_nan(m["biomarker_true"]))
        tr.measured.append(_nan(m["measured"]))
        tr.estimate.append(_nan(m["estimate"]))
        tr.proposed.append(proposed)
        tr.applied.append([_nan(v) for v in m["applied_ma"]])
        ev.steps_logged += 1
        ev.patients_logged.add(key[1])
        if m["intervened"]:
            ev.interventions += 1
            d = m.get("distance_ma")
            if d is not None:
                ev.distances_ma.append(float(d))
            if m.get("reasons"):  # the shield's own record of why (logs since it existed)
                for r in m["reasons"]:
                    if r == "projection":  # named by the limit the proposal broke
                        ev.reasons[_why(np.asarray(proposed), limits)] += 1
                    else:
                        ev.reasons[REASON_LABELS.get(r, r)] += 1
            elif m.get("fallback"):
                ev.reasons[f"fallback: {m['fallback']}"] += 1
            else:
                ev.reasons[_why(np.asarray(proposed), limits)] += 1

    for (c, patient, episode), tr in sorted(tracks.items(), key=lambda kv: _order(kv[0], order)):
        ev = out[c]
        ev.episodes_logged += 1
        applied = np.asarray(tr.applied, dtype=float)
        if ev.example is None:  # the lowest (patient, episode) logged for this controller
            ev.example = Example(
                patient=patient,
                episode=episode,
                t_s=np.asarray(tr.t),
                biomarker_true=np.asarray(tr.true),
                measured=np.asarray(tr.measured),
                estimate=np.asarray(tr.estimate),
                proposed_ma=np.asarray(tr.proposed, dtype=float),
                applied_ma=applied,
            )
        if limits is None or applied.ndim != 2 or applied.shape[1] != limits.n_channels:
            continue
        counts = _audit(limits, np.asarray(tr.t), applied)
        if ev.audit is None:
            ev.audit = dict.fromkeys(counts, 0)
        for k, v in counts.items():
            ev.audit[k] = ev.audit.get(k, 0) + v
    return out


def _order(key: tuple[str, int, int], order: list[str]) -> tuple:
    c, p, e = key
    return (order.index(c) if c in order else len(order), c, p, e)


def _audit(limits: StimulationLimits, t: np.ndarray, applied: np.ndarray) -> dict[str, int]:
    """Hard-limit violations among one episode's logged commands.

    Ramps are judged only between consecutive logged steps one control period apart (the
    median spacing), so an episode logged with gaps is never judged across a gap.
    """
    n = len(t)
    prev = np.full_like(applied, np.nan)
    dt = float(np.median(np.diff(t))) if n > 1 else 0.0
    if n > 1 and dt > 0:
        adjacent = np.abs(np.diff(t) - dt) <= 1e-6 * max(dt, 1.0)
        prev[1:][adjacent] = applied[:-1][adjacent]
    return count_violations(limits, dt if dt > 0 else 1.0, prev, applied)


# ---- the run directory -----------------------------------------------------------------
def _read_json(path: Path, notes: list[str]) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        notes.append(f"{path.name} could not be read ({e}); its numbers are missing.")
        return None


def _read_training(path: Path, notes: list[str]) -> list[dict]:
    rows = []
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        return rows
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError:
            # A killed learner can leave half a line at the end; anything else is worth saying.
            what = "the last line is cut" if i == len(lines) else f"line {i} is not JSON"
            notes.append(f"training/metrics.jsonl: {what}; it was skipped.")
    return rows


def load_run(run_dir: str | Path) -> RunEvidence:
    """Read a run directory and derive every verdict the report shows."""
    run_dir = Path(run_dir)
    notes: list[str] = []
    summary = _read_json(run_dir / "summary.json", notes)
    if summary is None:
        notes.append(
            "No summary.json: the run did not finish its evaluation. Cohort numbers and "
            "budgets are missing; hard limits are judged from the logged steps only."
        )
        summary_ok: dict = {}
    else:
        summary_ok = summary
    complete = bool(summary_ok.get("complete", False))
    if summary_ok.get("outcome_observed") is False:  # a replay of a recording
        notes.append(
            str(
                summary_ok.get("outcome_note")
                or "The outcome under stimulation is NOT observed: a recording does not "
                "respond to the commands."
            )
        )
    if summary is not None and not complete:
        notes.append(
            'summary.json says "complete": false: the run stopped early, so these numbers '
            "cover only the part that finished."
        )

    limits, limits_error = None, None
    if isinstance(summary_ok.get("limits"), dict):
        try:
            limits = StimulationLimits(**summary_ok["limits"])
        except (LimitsError, TypeError) as e:
            limits_error = str(e)
            notes.append(f"The recorded limits are invalid: {e}")
    elif summary is not None:
        notes.append("summary.json records no limits; the logged steps cannot be re-audited.")

    scenario_path = run_dir / "scenario.toml"
    scenario_text = scenario_path.read_text() if scenario_path.exists() else None
    if scenario_text is None:
        notes.append("No scenario.toml: the exact configuration cannot be shown.")

    training = _read_training(run_dir / "training" / "metrics.jsonl", notes)

    order = list((summary_ok.get("controllers") or {}).keys())
    mcap_path = run_dir / MCAP_NAME
    mcap_present = mcap_path.exists()
    mcap_complete = mcap_present and is_complete(mcap_path)
    logged: dict[str, ControllerEvidence] = {}
    if not mcap_present:
        notes.append(
            "No episodes.mcap: example episodes, the shield-intervention distribution and the "
            "re-audit of logged commands are missing."
        )
    else:
        if not mcap_complete:
            notes.append(
                "episodes.mcap was not closed (the run was killed or is still running); it "
                "was read up to its last complete record."
            )
        logged = _scan_mcap(mcap_path, limits, order)

    controllers: dict[str, ControllerEvidence] = {}
    for name in order + [c for c in logged if c not in order]:
        ev = logged.get(name) or ControllerEvidence(name=name)
        raw = (summary_ok.get("controllers") or {}).get(name)
        if isinstance(raw, dict):
            ev.in_summary = True
            for key, value in raw.items():
                metric = Metric.parse(value)
                if metric is not None and key != "n_patients":
                    ev.metrics[key] = metric
            ev.n_patients = raw.get("n_patients")
            ev.reasons_all = {
                REASON_LABELS.get(str(k), str(k)): int(v)
                for k, v in (raw.get("shield_reasons") or {}).items()
                if isinstance(v, int | float) and v
            }
            ev.budgets_met = {str(k): bool(v) for k, v in (raw.get("budgets_met") or {}).items()}
            ev.budget_verdicts = {
                str(k): str(v) for k, v in (raw.get("budget_verdicts") or {}).items()
            }
            ev.lambda_trajectory = [
                (int(u), {str(k): float(v) for k, v in lam.items()})
                for u, lam in raw.get("lambda_trajectory") or []
            ]
        controllers[name] = ev

    cost_names = [str(c) for c in summary_ok.get("cost_names") or []]
    budget_values = {str(k): float(v) for k, v in (summary_ok.get("budgets") or {}).items()}
    period = summary_ok.get("control_period_s")
    control_period_s = float(period) if isinstance(period, (int, float)) and period > 0 else None
    for ev in controllers.values():
        ev.hard_limits = _hard_limit_check(ev, mcap_present)
        ev.budgets = _budget_checks(ev, budget_values, control_period_s)

    return RunEvidence(
        run_dir=run_dir,
        summary=summary,
        complete=complete,
        scenario=summary_ok.get("scenario"),
        seed=summary_ok.get("seed"),
        neuromod_version=summary_ok.get("neuromod_version"),
        cost_names=cost_names,
        budget_values=budget_values,
        control_period_s=control_period_s,
        limits=limits,
        limits_error=limits_error,
        scenario_text=scenario_text,
        scenario_sha256=None
        if scenario_text is None
        else hashlib.sha256(scenario_text.encode()).hexdigest(),
        training=training,
        mcap_present=mcap_present,
        mcap_complete=mcap_complete,
        controllers=controllers,
        notes=notes,
    )


def _hard_limit_check(ev: ControllerEvidence, mcap_present: bool) -> Check:
    """FAIL if either count is above zero; PASS needs at least one count and none above zero."""
    parts, statuses = [], []
    m = ev.metrics.get("hard_limit_violations")
    if m is not None and m.mean is not None:
        worst = max(v for v in (m.mean, m.lo, m.hi) if v is not None)
        statuses.append(PASS if worst == 0 else FAIL)
        ci = "" if m.lo is None or m.hi is None else f" [{m.lo:.4g}, {m.hi:.4g}]"
        parts.append(f"runner's independent count over all episodes: mean {m.mean:.4g}{ci}")
    if ev.audit is not None:
        total = ev.audit.get("total", 0)
        statuses.append(PASS if total == 0 else FAIL)
        broken = ", ".join(
            f"{label} {sum(ev.audit.get(k, 0) for k in keys)}"
            for label, keys in AUDIT_LIMITS
            if sum(ev.audit.get(k, 0) for k in keys)
        )
        parts.append(
            f"re-audit of {ev.steps_logged} logged steps: {total} violations"
            + (f" ({broken})" if broken else "")
        )
    elif mcap_present and ev.steps_logged:
        parts.append("logged steps not re-audited (no valid limits recorded)")
    if not statuses:
        return Check(ev.name, NO_DATA, "no violation count recorded")
    return Check(ev.name, _combine(statuses), "; ".join(parts))


_VERDICT = {"pass": PASS, "uncertain": UNCERTAIN, "fail": FAIL}


def _budget_checks(
    ev: ControllerEvidence, budgets: dict[str, float], control_period_s: float | None = None
) -> list[Check]:
    """Each budgeted channel: PASS when the one-sided 95 % upper bound across patients is
    within the budget, UNCERTAIN when only the mean is, FAIL when the mean is over. The
    runner's verdict where it gave one; else judged here on the same rule (and said so)."""
    out = []
    for channel, budget in budgets.items():
        m = ev.metrics.get(channel)
        k, unit = channel_unit(channel, control_period_s)
        u = unit_suffix(unit)
        value = "" if m is None or m.mean is None else f"{k * m.mean:.4g}{u}"
        if m is not None and m.lo is not None and m.hi is not None:
            value += f" [{k * m.lo:.4g}, {k * m.hi:.4g}]"
        if m is not None and m.ucb is not None:
            value += f", upper bound {k * m.ucb:.4g}{u}"
        if channel in ev.budget_verdicts and ev.budget_verdicts[channel] in _VERDICT:
            status = _VERDICT[ev.budget_verdicts[channel]]
        elif m is not None and m.mean is not None:
            bound = m.ucb if m.ucb is not None else m.hi
            status = _VERDICT[budget_verdict({"mean": m.mean, "ucb95": bound}, budget)]
            value += " (judged here on the upper bound)"
        elif channel in ev.budgets_met:  # an older summary: the runner's mean-only verdict
            status = PASS if ev.budgets_met[channel] else FAIL
            value += " (the runner's verdict on the mean)"
        else:
            status, value = NO_DATA, "no value recorded"
        out.append(Check(channel, status, value))
    return out
