"""`neuromod view`: a browser viewer served for real (until Ctrl-C / SIGTERM), one line and
exit 2 for a taken port and for no display."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from typer.testing import CliRunner

from neuromod.cli import app
from neuromod.telemetry.rerun_view import RerunView

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
pytestmark = pytest.mark.skipif(os.name != "posix", reason="POSIX signals")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def run_dir(tmp_path):
    """A run directory with a small real recording."""
    view = RerunView(tmp_path / "episodes.rrd")
    for i in range(20):
        view.add_step(
            {
                "controller": "cdbs",
                "patient": 0,
                "episode": 0,
                "t_s": 0.02 * (i + 1),
                "biomarker_true": 1.0,
                "measured": 1.0,
                "estimate": 1.0,
                "proposed_ma": [2.0],
                "applied_ma": [1.5],
                "costs": {"energy": 0.1},
                "lambdas": None,
                "distance_ma": 0.5,
                "intervened": True,
                "fallback": None,
            }
        )
    view.close()
    return tmp_path


def _listeners(port: int) -> list[str] | None:
    """The addresses listening on TCP ``port`` (hex, as /proc/net/tcp has them), or None
    off Linux."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            return None if table.endswith("tcp") else found
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:  # LISTEN
                found.append(addr)
    return found


def _answers(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1):
            return True
    except OSError:
        return False


def _one_error_line(out, *names: str) -> str:
    assert out.exit_code == 2, (out.exit_code, out.stdout, out.stderr, out.exception)
    assert out.exception is None or isinstance(out.exception, SystemExit), out.exception
    assert "Traceback" not in out.stdout + out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for name in names:
        assert name in lines[0], (name, lines[0])
    return lines[0]


def _ctrl_c_reaches_it() -> None:
    """In the child, before exec: SIGINT back to its default, as in a foreground terminal.
    A test suite started as a background job (``cmd &`` without job control) has SIGINT
    ignored, and a child inherits that, so Ctrl-C would never reach the command under test."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize(
    ("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"]
)
def test_view_web_serves_the_recording_to_a_browser_until_stopped(run_dir, sig, status):
    port, grpc_port = _free_port(), _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "neuromod.cli", "view", str(run_dir), "--web"]
        + ["--port", str(port), "--grpc-port", str(grpc_port)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=_ctrl_c_reaches_it,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while not any(ln.startswith("http") for ln in lines):
            assert proc.poll() is None, (proc.returncode, lines, proc.stderr.read())
            assert time.monotonic() < deadline, lines
            time.sleep(0.05)
        urls = [ln.strip() for ln in lines if ln.startswith("http")]
        assert urls == [
            f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        ]
        # Loopback only, by default: nothing listens on these ports on any other address.
        for p in (port, grpc_port):
            assert _listeners(p) in (None, ["0100007F"]), (p, _listeners(p))
        with urllib.request.urlopen(urls[0], timeout=10) as r:
            assert r.status == 200
            assert b"<html" in r.read().lower()
        proc.send_signal(sig)
        t0 = time.monotonic()
        proc.wait(timeout=10)
        assert time.monotonic() - t0 < 5
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = proc.stderr.read()
    assert proc.returncode == status, err
    assert "Traceback" not in err and "stopped serving" in err
    # The viewer went with it: nothing answers on either port any more.
    assert not _answers(port) and not _answers(grpc_port)


def test_view_web_on_a_port_in_use_is_one_line(run_dir):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = runner.invoke(
            app,
            ["view", str(run_dir), "--web", "--port", str(port), "--grpc-port", str(_free_port())],
        )
        line = _one_error_line(out, "already in use")
        assert line.startswith(f"error: --port: {port} ")
        assert out.stdout == ""
        out = runner.invoke(
            app,
            ["view", str(run_dir), "--web", "--port", str(_free_port()), "--grpc-port", str(port)],
        )
        assert _one_error_line(out, "already in use").startswith(f"error: --grpc-port: {port} ")


def test_view_web_options_are_one_line_each(run_dir):
    _one_error_line(runner.invoke(app, ["view", str(run_dir), "--port", "9999"]), "--port", "--web")
    _one_error_line(
        runner.invoke(app, ["view", str(run_dir), "--web", "--bind", "localhost"]),
        "--bind",
        "'localhost'",
        "IP address",
    )
    _one_error_line(
        runner.invoke(app, ["view", str(run_dir), "--web", "--port", "70000"]), "--port"
    )
    _one_error_line(
        runner.invoke(
            app, ["view", str(run_dir), "--web", "--port", "9999", "--grpc-port", "9999"]
        ),
        "--grpc-port",
    )


def test_view_without_a_display_says_what_to_do_and_exits_2(run_dir, monkeypatch):
    started: list[list[str]] = []
    monkeypatch.setattr(subprocess, "Popen", lambda args, **kw: started.append(args))
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = runner.invoke(app, ["view", str(run_dir)])
    _one_error_line(out, "no display", "--web", f"{run_dir / 'episodes.rrd'} with `rerun`")
    assert not started

    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    out = runner.invoke(app, ["view", str(run_dir)])
    assert out.exit_code == 0, out.stderr
    assert started[-1][-1] == str(run_dir / "episodes.rrd")

    monkeypatch.delenv("WAYLAND_DISPLAY")
    monkeypatch.setenv("DISPLAY", ":0")
    assert runner.invoke(app, ["view", str(run_dir)]).exit_code == 0 and len(started) == 2

    monkeypatch.delenv("DISPLAY")
    for platform in ("darwin", "win32"):  # a display is assumed there
        monkeypatch.setattr(sys, "platform", platform)
        assert runner.invoke(app, ["view", str(run_dir)]).exit_code == 0
    assert len(started) == 4
