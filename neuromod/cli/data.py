"""The commands on recordings: export a run's episodes, replay a recording, fit a virtual
patient to one."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from neuromod.cli.common import (
    _check_checkpoint,
    _check_magic,
    _field,
    _load,
    _remove_created,
    _run_dir,
    _writable_dir,
)
from neuromod.cli.options import (
    QuietOpt,
    RunDirArg,
    _checkpoint_option,
    _lfp_channel_option,
    _out_option,
    console,
    fail,
)


def export_cmd(
    run_dir: RunDirArg,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="bids: an iEEG-BIDS dataset (mne-bids, BrainVision), one recording per "
            "episode; nwb: one NWB file (pynwb). Needs the data extra.",
        ),
    ],
    out: Annotated[
        Path | None,
        _out_option("Output directory (default RUN_DIR/export/<format>)."),
    ] = None,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an earlier export there.")
    ] = False,
) -> None:
    """Export the run's logged evaluation episodes (episodes.mcap) as iEEG-BIDS or NWB: the
    sensed LFP (where logged, the default), the per-period biomarker (measured, estimated,
    true), the proposed and applied amplitudes and the shield's interventions
    (docs/data.md)."""
    from neuromod.data import (
        FORMATS,
        EpisodesError,
        ExportError,
        MissingExtraError,
        default_out,
        export_run,
    )

    if fmt not in FORMATS:
        fail(f"--format: {fmt!r} is not allowed (allowed: {', '.join(FORMATS)})")
    _run_dir(run_dir)
    mcap = run_dir / "episodes.mcap"
    if not mcap.exists():
        fail(
            f"{mcap}: no such file (allowed: a run directory with its telemetry; the run had "
            "outputs.mcap = false, or did not get that far)"
        )
    _check_magic(mcap, b"\x89MCAP", "an MCAP recording")
    target = out if out is not None else default_out(run_dir, fmt)
    _writable_dir(target, "--out" if out is not None else None)
    try:
        result = export_run(run_dir, fmt, target, overwrite=overwrite)
    except (MissingExtraError, EpisodesError, ExportError) as e:
        fail(str(e))
    n = len(result.episodes)
    what = f"{n} episode{'s' if n != 1 else ''}"
    if fmt == "bids":
        print(f"wrote {what} as iEEG-BIDS recordings (one per episode)")
    else:
        print(f"wrote {what} to one NWB file")
    print(result.out)


def export_controller_cmd(
    run_dir: RunDirArg,
    out: Annotated[
        Path | None,
        _out_option("Output directory (default RUN_DIR/export/controller)."),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        _checkpoint_option("The checkpoint to export (default: the run's learned controller)."),
    ] = None,
    verify_episodes: Annotated[
        int,
        typer.Option(
            "--verify-episodes",
            help="Evaluation episodes to replay through the exported runtime and compare "
            "with the training stack (0: no check).",
        ),
    ] = 1,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an earlier export there.")
    ] = False,
) -> None:
    """Export the run's learned controller as a torch-free device artifact (docs/device.md):
    the policy, each held-out patient's calibrated estimator and detector, the limits and the
    shield's settings, with a manifest; then replay evaluation episodes through it and check
    its commands equal the training stack's within 1e-9 mA and pass the hard-limit audit."""
    if not 0 <= verify_episodes <= 1000:
        fail(f"--verify-episodes: {verify_episodes} is not allowed (allowed: 0 to 1000)")
    _run_dir(run_dir)
    scen = run_dir / "scenario.toml"
    if not scen.is_file():
        fail(f"{scen}: no such file (allowed: a run directory that `neuromod run` wrote)")
    from neuromod.device.controller import ExportError
    from neuromod.device.export import check_target, export_controller, run_checkpoint

    s = _load(str(scen))
    if s.is_walker:
        fail(
            f"{scen}: a walker task (allowed: a neuromodulation run; the device runtime is for stimulators)"
        )
    try:
        ckpt = checkpoint if checkpoint is not None else run_checkpoint(run_dir, s)
    except ExportError as e:
        fail(str(e))
    _check_checkpoint(ckpt, s, "--checkpoint" if checkpoint is not None else str(run_dir))
    target = out if out is not None else run_dir / "export" / "controller"
    try:
        check_target(target, overwrite)
    except ExportError as e:
        fail(f"--out: {e}")
    created = _writable_dir(target, "--out" if out is not None else None)
    try:
        manifest = export_controller(
            run_dir, target, checkpoint=ckpt, verify_episodes=verify_episodes, overwrite=overwrite
        )
    except ExportError as e:
        _remove_new(created)
        fail(str(e))
    except BaseException:
        _remove_new(created)
        raise
    n = len(manifest["patient_ids"])
    print(f"wrote the controller for {n} patient{'s' if n != 1 else ''} to {target}")
    v = manifest.get("verification")
    if v is not None:
        verdict = "equal" if v["equal"] else "NOT EQUAL"
        print(
            f"checked on {v['episodes']} episode(s) x {v['patients']} patients x "
            f"{v['periods_per_episode']} periods: max |runtime - training stack| = "
            f"{v['max_abs_diff_ma']:.3g} mA ({verdict} within {v['tolerance_ma']:g} mA), "
            f"{v['hard_limit_violations']} hard-limit violations"
        )
        if not v["equal"] or v["hard_limit_violations"]:
            raise typer.Exit(1)


def _remove_new(created: Path | None) -> None:
    """After a failed export: remove the folders this invocation created (never one that
    existed before; an earlier export is replaced only once the new one is complete)."""
    if created is not None:
        import shutil

        shutil.rmtree(created, ignore_errors=True)


def _read_program(spec: str):
    """``--program``: one patient's record (a JSON file) or ``summary.json#ID``; one-line
    user errors."""
    import json

    from neuromod.programming import Program

    path, _, pid = spec.partition("#")
    try:
        data = json.loads(Path(path).read_text())
    except OSError as e:
        fail(f"--program: {path}: {e.strerror or e}")
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        fail(f"--program: {path}: not JSON ({e})")
    if pid:
        patients = (
            ((data.get("programming") or {}).get("patients")) if isinstance(data, dict) else None
        )
        if not patients:
            fail(
                f"--program: {path}: no programming.patients (allowed: a programmed run's summary.json)"
            )
        ids = [p.get("patient") for p in patients]
        try:
            data = patients[ids.index(int(pid))]
        except ValueError:
            fail(f"--program: patient {pid!r} is not in {path} (allowed: one of {ids})")
    try:
        return Program.from_record(data)
    except ValueError as e:
        fail(f"--program: {path}: {e}")


def replay_cmd(
    recording: Annotated[
        Path,
        typer.Argument(help="A recorded LFP: an .nwb file, or a BIDS root or a file inside one."),
    ],
    scenario: Annotated[
        str,
        typer.Option(
            "--scenario",
            "-s",
            help="The scenario whose limits, estimator, compare.controllers and baselines "
            "the recording is replayed through.",
        ),
    ],
    out: Annotated[
        Path | None,
        _out_option("Run directory (default: runs/<scenario>-replay-<timestamp>)."),
    ] = None,
    lfp_channel: Annotated[
        str | None,
        _lfp_channel_option("The LFP channel to replay (default: the first)."),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        _checkpoint_option("A learner checkpoint, to replay 'learned' too."),
    ] = None,
    program: Annotated[
        str | None,
        typer.Option(
            "--program",
            help="The recorded patient's program: a JSON file holding one patient's record "
            "(window_ma, cdbs_ma, thresholds; docs/programming.md), or RUN/summary.json#ID "
            "for patient ID of a programmed run.",
        ),
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Replay a recorded LFP through the device side, open loop: what every controller of
    the scenario would have commanded (docs/replay.md). The outcome under stimulation is NOT
    observed: the recording does not respond to the commands."""
    import datetime as _dt

    from neuromod.data import MissingExtraError
    from neuromod.replay import OUTCOME_NOT_OBSERVED, ReplayError, replay

    s = _load(scenario)
    if s.is_walker:
        fail(
            f"--scenario: {scenario!r} is a walker task ({s.patients.model}); a recording "
            "replays only through a neuromodulation scenario"
        )
    if checkpoint is not None:
        if "learned" not in s.controllers():
            fail(
                "--checkpoint: only with 'learned' in the scenario's compare.controllers "
                f"(it has: {', '.join(s.controllers())})"
            )
        _check_checkpoint(checkpoint, s, "--checkpoint")
    elif s.compare.checkpoint and "learned" in s.controllers():
        _check_checkpoint(Path(s.compare.checkpoint), s, _field(scenario, "compare.checkpoint"))
    prog = _read_program(program) if program is not None else None
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path("runs") / f"{s.name}-replay-{stamp}"
    else:
        run_dir = out
    created = _writable_dir(run_dir, "--out" if out is not None else None)
    if not quiet:
        console.print(f"run directory: {run_dir}")
    try:
        result = replay(
            recording, s, run_dir, lfp_channel=lfp_channel, checkpoint=checkpoint, program=prog
        )
    except (ReplayError, MissingExtraError) as e:
        _remove_created(created, run_dir)
        fail(str(e))
    summary = result.summary
    if not quiet:
        t = Table(title=f"replay of {summary['recording']['replayed_channel']} ({s.name})")
        for c in ["controller", "mean mA", "TEED % cDBS", "stim-on %", "stim-on periods"]:
            t.add_column(c, no_wrap=c == "controller")
        for c in ["shield interventions", "violations"]:
            t.add_column(c)
        for name, m in summary["controllers"].items():
            reasons = ", ".join(f"{k} {v}" for k, v in m["shield_reasons"].items())
            t.add_row(
                name,
                f"{m['mean_amplitude_ma']:.2f}",
                f"{m['teed_pct_of_cdbs']['mean']:.1f}",
                f"{m['stimulation_time_pct']['mean']:.1f}",
                str(m["stim_on_periods"]["count"]),
                f"{m['shield_interventions']['total']}" + (f" ({reasons})" if reasons else ""),
                str(m["hard_limit_violations"]["total"]),
            )
        console.print(t)
        for name, why in summary["skipped"].items():
            console.print(f"skipped {name}: {why}")
        if result.report is not None:
            console.print(f"report: {result.report[0]}")
        elif result.report_error:
            console.print(f"[yellow]report skipped: {result.report_error}[/yellow]")
    print(f"note: {OUTCOME_NOT_OBSERVED}")
    print(run_dir)


def fit_cmd(
    recording: Annotated[
        str, typer.Argument(help="An .nwb file or an iEEG-BIDS recording, with stimulation.")
    ],
    out: Annotated[Path, _out_option("The fit file to write (patients/NAME.toml).")],
    model: Annotated[str, typer.Option("--model", help="The patient model to fit.")] = "linear",
    lfp_channel: Annotated[
        str | None, _lfp_channel_option("LFP channel (default: the first).")
    ] = None,
    stim_channel: Annotated[
        str | None,
        typer.Option("--stim-channel", help="Stimulation amplitude channel (default: by name)."),
    ] = None,
    dt: Annotated[float, typer.Option("--dt", help="Control period, s.")] = 0.02,
    holdout: Annotated[
        float, typer.Option("--holdout", help="Final fraction held out to measure the fit.")
    ] = 0.25,
) -> None:
    """Fit a virtual patient (linear model) to a recording with stimulation (docs/fit.md)."""
    from neuromod.data import MissingExtraError
    from neuromod.fit import HORIZONS_S, fit_recording, write_fit

    if out.is_dir():
        fail(f"--out: {out}: is a directory (allowed: a .toml file to write)")
    try:
        result = fit_recording(
            recording,
            model=model,
            lfp_channel=lfp_channel,
            stim_channel=stim_channel,
            dt=dt,
            holdout=holdout,
        )
    except (ValueError, MissingExtraError) as e:
        fail(str(e))
    try:
        path = write_fit(result, out)
    except OSError as e:
        fail(f"--out: {out}: cannot be written ({e.strerror})")
    print(
        f"fitted {result.model} patient: "
        + ", ".join(f"{k} = {v:.4g}" for k, v in result.overrides.items())
    )
    q = result.quality
    for name in ["1step"] + [f"{t:g}s" for t in HORIZONS_S]:
        print(
            f"held-out RMSE {name:>5}: {q[f'rmse_{name}']:.4f} (persistence "
            f"{q[f'persistence_{name}']:.4f}, ratio {q[f'ratio_{name}']:.3f})"
        )
    for note in result.meta.get("notes", []):
        print(f"note: {note}")
    print(path)
