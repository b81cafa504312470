"""The `qd` command: pretrain, evolve, reevaluate, render, report, run."""

from __future__ import annotations

import sys

import typer

from qd_cli.common import CliError, fail
from qd_cli.evolve_cmd import evolve, export_elite
from qd_cli.pretrain_cmd import pretrain
from qd_cli.reevaluate_cmd import reevaluate
from qd_cli.render_cmd import render, report
from qd_cli.run_cmd import run

app = typer.Typer(
    help="Find many different and strong SMAX team policies (QMIX + MAP-Elites).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Pipeline: qd pretrain -> qd evolve -> qd reevaluate -> qd render -> qd report,
    or all of it: qd run --preset demo."""


app.command()(pretrain)
app.command()(evolve)
app.command("export-elite")(export_elite)
app.command()(reevaluate)
app.command()(render)
app.command()(report)
app.command()(run)


# Typer runs commands inside its own exception handling; CliError must become a clean
# message wherever it is raised, so commands are wrapped at registration.
def _clean_errors(fn):
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CliError as e:
            raise fail(str(e)) from None

    return wrapper


for command in app.registered_commands:
    command.callback = _clean_errors(command.callback)

if __name__ == "__main__":
    sys.exit(app())
