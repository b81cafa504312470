"""`qd grow`: a repertoire that spreads over the grid by itself, from one strong team."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from qd_cli.common import CliError, console, format_count, parse_count, prepare_out_dir
from qd_core.config import GrowthConfig

_D = GrowthConfig()


def grow(
    init_policy: List[str] = typer.Option(
        list(_D.init_policies), help="A starting team (checkpoint, builtin:<name>, or a "
                                     "`qd pretrain` / `qd seeds` directory); repeatable."),
    rounds: int = typer.Option(_D.rounds, help="Rounds of place -> target -> shape -> evolve."),
    budget_minutes: float = typer.Option(
        _D.budget_minutes, help="Run time in minutes: a round starts only if the longest "
                                "round so far still fits (0: no budget, --rounds only)."),
    seeds_per_round: int = typer.Option(_D.seeds_per_round,
                                        help="Target cells (one shaped seed each) per round."),
    seed_steps: str = typer.Option(format_count(_D.seeds.train.total_steps),
                                   help="Shaping env steps per seed."),
    iterations: int = typer.Option(_D.evolve_iterations,
                                   help="MAP-Elites iterations per round."),
    placement_envs: int = typer.Option(_D.placement_envs,
                                       help="Fresh envs each team is placed on per round."),
    strong_win_rate: float = typer.Option(_D.strong_win_rate,
                                          help="Win rate that makes a placed team strong."),
    reach: float = typer.Option(_D.reach, help="How far a shaping target overshoots the "
                                               "target cell's centre (1: the centre)."),
    max_attempts: int = typer.Option(_D.max_attempts, help="Rounds a cell is aimed at, at most."),
    seed: int = typer.Option(_D.seed, help="PRNG seed: same seed and options, same files."),
    out: Path = typer.Option(Path("runs/grow"), help="Run directory to write."),
    overwrite: bool = typer.Option(False, help="Replace an existing --out."),
    resume: Optional[Path] = typer.Option(
        None, help="Continue this killed or interrupted growth run (its options are kept)."),
) -> None:
    """Grow a repertoire from one strong team with no choice by hand: each round places every
    team where it plays, aims shaped copies of strong teams at the cells next to them, and
    runs MAP-Elites from all of them. RUN_DIR then reads like a `qd evolve` run.

    Example: qd grow --init-policy builtin:2s3z --rounds 4 --out runs/grow
    """
    from qd_core.growth import GROW_STATE_FILE, run_growth
    from qd_core.repertoire import RepertoireError
    from qmix_rl.checkpoint import CheckpointError
    from qmix_rl.pretrain import TrainingDiverged

    if resume is not None:
        if not (Path(resume) / GROW_STATE_FILE).is_file():
            raise CliError(f"{resume} is not a growth run directory (no {GROW_STATE_FILE})")
        out, cfg = Path(resume), None
    else:
        try:
            cfg = _D.with_options(
                init_policies=tuple(init_policy), rounds=rounds, budget_minutes=budget_minutes,
                seeds_per_round=seeds_per_round, placement_envs=placement_envs,
                strong_win_rate=strong_win_rate, reach=reach, max_attempts=max_attempts,
                seed=seed, seed_steps=parse_count(seed_steps, "--seed-steps"),
                evolve_iterations=iterations)
            cfg.validate()
            from qd_core.growth import starting_teams

            starting_teams(cfg.init_policies)  # a clear error before the directory is made
        except CheckpointError as e:
            raise CliError(str(e)) from None
        except ValueError as e:
            raise CliError(f"bad option: {e}") from None
        out = prepare_out_dir(out, overwrite)
        console.print(f"growing from {', '.join(cfg.init_policies)}: {cfg.rounds} rounds of "
                      f"{cfg.seeds_per_round} seeds x {cfg.seeds.train.total_steps:,} steps "
                      f"and {cfg.evolve_iterations} MAP-Elites iterations"
                      + (f", budget {cfg.budget_minutes:g} min" if cfg.budget_minutes else "")
                      + f"; writing to {out}")

    def on_progress(p):
        console.print(f"[{p.elapsed_s / 60:5.1f} min] round {p.round + 1}/{p.rounds} "
                      f"{p.stage}: {p.message}")

    def seed_progress(p):
        if not console.is_terminal or p.env_steps == p.total_steps:
            console.print(f"    shaping: {p.env_steps:,}/{p.total_steps:,} env steps, "
                          f"{p.steps_per_second:,.0f} steps/s")

    def evolve_progress(p):
        if p.checkpointed or p.iteration == p.total_iterations:
            console.print(f"    evolve: iteration {p.iteration:,}/{p.total_iterations:,}, "
                          f"coverage {p.coverage:.0f}%, max fitness {p.max_fitness:.3f}")

    try:
        summary = run_growth(cfg, out, resume=resume is not None, on_progress=on_progress,
                             seed_progress=seed_progress, evolve_progress=evolve_progress)
    except (RepertoireError, CheckpointError, TrainingDiverged) as e:
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted[/]: every finished stage is kept; continue with "
                      f"`qd grow --resume {out}`")
        raise typer.Exit(code=130) from None
    console.print(f"done: {summary['rounds']} rounds ({summary['stopped']}) in "
                  f"{summary['elapsed_s'] / 60:.1f} min; count the strong cells with "
                  f"`qd reevaluate {out} --all-cells`")



