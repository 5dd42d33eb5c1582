"""What the commands share: the options and arguments more than one command takes (each
defined once), and user errors as one line with exit status 2."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from typer.core import TyperGroup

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


# ---- options and arguments more than one command takes: each defined once -------------------
# An option whose help differs per command (what goes in --out, which checkpoint) is made by
# its one function, called with that command's help; the rest are the aliases below.
def _out_option(help: str) -> Any:
    """``--out``: where the command writes (run, train, evaluate, sweep, export, replay, fit)."""
    return typer.Option("--out", help=help)


def _checkpoint_option(help: str) -> Any:
    """``--checkpoint``: a learner checkpoint (evaluate, sweep, replay)."""
    return typer.Option("--checkpoint", help=help)


def _lfp_channel_option(help: str) -> Any:
    """``--lfp-channel``: the recording's LFP channel (replay, fit)."""
    return typer.Option("--lfp-channel", help=help)


OutOpt = Annotated[Path | None, _out_option("Run directory (default: runs/<name>-<timestamp>).")]
"""``--out`` of the commands that make a run directory from a scenario (run, train, evaluate)."""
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
RunDirArg = Annotated[Path, typer.Argument(help="A run directory (from `neuromod run`).")]


def _fail_lines(lines: list[str]) -> NoReturn:
    """Print one line per problem and exit with status 2."""
    for line in lines:
        print(f"error: {line}", file=sys.stderr)
    raise typer.Exit(USER_ERROR)
