"""The `neuromod` command line (typer).

User errors (a bad file, bad limits) print one line naming the field and what is allowed,
and exit with status 2; no traceback.
"""

from __future__ import annotations

from typing import Annotated

import typer

from neuromod import __version__
from neuromod.cli.data import export_cmd, export_controller_cmd, fit_cmd, replay_cmd
from neuromod.cli.options import _OneLineUsageErrors
from neuromod.cli.run import evaluate_cmd, run_cmd, sweep_cmd, train_cmd
from neuromod.cli.tools import limits_cmd, report_cmd, scenarios_cmd, validate_cmd, view_cmd

__all__ = ["app", "main"]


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


# The commands, in the order `neuromod --help` lists them.
app.command("limits")(limits_cmd)
app.command("run")(run_cmd)
app.command("train")(train_cmd)
app.command("evaluate")(evaluate_cmd)
app.command("report")(report_cmd)
app.command("view")(view_cmd)
app.command("sweep")(sweep_cmd)
app.command("validate")(validate_cmd)
app.command("scenarios")(scenarios_cmd)
app.command("export")(export_cmd)
app.command("export-controller")(export_controller_cmd)
app.command("replay")(replay_cmd)
app.command("fit")(fit_cmd)
