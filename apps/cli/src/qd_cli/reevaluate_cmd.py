"""`qd reevaluate`: every chosen elite on 512 fresh envs, with win rates and playstyle tags;
`qd styles`: the strongest team of each named playstyle, from that table."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from qd_cli.common import CliError, console
from qd_cli.selection import choose_cells, load_run_repertoire
from playstyle_eval.config import DEFAULT_FITNESS_THRESHOLD, ReevaluationConfig

_D = ReevaluationConfig()


def reevaluate(
    run_dir: Path = typer.Argument(..., help="An evolve run directory."),
    threshold: float = typer.Option(
        DEFAULT_FITNESS_THRESHOLD, help="Re-evaluate every elite with fitness above this."),
    top: Optional[int] = typer.Option(None, help="Instead: the K best elites."),
    cells: Optional[str] = typer.Option(None, help="Instead: these cells, e.g. 22,32."),
    all_cells: bool = typer.Option(
        False, help="Instead: every filled cell (the whole repertoire)."),
    num_envs: int = typer.Option(_D.num_envs, help="Fresh envs per elite, one episode each."),
    seed: int = typer.Option(_D.seed, help="PRNG seed of the envs (the same for every elite)."),
    tags_config: Optional[Path] = typer.Option(
        None, help="TOML file with a [tags] table of playstyle thresholds."),
    elite_batch: int = typer.Option(_D.elite_batch,
                                    help="Elites vmapped together (memory vs speed)."),
    overwrite: bool = typer.Option(False, help="Replace an existing reevaluation.csv."),
) -> None:
    """Re-evaluate elites over fresh envs; writes RUN_DIR/reevaluation.csv and
    RUN_DIR/winrate_heatmap.png, and prints a table with win rates (95 % Wilson interval) and
    playstyle tags, then a one-line summary of the strong cells (win rate >= 80 %).

    Example: qd reevaluate runs/evo --all-cells --num-envs 512
    """
    from playstyle_eval.reevaluate import (
        REEVALUATION_FILE, reevaluate as run_reevaluation, write_reevaluation,
    )
    from playstyle_eval.summary import (
        WIN_RATE_HEATMAP_FILE, summarize_repertoire, win_rate_heatmap_png,
    )
    from playstyle_eval.tags import TagConfigError, load_tag_thresholds
    from smax_runtime.fileio import atomic_write_bytes

    try:
        cfg = ReevaluationConfig(num_envs=num_envs, seed=seed, elite_batch=elite_batch).validate()
        thresholds = load_tag_thresholds(tags_config)
    except (ValueError, TagConfigError) as e:
        raise CliError(str(e)) from None
    rep = load_run_repertoire(run_dir)
    out = Path(run_dir) / REEVALUATION_FILE
    if out.exists() and not overwrite:
        raise CliError(f"{out} already exists; pass --overwrite to replace it")
    chosen = choose_cells(rep, threshold, top, cells, all_cells)
    with console.status(f"re-evaluating {len(chosen)} elite(s) x {num_envs} envs "
                        f"(one compiled call)..."):
        start = time.perf_counter()
        table = run_reevaluation(rep, chosen, cfg, thresholds)
        seconds = time.perf_counter() - start
    write_reevaluation(table, out)
    heatmap = Path(run_dir) / WIN_RATE_HEATMAP_FILE
    atomic_write_bytes(heatmap, win_rate_heatmap_png(
        table, f"Re-evaluated win rate where each team plays ({num_envs} envs per elite)",
        rep.grid_shape))
    print_table(table)
    console.print(f"{len(chosen) * num_envs:,} episodes in {seconds:.1f} s; written to {out} "
                  f"and {heatmap}")
    console.print(summarize_repertoire(table, thresholds.min_episode_share,
                                       shape=rep.grid_shape).line())
    print_styles(table, thresholds.min_episode_share)


def print_table(table) -> None:
    from playstyle_eval.reevaluate import table_descriptors, win_rate_text
    from qd_core.descriptors import descriptor_label

    names = table_descriptors(table)
    view = Table(title="Re-evaluated elites", header_style="bold")
    for name in ("cell", "plays in", ", ".join(map(descriptor_label, names)) + " (stored)",
                 "stored fit.", "fitness", "win rate (95% CI)", "return", "allies alive"):
        view.add_column(name, justify="right", no_wrap=True)
    view.add_column("tags (share of episodes)", min_width=30)

    for r in table.to_dict("records"):
        view.add_row(
            str(r["cell"]), str(r["played_cell"]),
            ", ".join(f"{r[n]:.2f}" for n in names)
            + " (" + ", ".join(f"{r['stored_' + n]:.2f}" for n in names) + ")",
            f"{r['stored_fitness']:.3f}", f"{r['fitness']:.3f}", win_rate_text(r),
            f"{r['mean_return']:.3f}", f"{r['mean_allies_alive']:.2f}", r["tags"] or "-",
        )
    _result_console().print(view)


def _result_console():
    """stdout, not the stderr console: a table is the command's result; a pipe or log file
    gets a wide table instead of 80 columns."""
    from rich.console import Console

    out = Console()
    return out if out.is_terminal else Console(width=160)


def print_styles(table, min_episode_share: float) -> None:
    """The thesis' named playstyles and the strongest team that shows each (stdout)."""
    from playstyle_eval.styles import NAMED_STYLES, style_teams
    from playstyle_eval.tags import TAG_LABELS

    view = Table(title="Named playstyles: the strongest team that shows each",
                 header_style="bold")
    for name in ("playstyle", "cell", "plays in", "win rate (95% CI)", "fired in"):
        view.add_column(name, justify="left" if name == "playstyle" else "right",
                        no_wrap=True)
    view.add_column("tags", min_width=20)
    for style, team in zip(NAMED_STYLES, style_teams(table, min_episode_share)):
        if team is None:
            view.add_row(TAG_LABELS[style], "-", "-", "-", "never", "-")
            continue
        fired = f"{100 * team.share:.0f}%" + ("" if team.shown else " (not shown)")
        view.add_row(team.label, str(team.cell), str(team.played_cell), team.win_rate_text(),
                     fired, team.tags or "-")
    out = _result_console()
    out.print(view)
    out.print(f"A team shows a playstyle when its rule fired in at least "
              f"{100 * min_episode_share:.0f}% of its battles; \"not shown\": no team does, "
              f"and the row is the team in whose battles it fired most often.")


def styles(
    run_dir: Path = typer.Argument(..., help="A run directory with a re-evaluation."),
    tags_config: Optional[Path] = typer.Option(
        None, help="TOML file with a [tags] table; its min_episode_share decides 'shows'."),
) -> None:
    """For each playstyle the thesis names, the strongest re-evaluated team that shows it:
    its cell, the cell where it plays, its win rate (95 % interval) and how often the style's
    rule fired in its battles. Reads RUN_DIR/reevaluation.csv; plays nothing.

    Example: qd styles runs/demo/evolve
    """
    from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation
    from playstyle_eval.tags import TagConfigError, load_tag_thresholds
    from qd_core.repertoire import RepertoireError

    path = Path(run_dir) / REEVALUATION_FILE
    if not path.is_file():
        raise CliError(f"{path} does not exist: run `qd reevaluate {run_dir} --all-cells` "
                       f"first")
    try:
        thresholds = load_tag_thresholds(tags_config)
        table = read_reevaluation(path)
    except (TagConfigError, RepertoireError) as e:
        raise CliError(str(e)) from None
    print_styles(table, thresholds.min_episode_share)
