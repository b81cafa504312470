"""`qd league`: the chosen elites play each other on both sides of SMAX."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Annotated, List, Optional

import typer

from qd_cli.common import CliError, console, user_errors
from qd_cli.selection import choose_cells, load_run_repertoire
from playstyle_eval.config import DEFAULT_FITNESS_THRESHOLD, LeagueConfig

_D = LeagueConfig()


class LeagueOptions:
    """The options of `qd league`: type and help; the defaults, which the
    config dataclasses hold, are in the signature."""

    run_dir = Annotated[Path, typer.Argument(
        help="An evolve run directory.")]
    threshold = Annotated[float, typer.Option(
        help="Every elite with fitness above this plays.")]
    top = Annotated[Optional[int], typer.Option(
        help="Instead: the K best elites.")]
    cells = Annotated[Optional[str], typer.Option(
        help="Instead: these cells, e.g. 22,32.")]
    policy = Annotated[List[str], typer.Option(
        help=("Also a policy checkpoint (or builtin:<scenario>) of the same scenario and "
              "network sizes; repeatable."))]
    include_heuristic = Annotated[bool, typer.Option(
        help="Also JaxMARL's heuristic team, on either side.")]
    num_envs = Annotated[int, typer.Option(
        help="Battles per ordered pair (same keys for every pair).")]
    seed = Annotated[int, typer.Option(
        help="PRNG seed of the battles.")]
    pair_batch = Annotated[int, typer.Option(
        help="Pairs vmapped together (memory vs speed).")]
    overwrite = Annotated[bool, typer.Option(
        help="Replace an existing league.csv.")]


def league(
    run_dir: LeagueOptions.run_dir,
    threshold: LeagueOptions.threshold = DEFAULT_FITNESS_THRESHOLD,
    top: LeagueOptions.top = None,
    cells: LeagueOptions.cells = None,
    policy: LeagueOptions.policy = [],
    include_heuristic: LeagueOptions.include_heuristic = False,
    num_envs: LeagueOptions.num_envs = _D.num_envs,
    seed: LeagueOptions.seed = _D.seed,
    pair_batch: LeagueOptions.pair_batch = _D.pair_batch,
    overwrite: LeagueOptions.overwrite = False,
) -> None:
    """Every ordered pair of the chosen teams plays --num-envs battles, A as team 0 against B
    as team 1; writes RUN_DIR/league.csv (wins, losses, draws, win rate with its 95 %
    interval), RUN_DIR/league.png (the matchup matrix) and RUN_DIR/ratings.csv (per team a
    Bradley-Terry rating with its 95 % interval and its weight in the Nash mixture), shown
    by `qd report`, and prints the Nash support and the rock-paper-scissors cycles.

    Example: qd league runs/demo/evolve --top 10 --include-heuristic
    """
    from playstyle_eval.league import (
        LEAGUE_FILE, LEAGUE_PNG, league_entrants, league_png, play_league, write_league,
    )
    from playstyle_eval.ratings import RATINGS_FILE
    from qmix_rl.checkpoint import CheckpointError
    from smax_runtime.fileio import atomic_write_bytes
    from smax_runtime.sides import SideError

    with user_errors():
        cfg = LeagueConfig(num_envs=num_envs, seed=seed, pair_batch=pair_batch).validate()
    rep = load_run_repertoire(run_dir)
    out = Path(run_dir) / LEAGUE_FILE
    for existing in (out, Path(run_dir) / RATINGS_FILE):
        if existing.exists() and not overwrite:
            raise CliError(f"{existing} already exists; pass --overwrite to replace it")
    chosen = choose_cells(rep, threshold, top, cells)
    if len(chosen) < 2:
        raise CliError(f"a league needs at least 2 elites; the selection has {len(chosen)} "
                       f"(cell {chosen[0]}): widen it with --top K, --cells or a lower "
                       f"--threshold")
    with user_errors(CheckpointError, SideError):
        participants, params = league_entrants(rep, chosen, policy, include_heuristic,
                                               _tags(Path(run_dir)))
    pairs = len(participants) ** 2
    with console.status(f"league: {len(participants)} teams, {pairs} ordered pairs x "
                        f"{num_envs} battles (one compiled call)..."):
        start = time.perf_counter()
        table = play_league(params, participants, rep.spec, rep.network, cfg)
        seconds = time.perf_counter() - start
    write_league(table, out)
    png = Path(run_dir) / LEAGUE_PNG
    labels = {p.name: p.tags for p in participants}
    atomic_write_bytes(png, league_png(
        table, labels, f"League on {rep.spec.scenario}: {num_envs} battles per pair"))
    console.print(f"{pairs * num_envs:,} battles in {seconds:.1f} s; written to {out} and {png}")
    _write_and_print_ratings(table, Path(run_dir) / RATINGS_FILE)


def _tags(run_dir: Path) -> dict[int, str]:
    """Each re-evaluated cell's tags as a label ("Focus fire, Flanking ranged unit"), or none
    before `qd reevaluate`: labels only, the league does not need them."""
    from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation
    from qd_core.repertoire import RepertoireError

    if not (run_dir / REEVALUATION_FILE).is_file():
        return {}
    try:
        table = read_reevaluation(run_dir / REEVALUATION_FILE)
    except RepertoireError:
        return {}
    # "Focus fire 92%; Flanking ranged unit 51%" -> "Focus fire, Flanking ranged unit"
    return {int(r["cell"]): re.sub(r" \d+%", "", str(r["tags"])).replace(";", ",")
            for r in table.to_dict("records")}


def _write_and_print_ratings(table, path: Path) -> None:
    from playstyle_eval.league import counter_text, standings
    from playstyle_eval.ratings import (
        CYCLE_SHARE, cycles, cycles_text, nash_support, pair_results, rating_text,
        ratings_table, write_ratings,
    )

    ratings = ratings_table(table)
    write_ratings(ratings, path)
    by_team = {r["team"]: r for r in ratings.to_dict("records")}
    console.print(f"ratings (Bradley-Terry, Elo scale, 95 % interval) and the Nash mixture "
                  f"written to {path}")
    for s in standings(table):
        r = by_team[s.name]
        console.print(f"  {s.name}: rating {rating_text(r)}, Nash weight "
                      f"{r['nash_weight']:.2f}; {100 * s.mean_win_rate:.0f}% over both "
                      f"sides; hardest counter {counter_text(s)}; beats "
                      f"{', '.join(s.beats) or 'none'}")
    console.print(f"Nash support (the teams a designer needs, heaviest first): "
                  f"{', '.join(nash_support(ratings))}")
    console.print(f"cycles (each edge >= {100 * CYCLE_SHARE:.0f}% over both sides): "
                  f"{cycles_text(cycles(pair_results(table)))}")
