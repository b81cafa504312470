"""The `qd` command: pretrain, seeds, evolve, grow, export-elite, reevaluate, styles, league,
render, report, run."""

from __future__ import annotations

import os
import sys

import typer

from qd_cli.common import CliError, console, fail
from qd_cli.evolve_cmd import evolve, export_elite
from qd_cli.grow_cmd import grow
from qd_cli.league_cmd import league
from qd_cli.pretrain_cmd import pretrain
from qd_cli.reevaluate_cmd import reevaluate, styles
from qd_cli.render_cmd import render, report
from qd_cli.run_cmd import run
from qd_cli.seeds_cmd import seeds

app = typer.Typer(
    help="Find many different and strong SMAX team policies (QMIX + MAP-Elites).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Pipeline: qd pretrain / qd seeds -> qd evolve (or both by itself: qd grow) ->
    qd reevaluate (qd styles) -> qd league -> qd render -> qd report, or all of it: qd run --preset demo."""


app.command()(pretrain)
app.command()(seeds)
app.command()(evolve)
app.command()(grow)
app.command("export-elite")(export_elite)
app.command()(reevaluate)
app.command()(styles)
app.command()(league)
app.command()(render)
app.command()(report)
app.command()(run)


# Typer runs commands inside its own exception handling; CliError must become a clean
# message wherever it is raised, and Ctrl-C exit code 130 (click would print "Aborted!" and
# exit 1), so commands are wrapped at registration.
def _clean_errors(fn):
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except CliError as e:
            raise fail(str(e)) from None
        except KeyboardInterrupt:  # commands with a checkpoint to point at say so themselves
            console.print("[yellow]interrupted[/]: every file written so far is complete "
                          "(each is written atomically); run the command again to finish")
            raise typer.Exit(code=130) from None

    return wrapper


for command in app.registered_commands:
    command.callback = _clean_errors(command.callback)


def main() -> None:
    """The `qd` console script: the app, plus a hard exit after Ctrl-C."""
    try:
        app()
    except SystemExit as e:
        if e.code == 130:
            # Ctrl-C during XLA compilation leaves compiler threads running; letting Python
            # finalize under them ends in a C++ abort ("pure virtual method called", exit 134)
            # after our message. Everything worth keeping is already on disk (atomic writes).
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        raise


if __name__ == "__main__":
    main()
