"""Rerun telemetry: one recording per run, a blueprint per controller, kill-safe ``.rrd``.

Entity paths (``{c}`` the controller, ``{p}`` the patient id):

    /{c}/biomarker/patient_{p}    [true, measured, estimate]
    /{c}/stimulation/patient_{p}  [proposed, applied] per channel, mA
    /{c}/cost/patient_{p}         one series per cost channel
    /{c}/lambda/patient_{p}       one series per multiplier (learners only)
    /{c}/shield/patient_{p}       [distance_ma, intervened]
    /{c}/events/patient_{p}       text log: fallbacks and finished episodes
    /training/lambda, /training/cost, /training/return

Timelines: ``time`` (duration, s: a patient's episodes laid end to end), ``step`` (sequence:
that patient's step count across episodes) and ``update`` (learner updates).

Steps are buffered and sent as columns (``send_columns``: ~1 us a step against ~150 us for a
row-wise ``log`` of the same data) when :meth:`RerunView.flush` runs; the recorder calls it
every ``flush_interval_s``, and the recording stream then writes the file sink, so a killed
run keeps all but the last interval. Such a file has no RRD footer:
``rerun rrd verify --check-footers false`` accepts it and the viewer opens it.
"""

from __future__ import annotations

import os
import sys
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

APPLICATION_ID = "neuromod"
WEB_VIEWER_PORT = 9090
GRPC_PORT = 9876

_GREY = (150, 150, 150)
_BLUE = (120, 170, 230)
_ORANGE = (240, 140, 30)
_PINK = (240, 150, 150)
_RED = (200, 30, 30)


def has_display() -> bool:
    """True if a native viewer window can open here (macOS, Windows, or an X/Wayland display)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def blueprint(controllers: list[str]) -> rrb.Blueprint:
    """The layout: a tab per controller (biomarker, stimulation, costs, lambda, shield), training."""
    tabs = []
    for c in controllers:
        tabs.append(
            rrb.Vertical(
                rrb.TimeSeriesView(
                    origin=f"/{c}/biomarker", name=f"{c}: biomarker (true, measured, estimate)"
                ),
                rrb.TimeSeriesView(
                    origin=f"/{c}/stimulation", name=f"{c}: stimulation proposed / applied (mA)"
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(origin=f"/{c}/cost", name=f"{c}: costs"),
                    rrb.TimeSeriesView(origin=f"/{c}/lambda", name=f"{c}: lambda"),
                    rrb.TimeSeriesView(origin=f"/{c}/shield", name=f"{c}: shield"),
                ),
                rrb.TextLogView(origin=f"/{c}/events", name=f"{c}: events"),
                row_shares=[3, 3, 2, 1],
                name=c,
            )
        )
    tabs.append(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/training/lambda", name="lambda per channel"),
            rrb.TimeSeriesView(origin="/training/cost", name="mean cost per channel"),
            rrb.TimeSeriesView(origin="/training/return", name="return"),
            name="training",
        )
    )
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="time"), collapse_panels=False)


@dataclass
class _Stream:
    """Buffered steps of one (controller, patient)."""

    controller: str
    patient: int
    n_channels: int
    cost_names: list[str]
    lambda_names: list[str] = field(default_factory=list)
    step: int = 0
    offset_s: float = 0.0
    episode: int | None = None
    last_t: float = 0.0
    last_dt: float = 0.0
    rows: dict[str, list] = field(default_factory=dict)
    events: list[tuple[int, float, str, str]] = field(default_factory=list)

    def path(self, kind: str) -> str:
        return f"/{self.controller}/{kind}/patient_{self.patient}"


def _floats(values: Any, n: int) -> list[float]:
    out = [np.nan] * n
    for i, v in enumerate(list(values)[:n]):
        out[i] = np.nan if v is None else float(v)
    return out


class RerunView:
    """Streams run telemetry to an ``.rrd`` file and optionally to a live viewer."""

    def __init__(
        self,
        path: str | Path | None,
        *,
        live: bool = False,
        recording_id: str | None = None,
    ) -> None:
        self.path = None if path is None else Path(path)
        self.rec = rr.RecordingStream(
            APPLICATION_ID, recording_id=recording_id or str(uuid.uuid4())
        )
        self.viewer_url: str | None = None
        self._controllers: list[str] = []
        sinks: list[Any] = []
        if self.path is not None:
            sinks.append(rr.FileSink(str(self.path)))
        if live:
            if has_display():
                exe = Path(sys.executable).with_name("rerun")
                rr.spawn(
                    recording=self.rec,
                    connect=False,
                    executable_path=str(exe) if exe.exists() else None,
                )
                sinks.append(rr.GrpcSink())
            else:
                # Loopback only: reach it from elsewhere through an SSH tunnel (docs/telemetry.md).
                server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=GRPC_PORT)
                sinks.append(server)
        if not sinks:
            raise ValueError("RerunView needs a path, live=True, or both")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint([]))
        if live and not has_display():
            uri = server.uri
            rr.serve_web_viewer(web_port=WEB_VIEWER_PORT, open_browser=False, connect_to=uri)
            from urllib.parse import quote

            self.viewer_url = f"http://localhost:{WEB_VIEWER_PORT}/?url={quote(uri, safe='')}"
            print(f"Rerun web viewer: {self.viewer_url}", flush=True)
        self._streams: dict[tuple[str, int], _Stream] = {}
        self._training_seen: set[str] = set()

    # ---- steps ---------------------------------------------------------------------------
    def add_step(self, m: dict[str, Any]) -> None:
        """Buffer one ``/step`` message (plain data, as written to the MCAP)."""
        c, p = m["controller"], int(m["patient"])
        s = self._streams.get((c, p))
        if s is None:
            s = self._new_stream(m)
        if s.episode is not None and m["episode"] != s.episode:
            # Lay episodes end to end on the `time` timeline.
            s.offset_s += s.last_t + s.last_dt
            s.events.append((s.step, s.offset_s, f"episode {m['episode']} starts", "INFO"))
        elif s.episode is not None:
            s.last_dt = float(m["t_s"]) - s.last_t
        s.episode = m["episode"]
        s.last_t = float(m["t_s"])
        r = s.rows
        r["step"].append(s.step)
        r["time"].append(s.offset_s + s.last_t)
        r["biomarker"].append(
            _floats([m["biomarker_true"], m["measured"], m["estimate"]], 3),
        )
        r["stimulation"].append(
            _floats(m["proposed_ma"], s.n_channels) + _floats(m["applied_ma"], s.n_channels)
        )
        costs = m.get("costs") or {}
        r["cost"].append([np.nan if costs.get(k) is None else costs[k] for k in s.cost_names])
        lam = m.get("lambdas") or {}
        if s.lambda_names:
            r["lambda"].append([np.nan if lam.get(k) is None else lam[k] for k in s.lambda_names])
        r["shield"].append([_floats([m["distance_ma"]], 1)[0], float(bool(m["intervened"]))])
        if m.get("fallback"):
            s.events.append((s.step, r["time"][-1], f"fallback: {m['fallback']}", "WARN"))
        s.step += 1

    def add_episode(self, controller: str, patient: int, episode: int, summary: dict) -> None:
        """Note a finished episode in the controller's event log."""
        s = self._streams.get((controller, int(patient)))
        if s is None:
            return
        brief = ", ".join(
            f"{k}={v:.4g}" for k, v in summary.items() if isinstance(v, int | float) and v == v
        )
        s.events.append(
            (max(s.step - 1, 0), s.offset_s + s.last_t, f"episode {episode} done: {brief}", "INFO")
        )

    def _new_stream(self, m: dict[str, Any]) -> _Stream:
        c, p = m["controller"], int(m["patient"])
        n = max(len(m["proposed_ma"]), len(m["applied_ma"]), 1)
        s = _Stream(
            controller=c,
            patient=p,
            n_channels=n,
            cost_names=list((m.get("costs") or {}).keys()),
            lambda_names=list((m.get("lambdas") or {}).keys()),
        )
        s.rows = {k: [] for k in ("step", "time", "biomarker", "stimulation", "cost", "lambda")}
        s.rows["shield"] = []
        self._streams[(c, p)] = s
        ch = [""] if n == 1 else [f"[{i}]" for i in range(n)]
        log = self.rec.log
        log(
            s.path("biomarker"),
            rr.SeriesLines(names=["true", "measured", "estimate"], colors=[_GREY, _BLUE, _ORANGE]),
            static=True,
        )
        log(
            s.path("stimulation"),
            rr.SeriesLines(
                names=[f"proposed{x}" for x in ch] + [f"applied{x}" for x in ch],
                colors=[_PINK] * n + [_RED] * n,
            ),
            static=True,
        )
        if s.cost_names:
            log(s.path("cost"), rr.SeriesLines(names=s.cost_names), static=True)
        if s.lambda_names:
            log(s.path("lambda"), rr.SeriesLines(names=s.lambda_names), static=True)
        log(s.path("shield"), rr.SeriesLines(names=["distance_ma", "intervened"]), static=True)
        if c not in self._controllers:
            self._controllers.append(c)
            self.rec.send_blueprint(blueprint(self._controllers), make_active=True)
        return s

    # ---- training ------------------------------------------------------------------------
    def add_training(self, update: int, metrics: dict[str, Any]) -> None:
        """Log one learner update on the ``update`` timeline."""
        self.rec.set_time("update", sequence=int(update))
        priced = metrics.get("constraint_cost") or metrics.get("cost_per_step")
        for path, d in (("/training/lambda", metrics.get("lambda")), ("/training/cost", priced)):
            if not isinstance(d, dict) or not d:
                continue
            if path not in self._training_seen:
                self.rec.log(path, rr.SeriesLines(names=list(d.keys())), static=True)
                self._training_seen.add(path)
            self.rec.log(path, rr.Scalars([np.nan if v is None else float(v) for v in d.values()]))
        ret = metrics.get("episode_return")
        if isinstance(ret, int | float):
            self.rec.log("/training/return", rr.Scalars([float(ret)]))
        self.rec.reset_time()

    # ---- flushing ------------------------------------------------------------------------
    def flush(self) -> None:
        """Send buffered steps as columns and flush the recording to its sinks."""
        for s in self._streams.values():
            r = s.rows
            n = len(r["step"])
            if n:
                idx = [
                    rr.TimeColumn("step", sequence=np.asarray(r["step"], dtype=np.int64)),
                    rr.TimeColumn("time", duration=np.asarray(r["time"], dtype=float)),
                ]
                for kind in ("biomarker", "stimulation", "cost", "lambda", "shield"):
                    if not r[kind]:
                        continue
                    arr = np.asarray(r[kind], dtype=float)
                    k = arr.shape[1]
                    if k == 0:
                        continue
                    self.rec.send_columns(
                        s.path(kind),
                        indexes=idx,
                        columns=rr.Scalars.columns(scalars=arr.ravel()).partition([k] * n),
                    )
                for v in r.values():
                    v.clear()
            if s.events:
                self.rec.send_columns(
                    s.path("events"),
                    indexes=[
                        rr.TimeColumn("step", sequence=[e[0] for e in s.events]),
                        rr.TimeColumn("time", duration=[e[1] for e in s.events]),
                    ],
                    columns=rr.TextLog.columns(
                        text=[e[2] for e in s.events], level=[e[3] for e in s.events]
                    ),
                )
                s.events.clear()
        self.rec.flush(timeout_sec=5.0)

    def close(self) -> None:
        """Flush and close the sinks (the file gets its RRD footer)."""
        self.flush()
        self.rec.disconnect()
