"""The `neuromod` command line (typer).

User errors (a bad file, bad limits) print one line naming the field and what is allowed,
and exit with status 2; no traceback.
"""

from __future__ import annotations

import os
import sys
import tomllib
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table
from typer.core import TyperGroup

from neuromod import __version__

console = Console()
USER_ERROR = 2


def fail(message: str) -> NoReturn:
    """Print one line for a user error and exit with status 2."""
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(USER_ERROR)


# click's exceptions as typer raises them (typer vendors its own click: not ``import click``).
_click_errors = sys.modules[typer.BadParameter.__module__]


def _usage_line(e: Any) -> str:
    """A click usage error (a bad option value, a missing argument) as one line."""
    where = f" (see `{e.ctx.command_path} --help`)" if e.ctx is not None else ""
    param = getattr(e, "param", None)
    if type(e) is _click_errors.BadParameter and param is not None and e.message:
        name = param.opts[0] if param.param_type_name == "option" else param.human_readable_name
        message = e.message.rstrip(".")
        return f"{name}: {message[:1].lower()}{message[1:]}{where}"
    return f"{e.format_message().rstrip('.')}{where}"


class _OneLineUsageErrors(TyperGroup):
    """Usage errors (``--seed abc``, an unknown option) as one ``error:`` line, exit 2, like
    every other user error, instead of click's usage box."""

    def make_context(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return super().make_context(*args, **kwargs)
        except getattr(_click_errors, "NoArgsIsHelpError", ()):
            raise
        except _click_errors.UsageError as e:
            fail(_usage_line(e))

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except getattr(_click_errors, "NoArgsIsHelpError", ()):
            raise
        except _click_errors.UsageError as e:
            fail(_usage_line(e))


app = typer.Typer(
    name="neuromod",
    help="Design and test safety-constrained closed-loop neuromodulation controllers in simulation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_OneLineUsageErrors,
)


def _version(value: bool) -> None:
    if value:
        print(f"neuromod {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """neuromod: closed-loop neuromodulation controllers, shielded and tested in simulation."""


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


@app.command("limits")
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


# ---- scenarios and runs ----------------------------------------------------------------------
def _fail_lines(lines: list[str]) -> NoReturn:
    """Print one line per problem and exit with status 2."""
    for line in lines:
        print(f"error: {line}", file=sys.stderr)
    raise typer.Exit(USER_ERROR)


def _load(scenario: str, seed: int | None = None):
    """The scenario (a path, or a shipped scenario's name), with ``--seed`` applied."""
    from neuromod.scenario import ScenarioError, find_scenario, load_scenario

    try:
        s = load_scenario(find_scenario(scenario))
    except ScenarioError as e:
        _fail_lines(e.lines())
    if seed is not None:
        if not 0 <= seed <= 2**31 - 1:
            fail(f"--seed: {seed} is not allowed (allowed: an integer from 0 to {2**31 - 1})")
        s = s.model_copy(update={"seed": seed})
    return s


def _field(scenario: str, path: str) -> str:
    """``FILE: FIELD`` for a field of the scenario named ``scenario``."""
    from neuromod.scenario import find_scenario

    return f"{find_scenario(scenario)}: {path}"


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


def _writable_dir(path: Path, flag: str | None = "--out") -> Path | None:
    """Fail (one line) unless a run can write to directory ``path``, before anything is
    written; the outermost folder this invocation will create (None: ``path`` exists)."""
    name = f"{flag}: {path}" if flag else f"{path}"
    hint = "" if flag else "; pass --out DIR"
    if path.exists():
        if not path.is_dir():
            fail(f"{name}: exists and is not a directory (allowed: a new or an existing directory)")
        if not os.access(path, os.W_OK | os.X_OK):
            fail(f"{name}: not writable (allowed: a directory you can write to{hint})")
        return None
    first, parent = path, path.parent
    while not parent.exists() and parent != parent.parent:
        first, parent = parent, parent.parent
    if not parent.is_dir():
        fail(f"{name}: cannot be created ({parent} is a file, not a directory)")
    if not os.access(parent, os.W_OK | os.X_OK):
        fail(f"{name}: cannot be created ({parent} is not writable{hint})")
    return first


def _remove_created(created: Path | None, run_dir: Path) -> None:
    """After a user error: remove the folders this invocation created, unless training left
    a checkpoint in them (never a folder that existed before)."""
    if created is not None and not any((run_dir / "training").glob("*.pt")):
        import shutil

        shutil.rmtree(created, ignore_errors=True)


CHECKPOINT_ALLOWED = (
    "allowed: a checkpoint written by `neuromod train`, e.g. RUN_DIR/training/checkpoint.pt"
)


def _check_checkpoint(path: Path, s, field: str) -> None:
    """Fail (one line naming ``field`` and the file) unless ``path`` is a checkpoint whose
    policy fits scenario ``s``'s task; before anything is written."""
    name = "checkpoint.pt"
    if not path.exists():
        fail(f"{field}: {path}: no such file")
    if path.is_dir():
        if (path / "training" / name).is_file():
            fail(
                f"{field}: {path}: a run directory, not a checkpoint (allowed: a checkpoint "
                f"file, here {path / 'training' / name})"
            )
        if not (path / name).is_file():
            fail(f"{field}: {path}: a directory without {name} ({CHECKPOINT_ALLOWED})")
    elif path.stat().st_size == 0:
        fail(f"{field}: {path}: an empty file, not a checkpoint ({CHECKPOINT_ALLOWED})")
    from neuromod.controllers import LearnerMissingError, load_learned

    try:
        ctrl = load_learned(path)  # rebuilds the policy: everything evaluation reads is there
        from neuromod.learn.checkpoint import load_checkpoint

        state = load_checkpoint(path)
    except LearnerMissingError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{field}: {path}: cannot be read ({e.strerror})")
    except KeyError as e:
        fail(f"{field}: {path}: not a checkpoint (no {e} in it) ({CHECKPOINT_ALLOWED})")
    except (ValueError, TypeError, RuntimeError, AttributeError) as e:
        # CheckpointError (a ValueError) names the file and why; the rest: a file torch
        # reads that holds something other than a policy.
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        text = text if text.startswith(str(path)) else f"{path}: not a checkpoint ({text})"
        fail(f"{field}: {text} ({CHECKPOINT_ALLOWED})")
    trained = [str(c) for c in state.get("cost_names") or []]
    channels = list(s.budget_map())
    if trained and not set(trained) <= set(channels):

        def task(costs: list[str]) -> str:
            kind = "a walker task" if "velocity" in costs else "a neuromodulation task"
            return f"{kind} (costs {', '.join(costs)})"

        fail(
            f"{field}: {path}: trained for {task(trained)}, but scenario {s.name!r} is "
            f"{task(channels)} (allowed: a checkpoint trained for this scenario's task)"
        )
    obs, act = int(state["actor_spec"]["obs_dim"]), int(ctrl.n_channels)
    want_obs, want_act = _task_dims(s)
    if (want_obs is not None and want_obs != obs) or (want_act is not None and want_act != act):

        def n(k: int | None, what: str) -> str:
            return f"{k} {what}" if k == 1 else f"{k} {what}s"

        has = n(want_act, "action") if want_obs is None else f"{want_obs} and {want_act}"
        fail(
            f"{field}: {path}: its policy takes {n(obs, 'observation')} and gives "
            f"{n(act, 'action')}, but scenario {s.name!r} ({s.env_id}) has {has} (allowed: a "
            "checkpoint trained for this scenario's task)"
        )


def _task_dims(s) -> tuple[int | None, int | None]:
    """(observations, actions) of the scenario's task, None where not known without
    building its patients: a neuromodulation task's observation follows its channels, so
    only those are compared; a walker whose env cannot be built here gives (None, None)
    (the run says why)."""
    if not s.is_walker:
        return None, s.stimulation_limits().n_channels
    import warnings

    import gymnasium as gym

    from neuromod.runner import make_env

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = make_env(s, "eval", num_envs=1)
    except (ImportError, OSError, gym.error.Error):
        return None, None
    try:
        return int(env.single_observation_space.shape[0]), int(env.single_action_space.shape[0])
    finally:
        env.close()


def _execute(s, out: Path | None, quiet: bool, **kwargs: Any):
    """Run with progress; user errors exit 2 (leaving no run directory this invocation
    created), Ctrl-C exits 130 leaving a readable run dir."""
    from neuromod.controllers import LearnerMissingError
    from neuromod.runner import RunError, default_run_dir, run

    run_dir = out if out is not None else default_run_dir(s)
    created = _writable_dir(run_dir, "--out" if out is not None else None)
    progress = _progress(quiet)
    if not quiet:
        console.print(f"run directory: {run_dir}")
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


def _print_summary(result) -> None:
    """One row per controller: cohort means with the half-width of their 95 % interval."""
    summary = result.summary
    walker = summary.get("reference") is None
    t = Table(
        title=f"{summary['scenario']}: {summary['n_patients']} held-out "
        f"{'envs' if walker else 'patients'}, mean ± 95 % CI half-width"
    )
    cols = (
        ["controller", "return", "velocity cost/ep"]
        if walker
        else ["controller", "biomarker % off", "TEED % cDBS", "in window %"]
    )
    shield_col = "shield (count)" if walker else "shield % periods"
    for c in [*cols, shield_col, "violations", "budgets (95 % bound)"]:
        t.add_column(c, no_wrap=c == "controller")

    def f(m: Any) -> str:
        if not isinstance(m, dict) or m.get("mean") is None:
            return "-"
        lo, hi = m["ci95"]
        return f"{m['mean']:.1f}" if lo is None else f"{m['mean']:.1f} ±{(hi - lo) / 2:.1f}"

    for name, m in summary["controllers"].items():
        verdicts = m.get("budget_verdicts") or {
            k: "pass" if ok else "fail" for k, ok in m.get("budgets_met", {}).items()
        }
        over = [k for k, v in verdicts.items() if v == "fail"]
        unsure = [k for k, v in verdicts.items() if v == "uncertain"]
        budgets = (
            ", ".join(
                [
                    *(["over: " + ", ".join(over)] if over else []),
                    *(["uncertain: " + ", ".join(unsure)] if unsure else []),
                ]
            )
            or "pass"
        )
        keys = (
            ["episode_return", "velocity"]
            if walker
            else ["biomarker_pct_of_off", "teed_pct_of_cdbs", "time_in_window_pct"]
        )
        t.add_row(
            name,
            *(f(m.get(k)) for k in keys),
            str(m["shield_interventions"]["total"])
            if walker or "shield_interventions_pct" not in m
            else f(m["shield_interventions_pct"]),
            str(m["hard_limit_violations"]["total"]),
            budgets,
        )
    console.print(t)


def _finish(result, quiet: bool) -> None:
    if not quiet:
        _print_summary(result)
        if result.report is not None:
            console.print(f"report: {result.report[0]}")
        elif result.report_error:
            console.print(f"[yellow]report skipped: {result.report_error}[/yellow]")
    print(result.run_dir)


OutOpt = Annotated[
    Path | None, typer.Option("--out", help="Run directory (default: runs/<name>-<timestamp>).")
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Override the scenario's seed.")]
QuietOpt = Annotated[
    bool, typer.Option("--quiet", "-q", help="No progress bars or tables (for scripts).")
]
ScenarioArg = Annotated[
    str,
    typer.Argument(
        help="A scenario file, or the name of a shipped one (see `neuromod scenarios`)."
    ),
]


@app.command("run")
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


@app.command("train")
def train_cmd(
    scenario: ScenarioArg,
    out: OutOpt = None,
    seed: SeedOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Train the scenario's learner only (checkpoints in RUN_DIR/training).

    Works for every scenario with a learner, the walker benchmarks included; prints the run
    directory last."""
    from neuromod.runner import RunError, default_run_dir, train_only

    s = _load(scenario, seed)
    if not s.has_learner:
        fail("learner.algo: 'none' leaves nothing to train (allowed: ppo_lag, a2c_lag)")
    run_dir = out if out is not None else default_run_dir(s)
    created = _writable_dir(run_dir, "--out" if out is not None else None)
    progress = _progress(quiet)
    if not quiet:
        console.print(f"run directory: {run_dir}")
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


@app.command("evaluate")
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
        Path | None, typer.Option("--checkpoint", help="A learner checkpoint (for learned).")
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


def _run_dir(path: Path) -> Path:
    if not path.exists():
        fail(f"{path}: no such run directory")
    if not path.is_dir():
        fail(f"{path}: not a directory (allowed: a run directory)")
    return path


def _check_run_files(run_dir: Path) -> None:
    """Fail (one line naming the file) where a file of the run is not what the run wrote:
    the runner writes summary.json atomically, so a damaged one was not left by a run. An
    episodes.mcap cut short (a killed run) is fine: the report reads it up to its end."""
    import json

    summary = run_dir / "summary.json"
    if summary.exists():
        try:
            data = json.loads(summary.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:  # UnicodeDecodeError and JSONDecodeError included
            why = getattr(e, "strerror", None) or str(e).splitlines()[0]
            fail(
                f"{summary}: not a run summary ({why}) (allowed: the summary.json a run "
                "writes; move it away to report from the rest)"
            )
        if not isinstance(data, dict):
            fail(
                f"{summary}: not a run summary (a JSON {type(data).__name__}, not an object) "
                "(allowed: the summary.json a run writes; move it away to report from the rest)"
            )
    scenario = run_dir / "scenario.toml"
    if scenario.exists():
        try:
            scenario.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            fail(f"{scenario}: not a UTF-8 text file (allowed: the scenario.toml a run writes)")
        except OSError as e:
            fail(f"{scenario}: cannot be read ({e.strerror})")
    _check_magic(run_dir / "episodes.mcap", b"\x89MCAP", "an MCAP recording")


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    """Fail unless ``path`` (where it exists and is not empty) starts like ``what``."""
    if not path.exists():
        return
    if path.is_dir():
        fail(f"{path}: is a directory (allowed: {what} a run writes)")
    try:
        with path.open("rb") as f:
            head = f.read(len(magic))
    except OSError as e:
        fail(f"{path}: cannot be read ({e.strerror})")
    if head and head != magic:
        fail(f"{path}: not {what} (it does not start like one; allowed: {what} a run writes)")


@app.command("report")
def report_cmd(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (from `neuromod run`).")],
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


@app.command("view")
def view_cmd(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (from `neuromod run`).")],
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


@app.command("sweep")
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
        typer.Option(
            "--out", help="Sweep directory (default: sweeps/<name>; the same command resumes)."
        ),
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
        typer.Option(
            "--checkpoint",
            help="--cohort-eval learned: the policy; {seed} and {run} are filled in per run.",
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


@app.command("validate")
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


@app.command("scenarios")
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


@app.command("export")
def export_cmd(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (from `neuromod run`).")],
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
        typer.Option("--out", help="Output directory (default RUN_DIR/export/<format>)."),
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


@app.command("replay")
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
        typer.Option("--out", help="Run directory (default: runs/<scenario>-replay-<timestamp>)."),
    ] = None,
    lfp_channel: Annotated[
        str | None,
        typer.Option("--lfp-channel", help="The LFP channel to replay (default: the first)."),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option("--checkpoint", help="A learner checkpoint, to replay 'learned' too."),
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
    if out is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path("runs") / f"{s.name}-replay-{stamp}"
    else:
        run_dir = out
    created = _writable_dir(run_dir, "--out" if out is not None else None)
    if not quiet:
        console.print(f"run directory: {run_dir}")
    try:
        result = replay(recording, s, run_dir, lfp_channel=lfp_channel, checkpoint=checkpoint)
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


@app.command("fit")
def fit_cmd(
    recording: Annotated[
        str, typer.Argument(help="An .nwb file or an iEEG-BIDS recording, with stimulation.")
    ],
    out: Annotated[Path, typer.Option("--out", help="The fit file to write (patients/NAME.toml).")],
    model: Annotated[str, typer.Option("--model", help="The patient model to fit.")] = "linear",
    lfp_channel: Annotated[
        str | None, typer.Option("--lfp-channel", help="LFP channel (default: the first).")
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


if __name__ == "__main__":  # pragma: no cover
    app()
