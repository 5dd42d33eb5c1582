"""Rerun telemetry: one recording per run, a blueprint per controller, kill-safe ``.rrd``.

Entity paths (``{c}`` the controller, ``{p}`` the patient id):

    /{c}/biomarker/patient_{p}    [true, measured, estimate]
    /{c}/stimulation/patient_{p}  [proposed, applied] per channel, mA
    /{c}/cost/patient_{p}         one series per cost channel
    /{c}/lambda/patient_{p}       one series per multiplier (learners only)
    /{c}/shield/distance/patient_{p}    distance_ma: |u* - u|, mA
    /{c}/shield/intervened/patient_{p}  intervened: 0/1, a step line on its own axis
    /{c}/detector/patient_{p}     detected: the seizure detector's flag, 0/1 (with a detector)
    /{c}/lfp/patient_{p}          sensed LFP, one row per sample (``add_lfp``)
    /{c}/events/patient_{p}       text log: fallbacks and finished episodes
    /training/lambda, /training/cost, /training/return

Timelines: ``time`` (duration, s: a patient's episodes laid end to end), ``step`` (sequence:
that patient's step count across episodes; not on LFP samples) and ``update`` (learner
updates).

Steps and LFP samples are buffered and sent as columns (``send_columns``: ~1 us a step against
~150 us for a row-wise ``log`` of the same data; ``benchmarks/rerun_log.py`` for the LFP) when
:meth:`RerunView.flush` runs; the recorder calls it every ``flush_interval_s``, and the
recording stream then writes the file sink, so a killed run keeps all but the last interval.
Such a file has no RRD footer: ``rerun rrd verify --check-footers false`` accepts it and the
viewer opens it.

:class:`WebViewer` serves a finished (or killed) ``.rrd`` to a browser (``neuromod view
RUN --web``) through ``rerun --serve-web``, bound to one address.
"""

from __future__ import annotations

import ipaddress
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from neuromod.telemetry.mcap_log import lfp_samples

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


def blueprint(
    controllers: list[str],
    lfp: set[str] | frozenset[str] = frozenset(),
    detector: set[str] | frozenset[str] = frozenset(),
) -> rrb.Blueprint:
    """The layout: a tab per controller (biomarker, LFP where logged, stimulation, the seizure
    detector's flag where there is one, costs and lambda, the shield's distance and its
    intervention flag on separate axes, events), and a training tab."""
    tabs = []
    for c in controllers:
        rows: list[Any] = [
            rrb.TimeSeriesView(
                origin=f"/{c}/biomarker", name=f"{c}: biomarker (true, measured, estimate)"
            )
        ]
        shares = [3]
        if c in lfp:
            rows.append(rrb.TimeSeriesView(origin=f"/{c}/lfp", name=f"{c}: sensed LFP"))
            shares.append(3)
        rows.append(
            rrb.TimeSeriesView(
                origin=f"/{c}/stimulation", name=f"{c}: stimulation proposed / applied (mA)"
            )
        )
        shares.append(3)
        if c in detector:
            rows.append(
                rrb.TimeSeriesView(
                    origin=f"/{c}/detector",
                    name=f"{c}: seizure detector (0/1)",
                    axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)),
                )
            )
            shares.append(1)
        rows += [
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=f"/{c}/cost", name=f"{c}: costs"),
                rrb.TimeSeriesView(origin=f"/{c}/lambda", name=f"{c}: lambda"),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(
                    origin=f"/{c}/shield/distance", name=f"{c}: shield |u* - u| (mA)"
                ),
                rrb.TimeSeriesView(
                    origin=f"/{c}/shield/intervened",
                    name=f"{c}: shield intervened (0/1)",
                    axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)),
                ),
            ),
            rrb.TextLogView(origin=f"/{c}/events", name=f"{c}: events"),
        ]
        shares += [2, 2, 1]
        tabs.append(rrb.Vertical(*rows, row_shares=shares, name=c))
    tabs.append(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/training/lambda", name="lambda per channel"),
            rrb.TimeSeriesView(origin="/training/cost", name="mean cost per channel"),
            rrb.TimeSeriesView(origin="/training/return", name="return"),
            name="training",
        )
    )
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="time"), collapse_panels=False)


# The per-step series, each an entity under /{controller}/.../patient_{p}.
_SERIES = (
    "biomarker",
    "stimulation",
    "cost",
    "lambda",
    "shield/distance",
    "shield/intervened",
    "detector",
)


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
    first_t: float = 0.0  # the episode's first t_s
    last_t: float = 0.0
    last_dt: float = 0.0
    rows: dict[str, list] = field(default_factory=dict)
    events: list[tuple[int, float, str, str]] = field(default_factory=list)
    has_detector: bool = False  # its steps carry the seizure detector's flag
    detecting: bool = False  # the flag at the last step

    def path(self, kind: str) -> str:
        return f"/{self.controller}/{kind}/patient_{self.patient}"


@dataclass
class _Lfp:
    """Buffered LFP samples of one (controller, patient)."""

    path: str
    n_channels: int
    episode: int | None = None
    offset_s: float = 0.0  # where this episode starts on the `time` timeline
    end_s: float = 0.0  # the end of the last samples logged, from the episode's start
    times: list[np.ndarray] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)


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
        self._lfp: dict[tuple[str, int], _Lfp] = {}
        self._lfp_controllers: set[str] = set()
        self._detector_controllers: set[str] = set()
        self._training_seen: set[str] = set()

    # ---- steps ---------------------------------------------------------------------------
    def add_step(self, m: dict[str, Any]) -> None:
        """Buffer one ``/step`` message (plain data, as written to the MCAP)."""
        c, p = m["controller"], int(m["patient"])
        s = self._streams.get((c, p))
        if s is None:
            s = self._new_stream(m)
        t = float(m["t_s"])
        if s.episode is not None and m["episode"] != s.episode:
            # Lay episodes end to end on the `time` timeline: the next starts where this one
            # ended (its span plus a period), whether t_s marks the start of each period
            # (0, dt, ...) or its end (dt, 2 dt, ..., as the runner logs it); so the steps
            # line up with the LFP, which starts each episode at 0.
            s.offset_s += max(s.last_t - s.first_t + s.last_dt, s.last_t)
            s.first_t = t
            s.events.append((s.step, s.offset_s, f"episode {m['episode']} starts", "INFO"))
        elif s.episode is not None:
            s.last_dt = t - s.last_t
        else:
            s.first_t = t
        s.episode = m["episode"]
        s.last_t = t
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
        r["shield/distance"].append(_floats([m["distance_ma"]], 1))
        r["shield/intervened"].append([float(bool(m["intervened"]))])
        if "detected" in m:
            if c not in self._detector_controllers:
                self._detector_controllers.add(c)
                self._send_blueprint()
            if not s.has_detector:
                s.has_detector = True
                self.rec.log(
                    s.path("detector"),
                    rr.SeriesLines(names=["detected"], interpolation_mode="StepAfter"),
                    static=True,
                )
            on = bool(m["detected"])
            r["detector"].append([float(on)])
            if on and not s.detecting:
                s.events.append((s.step, r["time"][-1], "seizure detected", "INFO"))
            s.detecting = on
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
        s.rows = {k: [] for k in ("step", "time", *_SERIES)}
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
        log(s.path("shield/distance"), rr.SeriesLines(names=["distance_ma"]), static=True)
        log(
            s.path("shield/intervened"),
            rr.SeriesLines(names=["intervened"], interpolation_mode="StepAfter"),
            static=True,
        )
        if c not in self._controllers:
            self._controllers.append(c)
            self._send_blueprint()
        return s

    def _send_blueprint(self) -> None:
        self.rec.send_blueprint(
            blueprint(self._controllers, self._lfp_controllers, self._detector_controllers),
            make_active=True,
        )

    # ---- LFP -----------------------------------------------------------------------------
    def add_lfp(
        self,
        controller: str,
        patient: int,
        episode: int,
        t_s: float,
        samples: Any,
        rate_hz: float,
        names: list[str] | None = None,
    ) -> None:
        """Buffer a stretch of sensed LFP: ``samples`` (k,) or (k, channels) taken at
        ``rate_hz`` from ``t_s`` (the first sample's time since the episode began, s). One
        control period or a whole episode at once; NaN (a dropout) is kept. Sent as columns at
        the next :meth:`flush`, on the ``time`` timeline, episodes laid end to end as for the
        steps."""
        x, rate = lfp_samples(samples, rate_hz)
        c, p = str(controller), int(patient)
        s = self._lfp.get((c, p))
        if s is None:
            n = x.shape[1]
            if names is None:
                names = ["lfp"] if n == 1 else [f"lfp[{i}]" for i in range(n)]
            if len(names) != n:
                raise ValueError(f"names: {len(names)} names for {n} LFP channels")
            s = _Lfp(path=f"/{c}/lfp/patient_{p}", n_channels=n)
            self._lfp[(c, p)] = s
            self.rec.log(s.path, rr.SeriesLines(names=list(names), widths=[1.0] * n), static=True)
            if c not in self._lfp_controllers:
                self._lfp_controllers.add(c)
                if c not in self._controllers:
                    self._controllers.append(c)
                self._send_blueprint()
        elif x.shape[1] != s.n_channels:
            raise ValueError(
                f"samples: {x.shape[1]} LFP channels, {s.n_channels} before for {s.path}"
            )
        if s.episode is not None and int(episode) != s.episode:
            s.offset_s += s.end_s
            s.end_s = 0.0
        s.episode = int(episode)
        k = x.shape[0]
        if k == 0:
            return
        t0 = float(t_s)
        s.times.append(s.offset_s + t0 + np.arange(k) / rate)
        s.values.append(x)
        s.end_s = max(s.end_s, t0 + k / rate)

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
                for kind in _SERIES:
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
        for s in self._lfp.values():
            if not s.times:
                continue
            t = np.concatenate(s.times)
            x = np.concatenate(s.values)
            s.times.clear()
            s.values.clear()
            cols = rr.Scalars.columns(scalars=x.ravel())
            if s.n_channels > 1:
                cols = cols.partition([s.n_channels] * len(t))
            self.rec.send_columns(s.path, indexes=[rr.TimeColumn("time", duration=t)], columns=cols)
        self.rec.flush(timeout_sec=5.0)

    def close(self) -> None:
        """Flush and close the sinks (the file gets its RRD footer)."""
        self.flush()
        self.rec.disconnect()


# ---- serving a recording to a browser ------------------------------------------------------
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class WebViewerError(RuntimeError):
    """The web viewer could not start, or stopped by itself."""


def _family(bind: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ipaddress.ip_address(bind).version == 6 else socket.AF_INET


def _loopback_of(bind: str) -> str:
    """Where to reach a server bound to ``bind`` from this machine."""
    ip = ipaddress.ip_address(bind)
    if ip.is_unspecified:
        return "::1" if ip.version == 6 else "127.0.0.1"
    return bind


def port_problem(bind: str, port: int) -> str | None:
    """Why nothing can listen on ``bind``:``port`` now (``"already in use"``, ...), or None.

    Binds with ``SO_REUSEADDR`` as the servers do, so only a listening socket (not a
    connection in TIME_WAIT) counts as in use."""
    with socket.socket(_family(bind), socket.SOCK_STREAM) as s:
        if os.name != "nt":  # on Windows SO_REUSEADDR lets two sockets share a port
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
        except OSError as e:
            if e.errno in (98, 48, 10048):  # EADDRINUSE on Linux, macOS, Windows
                return "already in use"
            return e.strerror or str(e)
    return None


def free_port(bind: str = "127.0.0.1") -> int:
    """A port nothing listens on at ``bind`` now."""
    with socket.socket(_family(bind), socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def viewer_urls(bind: str, port: int, grpc_port: int) -> list[str]:
    """The URLs that open the web viewer on the recording: the bound address (loopback and
    this host's name when bound to every interface)."""
    ip = ipaddress.ip_address(bind)
    hosts = [_loopback_of(bind)]
    if ip.is_unspecified:
        hosts.append(socket.gethostname())
    urls = []
    for h in hosts:
        host = f"[{h}]" if ":" in h else h
        data = quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")
        urls.append(f"http://{host}:{port}/?url={data}")
    return urls


class WebViewer:
    """``rerun --serve-web RRD`` in a child process: the web viewer's files on ``port`` and
    the recording on a gRPC server on ``grpc_port``, both bound to ``bind`` only.

    The child runs in its own session (a Ctrl-C in the terminal reaches only the parent,
    which stops it) and, on Linux, dies with its parent. Its log is kept (the last lines
    explain a failure); warnings and errors go to our stderr as they come."""

    def __init__(
        self,
        rrd: str | Path,
        *,
        bind: str = "127.0.0.1",
        port: int = WEB_VIEWER_PORT,
        grpc_port: int = GRPC_PORT,
        executable: str | None = None,
    ) -> None:
        self.rrd = Path(rrd)
        self.bind = str(ipaddress.ip_address(bind))
        self.port = int(port)
        self.grpc_port = int(grpc_port)
        self.executable = rerun_binary(executable)
        self.proc: subprocess.Popen[str] | None = None
        self.log: deque[str] = deque(maxlen=40)
        self._reader: threading.Thread | None = None

    @property
    def urls(self) -> list[str]:
        return viewer_urls(self.bind, self.port, self.grpc_port)

    def command(self) -> list[str]:
        size = self.rrd.stat().st_size if self.rrd.exists() else 0
        # The gRPC server keeps the recording in memory for every viewer that connects and
        # drops the oldest data past its limit (1 GiB by default): leave room for all of it.
        limit_mib = max(1024, -(-4 * size // 2**20))
        return [
            self.executable,
            "--serve-web",
            str(self.rrd),
            "--bind",
            self.bind,
            "--web-viewer-port",
            str(self.port),
            "--port",
            str(self.grpc_port),
            "--server-memory-limit",
            f"{limit_mib}MiB",
        ]

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the child and wait until both ports answer; raises :class:`WebViewerError`
        (with the child stopped) where it does not come up."""
        kwargs: dict[str, Any] = {}
        if os.name == "posix":
            kwargs["start_new_session"] = True
            if sys.platform.startswith("linux"):
                kwargs["preexec_fn"] = _death_signal()
        self.proc = subprocess.Popen(
            self.command(),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            encoding="utf-8",
            errors="replace",
            **kwargs,
        )
        self._reader = threading.Thread(target=self._read, name="rerun-web-log", daemon=True)
        self._reader.start()
        host = _loopback_of(self.bind)
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                self._reader.join(timeout=2.0)
                raise WebViewerError(
                    f"`rerun --serve-web` exited with status {self.proc.returncode}"
                    f"{self._last_words()}"
                )
            if all(_answers(host, p) for p in (self.port, self.grpc_port)):
                return
            if time.monotonic() > deadline:
                self.stop()
                raise WebViewerError(
                    f"`rerun --serve-web` did not listen on {self.bind} ports {self.port} and "
                    f"{self.grpc_port} within {timeout_s:.0f} s{self._last_words()}"
                )
            time.sleep(0.05)

    def wait(self, timeout_s: float | None = None) -> int | None:
        """The child's exit status once it exits (None if still running after
        ``timeout_s``)."""
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the child (its whole process group): SIGTERM, then SIGKILL after
        ``timeout_s``."""
        if self.proc is None:
            return
        self._signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._signal(signal.SIGKILL)
            self.proc.wait()

    def _signal(self, sig: int) -> None:
        assert self.proc is not None
        if self.proc.poll() is not None:
            return
        if os.name == "posix":  # the child leads its own process group (start_new_session)
            try:
                os.killpg(self.proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
        else:
            self.proc.kill() if sig == getattr(signal, "SIGKILL", None) else self.proc.terminate()

    def __enter__(self) -> WebViewer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = _ANSI.sub("", raw).rstrip()
            if not line:
                continue
            self.log.append(line)
            if " WARN " in line or " ERROR " in line:
                print(f"rerun: {line}", file=sys.stderr, flush=True)

    def _last_words(self) -> str:
        lines = [ln for ln in self.log if " WARN " in ln or " ERROR " in ln] or list(self.log)
        return f": {lines[-1]}" if lines else ""


def rerun_binary(executable: str | None = None) -> str:
    """The rerun viewer's binary itself. The ``rerun`` script pip installs is a Python
    wrapper that runs the binary as its own child: stopping the wrapper would leave the
    binary serving. So the binary ``rerun_cli`` ships (or ``RERUN_CLI_PATH``, as the wrapper
    reads it), else ``executable``, else ``rerun`` next to the interpreter or on PATH."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
    except ImportError:
        pass
    else:
        d = Path(rerun_cli.__file__).parent
        for b in (d / "Rerun.app" / "Contents" / "MacOS" / "Rerun", d / "rerun", d / "rerun.exe"):
            if b.is_file():
                return str(b)
    if executable:
        return executable
    exe = Path(sys.executable).with_name("rerun")
    return str(exe) if exe.exists() else "rerun"


def _answers(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _death_signal() -> Any:
    """Linux: a function for the child (after fork, before exec) that has the kernel send it
    SIGTERM when its parent dies; looked up here, in the parent, so the child imports
    nothing."""
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
