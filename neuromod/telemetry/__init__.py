"""Run telemetry: every step to MCAP (the record) and Rerun (the view), safe against SIGKILL.

    with RunRecorder(run_dir) as rec:
        rec.log_step("cdbs", patient=0, episode=0, t_s=0.02, measured=..., ...)
        rec.log_episode("cdbs", 0, 0, {"teed_pct_of_cdbs": 100.0})
        rec.log_training(3, metrics_line)   # a line of training/metrics.jsonl, as the learner wrote it

writes ``run_dir/episodes.mcap`` and ``run_dir/episodes.rrd``. A background thread flushes
both every ``flush_interval_s``, so a killed run loses at most that much of either file, even
while the caller is busy elsewhere (a long learner update). See ``docs/telemetry.md``.
"""

from __future__ import annotations

import atexit
import threading
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from neuromod.telemetry.mcap_log import (
    EPISODE_TOPIC,
    LFP_TOPIC,
    PROGRAMMING_TOPIC,
    STEP_TOPIC,
    TRAINING_TOPIC,
    McapLog,
    is_complete,
    lfp_samples,
    read_mcap,
    read_mcap_metadata,
    read_steps,
    to_plain,
)

MCAP_NAME = "episodes.mcap"
RRD_NAME = "episodes.rrd"

__all__ = [
    "EPISODE_TOPIC",
    "LFP_TOPIC",
    "MCAP_NAME",
    "PROGRAMMING_TOPIC",
    "RRD_NAME",
    "STEP_TOPIC",
    "TRAINING_TOPIC",
    "RunRecorder",
    "is_complete",
    "read_mcap",
    "read_mcap_metadata",
    "read_steps",
]


class RunRecorder:
    """Logs a run's steps, episodes and learner updates to MCAP and (optionally) Rerun."""

    def __init__(
        self,
        run_dir: str | Path,
        rerun: bool = True,
        live: bool = False,
        flush_interval_s: float = 0.5,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s: {flush_interval_s!r} is not > 0")
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.mcap_path = self.run_dir / MCAP_NAME
        self.rrd_path = self.run_dir / RRD_NAME if rerun else None
        self.flush_interval_s = float(flush_interval_s)
        self._lock = threading.Lock()
        self._mcap = McapLog(self.mcap_path, metadata=metadata)
        self._rerun = None
        if rerun or live:
            from neuromod.telemetry.rerun_view import RerunView

            self._rerun = RerunView(self.rrd_path, live=live)
        self._step_index: dict[tuple[str, int, int], int] = {}
        self._dirty = False
        self._closed = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, name="neuromod-telemetry-flush", daemon=True
        )
        self._flusher.start()
        # A script that forgets close() still leaves complete files behind.
        atexit.register(self.close)

    @property
    def viewer_url(self) -> str | None:
        """The web viewer's URL when ``live=True`` runs headless, else None."""
        return None if self._rerun is None else self._rerun.viewer_url

    def log_step(
        self,
        controller: str,
        patient: int,
        episode: int,
        t_s: float,
        measured: float,
        estimate: float,
        biomarker_true: float,
        proposed_ma: Any,
        applied_ma: Any,
        costs: dict[str, float],
        intervened: bool,
        distance_ma: float,
        fallback: str | None = None,
        lambdas: dict[str, float] | None = None,
        reasons: list[str] | None = None,
        detected: bool | None = None,
    ) -> None:
        """Record one control period of one patient (amplitudes in mA, one per channel).

        ``applied_ma`` is what the patient received; ``reasons`` names every reason the
        command departed from the proposal or from a ramp (:data:`safety.wrappers.INPUT_REASONS`);
        ``detected`` is the device's seizure-detector flag (runs with a detector only).
        """
        key = (str(controller), int(patient), int(episode))
        m = {
            "controller": key[0],
            "patient": key[1],
            "episode": key[2],
            "step": self._step_index.get(key, 0),
            "t_s": _num(t_s),
            "measured": _num(measured),
            "estimate": _num(estimate),
            "biomarker_true": _num(biomarker_true),
            "proposed_ma": [_num(v) for v in _as_list(proposed_ma)],
            "applied_ma": [_num(v) for v in _as_list(applied_ma)],
            "costs": {str(k): _num(v) for k, v in costs.items()},
            "intervened": bool(intervened),
            "distance_ma": _num(distance_ma),
            "fallback": None if fallback is None else str(fallback),
            "lambdas": None if lambdas is None else {str(k): _num(v) for k, v in lambdas.items()},
        }
        if reasons is not None:
            m["reasons"] = [str(r) for r in reasons]
        if detected is not None:
            m["detected"] = bool(detected)
        self._step_index[key] = m["step"] + 1
        with self._lock:
            self._check_open()
            self._mcap.write(STEP_TOPIC, m)
            if self._rerun is not None:
                self._rerun.add_step(m)
            self._dirty = True

    def log_lfp(
        self,
        controller: str,
        patient: int,
        episode: int,
        t_s: float,
        samples: Any,
        rate_hz: float,
        unit: str = "a.u.",
    ) -> None:
        """Record a stretch of the sensed LFP (what the device's front end recorded):
        ``samples`` (k,) or (k, channels) at ``rate_hz`` from ``t_s``, the first sample's time
        in the episode, in ``unit`` (``V``, ``mV``, ``uV``; ``a.u.`` for a model's own units).

        The runner calls it once per control period, after :meth:`log_step` of the same
        period; the MCAP message (``/lfp``) carries the index of the step last logged for the
        same controller, patient and episode, and ``t_s`` places its samples on the episode's
        clock (how an export lays the LFP beside the steps). Rerun gets it in columns."""
        x, rate = lfp_samples(samples, rate_hz)
        key = (str(controller), int(patient), int(episode))
        t0 = _num(t_s)
        if t0 is None:
            raise ValueError(f"t_s: {t_s!r} is not a finite number")
        m: dict[str, Any] = {
            "controller": key[0],
            "patient": key[1],
            "episode": key[2],
            "t_s": t0,
            "rate_hz": rate,
            "unit": str(unit),
            "samples": [[_num(v) for v in ch] for ch in x.T.tolist()],
        }
        if key in self._step_index:
            m["step"] = self._step_index[key] - 1
        with self._lock:
            self._check_open()
            self._mcap.write(LFP_TOPIC, m)
            if self._rerun is not None:
                self._rerun.add_lfp(controller, patient, episode, t_s, x, rate)
            self._dirty = True

    def log_episode(self, controller: str, patient: int, episode: int, summary: dict) -> None:
        """Record the summary of one finished episode."""
        m = {
            "controller": str(controller),
            "patient": int(patient),
            "episode": int(episode),
            "summary": to_plain(dict(summary)),
        }
        with self._lock:
            self._check_open()
            self._mcap.write(EPISODE_TOPIC, m)
            if self._rerun is not None:
                self._rerun.add_episode(m["controller"], m["patient"], m["episode"], m["summary"])
            self._dirty = True

    def log_programming(self, program: Any) -> None:
        """Record the held-out patients' programming sessions (a
        :class:`~neuromod.programming.Program`): every hold, and each patient's program with
        their last hold (``/programming``)."""
        with self._lock:
            self._check_open()
            for i in range(program.n):
                holds = program.holds[i] if program.holds else []
                record = to_plain(program.record(i))
                record.pop("titration", None)
                for j, h in enumerate(holds):
                    m = {"patient": int(program.patient_ids[i]), "hold": j, **to_plain(h)}
                    if j == len(holds) - 1:
                        m["program"] = record
                    self._mcap.write(PROGRAMMING_TOPIC, m)
            self._dirty = True

    def log_training(self, update: int, metrics: dict) -> None:
        """Record one learner update: a metrics line as the learner wrote it (``lambda`` and
        ``constraint_cost`` per channel, ``episode_return``, ...: ``TRAINING_SCHEMA``)."""
        m = {**to_plain(dict(metrics)), "update": int(update)}
        with self._lock:
            self._check_open()
            self._mcap.write(TRAINING_TOPIC, m)
            if self._rerun is not None:
                self._rerun.add_training(m["update"], m)
            self._dirty = True

    def flush(self) -> None:
        """Write everything logged so far to disk now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def close(self) -> None:
        """Flush, finish both files (MCAP summary and footer, RRD footer) and stop the flusher."""
        atexit.unregister(self.close)
        self._stop.set()
        if self._flusher.is_alive() and self._flusher is not threading.current_thread():
            self._flusher.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._rerun is not None:
                    self._rerun.close()
            finally:
                self._mcap.close()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ---- internals -----------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"RunRecorder for {self.run_dir} is closed")

    def _flush_locked(self) -> None:
        self._mcap.flush()
        if self._rerun is not None:
            self._rerun.flush()
        self._dirty = False

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            with self._lock:
                if self._dirty and not self._closed:
                    self._flush_locked()


def _num(value: Any) -> float | None:
    """A float for JSON: None, NaN and infinities become None."""
    if value is None:
        return None
    v = float(value)
    return v if v - v == 0.0 else None  # false for nan and +-inf


def _as_list(value: Any) -> list:
    """A scalar, a sequence or an array (any shape, e.g. (1, C)) of amplitudes as a flat list."""
    if isinstance(value, list | tuple) and not any(isinstance(v, list | tuple) for v in value):
        return list(value)
    return np.ravel(np.asarray(value, dtype=float)).tolist()
