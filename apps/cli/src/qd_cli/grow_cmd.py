"""`qd grow`: a repertoire that spreads over the grid by itself, from one strong team."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, List, Optional

import typer

from qd_cli.common import (
    RunDirOption, OverwriteOption,
    CliError, console, format_count, interrupted, parse_count, prepare_out_dir, user_errors,
)
from qd_core.config import DEFAULT_DESCRIPTOR_TEXT, GrowthConfig

_D = GrowthConfig()


class GrowOptions:
    """The options of `qd grow`: type and help; the defaults, which the
    config dataclasses hold, are in the signature."""

    init_policy = Annotated[List[str], typer.Option(
        help=("A starting team (checkpoint, builtin:<name>, or a `qd pretrain` / `qd seeds` "
              "directory); repeatable."))]
    rounds = Annotated[int, typer.Option(
        help="Rounds of place -> target -> shape -> evolve.")]
    budget_minutes = Annotated[float, typer.Option(
        help=("Run time in minutes: a round starts only if the longest round so far still fits "
              "(0: no budget, --rounds only)."))]
    seeds_per_round = Annotated[int, typer.Option(
        help="Target cells (one shaped seed each) per round.")]
    seed_steps = Annotated[str, typer.Option(
        help="Shaping env steps per seed.")]
    seed_learning_rate = Annotated[float, typer.Option(
        help=("Learning rate of the seeds' QMIX training: twice qd seeds' default, at which "
              "a seed moves about as far in 5e5 steps as in 1e6 at qd seeds' rate "
              "(docs/findings.md)."))]
    iterations = Annotated[int, typer.Option(
        help="MAP-Elites iterations per round.")]
    path_snapshots = Annotated[int, typer.Option(
        help=("Teams kept along each seed's training, evenly spaced, placed with the seeds: "
              "the strong cells a seed passes on its way count too (0: only where it ends)."))]
    consolidate_from = Annotated[float, typer.Option(
        help=("Also aim at every cell whose own team wins at least this share of its placement "
              "battles but is not strong, by training that team toward its own cell "
              "(0: only cells next to strong ones)."))]
    aim_high = Annotated[str, typer.Option(
        help=("One of --descriptors: aim at the cells highest on it first, to grow toward a "
              "style (for example melee_flank; empty: the whole frontier alike)."))]
    placement_envs = Annotated[int, typer.Option(
        help="Fresh envs each team is placed on per round.")]
    strong_win_rate = Annotated[float, typer.Option(
        help="Win rate that makes a placed team strong.")]
    reach = Annotated[float, typer.Option(
        help=("How far a shaping target overshoots the target cell's centre (1: the centre); "
              "a cell's k-th attempt aims k times as far."))]
    max_attempts = Annotated[int, typer.Option(
        help="Rounds a cell is aimed at, at most.")]
    descriptors = Annotated[str, typer.Option(
        help=("The grid's two axes, name[:low:high][:bins] each (as qd evolve's): the cells growth "
              "aims at and shapes its seeds toward (docs/descriptors.md)."))]
    shaping = Annotated[str, typer.Option(
        help=("How a seed's bonus measures its distance to its target: 'step' (each step's "
              "value), 'episode' (the episode's running value; for a descriptor that is 0 "
              "or 1 on each step, such as melee_flank) or 'auto' (what the descriptors ask "
              "for: 'step' on the thesis' two). See docs/findings.md."))]
    weight = Annotated[float, typer.Option(
        help=("Shaping weight of a seed's first descriptor (as qd seeds' --weight): a higher "
              "one moves seeds further and costs them battles (docs/findings.md)."))]
    spread_weight = Annotated[float, typer.Option(
        help="Shaping weight of a seed's second descriptor (as qd seeds' --spread-weight).")]
    seed = Annotated[int, typer.Option(
        help="PRNG seed: same seed and options, same files.")]
    out = RunDirOption
    overwrite = OverwriteOption
    resume = Annotated[Optional[Path], typer.Option(
        help="Continue this killed or interrupted growth run (its options are kept).")]


def grow(
    ctx: typer.Context,
    init_policy: GrowOptions.init_policy = list(_D.init_policies),
    rounds: GrowOptions.rounds = _D.rounds,
    budget_minutes: GrowOptions.budget_minutes = _D.budget_minutes,
    seeds_per_round: GrowOptions.seeds_per_round = _D.seeds_per_round,
    seed_steps: GrowOptions.seed_steps = format_count(_D.seeds.train.total_steps),
    seed_learning_rate: GrowOptions.seed_learning_rate = _D.seeds.train.learning_rate,
    iterations: GrowOptions.iterations = _D.evolve_iterations,
    path_snapshots: GrowOptions.path_snapshots = _D.path_snapshots,
    consolidate_from: GrowOptions.consolidate_from = _D.consolidate_from,
    aim_high: GrowOptions.aim_high = _D.aim_high,
    placement_envs: GrowOptions.placement_envs = _D.placement_envs,
    strong_win_rate: GrowOptions.strong_win_rate = _D.strong_win_rate,
    reach: GrowOptions.reach = _D.reach,
    max_attempts: GrowOptions.max_attempts = _D.max_attempts,
    descriptors: GrowOptions.descriptors = DEFAULT_DESCRIPTOR_TEXT,
    shaping: GrowOptions.shaping = _D.seeds.shaping,
    weight: GrowOptions.weight = _D.seeds.weight,
    spread_weight: GrowOptions.spread_weight = _D.seeds.spread_weight,
    seed: GrowOptions.seed = _D.seed,
    out: GrowOptions.out = Path("runs/grow"),
    overwrite: GrowOptions.overwrite = False,
    resume: GrowOptions.resume = None,
) -> None:
    """Grow a repertoire from one strong team with no choice by hand: each round places every
    team where it plays, aims shaped copies of strong teams at the cells next to them, and
    runs MAP-Elites from all of them. RUN_DIR then reads like a `qd evolve` run.

    Example: qd grow --init-policy builtin:2s3z --rounds 4 --out runs/grow
    """
    from qd_core.descriptors import describe, resolve_shaping
    from qd_core.growth import GROW_STATE_FILE

    if resume is not None:
        if not (Path(resume) / GROW_STATE_FILE).is_file():
            raise CliError(f"{resume} is not a growth run directory (no {GROW_STATE_FILE})")
        out, cfg = Path(resume), None
    else:
        cfg = _new_config(ctx.params)
        out = prepare_out_dir(out, overwrite)
        console.print(f"growing from {', '.join(cfg.init_policies)}: {cfg.rounds} rounds of "
                      f"{cfg.seeds_per_round} seeds x {cfg.seeds.train.total_steps:,} steps "
                      f"and {cfg.evolve_iterations} MAP-Elites iterations"
                      + (f", budget {cfg.budget_minutes:g} min" if cfg.budget_minutes else "")
                      + f", over {describe(cfg.evolve.descriptors)}"
                      + (f", aiming high on {cfg.aim_high}" if cfg.aim_high else "")
                      + f", {resolve_shaping(cfg.seeds.shaping, cfg.evolve.descriptors)} shaping"
                      + f" (weights {cfg.seeds.weight:g}, {cfg.seeds.spread_weight:g})"
                      + f"; writing to {out}")
    summary = _grow_with_progress(cfg, out, resume is not None)
    console.print(f"done: {summary['rounds']} rounds ({summary['stopped']}) in "
                  f"{summary['elapsed_s'] / 60:.1f} min; count the strong cells with "
                  f"`qd reevaluate {out} --all-cells`")


def _new_config(o: dict) -> GrowthConfig:
    from dataclasses import replace

    from qd_core.descriptors import UnknownDescriptorError, parse_descriptors
    from qd_core.growth import starting_teams
    from qmix_rl.checkpoint import CheckpointError

    with user_errors(CheckpointError, UnknownDescriptorError):
        cfg = _D.with_options(
            init_policies=tuple(o["init_policy"]), evolve_iterations=o["iterations"],
            evolve=replace(_D.evolve, descriptors=parse_descriptors(o["descriptors"])),
            seed_steps=parse_count(o["seed_steps"], "--seed-steps"), shaping=o["shaping"],
            seed_learning_rate=o["seed_learning_rate"],
            weight=o["weight"], spread_weight=o["spread_weight"],
            **{k: o[k] for k in ("rounds", "budget_minutes", "seeds_per_round",
                                 "path_snapshots", "consolidate_from", "aim_high",
                                 "placement_envs",
                                 "strong_win_rate", "reach", "max_attempts", "seed")})
        cfg.validate()
        starting_teams(cfg.init_policies)  # a clear error before the directory is made
    return cfg


def _grow_with_progress(cfg, out: Path, resume: bool) -> dict:
    from qd_core.growth import run_growth
    from qd_core.repertoire import RepertoireError
    from qmix_rl.checkpoint import CheckpointError
    from qmix_rl.pretrain import TrainingDiverged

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
        with user_errors(RepertoireError, CheckpointError, TrainingDiverged):
            return run_growth(cfg, out, resume=resume, on_progress=on_progress,
                              seed_progress=seed_progress, evolve_progress=evolve_progress)
    except KeyboardInterrupt:
        raise interrupted(f"every finished stage is kept; continue with "
                          f"`qd grow --resume {out}`") from None



