"""Programming each patient as a clinic would, before any controller runs.

After the device's calibration (:class:`neuromod.loop.PatientLoop`) and before evaluation or
training, :func:`program_patients` runs one programming session per patient, in simulated
time, and returns each patient's :class:`Program`. The session uses only what a clinician can
observe in the programming room:

- the device's sensed biomarker, as the controllers read it (the observation's Kalman level,
  relative to the untreated measured level);
- the side effects the patient reports. A patient above their side-effect threshold feels it;
  the clinician asks at the end of every hold. A report needs the side effect to have lasted
  the last ``report_delay_s`` of the hold (a sustained side effect, not a flicker), and each
  answer is missed (the patient says nothing) with probability ``miss_probability``.
  Reports are never false: only misses err.

Every command of the session passes the stimulator's :class:`~safety.Shield` (the window,
charge and ramp limits), as a clinician's programmer is bound by the device.

The session, per channel (the others at the window's bottom):

1. **Ascend** (the monopolar review): amplitudes a_k = a_min + k * step, each held
   ``hold_s``; the biomarker is averaged over the hold after ``settle_s``. It stops at the
   first reported side effect or at the stimulator's top.
2. **Descend** (confirm): from the first reported level step down, hold and ask again, until
   a level is answered side-effect free. The lowest level with a report is the side-effect
   amplitude a_se; the level below it, a_free = a_se - step, was answered free.
3. The window: **upper** = a_free - margin (the stimulator's top if no side effect appeared),
   rounded down to the amplitude resolution a float32 observation carries exactly. With
   truthful answers the threshold theta satisfies a_free <= theta < a_se, hence
   theta - step - margin < upper <= theta - margin: never above the threshold, and within
   one step plus the margin of it.
   **cDBS** = the lowest tested amplitude whose suppression s_k = 1 - y_k / y_0 reaches
   ``cdbs_benefit_share`` of the best suppression seen at or below the upper limit (capped
   at the upper limit); **lower** = the same with ``lower_benefit_share`` (capped at cDBS).
   With ``amplitude_rule = "upper_limit"`` (epilepsy, where the benefit is chronic and not
   seen within a hold) cDBS is the upper limit, as anterior-thalamic DBS and RNS amplitudes
   are titrated to the highest well-tolerated one, and the lower limit is the window's bottom.
4. **Record at the limits** (ADAPT-PD): hold at the upper limit (asking again: a report there
   lowers the upper limit by one step and the hold repeats, so a missed answer in steps 1-2
   is caught), then at the lower limit. The dual thresholds are the median biomarker at the
   upper limit (lower threshold) and at the lower limit (upper threshold) (Stanslaski et al.
   2024, npj Parkinson's Disease 10:174); the single threshold is the 75th percentile of the
   untreated hold's biomarker (Little et al. 2013, Ann Neurol 74:449); the PI set-point is
   the median biomarker at the lower limit (the least stimulation that still helps).

Defaults and their reasons are in ``docs/programming.md``. Sessions depend only on the
loop's seed and each patient's id, so a patient programmed in a batch gets the program it
would alone.

This module reads no ground truth: the observation is the device's, and the side-effect
report is the patient's experience (the loop's ``side_effect`` cost channel, the same
indicator the scoring uses), passed through the report model above.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from safety import Shield

MODES = ("cohort", "per_patient")


class ProgrammingConfig(BaseModel):
    """The scenario's ``[programming]`` section (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    mode: Literal["cohort", "per_patient"] = "cohort"
    """``per_patient``: a programming session per patient sets each patient's window and the
    clinical controllers' settings; ``cohort``: one setting for all (the ``[baselines]``
    tables), as a benchmark that defines one setting (DBS-Gym) asks."""
    step_ma: float = Field(0.25, ge=0.01, le=2.0)
    """Titration step, mA (clinics: 0.1-0.5 mA)."""
    hold_s: float = Field(20.0, gt=0.0, le=600.0)
    """How long each amplitude is held, s of simulated time (clinics: tens of seconds)."""
    record_s: float = Field(30.0, gt=0.0, le=3600.0)
    """The recordings the thresholds come from (untreated, at the lower and at the upper
    limit) are held this long, s."""
    settle_s: float = Field(2.0, ge=0.0, le=600.0)
    """The start of each hold not used for the biomarker's average, s."""
    report_delay_s: float = Field(2.0, ge=0.0, le=600.0)
    """A side effect is reported only once it has lasted this long, s."""
    miss_probability: float = Field(0.05, ge=0.0, lt=1.0)
    """Each answer to "any side effect?" is missed with this probability."""
    margin_ma: float = Field(0.1, ge=0.0, le=5.0)
    """The upper limit lies this far below the highest side-effect-free level tested, mA."""
    amplitude_rule: Literal["benefit", "upper_limit"] = "benefit"
    """How the cDBS amplitude is chosen: from the benefit seen, or the upper limit."""
    cdbs_benefit_share: float = Field(0.9, gt=0.0, le=1.0)
    """cDBS: the lowest amplitude reaching this share of the best suppression seen."""
    lower_benefit_share: float = Field(0.5, ge=0.0, le=1.0)
    """aDBS lower limit: the lowest amplitude reaching this share of the best suppression."""
    threshold_percentile: float = Field(75.0, gt=0.0, lt=100.0)
    """Single threshold: this percentile of the untreated biomarker (Little et al.: 75)."""
    max_holds: int = Field(64, ge=4, le=10_000)
    """At most this many holds per channel (a session always ends)."""

    @field_validator("settle_s")
    @classmethod
    def _settle(cls, v: float, info: ValidationInfo) -> float:
        top = min(info.data.get("hold_s", math.inf), info.data.get("record_s", math.inf))
        if not v < top:
            raise ValueError(f"{v!r} is not allowed (allowed: < hold_s and record_s, {top!r})")
        return v

    @field_validator("report_delay_s")
    @classmethod
    def _delay(cls, v: float, info: ValidationInfo) -> float:
        top = min(info.data.get("hold_s", math.inf), info.data.get("record_s", math.inf))
        if v > top:
            raise ValueError(f"{v!r} is not allowed (allowed: <= hold_s and record_s, {top!r})")
        return v

    @property
    def per_patient(self) -> bool:
        return self.mode == "per_patient"


# ---- the program ----------------------------------------------------------------------------
@dataclass
class Program:
    """Each patient's program, rows in the loop's patient order. Amplitudes in mA."""

    patient_ids: list[int]
    lower_ma: np.ndarray
    """(n, C): the aDBS window's lower limit (the dual threshold's lower amplitude)."""
    upper_ma: np.ndarray
    """(n, C): the programmed upper limit; the shield enforces it for every controller."""
    cdbs_ma: np.ndarray
    """(n, C): continuous DBS's amplitude (also single threshold's on and responsive's burst)."""
    side_effect_ma: np.ndarray
    """(n, C): the lowest amplitude with a reported side effect (inf: none up to the top)."""
    single_threshold: np.ndarray
    """(n,): single threshold's beta threshold, fraction of the untreated level."""
    dual_lower: np.ndarray
    """(n,): dual threshold's lower threshold (the biomarker at the upper limit)."""
    dual_upper: np.ndarray
    """(n,): dual threshold's upper threshold (the biomarker at the lower limit)."""
    pi_setpoint: np.ndarray
    """(n,): PI's set-point (the biomarker at the lower limit)."""
    best_suppression: np.ndarray
    """(n,): the best suppression 1 - y_k / y_0 seen at or below the upper limit."""
    session_s: np.ndarray
    """(n,): the session's length, s of simulated time (ramps included)."""
    holds: list[list[dict[str, Any]]] = field(default_factory=list)
    """Per patient, every hold: phase, channel, amplitude, biomarker, report."""
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.patient_ids)

    @property
    def n_channels(self) -> int:
        return int(self.upper_ma.shape[1])

    def record(self, i: int) -> dict[str, Any]:
        """Patient ``i``'s program as plain JSON values (``summary.json``'s ``programming``)."""
        holds = self.holds[i] if self.holds else []
        return {
            "patient": int(self.patient_ids[i]),
            "window_ma": [
                [float(a), float(b)]
                for a, b in zip(self.lower_ma[i], self.upper_ma[i], strict=True)
            ],
            "cdbs_ma": [float(x) for x in self.cdbs_ma[i]],
            "side_effect_ma": [_num(x) for x in self.side_effect_ma[i]],
            "single_threshold": _num(self.single_threshold[i]),
            "dual_thresholds": [_num(self.dual_lower[i]), _num(self.dual_upper[i])],
            "pi_setpoint": _num(self.pi_setpoint[i]),
            "best_suppression": _num(self.best_suppression[i]),
            "session_s": round(float(self.session_s[i]), 3),
            "steps": len(holds),
            "titration": {
                "amplitudes_ma": [h["amplitude_ma"] for h in holds],
                "phases": [h["phase"] for h in holds],
                "biomarker": [h["biomarker"] for h in holds],
                "side_effect_reported": [h["reported"] for h in holds],
            },
        }

    def to_dict(self) -> dict[str, Any]:
        """Everything, as JSON values (the export and replay carry it)."""
        return {
            "patient_ids": [int(k) for k in self.patient_ids],
            "lower_ma": self.lower_ma.tolist(),
            "upper_ma": self.upper_ma.tolist(),
            "cdbs_ma": self.cdbs_ma.tolist(),
            "side_effect_ma": [[_num(x) for x in row] for row in self.side_effect_ma],
            "single_threshold": [_num(x) for x in self.single_threshold],
            "dual_lower": [_num(x) for x in self.dual_lower],
            "dual_upper": [_num(x) for x in self.dual_upper],
            "pi_setpoint": [_num(x) for x in self.pi_setpoint],
            "best_suppression": [_num(x) for x in self.best_suppression],
            "session_s": [float(x) for x in self.session_s],
            "holds": self.holds,
            "config": self.config,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Program:
        def arr(k: str) -> np.ndarray:
            return np.array(
                [
                    [math.inf if x is None else x for x in r] if isinstance(r, list) else r
                    for r in d[k]
                ],
                dtype=float,
            )

        def vec(k: str) -> np.ndarray:
            return np.array([math.nan if x is None else x for x in d[k]], dtype=float)

        return cls(
            patient_ids=[int(k) for k in d["patient_ids"]],
            lower_ma=arr("lower_ma"),
            upper_ma=arr("upper_ma"),
            cdbs_ma=arr("cdbs_ma"),
            side_effect_ma=arr("side_effect_ma"),
            single_threshold=vec("single_threshold"),
            dual_lower=vec("dual_lower"),
            dual_upper=vec("dual_upper"),
            pi_setpoint=vec("pi_setpoint"),
            best_suppression=vec("best_suppression"),
            session_s=vec("session_s"),
            holds=list(d.get("holds", [])),
            config=dict(d.get("config", {})),
        )

    @classmethod
    def from_record(cls, rec: dict[str, Any], patient_id: int = 0) -> Program:
        """One patient's program from its :meth:`record` (``summary.json``'s
        ``programming.patients`` entry, or one a clinician wrote with at least
        ``window_ma``), as patient ``patient_id``; ValueError naming a bad field."""
        if not isinstance(rec, dict) or "window_ma" not in rec:
            raise ValueError("program: needs 'window_ma' ([[lower, upper], ...] per channel, mA)")
        try:
            win = np.array(rec["window_ma"], dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            raise ValueError(
                "program.window_ma: not [[lower, upper], ...] (one pair per channel, mA)"
            ) from None
        if not np.all(np.isfinite(win)) or np.any(win[:, 0] > win[:, 1]) or np.any(win < 0):
            raise ValueError(
                f"program.window_ma: {win.tolist()} is not allowed (allowed: finite pairs "
                "0 <= lower <= upper, mA)"
            )
        c = win.shape[0]

        def row(key: str, default: np.ndarray) -> np.ndarray:
            v = rec.get(key)
            if v is None:
                return default
            a = np.array([math.inf if x is None else x for x in np.ravel(v)], dtype=float)
            if a.shape != (c,):
                raise ValueError(f"program.{key}: {v!r} needs one value per channel ({c})")
            return a

        def one(key: str, default: float) -> float:
            v = rec.get(key)
            if v is None:
                return default
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"program.{key}: {v!r} is not allowed (allowed: a number > 0)")
            return float(v)

        lower, upper = float32_floor(win[:, 0]), float32_floor(win[:, 1])
        cdbs = np.minimum(float32_floor(row("cdbs_ma", upper)), upper)
        dual = rec.get("dual_thresholds") or [None, None]
        if not isinstance(dual, list) or len(dual) != 2:
            raise ValueError("program.dual_thresholds: needs [lower, upper]")
        d_lo = one("dual_lower", 0.0) if dual[0] is None else float(dual[0])
        d_hi = one("dual_upper", 0.0) if dual[1] is None else float(dual[1])
        return cls(
            patient_ids=[int(patient_id)],
            lower_ma=lower[None],
            upper_ma=upper[None],
            cdbs_ma=cdbs[None],
            side_effect_ma=row("side_effect_ma", np.full(c, math.inf))[None],
            single_threshold=np.array([one("single_threshold", 1.0)]),
            dual_lower=_positive(np.array([d_lo])),
            dual_upper=_positive(np.array([d_hi])),
            pi_setpoint=np.array([one("pi_setpoint", 1.0)]),
            best_suppression=np.array([float(rec.get("best_suppression") or 0.0)]),
            session_s=np.array([float(rec.get("session_s") or 0.0)]),
            holds=[],
            config={"source": "record"},
        )

    def take(self, rows: list[int] | np.ndarray) -> Program:
        """The program of some patients (rows of this one), in the given order."""
        r = np.asarray(rows, dtype=int)
        return Program(
            patient_ids=[self.patient_ids[i] for i in r],
            lower_ma=self.lower_ma[r].copy(),
            upper_ma=self.upper_ma[r].copy(),
            cdbs_ma=self.cdbs_ma[r].copy(),
            side_effect_ma=self.side_effect_ma[r].copy(),
            single_threshold=self.single_threshold[r].copy(),
            dual_lower=self.dual_lower[r].copy(),
            dual_upper=self.dual_upper[r].copy(),
            pi_setpoint=self.pi_setpoint[r].copy(),
            best_suppression=self.best_suppression[r].copy(),
            session_s=self.session_s[r].copy(),
            holds=[self.holds[i] for i in r] if self.holds else [],
            config=dict(self.config),
        )

    def baseline_params(self, name: str) -> dict[str, np.ndarray] | None:
        """The per-patient settings a clinical baseline takes from the program (arrays with
        one row per patient), or None for a controller the program does not set."""
        if name == "cdbs":
            return {"amplitude_ma": self.cdbs_ma}
        if name == "single_threshold":
            return {"threshold": self.single_threshold, "on_ma": self.cdbs_ma}
        if name == "dual_threshold":
            return {
                "lower": self.dual_lower,
                "upper": self.dual_upper,
                "amplitude_min_ma": self.lower_ma,
                "amplitude_max_ma": self.upper_ma,
            }
        if name == "pi":
            return {"setpoint": self.pi_setpoint, "output_max_ma": self.upper_ma}
        if name == "responsive":
            return {"amplitude_ma": self.cdbs_ma}
        return None


def programming_summary(program: Program) -> dict[str, Any]:
    """``summary.json``'s ``programming``: the settings, each patient's program and the
    cohort's figures (means of the per-patient values)."""
    sub = program.upper_ma - program.lower_ma
    finite = np.isfinite(program.side_effect_ma)
    return {
        "mode": "per_patient",
        "config": dict(program.config),
        "cohort": {
            "n_patients": program.n,
            "upper_ma_mean": float(np.mean(program.upper_ma)),
            "lower_ma_mean": float(np.mean(program.lower_ma)),
            "cdbs_ma_mean": float(np.mean(program.cdbs_ma)),
            "range_ma_mean": float(np.mean(sub)),
            "range_ma_sd": float(np.std(sub)),
            "patients_with_side_effect": int(np.count_nonzero(finite.any(axis=1))),
            "session_s_mean": float(np.mean(program.session_s)),
            "holds_mean": float(np.mean([len(h) for h in program.holds])) if program.holds else 0.0,
        },
        "patients": [program.record(i) for i in range(program.n)],
    }


def _num(x: float) -> float | None:
    """A float for JSON (None for NaN and infinities)."""
    x = float(x)
    return x if math.isfinite(x) else None


def float32_floor(x: np.ndarray) -> np.ndarray:
    """The largest float32 values at or below ``x``, as float64: an amplitude the float32
    observation carries exactly, never above what was asked."""
    x = np.asarray(x, dtype=np.float64)
    f = x.astype(np.float32)
    over = f.astype(np.float64) > x
    f = np.where(over, np.nextafter(f, np.float32(-np.inf)), f)
    return f.astype(np.float64)


# ---- the session ------------------------------------------------------------------------------
ASCEND, DESCEND, AT_UPPER, AT_LOWER = "ascend", "descend", "at_upper", "at_lower"


def program_patients(
    loop: Any, cfg: ProgrammingConfig, answer: Callable[[int, bool], bool] | None = None
) -> Program:
    """Run one programming session per patient of ``loop`` (a calibrated
    :class:`~neuromod.loop.PatientLoop`) and return their :class:`Program`. The loop's
    patients are left mid-session: the next episode's ``reset`` starts them afresh.

    Each patient's session runs on its own clock (a patient whose titration ends early
    waits at the window's bottom while the others go on), so a patient's program is the
    same alone or in any batch.

    ``answer(i, felt)``: patient ``i``'s answer to "any side effect?" when they ``felt`` a
    sustained one (default: yes, unless missed with ``miss_probability``; never yes when
    nothing was felt). A test can script the misses with it."""
    lim = loop.limits
    n = loop.n
    dt = float(loop.dt_s)
    shield = Shield(lim, dt)
    amin = np.asarray(lim.lower_ma, dtype=float)
    amax = np.asarray(lim.upper_ma, dtype=float)
    rngs = [np.random.default_rng([int(loop.seed), int(k), 0x9209]) for k in loop.ids]

    def ask(i: int, felt: bool) -> bool:
        if answer is not None:
            return bool(felt) and bool(answer(i, bool(felt)))
        # One draw per question, so a patient's answers do not depend on the others'.
        missed = rngs[i].random() < cfg.miss_probability
        return bool(felt) and not missed

    timing = _Timing(
        hold=max(1, int(round(cfg.hold_s / dt))),
        record=max(1, int(round(cfg.record_s / dt))),
        settle=int(round(cfg.settle_s / dt)),
        delay=max(1, int(round(cfg.report_delay_s / dt))),
    )
    sessions = [_PatientSession(i, cfg, amin, amax, timing, ask) for i in range(n)]
    runs = [s.run() for s in sessions]
    targets = np.tile(amin, (n, 1))
    live = np.ones(n, dtype=bool)
    for i, r in enumerate(runs):
        targets[i] = next(r)
    loop.reset(seed=2_000_003)
    prev = np.tile(amin, (n, 1))
    side = loop.cost_names.index("side_effect")
    while live.any():
        u, _ = shield.project(np.where(live[:, None], targets, amin), prev)
        obs, _, cost, _ = loop.step(u)
        prev = loop.applied.copy()
        for i in np.flatnonzero(live):
            sessions[i].periods += 1
            try:
                targets[i] = runs[i].send((float(obs[i, 0]), bool(cost[i, side] > 0), prev[i]))
            except StopIteration:
                live[i] = False
    p = [s.result for s in sessions]

    def stack(k: str) -> np.ndarray:
        return np.array([r[k] for r in p], dtype=float)

    dual_lo, dual_hi = stack("dual_lower"), stack("dual_upper")
    # The thresholds must be ordered (lower < upper); where the biomarker did not fall with
    # the amplitude, a 10 % band around their mean.
    bad = ~(dual_lo < dual_hi)
    mid = 0.5 * (dual_lo + dual_hi)
    dual_lo = np.where(bad, 0.95 * mid, dual_lo)
    dual_hi = np.where(bad, 1.05 * mid, dual_hi)
    return Program(
        patient_ids=list(loop.ids),
        lower_ma=stack("lower_ma"),
        upper_ma=stack("upper_ma"),
        cdbs_ma=stack("cdbs_ma"),
        side_effect_ma=stack("side_effect_ma"),
        single_threshold=_positive(stack("single_threshold")),
        dual_lower=_positive(dual_lo),
        dual_upper=_positive(dual_hi),
        pi_setpoint=_positive(dual_hi.copy()),
        best_suppression=stack("best_suppression"),
        session_s=np.array([s.periods for s in sessions], dtype=float) * dt,
        holds=[s.holds for s in sessions],
        config=cfg.model_dump(),
    )


@dataclass(frozen=True)
class _Timing:
    """The session's durations in control periods."""

    hold: int
    record: int
    settle: int
    delay: int


class _PatientSession:
    """One patient's session as a generator (see :meth:`run`): it yields the next period's
    command and is sent back ``(biomarker, felt, applied)`` after each period."""

    def __init__(self, i, cfg, amin, amax, timing: _Timing, ask) -> None:
        self.i, self.cfg, self.amin, self.amax, self.t = i, cfg, amin, amax, timing
        self.ask = ask
        self.periods = 0
        self.holds: list[dict[str, Any]] = []
        self.result: dict[str, Any] = {}
        self._sent: tuple[float, bool, np.ndarray] | None = None

    def _hold(self, target: np.ndarray, periods: int):
        """Ramp to ``target`` (the shield's ramps), then hold it; ``(levels, felt)`` over
        the hold after the settle time, and whether a side effect lasted its last
        ``delay`` periods. A generator: ``yield from``."""
        target = np.asarray(target, dtype=float)
        last = None
        for _ in range(100_000):  # ramp (bounded: the shield's ramps always arrive)
            applied = self._sent[2]
            if np.all(np.abs(applied - target) <= 1e-12):
                break
            if last is not None and np.all(np.abs(applied - last) <= 1e-12):
                break  # as close as the limits allow (a total-current cap, say)
            last = np.array(applied, dtype=float)
            self._sent = yield target
        ys, felt = [], []
        for _ in range(periods):
            self._sent = yield target
            ys.append(self._sent[0])
            felt.append(self._sent[1])
        settle = min(self.t.settle, periods - 1)
        delay = min(self.t.delay, periods)
        return np.array(ys[settle:]), bool(all(felt[-delay:]))

    def _note(self, phase: str, ch: int | None, amp: Any, level: float, reported: bool) -> None:
        self.holds.append(_hold(phase, ch, amp, level, reported))

    def run(self):
        cfg, amin, amax, t, i = self.cfg, self.amin, self.amax, self.t, self.i
        c = len(amin)
        first = yield amin.copy()
        self._sent = first
        side_ma = np.full(c, np.inf)
        upper = amax.copy()
        levels: list[dict[int, float]] = [{} for _ in range(c)]
        untreated: np.ndarray | None = None

        # 1-2. Per channel: ascend to the first report, descend to the first free level.
        for ch in range(c):
            k, phase, lowest = 0, ASCEND, -1
            for _ in range(cfg.max_holds):
                amp = min(amin[ch] + k * cfg.step_ma, amax[ch])
                target = amin.copy()
                target[ch] = amp
                record = ch == 0 and k == 0 and phase == ASCEND
                y, felt = yield from self._hold(target, t.record if record else t.hold)
                reported = self.ask(i, felt)
                level = float(np.median(y))
                if record:
                    untreated = y
                if phase == ASCEND:
                    levels[ch][k] = level
                self._note(phase, ch, amp, level, reported)
                top = amin[ch] + k * cfg.step_ma >= amax[ch] - 1e-12
                if reported:
                    lowest = k
                    if k == 0:
                        break
                    phase, k = DESCEND, k - 1
                elif phase == DESCEND or top:
                    break
                else:
                    k += 1
            if lowest >= 0:
                side_ma[ch] = min(amin[ch] + lowest * cfg.step_ma, amax[ch])
                upper[ch] = max(side_ma[ch] - cfg.step_ma - cfg.margin_ma, amin[ch])
        upper = np.maximum(float32_floor(upper), amin)

        # 3. The settings from the ascent's biomarker.
        cdbs, lower, best = amin.copy(), amin.copy(), 0.0
        for ch in range(c):
            cd, lo, b = _from_benefit(levels[ch], amin[ch], cfg, upper[ch])
            if cfg.amplitude_rule == "upper_limit":
                cd, lo = upper[ch], amin[ch]
            cdbs[ch], lower[ch] = cd, lo
            if ch == 0:
                best = b
        cdbs = np.minimum(float32_floor(cdbs), upper)
        lower = np.minimum(float32_floor(lower), cdbs)

        # 4. Record at the upper limit (asking again: a report there means an answer was
        # missed, and lowers the limit a step), then at the lower limit.
        at_upper = None
        for _ in range(cfg.max_holds):
            y, felt = yield from self._hold(upper, t.record)
            reported = self.ask(i, felt)
            self._note(AT_UPPER, None, upper.tolist(), float(np.median(y)), reported)
            if not (reported and np.any(upper > amin)):
                at_upper = y
                break
            side_ma = np.minimum(side_ma, upper)
            upper = np.maximum(float32_floor(upper - cfg.step_ma), amin)
            cdbs = np.minimum(cdbs, upper)
            lower = np.minimum(lower, cdbs)
        at_lower, _ = yield from self._hold(lower, t.record)
        self._note(AT_LOWER, None, lower.tolist(), float(np.median(at_lower)), False)
        self.result = {
            "lower_ma": lower,
            "upper_ma": upper,
            "cdbs_ma": cdbs,
            "side_effect_ma": side_ma,
            "single_threshold": _percentile(untreated, cfg.threshold_percentile),
            "dual_lower": _median(at_upper),
            "dual_upper": _median(at_lower),
            "best_suppression": best,
        }


def _hold(phase: str, ch: int | None, amp: Any, level: float, reported: bool) -> dict[str, Any]:
    a = [round(float(x), 6) for x in amp] if isinstance(amp, list) else round(float(amp), 6)
    return {
        "phase": phase,
        "channel": ch,
        "amplitude_ma": a,
        "biomarker": round(level, 6) if math.isfinite(level) else None,
        "reported": bool(reported),
    }


def _from_benefit(
    levels: dict[int, float], amin: float, cfg: ProgrammingConfig, upper: float
) -> tuple[float, float, float]:
    """``(cdbs, lower, best)`` from the ascent's mean biomarker per level index."""
    if 0 not in levels or not math.isfinite(levels[0]) or levels[0] <= 0:
        return upper, amin, 0.0
    y0 = levels[0]
    tested = sorted(
        (amin + k * cfg.step_ma, 1.0 - y / y0)
        for k, y in levels.items()
        if math.isfinite(y) and amin + k * cfg.step_ma <= upper + 1e-12
    )
    # The dose-response read as a clinician reads it: suppression does not fall as the
    # amplitude rises, so the noisy per-hold values are fitted by a non-decreasing curve
    # (isotonic regression, pool-adjacent-violators) before the shares are taken.
    tested = list(zip([a for a, _ in tested], isotonic([s for _, s in tested]), strict=True))
    best = max((s for _, s in tested), default=0.0)
    if not best > 0:
        return upper, amin, 0.0
    cd = next(a for a, s in tested if s >= cfg.cdbs_benefit_share * best)
    lo = next(a for a, s in tested if s >= cfg.lower_benefit_share * best)
    return min(cd, upper), min(lo, cd, upper), best


def isotonic(y: list[float]) -> list[float]:
    """The non-decreasing sequence closest to ``y`` in least squares (pool adjacent
    violators; Barlow et al. 1972)."""
    blocks: list[list[float]] = []  # [mean, weight]
    for v in y:
        blocks.append([float(v), 1.0])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            (m1, w1), (m2, w2) = blocks[-2], blocks[-1]
            blocks[-2:] = [[(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2]]
    out: list[float] = []
    for m, w in blocks:
        out.extend([m] * int(w))
    return out


def _percentile(y: np.ndarray | None, q: float) -> float:
    if y is None or not len(y):
        return math.nan
    return float(np.percentile(y, q))


def _median(y: np.ndarray | None) -> float:
    if y is None or not len(y):
        return math.nan
    return float(np.median(y))


def _positive(x: np.ndarray) -> np.ndarray:
    """Thresholds are fractions of the untreated level: finite and > 0 (1.0 otherwise)."""
    return np.where(np.isfinite(x) & (x > 0), x, 1.0)
