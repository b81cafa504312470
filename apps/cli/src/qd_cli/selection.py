"""The elites a command acts on: a run's repertoire and the cells chosen from it, with clean
errors for a missing run or a bad selection."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from qd_cli.common import CliError


def parse_cells(text: Optional[str]) -> Optional[list[int]]:
    if text is None:
        return None
    try:
        cells = [int(c) for c in text.replace(" ", "").split(",") if c]
    except ValueError:
        raise CliError(f"--cells must be comma-separated cell indices like 22,32, got {text!r}") \
            from None
    if not cells:
        raise CliError("--cells is empty; give cell indices like 22,32")
    return cells


def load_run_repertoire(run_dir: Path):
    """The repertoire of an evolve run directory, or a clean error."""
    from qd_core.repertoire import RepertoireError, load_repertoire

    if not Path(run_dir).is_dir():
        raise CliError(f"run directory {run_dir} does not exist; give the --out of a "
                       f"`qd evolve` run")
    try:
        return load_repertoire(run_dir)
    except RepertoireError as e:
        raise CliError(str(e)) from None


def choose_cells(rep, threshold: float, top: Optional[int], cells: Optional[str],
                 all_cells: bool = False) -> list[int]:
    from qd_core.repertoire import RepertoireError
    from playstyle_eval.reevaluate import select_elites

    if all_cells and (top is not None or cells is not None):
        raise CliError("--all-cells re-evaluates every filled cell; drop --top / --cells")
    try:
        return select_elites(rep, threshold=threshold, top=top, cells=parse_cells(cells),
                             all_cells=all_cells)
    except (RepertoireError, ValueError) as e:
        raise CliError(str(e)) from None
