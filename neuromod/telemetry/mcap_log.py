"""MCAP telemetry: one JSON message per device step, per episode and per learner update.

A run's ``episodes.mcap`` has three channels, each with MCAP's ``json`` message encoding and
a JSON Schema (``jsonschema`` schema encoding) so any MCAP tool (Foxglove, ``mcap cat``) can
read it without neuromod:

    /step       one message per patient per control period (see STEP_SCHEMA)
    /episode    one summary per finished episode (see EPISODE_SCHEMA)
    /training   one message per learner update (see TRAINING_SCHEMA)
    /lfp        the sensed LFP of one patient's control period (see LFP_SCHEMA), where logged
    /programming  one message per patient and hold of the programming session, where the
                patients were programmed per patient (see PROGRAMMING_SCHEMA)

Non-finite floats (a dropped-out measurement is NaN) are written as JSON ``null``;
:func:`read_steps` turns them back into NaN.

Kill safety: the writer uses small zstd chunks and :meth:`McapLog.flush` finishes the chunk in
progress and flushes the file. :class:`~neuromod.telemetry.RunRecorder` calls it every
``flush_interval_s``, so a run killed with SIGKILL loses at most that much. A killed file has
no summary section or footer; :func:`read_mcap` reads it front to back (MCAP's non-seeking
reader, in write order) and stops at the first incomplete record.
"""

from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

STEP_TOPIC = "/step"
EPISODE_TOPIC = "/episode"
TRAINING_TOPIC = "/training"
LFP_TOPIC = "/lfp"
PROGRAMMING_TOPIC = "/programming"
FORMAT = "neuromod-telemetry/3"
"""Written to the file's ``neuromod`` metadata record; bump when a schema changes (2 added
``/lfp``, 3 ``/programming``; a reader of 3 reads 1 and 2, which have neither)."""

CHUNK_SIZE_BYTES = 64 * 1024
"""Chunks close at this size or at each flush, whichever comes first."""

_MCAP_MAGIC = b"\x89MCAP0\r\n"

_NUM = {"type": ["number", "null"]}
_NUM_MAP = {"type": "object", "additionalProperties": _NUM}

STEP_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "neuromod.Step",
    "description": "One control period of one patient under one controller.",
    "type": "object",
    "properties": {
        "controller": {"type": "string"},
        "patient": {"type": "integer", "description": "patient id in the cohort"},
        "episode": {"type": "integer"},
        "step": {"type": "integer", "description": "index of this message in its episode"},
        "t_s": {"type": "number", "description": "time since the episode began, s"},
        "measured": {**_NUM, "description": "measured biomarker z (null: dropout)"},
        "estimate": {**_NUM, "description": "the device's estimate of the biomarker"},
        "biomarker_true": {**_NUM, "description": "ground truth (scoring and plots only)"},
        "proposed_ma": {"type": "array", "items": _NUM, "description": "controller's u, mA"},
        "applied_ma": {
            "type": "array",
            "items": _NUM,
            "description": "what the patient received (the shield's u*), mA",
        },
        "costs": {**_NUM_MAP, "description": "this period's cost per channel"},
        "intervened": {"type": "boolean", "description": "the shield changed the command"},
        "distance_ma": {**_NUM, "description": "|u* - u|, mA"},
        "fallback": {"type": ["string", "null"], "description": "fallback reason, if any"},
        "reasons": {
            "type": "array",
            "items": {"type": "string"},
            "description": "every reason the command departed from the proposal or a ramp "
            "(safety.wrappers.INPUT_REASONS); absent in logs written before it existed",
        },
        "detected": {
            "type": "boolean",
            "description": "the device's seizure detector reports a detection (runs with a "
            "[detector] only; absent otherwise)",
        },
        "lambdas": {
            "anyOf": [_NUM_MAP, {"type": "null"}],
            "description": "the accountant's multiplier per channel (learners only)",
        },
    },
    "required": [
        "controller",
        "patient",
        "episode",
        "step",
        "t_s",
        "measured",
        "estimate",
        "biomarker_true",
        "proposed_ma",
        "applied_ma",
        "costs",
        "intervened",
        "distance_ma",
        "fallback",
        "lambdas",
    ],
}

EPISODE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "neuromod.Episode",
    "description": "Summary of one finished episode (fields set by the runner).",
    "type": "object",
    "properties": {
        "controller": {"type": "string"},
        "patient": {"type": "integer"},
        "episode": {"type": "integer"},
        "summary": {"type": "object"},
    },
    "required": ["controller", "patient", "episode", "summary"],
}

TRAINING_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "neuromod.Training",
    "description": (
        "One learner update: a line of training/metrics.jsonl as the learner wrote it "
        "(neuromod.learn.TRAINING_FIELDS names the fields every learner writes)."
    ),
    "type": "object",
    "properties": {
        "update": {"type": "integer", "description": "1-based update (TD3-Lag: epoch)"},
        "env_steps": {"type": "integer", "description": "env steps so far, over all envs"},
        "lambda": {**_NUM_MAP, "description": "multiplier per constrained channel, after"},
        "lambda_before": {**_NUM_MAP, "description": "multiplier per channel, before"},
        "budget": {**_NUM_MAP, "description": "budget per constrained channel, raw units"},
        "constraint_cost": {
            "type": ["object", "null"],
            "additionalProperties": _NUM,
            "description": "J_c per channel the multipliers moved on, raw units (null: none)",
        },
        "cost_per_step": {**_NUM_MAP, "description": "mean per-step cost, every channel"},
        "episode_cost": {
            "type": ["object", "null"],
            "additionalProperties": _NUM,
            "description": "mean summed cost of the episodes that ended (null: none ended)",
        },
        "episode_return": {**_NUM, "description": "mean return of the episodes that ended"},
        "episode_length": {**_NUM, "description": "mean length of the episodes that ended"},
        "episodes": {"type": "integer", "description": "episodes that ended in the update"},
        "reward_per_step": _NUM,
        "steps_per_s": _NUM,
        "eval": {
            "type": ["object", "null"],
            "description": "noise-free evaluation episodes of this update (null: none)",
        },
    },
    "required": ["update", "env_steps", "lambda", "cost_per_step"],
    "additionalProperties": True,
}

LFP_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "neuromod.Lfp",
    "description": (
        "The sensed LFP (the device's front end: noise, artifacts, saturation, NaN in a "
        "dropout) of one patient over one control period, the input of the step logged "
        "with the same controller, patient, episode and step."
    ),
    "type": "object",
    "properties": {
        "controller": {"type": "string"},
        "patient": {"type": "integer"},
        "episode": {"type": "integer"},
        "step": {
            "type": "integer",
            "description": "the last /step logged for this controller, patient and episode "
            "(the runner: the step this period fed); absent where none was",
        },
        "t_s": {"type": "number", "description": "the first sample's time in the episode, s"},
        "rate_hz": {"type": "number", "exclusiveMinimum": 0, "description": "sample rate, Hz"},
        "unit": {
            "type": "string",
            "description": "the samples' unit: V, mV, uV, or a.u. (a model's own units)",
        },
        "samples": {
            "type": "array",
            "items": {"type": "array", "items": _NUM},
            "description": "one array per LFP channel, in time order (null: NaN, a dropout)",
        },
    },
    "required": ["controller", "patient", "episode", "t_s", "rate_hz", "unit", "samples"],
}

PROGRAMMING_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "neuromod.ProgrammingHold",
    "description": (
        "One hold of a held-out patient's programming session (neuromod.programming), in "
        "session order, and with the last hold the program it produced."
    ),
    "type": "object",
    "properties": {
        "patient": {"type": "integer"},
        "hold": {"type": "integer", "description": "index of the hold in the session"},
        "phase": {"type": "string", "description": "ascend, descend, at_upper or at_lower"},
        "channel": {"type": ["integer", "null"], "description": "the titrated channel"},
        "amplitude_ma": {
            "anyOf": [_NUM, {"type": "array", "items": _NUM}],
            "description": "the amplitude held, mA (per channel at the limits)",
        },
        "biomarker": {**_NUM, "description": "median device biomarker over the hold"},
        "reported": {"type": "boolean", "description": "a side effect was reported"},
        "program": {
            "type": "object",
            "description": "the patient's program (with the session's last hold only)",
        },
    },
    "required": ["patient", "hold", "phase", "amplitude_ma", "biomarker", "reported"],
}

SCHEMAS = {
    STEP_TOPIC: STEP_SCHEMA,
    EPISODE_TOPIC: EPISODE_SCHEMA,
    TRAINING_TOPIC: TRAINING_SCHEMA,
    LFP_TOPIC: LFP_SCHEMA,
    PROGRAMMING_TOPIC: PROGRAMMING_SCHEMA,
}


def to_plain(value: Any) -> Any:
    """``value`` as plain JSON data: numpy scalars and arrays unpacked, non-finite floats None."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, np.ndarray):
        return [to_plain(v) for v in value.tolist()]
    if isinstance(value, dict):
        return {str(k): to_plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot log a {type(value).__name__} as JSON: {value!r}")


def lfp_samples(samples: Any, rate_hz: Any) -> tuple[np.ndarray, float]:
    """A stretch of LFP as ``(k, channels)`` floats and its rate, checked: ``samples`` (k,)
    or (k, channels), ``rate_hz`` a finite number > 0 (ValueError naming the argument)."""
    rate = float(rate_hz)
    if not (rate > 0 and np.isfinite(rate)):
        raise ValueError(f"rate_hz: {rate_hz!r} is not a finite number > 0")
    x = np.asarray(samples, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"samples: shape {x.shape} (allowed: (k,) or (k, channels), k >= 1)")
    return x, rate


class McapLog:
    """Writes the three telemetry channels to one MCAP file; not thread-safe on its own."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")  # closed in close()
        self._writer = Writer(
            self._file, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD
        )
        self._writer.start(profile="", library="neuromod")
        from neuromod import __version__

        self._writer.add_metadata("neuromod", {"format": FORMAT, "neuromod_version": __version__})
        if metadata:  # the run's own record (the runner: the patient model actually used)
            self._writer.add_metadata("run", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        for topic, schema in SCHEMAS.items():
            sid = self._writer.register_schema(
                name=schema["title"],
                encoding="jsonschema",
                data=json.dumps(schema, sort_keys=True).encode(),
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        self._sequence = dict.fromkeys(SCHEMAS, 0)
        self._last_ns = 0
        self.closed = False
        self.flush()  # header, schemas and channels reach the disk before any step

    def write(self, topic: str, message: dict[str, Any]) -> None:
        """Append ``message`` (already plain JSON data) to ``topic``."""
        # Log times are wall-clock ns, kept strictly increasing so write order == time order.
        now = max(time.time_ns(), self._last_ns + 1)
        self._last_ns = now
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=now,
            publish_time=now,
            sequence=self._sequence[topic],
            data=json.dumps(message, allow_nan=False, separators=(",", ":")).encode(),
        )
        self._sequence[topic] += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (survives SIGKILL)."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary section and footer; the file is then a complete MCAP."""
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.close()


class _StrictStream:
    """A read-only stream that raises EndOfFile on a short read, so a cut record is never parsed."""

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw

    def read(self, n: int = -1) -> bytes:
        data = self._raw.read(n)
        if n is not None and n > 0 and len(data) < n:
            raise EndOfFile()
        return data


def is_complete(path: str | Path) -> bool:
    """True if the MCAP file at ``path`` was closed (ends with the footer's magic)."""
    p = Path(path)
    size = p.stat().st_size
    if size < 2 * len(_MCAP_MAGIC):
        return False
    with open(p, "rb") as f:
        head = f.read(len(_MCAP_MAGIC))
        f.seek(size - len(_MCAP_MAGIC))
        return head == _MCAP_MAGIC and f.read() == _MCAP_MAGIC


def read_mcap_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The file's metadata records by name: ``neuromod`` (format and version) and ``run``
    (the runner's: scenario, env id and the patient model actually used). A killed file
    gives what was read before its cut."""
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as raw:
        try:
            for m in NonSeekingReader(_StrictStream(raw)).iter_metadata():
                out[m.name] = dict(m.metadata)
        except (EndOfFile, InvalidMagic, struct.error):
            pass
    return out


def read_mcap(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, dict]]:
    """Yield ``(topic, message)`` in write order from a finished or a killed MCAP file.

    A killed file ends in a cut record; reading stops cleanly before it.
    """
    wanted = None if topics is None else set(topics)
    with open(path, "rb") as raw:
        reader = NonSeekingReader(_StrictStream(raw))
        it = reader.iter_messages(topics=wanted, log_time_order=False)
        while True:
            try:
                _schema, channel, message = next(it)
            except StopIteration:
                return
            except (EndOfFile, InvalidMagic, struct.error):
                return  # the truncated tail of a killed run
            yield channel.topic, json.loads(message.data)


_NUMERIC_FIELDS = ("measured", "estimate", "biomarker_true", "distance_ma")


def _nan(v: Any) -> Any:
    return float("nan") if v is None else v


def read_steps(path: str | Path, controller: str | None = None) -> list[dict]:
    """The ``/step`` messages (of one ``controller``, or all), with null floats back as NaN."""
    out = []
    for _topic, m in read_mcap(path, topics=[STEP_TOPIC]):
        if controller is not None and m.get("controller") != controller:
            continue
        for k in _NUMERIC_FIELDS:
            m[k] = _nan(m.get(k))
        for k in ("proposed_ma", "applied_ma"):
            m[k] = [_nan(v) for v in m.get(k) or []]
        m["costs"] = {c: _nan(v) for c, v in (m.get("costs") or {}).items()}
        if m.get("lambdas") is not None:
            m["lambdas"] = {c: _nan(v) for c, v in m["lambdas"].items()}
        out.append(m)
    return out
