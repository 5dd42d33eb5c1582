"""The commands that run a scenario: run, train, evaluate and sweep (with their progress
bars and summary tables)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from neuromod.cli.common import (
    _check_checkpoint,
    _field,
    _load,
    _remove_created,
    _writable_dir,
)
from neuromod.cli.options import (
    OutOpt,
    QuietOpt,
    ScenarioArg,
    SeedOpt,
    _checkpoint_option,
    _fail_lines,
    _out_option,
    console,
    fail,
)


class RichProgress:
    """The runner's progress as rich bars: done/total, rate, elapsed and ETA."""

    def __init__(self) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.text import Text

        class Rate(ProgressColumn):
            def render(self, task) -> Text:
                speed = task.finished_speed or task.speed
                unit = task.fields.get("unit", "")
                return Text("" if speed is None else f"{speed:,.0f} {unit}/s", style="cyan")

        self.bars = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            Rate(),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )
        self.tasks: dict[str, Any] = {}

    def __enter__(self) -> RichProgress:
        self.bars.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.bars.stop()

    def start(self, key: str, description: str, total: float, unit: str) -> None:
        self.tasks[key] = self.bars.add_task(description, total=total, unit=unit)

    def advance(self, key: str, amount: float = 1.0, **fields: Any) -> None:
        self.bars.advance(self.tasks[key], amount)

    def update(self, key: str, completed: float, **fields: Any) -> None:
        self.bars.update(self.tasks[key], completed=completed)

    def finish(self, key: str) -> None:
        task = self.tasks.get(key)
        if task is not None:
            t = self.bars.tasks[task]
            self.bars.update(task, completed=t.total)

    def note(self, message: str) -> None:
        self.bars.console.print(f"[dim]{message}[/dim]")


def _progress(quiet: bool):
    from neuromod.runner import QuietProgress

    return QuietProgress() if quiet else RichProgress()


def _open_run_dir(s, out: Path | None, quiet: bool):
    """The run directory (``--out`` or the default), whether this invocation created it
    (checked writable), and the progress display; says where it is unless quiet."""
    from neuromod.runner import default_run_dir

    run_dir = out if out is not None else default_run_dir(s)
    created = _writable_dir(run_dir, "--out" if out is not None else None)
    progress = _progress(quiet)
    if not quiet:
        console.print(f"run directory: {run_dir}")
    return run_dir, created, progress


def _execute(s, out: Path | None, quiet: bool, **kwargs: Any):
    """Run with progress; user errors exit 2 (leaving no run directory this invocation
    created), Ctrl-C exits 130 leaving a readable run dir."""
    from neuromod.controllers import LearnerMissingError
    from neuromod.runner import RunError, run

    run_dir, created, progress = _open_run_dir(s, out, quiet)
    try:
        if quiet:
            result = run(s, run_dir, progress=progress, **kwargs)
        else:
            with progress:
                result = run(s, run_dir, progress=progress, **kwargs)
    except (RunError, LearnerMissingError) as e:
        _remove_created(created, run_dir)
        fail(str(e))
    except KeyboardInterrupt:
        print(
            f'interrupted: partial results in {run_dir} (summary.json has "complete": false); '
            f"`neuromod report {run_dir}` reads them",
            file=sys.stderr,
        )
        raise typer.Exit(130) from None
    return result


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per controller: cohort means with the half-width of their 95 % interval,
    headings and cells broken over lines so the table stays whole at 80 columns."""
    walker = summary.get("reference") is None
    t = Table(
        title=f"{summary['scenario']}: {summary['n_patients']} held-out "
        f"{'envs' if walker else 'patients'}, mean ± 95 % CI half-width"
    )
    cols = (
        ["controller", "return", "velocity\ncost/ep"]
        if walker
        else ["controller", "biomarker\n% off", "TEED\n% cDBS", "side\neffects\n%"]
    )
    shield_col = "shield\ncount" if walker else "shield\n%"
    for c in [*cols, shield_col, "limit\nviol.", "budgets\n(95 %\nbound)"]:
        t.add_column(c, no_wrap=not c.startswith("budgets"))

    def f(m: Any, scale: float = 1.0) -> str:
        if not isinstance(m, dict) or m.get("mean") is None:
            return "-"
        lo, hi = m["ci95"]
        mean = m["mean"] * scale
        if lo is None:
            return f"{mean:.1f}"
        return f"{mean:.1f}\n±{(hi - lo) / 2 * scale:.1f}"

    for name, m in summary["controllers"].items():
        verdicts = m.get("budget_verdicts") or {
            k: "pass" if ok else "fail" for k, ok in m.get("budgets_met", {}).items()
        }
        over = [_short(k) for k, v in verdicts.items() if v == "fail"]
        unsure = [_short(k) for k, v in verdicts.items() if v == "uncertain"]
        budgets = (
            "\n".join(
                [
                    *(["over: " + ", ".join(over)] if over else []),
                    *(["unsure: " + ", ".join(unsure)] if unsure else []),
                ]
            )
            or "pass"
        )
        if walker:
            cells = [f(m.get("episode_return")), f(m.get("velocity"))]
        else:
            side = m.get("side_effect")
            cells = [
                f(m.get("biomarker_pct_of_off")),
                f(m.get("teed_pct_of_cdbs")),
                f(side, 100.0) if side is not None else "-",
            ]
        t.add_row(
            name,
            *cells,
            str(m["shield_interventions"]["total"])
            if walker or "shield_interventions_pct" not in m
            else f(m["shield_interventions_pct"]),
            str(m["hard_limit_violations"]["total"]),
            budgets,
        )
    return t


_SHORT = {"over_suppression": "over-supp.", "side_effect": "side eff.", "stimulation": "stims/h"}


def _short(budget: str) -> str:
    """A budget's name as the 80-column table prints it."""
    return _SHORT.get(budget, budget)


def _print_summary(result) -> None:
    console.print(summary_table(result.summary))


def _finish(result, quiet: bool) -> None:
    if not quiet:
        _print_summary(result)
        if result.report is not None:
            console.print(f"report: {result.report[0]}")
        elif result.report_error:
            console.print(f"[yellow]report skipped: {result.report_error}[/yellow]")
    print(result.run_dir)


def run_cmd(
    scenario: ScenarioArg,
    out: OutOpt = None,
    seed: SeedOpt = None,
    live: Annotated[
        bool, typer.Option("--live", help="Stream to a Rerun viewer while running.")
    ] = False,
    quiet: QuietOpt = False,
) -> None:
    """Train, evaluate every controller on held-out patients, log and report.

    Trains where the scenario has a learner; writes scenario.toml, training/, episodes.mcap,
    episodes.rrd, summary.json and the report to the run directory, whose path is printed
    last."""
    s = _load(scenario, seed)
    if s.compare.checkpoint and "learned" in s.controllers():
        _check_checkpoint(Path(s.compare.checkpoint), s, _field(scenario, "compare.checkpoint"))
    _finish(_execute(s, out, quiet, live=live), quiet)


def train_cmd(
    scenario: ScenarioArg,
    out: OutOpt = None,
    seed: SeedOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train the scenario's learner only (checkpoints in RUN_DIR/training).

    Works for every scenario with a learner, the walker benchmarks included; prints the run
    directory last."""
    from neuromod.runner import RunError, train_only

    s = _load(scenario, seed)
    if not s.has_learner:
        fail("learner.algo: 'none' leaves nothing to train (allowed: ppo_lag, a2c_lag)")
    run_dir, created, progress = _open_run_dir(s, out, quiet)
    try:
        if quiet:
            t = train_only(s, run_dir, progress=progress)
        else:
            with progress:
                t = train_only(s, run_dir, progress=progress)
    except RunError as e:
        _remove_created(created, run_dir)
        fail(str(e))
    except KeyboardInterrupt:
        print(f"interrupted: the last checkpoint is in {run_dir}/training", file=sys.stderr)
        raise typer.Exit(130) from None
    if not quiet:
        lam = ", ".join(f"{k} {v:.3g}" for k, v in t.lambdas.items())
        console.print(
            f"{t.env_steps} env steps, {t.updates} updates in {t.wall_s:.0f} s; lambda: {lam}"
        )
        console.print(f"checkpoint: {t.checkpoint}")
    print(run_dir)


def evaluate_cmd(
    scenario: ScenarioArg,
    controller: Annotated[
        str,
        typer.Option(
            "--controller",
            "-c",
            help="off, cdbs, single_threshold, dual_threshold, pi, or learned (with --checkpoint).",
        ),
    ],
    checkpoint: Annotated[
        Path | None, _checkpoint_option("A learner checkpoint (for learned).")
    ] = None,
    out: OutOpt = None,
    seed: SeedOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Evaluate one controller on the scenario's held-out patients (no training)."""
    from neuromod.controllers import CONTROLLER_NAMES, LEARNED

    s = _load(scenario, seed)
    name = LEARNED if controller in (LEARNED, s.learner.algo, "ppo_lag", "a2c_lag") else controller
    if name not in CONTROLLER_NAMES:
        from neuromod.controllers import make_controller

        try:  # an outside controller (import path or entry point), built once up front
            lim = None if s.is_walker else s.stimulation_limits()
            if lim is not None:
                make_controller(
                    name, s.compare.params.get(name), limits=lim, dt_s=s.patients.dt_s or 0.02
                ).reset(1)
        except Exception as e:  # noqa: BLE001 - whatever the outside controller raises
            fail(f"--controller: {e}")
    if s.is_walker and name != LEARNED:
        fail(
            f"--controller: {controller!r} is not allowed (allowed: learned; baselines do not apply to walker tasks)"
        )
    if name == LEARNED:
        ckpt = checkpoint or (Path(s.compare.checkpoint) if s.compare.checkpoint else None)
        if ckpt is None:
            fail("--checkpoint: missing (required for the learned controller)")
        field = "--checkpoint" if checkpoint else _field(scenario, "compare.checkpoint")
        _check_checkpoint(ckpt, s, field)
        checkpoint = ckpt
    elif checkpoint is not None:
        fail(f"--checkpoint: only for the learned controller, not {controller!r}")
    result = _execute(s, out, quiet, controllers=[name], checkpoint=checkpoint, train=False)
    _finish(result, quiet)


def sweep_cmd(
    scenario: ScenarioArg,
    seeds: Annotated[
        str | None,
        typer.Option("--seeds", help="Seeds: 0-9, 0,2,5 or 0-4,10 (default: the scenario's seed)."),
    ] = None,
    settings: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="PATH=V1,V2,...: a dotted scenario path and the values (TOML) to sweep; repeatable.",
        ),
    ] = None,
    backend: Annotated[
        str, typer.Option("--backend", help="local (a process pool on this machine) or ray.")
    ] = "local",
    address: Annotated[
        str | None,
        typer.Option(
            "--address",
            help="The Ray cluster to join (with --backend ray), e.g. auto or HOST:6379.",
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            help="Runs at once (default: one per core; ray: the CPUs of the local instance).",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        _out_option("Sweep directory (default: sweeps/<name>; the same command resumes)."),
    ] = None,
    cohort_eval: Annotated[
        str | None,
        typer.Option(
            "--cohort-eval",
            help="Instead of full runs: evaluate these controllers (comma-separated) and off "
            "on --patients held-out patients.",
        ),
    ] = None,
    patients: Annotated[
        int | None,
        typer.Option(
            "--patients", help="--cohort-eval: the cohort's size (default: patients.held_out)."
        ),
    ] = None,
    chunk: Annotated[
        int | None,
        typer.Option(
            "--chunk", help="--cohort-eval: patients per task (default: one chunk per worker)."
        ),
    ] = None,
    checkpoint: Annotated[
        str | None,
        _checkpoint_option(
            "--cohort-eval learned: the policy; {seed} and {run} are filled in per run."
        ),
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Run a scenario across seeds and settings (a full run each), in parallel; resumable.

    The cross product of --seeds and every --set is one run each, in DIR/<seed and settings>;
    DIR/sweep.json and DIR/sweep.html aggregate them across seeds and per setting. Runs that
    finished before are skipped; a failed run is recorded (RUN/error.txt) and the rest go on.
    Prints the sweep directory last; exit status 1 if any run failed."""
    from neuromod.runner import RunError
    from neuromod.scenario import find_scenario
    from neuromod.sweep import CohortSpec, SweepError, default_sweep_dir, parse_seeds, sweep

    s = _load(scenario)
    if cohort_eval is None:
        for flag, v in (("--patients", patients), ("--chunk", chunk), ("--checkpoint", checkpoint)):
            if v is not None:
                fail(f"{flag}: only with --cohort-eval")
    cohort = None
    if cohort_eval is not None:
        cohort = CohortSpec(cohort_eval, patients or s.patients.held_out, chunk, checkpoint)
    sweep_dir = out if out is not None else default_sweep_dir(s, cohort)
    _writable_dir(sweep_dir, "--out" if out is not None else None)
    try:
        seed_list = parse_seeds(seeds) if seeds is not None else None
        kwargs: dict[str, Any] = dict(
            backend=backend,
            workers=workers,
            address=address,
            cohort=cohort,
            source=str(find_scenario(scenario)),
        )
        progress = _progress(quiet)
        if quiet:
            result = sweep(s, seed_list, settings or [], sweep_dir, progress=progress, **kwargs)
        else:
            with progress:
                result = sweep(s, seed_list, settings or [], sweep_dir, progress=progress, **kwargs)
    except SweepError as e:
        _fail_lines(e.lines)
    except RunError as e:
        fail(str(e))
    except KeyboardInterrupt:
        print(
            f"interrupted: finished runs are kept in {sweep_dir}; run the same command again "
            "to resume",
            file=sys.stderr,
        )
        raise typer.Exit(130) from None
    if not quiet:
        _print_sweep(result.data)
        if result.html is not None:
            console.print(f"sweep report: {result.html}")
    failed = result.failed
    if failed:
        print(
            f"{len(failed)} of {len(result.data['runs'])} runs failed (each RUN/error.txt has "
            f"the traceback): {', '.join(failed)}",
            file=sys.stderr,
        )
    print(result.sweep_dir)
    if failed:
        raise typer.Exit(1)


def _print_sweep(data: dict[str, Any]) -> None:
    """One row per settings combination and controller: the mean across seeds ± the
    half-width of its 95 % interval."""
    groups = data["aggregate"]["groups"]
    keys = [
        ("biomarker_pct_of_off", "biomarker % off"),
        ("teed_pct_of_cdbs", "TEED % cDBS"),
        ("episode_return", "return"),
        ("velocity", "velocity cost"),
    ]
    present = {k for g in groups for c in g["controllers"].values() for k in c["metrics"]}
    keys = [(k, label) for k, label in keys if k in present]
    t = Table(
        title=f"{data['scenario']}: {data['counts']['complete']} of {len(data['runs'])} runs; "
        "mean across seeds ± 95 % CI half-width"
    )
    for c in ["settings", "controller", "runs", *(label for _, label in keys), "budgets met"]:
        t.add_column(c, no_wrap=c == "controller")

    def f(m: Any) -> str:
        if not isinstance(m, dict) or m.get("mean") is None:
            return "-"
        lo, hi = m["ci95"]
        return f"{m['mean']:.1f}" if m.get("n", 0) < 2 else f"{m['mean']:.1f} ±{(hi - lo) / 2:.1f}"

    for g in groups:
        for i, (name, c) in enumerate(g["controllers"].items()):
            bp = c["budgets_pass"]
            t.add_row(
                (g["group"] or "-") if i == 0 else "",
                name,
                str(c["n_runs"]),
                *(f(c["metrics"].get(k)) for k, _ in keys),
                f"{bp['passed']}/{bp['runs']}",
            )
    console.print(t)
