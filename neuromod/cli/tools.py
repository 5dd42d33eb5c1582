"""The commands that check or look at things: limits, report, view, validate, scenarios."""

from __future__ import annotations

import os
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from neuromod.cli.common import (
    _check_magic,
    _check_run_files,
    _run_dir,
)
from neuromod.cli.options import (
    RunDirArg,
    _fail_lines,
    console,
    fail,
)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        fail(f"{path}: no such file")
    except IsADirectoryError:
        fail(f"{path}: is a directory (allowed: a TOML file)")
    except UnicodeDecodeError:
        fail(f"{path}: not a UTF-8 text file (allowed: a TOML file)")
    except tomllib.TOMLDecodeError as e:
        fail(f"{path}: not valid TOML ({e})")
    except OSError as e:
        fail(f"{path}: cannot be read ({e.strerror})")


def limits_cmd(
    file: Annotated[
        Path,
        typer.Argument(
            help="A scenario (its [limits] table, or the default limits where it has none), "
            "or a TOML file of StimulationLimits fields."
        ),
    ],
) -> None:
    """Check a stimulator's hard limits and show what they imply (charge, Shannon k, TEED)."""
    from neuromod.scenario import WALKER_MODELS, Scenario
    from safety import LimitsError, StimulationLimits

    data = _read_toml(file)
    scenario = any(k in Scenario.model_fields for k in data)
    patients = data.get("patients")
    model = patients.get("model") if isinstance(patients, dict) else None
    if scenario and model in WALKER_MODELS:
        fail(
            f"{file}: patients.model: {model!r} is a walker task, which has action limits (the "
            "env's action box and walker.action_rate_limit_per_s), not stimulation limits "
            "(allowed: a neuromodulation scenario or a file of [limits])"
        )
    # A scenario's limits are its [limits] table (the default stimulator where it has none);
    # any other file is read as the table itself.
    table, prefix = (data.get("limits", {}), "limits.") if scenario else (data, "")
    if not isinstance(table, dict):
        fail(f"{file}: limits: {table!r} is not allowed (allowed: a table)")
    known = [f for f in StimulationLimits.__dataclass_fields__ if not f.startswith("_")]
    for key in table:
        if key not in known:
            fail(f"{file}: {prefix}{key}: unknown key (allowed: {', '.join(known)})")
    try:
        lim = StimulationLimits(**table)
    except LimitsError as e:
        fail(f"{file}: {prefix}{e}")
    except (TypeError, ValueError) as e:
        fail(f"{file}: {prefix.rstrip('.') or 'limits'}: {e}")
    default = " (the default stimulator: no [limits] table)" if scenario and not table else ""
    t = Table(title=f"Stimulation limits from {file}{default}")
    for col in (
        "channel",
        "window mA",
        "charge bound mA",
        "Q uC/phase",
        "D uC/cm2",
        "Shannon k",
        "ramp mA/s",
    ):
        t.add_column(col)
    q, d, k = lim.charge_per_phase_uc(), lim.charge_density_uc_cm2(), lim.shannon_k()
    for i in range(lim.n_channels):
        t.add_row(
            str(i),
            f"{lim.lower_ma[i]:g}-{lim.upper_ma[i]:g}",
            f"{lim.charge_bound_ma[i]:.3g}",
            f"{q[i]:.4g}",
            f"{d[i]:.4g} / {lim.charge_density_limit_uc_cm2:g}",
            f"{k[i]:.3f} / {lim.shannon_k_limit:g}",
            f"+{lim.ramp_up[i]:g} / -{lim.ramp_down[i]:g}",
        )
    console.print(t)
    teed = float(lim.teed_uj_per_s(lim.upper_ma))
    console.print(
        f"total current cap {lim.total_ma:g} mA; TEED at the top of every window {teed:.4g} uJ/s"
    )


def report_cmd(
    run_dir: RunDirArg,
) -> None:
    """Build (or rebuild) RUN_DIR/report.html and report.md from what the run left."""
    from neuromod.runner import RunError, build_report

    _run_dir(run_dir)
    if not any((run_dir / f).exists() for f in ("summary.json", "episodes.mcap", "scenario.toml")):
        fail(f"{run_dir}: not a run directory (no summary.json, episodes.mcap or scenario.toml)")
    _check_run_files(run_dir)
    try:
        html, md = build_report(run_dir)
    except RunError as e:
        fail(str(e))
    print(html)
    print(md)


def view_cmd(
    run_dir: RunDirArg,
    web: Annotated[
        bool,
        typer.Option(
            "--web", help="Serve the recording to a browser (until Ctrl-C) instead of a window."
        ),
    ] = False,
    port: Annotated[
        int | None,
        typer.Option(
            "--port", min=1, max=65535, help="With --web: the web viewer's port (default 9090)."
        ),
    ] = None,
    grpc_port: Annotated[
        int | None,
        typer.Option(
            "--grpc-port",
            min=1,
            max=65535,
            help="With --web: the port the browser fetches the recording from (default 9876).",
        ),
    ] = None,
    bind: Annotated[
        str | None,
        typer.Option(
            "--bind",
            help="With --web: the address to listen on (default 127.0.0.1, this machine only; "
            "0.0.0.0 for every interface).",
        ),
    ] = None,
) -> None:
    """Open the run's Rerun recording (episodes.rrd) in a viewer window, or serve it to a
    browser with --web."""
    import shutil
    import subprocess

    for flag, value in (("--port", port), ("--grpc-port", grpc_port), ("--bind", bind)):
        if value is not None and not web:
            fail(f"{flag}: only with --web")
    rrd = _run_dir(run_dir) / "episodes.rrd"
    if not rrd.exists():
        fail(f"{rrd}: no such file (the run had outputs.rerun = false, or did not get that far)")
    _check_magic(rrd, b"RRF", "a Rerun recording")
    exe = Path(sys.executable).with_name("rerun")
    exe_s = str(exe) if exe.exists() else shutil.which("rerun")
    if exe_s is None:
        fail("the `rerun` viewer is not installed (pip install rerun-sdk)")
    if web:
        _serve_web(rrd, exe_s, bind, port, grpc_port)
        return
    display = sys.platform in ("darwin", "win32") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )
    if not display:
        fail(
            f"no display here (DISPLAY and WAYLAND_DISPLAY are unset): `neuromod view {run_dir} "
            f"--web` serves it to a browser, or open {rrd} with `rerun` on a machine with one"
        )
    subprocess.Popen([exe_s, str(rrd)])
    print(f"opened {rrd} in the Rerun viewer")


def _serve_web(
    rrd: Path, exe: str, bind: str | None, port: int | None, grpc_port: int | None
) -> None:
    """`view --web`: serve ``rrd`` until Ctrl-C (exit 130) or SIGTERM (exit 143)."""
    import ipaddress
    import signal
    import threading

    from neuromod.telemetry import rerun_view as rv

    bind = "127.0.0.1" if bind is None else bind.strip()
    try:
        bind = str(ipaddress.ip_address(bind))
    except ValueError:
        fail(
            f"--bind: {bind!r} is not allowed (allowed: an IP address of this machine, e.g. "
            "127.0.0.1 for this machine only, or 0.0.0.0 for every interface)"
        )
    port = rv.WEB_VIEWER_PORT if port is None else port
    grpc_port = rv.GRPC_PORT if grpc_port is None else grpc_port
    if port == grpc_port:
        fail(f"--grpc-port: {grpc_port} is not allowed (allowed: a port other than --port)")
    problems = []
    for flag, p in (("--port", port), ("--grpc-port", grpc_port)):
        why = rv.port_problem(bind, p)
        if why == "already in use":
            problems.append(
                f"{flag}: {p} is already in use on {bind} "
                f"(allowed: a free port, e.g. {flag} {rv.free_port(bind)})"
            )
        elif why is not None:
            problems.append(f"--bind: cannot listen on {bind} ({why})")
    if problems:
        _fail_lines(list(dict.fromkeys(problems)))
    viewer = rv.WebViewer(rrd, bind=bind, port=port, grpc_port=grpc_port, executable=exe)

    def _terminate(signum: int, frame: Any) -> None:
        raise _Stopped(signum)

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        try:
            viewer.start()
        except rv.WebViewerError as e:
            print(f"error: {e}", file=sys.stderr)
            raise typer.Exit(1) from None
        ip = ipaddress.ip_address(bind)
        where = (
            "this machine only"
            if ip.is_loopback
            else f"every interface ({bind})"
            if ip.is_unspecified
            else bind
        )
        print(f"serving {rrd} to a browser on {where} (Ctrl-C to stop); open:", flush=True)
        for url in viewer.urls:
            print(url, flush=True)
        if ip.is_loopback:
            at = f"[{bind}]" if ip.version == 6 else bind
            print(
                f"from another machine: ssh -L {port}:{at}:{port} "
                f"-L {grpc_port}:{at}:{grpc_port} THIS_HOST, then open the URL there",
                file=sys.stderr,
                flush=True,
            )
        status = viewer.wait()
        print(f"error: `rerun --serve-web` stopped by itself (status {status})", file=sys.stderr)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        code = 128 + signal.SIGINT
    except _Stopped as e:
        code = 128 + e.signum
    finally:
        if main_thread and previous is not None:
            signal.signal(signal.SIGTERM, previous)
        viewer.stop()
    print("stopped serving", file=sys.stderr, flush=True)
    raise typer.Exit(code)


class _Stopped(Exception):
    """SIGTERM while `view --web` serves."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def validate_cmd(
    scenarios: Annotated[list[str], typer.Argument(help="Scenario files or shipped names.")],
) -> None:
    """Check scenario files: every problem on its own line with the field path; exit 2 if any."""
    from neuromod.scenario import ScenarioError, find_scenario, load_scenario

    bad: list[str] = []
    for name in scenarios:
        try:
            s = load_scenario(find_scenario(name))
        except ScenarioError as e:
            bad += e.lines()
            continue
        print(f"ok: {find_scenario(name)} ({s.name}: {s.patients.model} -> {s.env_id})")
    if bad:
        _fail_lines(bad)


def scenarios_cmd() -> None:
    """List the shipped scenarios, one line each."""
    from neuromod.scenario import ScenarioError, load_scenario, shipped_scenarios

    for path in shipped_scenarios():
        try:
            s = load_scenario(path)
        except ScenarioError as e:
            print(f"{path.stem:20s} INVALID: {e.lines()[0]}")
            continue
        learner = s.learner.algo if s.has_learner else "no learner"
        line = f"{path.stem:20s} {s.patients.model:15s} {learner:10s} {s.description}"
        print(line.rstrip())
