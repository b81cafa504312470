"""Shared CLI plumbing: clean errors, run-directory checks, number parsing."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

# soft_wrap: long paths in messages stay on one line, so they can be copied.
console = Console(stderr=True, soft_wrap=True)


class CliError(Exception):
    """An error the user can fix; printed without a traceback, exit code 2."""


def fail(message: str) -> "typer.Exit":
    from rich.markup import escape

    # Escaped: messages quote user input such as "[evolve]", which rich would eat as markup.
    console.print(f"[bold red]error:[/] {escape(message)}")
    return typer.Exit(code=2)


def on_command_line(ctx: typer.Context, name: str) -> bool:
    """Whether option `name` was given on the command line (not defaulted)."""
    # By name: Typer ships its own copy of click, whose ParameterSource is another enum.
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def flags_given(ctx: typer.Context, names) -> str:
    """The options of `names` given on the command line, as "--a, --b" ("" for none)."""
    return ", ".join("--" + n.replace("_", "-") for n in names if on_command_line(ctx, n))


def format_count(n: int) -> str:
    """10_000_000 -> '1e7', 1_500_000 -> '1.5e6': a count as the CLI's options take it."""
    return f"{n:g}".replace("e+0", "e").replace("e+", "e")


def parse_count(value: str, name: str, minimum: int = 1) -> int:
    """Accept '2e6', '2000000' or '2_000_000' for integer counts."""
    try:
        number = float(str(value).replace("_", ""))
    except ValueError:
        raise CliError(f"{name} must be a number like 2e6, got {value!r}") from None
    if not number.is_integer() or number < minimum:
        raise CliError(f"{name} must be a whole number >= {minimum}, got {value}")
    return int(number)


def prepare_out_dir(out: Path, overwrite: bool) -> Path:
    """Refuse to write into an existing non-empty directory unless asked to replace it."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise CliError(f"{out} already exists; pass --overwrite to replace it or pick another --out")
        if out.is_dir():
            shutil.rmtree(out)
        else:
            out.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"cannot create output directory {out}: {e.strerror}") from None
    if not os.access(out, os.W_OK):
        raise CliError(f"output directory {out} is not writable")
    return out


def discard_unstarted_run(out: Path, written: tuple[str, ...]) -> bool:
    """After Ctrl-C before a run's first checkpoint: remove the files it had written (only
    those), and the directory if that empties it, so that the same command simply runs
    again. Returns whether the directory is gone."""
    for name in written:
        (out / name).unlink(missing_ok=True)
    try:
        out.rmdir()  # fails, and keeps it, if anything else is inside
    except OSError:
        return False
    return True


# Options several commands share, with one help text.
RunDirOption = Annotated[Path, typer.Option(help="Run directory to write.")]
OverwriteOption = Annotated[bool, typer.Option(help="Replace an existing --out.")]


# Where `qd pretrain` and `qd evolve` run: options shared by both, free on --resume (the
# device count changes where the work runs, not what it computes).
DEVICE_OPTIONS = ("devices", "coordinator", "num_processes", "process_id")


def devices_option():
    return typer.Option(None, help="Local devices to split the batch over (default: all). "
                                   "The batch sizes must be multiples of it.")


def coordinator_option():
    return typer.Option(None, help="host:port of process 0 of a multi-host run "
                                   "(default: JAX_COORDINATOR_ADDRESS, or one process).")


def num_processes_option():
    return typer.Option(None, help="Processes of a multi-host run, one per host "
                                   "(default: JAX_NUM_PROCESSES).")


def process_id_option():
    return typer.Option(None, help="This process's index in a multi-host run; only process 0 "
                                   "writes (default: JAX_PROCESS_ID).")


def open_devices(devices, coordinator, num_processes, process_id):
    """Join a multi-host run if one is set up, then the mesh to run on; CliError if neither
    can be had."""
    from smax_runtime.devices import DeviceError, initialize_distributed, make_mesh

    try:
        initialize_distributed(coordinator, num_processes, process_id)
        return make_mesh(devices)
    except DeviceError as e:
        raise CliError(str(e)) from None


def describe_mesh(mesh) -> str:
    from smax_runtime.devices import describe

    return describe(mesh)


@contextmanager
def user_errors(*errors: type[Exception]):
    """Turn the errors a user can fix into CliError: each of `errors` by its own message, any
    other ValueError (a config's validation) as a bad option."""
    try:
        yield
    except CliError:
        raise
    except errors as e:
        raise CliError(str(e)) from None
    except ValueError as e:
        raise CliError(f"bad option: {e}") from None


def progress_bar(*fields: TextColumn) -> Progress:
    """A bar with the task's name, `fields`, elapsed and remaining time, on stderr."""
    return Progress(TextColumn("[progress.description]{task.description}"), BarColumn(),
                    *fields, TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                    transient=False)


def interrupted(advice: str) -> "typer.Exit":
    """After Ctrl-C: what was kept and how to go on, and exit code 130 (as a shell's)."""
    console.print(f"[yellow]interrupted[/]: {advice}")
    return typer.Exit(code=130)
