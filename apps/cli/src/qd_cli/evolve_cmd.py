"""`qd evolve`: MAP-Elites over QMIX teams, seeded with pretrained policies, resumable;
`qd export-elite`: one elite of a run as a standalone policy checkpoint."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, List, Optional

import typer
from rich.progress import TextColumn

from qd_cli.common import (
    RunDirOption, OverwriteOption,
    DEVICE_OPTIONS, CliError, console, coordinator_option, describe_mesh, devices_option,
    discard_unstarted_run, flags_given, format_count, interrupted, num_processes_option,
    on_command_line, open_devices, parse_count, prepare_out_dir, process_id_option,
    progress_bar, user_errors,
)
from qd_core.config import (
    DEFAULT_DESCRIPTOR_TEXT, STRONG_WIN_RATE, EmitterConfig, EvolveConfig,
)
from qmix_rl.config import NetworkConfig

# Defaults live in the config dataclasses; the options only show them.
_D, _E, _N = EvolveConfig(), EmitterConfig(), NetworkConfig()
# On --resume the run's own config.json fixes every option but these.
# What --resume may change: how long the search runs, and where its end places the teams
# (the placement changes no iteration of the search).
_FREE_ON_RESUME = ("total_steps", "placement_envs", "resume", *DEVICE_OPTIONS)


class EvolveOptions:
    """The options of `qd evolve`: type and help; the defaults, which the
    config dataclasses hold, are in the signature."""

    scenario = Annotated[str, typer.Option(
        help="SMAX scenario.")]
    total_steps = Annotated[str, typer.Option(
        help="Env steps (iterations x batch x envs x 100). On --resume, extends the run.")]
    num_envs = Annotated[int, typer.Option(
        help="Scoring envs per offspring, one episode each.")]
    rescore_every = Annotated[int, typer.Option(
        help=("Iterations between re-scorings of every elite on fresh envs, its fitness then "
              "the mean of all its scores (0: never, as the thesis)."))]
    rescore_envs = Annotated[int, typer.Option(
        help="Fresh envs per elite at each re-scoring.")]
    confirm_envs = Annotated[int, typer.Option(
        help=("Fresh envs an offspring that would take a cell is scored on again before it is "
              "added, judged on the mean of both scores (0: never, as the thesis)."))]
    placement_envs = Annotated[int, typer.Option(
        help=("When the run ends, play every elite and every seed policy on this many fresh "
              "battles and keep one team per cell where they play, the stronger, so that no "
              "strong team a luckier offspring displaced is lost (0: MAP-Elites' grid as it "
              "is, the thesis)."))]
    descriptors = Annotated[str, typer.Option(
        help=("The grid's two axes, name[:low:high][:bins] each, comma-separated (a range "
              "defaults to the descriptor's own, bins to 10); the descriptors and their "
              "formulas are in docs/descriptors.md."))]
    batch_size = Annotated[int, typer.Option(
        help="Offspring per iteration (PG + head + Iso+LineDD).")]
    pg_offspring = Annotated[int, typer.Option(
        help="Offspring from the QMIX policy-gradient emitter.")]
    pg_parents = Annotated[str, typer.Option(
        help=("Elites the PG offspring are trained from: uniform (over the filled cells, as the"
              " thesis) or frontier (cells at the edge of the region whose elites score at "
              "least --frontier-fitness)."))]
    frontier_fitness = Annotated[float, typer.Option(
        help=("Fitness that marks a strong elite for --pg-parents frontier and --pg-aim "
              "neighbours."))]
    pg_aim = Annotated[str, typer.Option(
        help=("What PG offspring are trained toward: return (as the thesis) or neighbours "
              "(return plus the behaviour of a neighbouring cell whose elite scores below "
              "--frontier-fitness and below the parent)."))]
    aim_weight = Annotated[float, typer.Option(
        help="Per-step weight of the movement-share term for --pg-aim neighbours.")]
    aim_spread_weight = Annotated[float, typer.Option(
        help="Per-step weight of the ally-spread term for --pg-aim neighbours.")]
    head_offspring = Annotated[int, typer.Option(
        help=("Offspring that differ from their parent only in the Q-head biases (one per "
              "action), by --head-sigma noise."))]
    head_sigma = Annotated[float, typer.Option(
        help="Noise on the Q-head biases.")]
    iso_sigma = Annotated[float, typer.Option(
        help="Iso+LineDD isotropic noise.")]
    line_sigma = Annotated[float, typer.Option(
        help="Iso+LineDD line noise.")]
    seed_policy = Annotated[List[str], typer.Option(
        help=("Policy checkpoint (or builtin:<scenario>) put in the initial population; "
              "repeatable."))]
    random_init = Annotated[int, typer.Option(
        help="Random genotypes in the initial population.")]
    hidden_size = Annotated[Optional[int], typer.Option(
        help=f"GRU hidden size; default the seed policy's, else {_N.hidden_size}.")]
    mixer_embed_dim = Annotated[Optional[int], typer.Option(
        help=f"Mixer embedding size; default the seed policy's, else "
                   f"{_N.mixer_embed_dim}.")]
    mixer_hypernet_hidden = Annotated[Optional[int], typer.Option(
        help=f"Mixer hypernetwork hidden size; default the seed policy's, else "
                   f"{_N.mixer_hypernet_hidden}.")]
    gradient_steps = Annotated[int, typer.Option(
        help="QMIX gradient steps per PG offspring.")]
    minibatch_episodes = Annotated[int, typer.Option(
        help="Episodes per PG minibatch.")]
    buffer_episodes = Annotated[int, typer.Option(
        help="Replay capacity in episodes.")]
    learning_rate = Annotated[float, typer.Option(
        help="Adam learning rate of the PG emitter.")]
    packing = Annotated[bool, typer.Option(
        help=("Pack each PG minibatch's episodes back to back, skipping their padding (same "
              "gradients; --no-packing for GPUs, where long lanes cost latency)."))]
    matmul_dtype = Annotated[str, typer.Option(
        help=("Input precision of the PG gradient steps' matmuls: float32, bfloat16 (faster on "
              "CPUs with AVX512-BF16; scoring stays float32) or auto (as in qd pretrain, whose "
              "default it is)."))]
    seed = Annotated[int, typer.Option(
        help="PRNG seed: same seed and options, same repertoire.")]
    checkpoint_every = Annotated[int, typer.Option(
        help="Iterations between resumable checkpoints.")]
    chunk_iterations = Annotated[int, typer.Option(
        help="Iterations per compiled call (progress).")]
    out = RunDirOption
    resume = Annotated[Optional[Path], typer.Option(
        help="Continue the run in this directory.")]
    overwrite = OverwriteOption


def evolve(
    ctx: typer.Context,
    scenario: EvolveOptions.scenario = _D.scenario,
    total_steps: EvolveOptions.total_steps = format_count(_D.total_steps),
    num_envs: EvolveOptions.num_envs = _D.num_envs,
    rescore_every: EvolveOptions.rescore_every = _D.rescore_every,
    rescore_envs: EvolveOptions.rescore_envs = _D.rescore_envs,
    confirm_envs: EvolveOptions.confirm_envs = _D.confirm_envs,
    placement_envs: EvolveOptions.placement_envs = _D.placement_envs,
    descriptors: EvolveOptions.descriptors = DEFAULT_DESCRIPTOR_TEXT,
    batch_size: EvolveOptions.batch_size = _E.batch_size,
    pg_offspring: EvolveOptions.pg_offspring = _E.pg_offspring,
    pg_parents: EvolveOptions.pg_parents = _E.pg_parents,
    frontier_fitness: EvolveOptions.frontier_fitness = _E.frontier_fitness,
    pg_aim: EvolveOptions.pg_aim = _E.pg_aim,
    aim_weight: EvolveOptions.aim_weight = _E.aim_weight,
    aim_spread_weight: EvolveOptions.aim_spread_weight = _E.aim_spread_weight,
    head_offspring: EvolveOptions.head_offspring = _E.head_offspring,
    head_sigma: EvolveOptions.head_sigma = _E.head_sigma,
    iso_sigma: EvolveOptions.iso_sigma = _E.iso_sigma,
    line_sigma: EvolveOptions.line_sigma = _E.line_sigma,
    seed_policy: EvolveOptions.seed_policy = [],
    random_init: EvolveOptions.random_init = _D.random_init,
    hidden_size: EvolveOptions.hidden_size = None,
    mixer_embed_dim: EvolveOptions.mixer_embed_dim = None,
    mixer_hypernet_hidden: EvolveOptions.mixer_hypernet_hidden = None,
    gradient_steps: EvolveOptions.gradient_steps = _E.gradient_steps,
    minibatch_episodes: EvolveOptions.minibatch_episodes = _E.minibatch_episodes,
    buffer_episodes: EvolveOptions.buffer_episodes = _E.buffer_episodes,
    learning_rate: EvolveOptions.learning_rate = _E.learning_rate,
    packing: EvolveOptions.packing = bool(_E.pack_shares),
    matmul_dtype: EvolveOptions.matmul_dtype = _E.train_matmul_dtype,
    seed: EvolveOptions.seed = _D.seed,
    checkpoint_every: EvolveOptions.checkpoint_every = _D.checkpoint_every,
    chunk_iterations: EvolveOptions.chunk_iterations = _D.chunk_iterations,
    out: EvolveOptions.out = Path("runs/evolve"),
    resume: EvolveOptions.resume = None,
    overwrite: EvolveOptions.overwrite = False,
    devices: Optional[int] = devices_option(),
    coordinator: Optional[str] = coordinator_option(),
    num_processes: Optional[int] = num_processes_option(),
    process_id: Optional[int] = process_id_option(),
) -> None:
    """Fill a grid of two behaviour descriptors (by default the thesis' 10 x 10 of movement
    share and ally spread) with strong QMIX teams.

    Writes metrics.csv, repertoire.safetensors, run_state.safetensors, heatmap.png and
    curves.png into --out.

    Example: qd evolve --seed-policy builtin:2s3z --total-steps 2e6 --out runs/evo
    """
    # First: joining a multi-host run must come before anything starts JAX (JaxMARL's
    # import does).
    mesh = open_devices(devices, coordinator, num_processes, process_id)
    from smax_runtime.devices import is_writer

    cfg, seeds, seed_refs, out = _plan(ctx, mesh)
    if resume is None and is_writer():  # the other processes of a run write nothing
        out = prepare_out_dir(out, overwrite)
    console.print(_banner(cfg, seed_refs, resume is not None, describe_mesh(mesh), out))
    summary = _evolve_with_progress(cfg, out, seeds, seed_refs, resume is not None, mesh)
    final = summary["final"]
    console.print(
        f"done: {summary['iteration']:,} iterations, {summary['env_steps']:,} env steps in "
        f"{summary['wall_time']:.0f} s; coverage {final['coverage']:.0f}%, max fitness "
        f"{final['max_fitness']:.3f}, QD score {final['qd_score']:.2f}. "
        + (f"Placed where they play: {summary['placed_cells']} cells. "
           if summary.get("placed_cells") is not None else "")
        + f"Repertoire: {summary['repertoire']}"
    )


def _plan(ctx: typer.Context, mesh):
    """The run's config, seed teams and references, and directory, from the options (a new
    run) or from the run's own config.json (--resume); CliError for anything wrong."""
    from qd_core.repertoire import RUN_STATE_FILE, RepertoireError
    from qd_core.descriptors import UnknownDescriptorError
    from qd_core.run import read_run_config, seeds_and_network
    from qmix_rl.checkpoint import CheckpointError
    from smax_runtime.devices import DeviceError, check_divides
    from smax_runtime.env import UnknownScenarioError, check_scenario

    o = ctx.params
    seeds = []
    with user_errors(UnknownScenarioError, UnknownDescriptorError, DeviceError, CheckpointError,
                     RepertoireError):
        steps = parse_count(o["total_steps"], "--total-steps")
        if o["resume"] is not None:
            if given := flags_given(ctx, [n for n in ctx.params if n not in _FREE_ON_RESUME]):
                raise CliError(f"{given} cannot be changed on --resume: the run's own "
                               f"config.json fixes them (only --total-steps may extend it, "
                               f"and --placement-envs place its teams)")
            out = Path(o["resume"])
            cfg, run_config = read_run_config(out)
            if not (out / RUN_STATE_FILE).is_file():
                raise CliError(f"{out} has no {RUN_STATE_FILE} to resume from")
            if on_command_line(ctx, "total_steps"):
                cfg = replace(cfg, total_steps=steps)
            if on_command_line(ctx, "placement_envs"):
                cfg = replace(cfg, placement_envs=o["placement_envs"])
            seed_refs = run_config.get("seed_policies", [])
        else:
            check_scenario(o["scenario"])
            sizes = {k: o[k] for k in ("hidden_size", "mixer_embed_dim",
                                       "mixer_hypernet_hidden") if o[k] is not None}
            seeds, network = seeds_and_network(o["seed_policy"], o["scenario"], sizes)
            cfg, seed_refs, out = _new_config(o, steps, network), list(o["seed_policy"]), o["out"]
            if cfg.random_init + len(seeds) == 0:
                raise CliError("the initial population is empty: give --random-init > 0 "
                               "or a --seed-policy")
        cfg.validate()
        check_divides(mesh, **{"--batch-size": cfg.emitter.batch_size,
                               "--pg-offspring": cfg.emitter.pg_offspring})
    return cfg, seeds, seed_refs, Path(out)


def _new_config(o: dict, steps: int, network: NetworkConfig) -> EvolveConfig:
    batch, pg, head = o["batch_size"], o["pg_offspring"], o["head_offspring"]
    if batch < pg + head:
        raise CliError(f"--batch-size ({batch}) must be at least --pg-offspring + "
                       f"--head-offspring ({pg} + {head}); the rest are Iso+LineDD offspring")
    if pg < 0 or head < 0:
        raise CliError(f"--pg-offspring and --head-offspring cannot be negative, got {pg} and "
                       f"{head}")
    emitter = EmitterConfig(
        pg_offspring=pg, head_offspring=head, ga_offspring=batch - pg - head,
        train_matmul_dtype=o["matmul_dtype"], **({} if o["packing"] else {"pack_shares": ()}),
        **{k: o[k] for k in ("head_sigma", "gradient_steps", "minibatch_episodes",
                             "buffer_episodes", "learning_rate", "iso_sigma", "line_sigma",
                             "pg_parents", "frontier_fitness", "pg_aim", "aim_weight",
                             "aim_spread_weight")})
    from qd_core.descriptors import parse_descriptors

    return EvolveConfig(
        total_steps=steps, network=network, emitter=emitter,
        descriptors=parse_descriptors(o["descriptors"]),
        **{k: o[k] for k in ("scenario", "num_envs", "random_init", "seed", "checkpoint_every",
                             "rescore_every", "rescore_envs", "confirm_envs",
                             "placement_envs", "chunk_iterations")})


def _banner(cfg: EvolveConfig, seed_refs, resume: bool, where: str, out: Path) -> str:
    from qd_core.config import DEFAULT_DESCRIPTORS
    from qd_core.descriptors import describe

    e = cfg.emitter
    return (
        f"{'resuming' if resume else 'evolving'} on [bold]{cfg.scenario}[/]: "
        f"{cfg.total_iterations(100):,} iterations x {cfg.env_steps_per_iteration(100):,} env "
        f"steps, batch {e.batch_size} ({e.pg_offspring} PG, {e.head_offspring} head"
        + (f" from the frontier of fitness {e.frontier_fitness:g}"
           if e.pg_parents == "frontier" else "")
        + (" aimed at weaker neighbouring cells" if e.pg_aim == "neighbours" else "")
        + f"), hidden {cfg.network.hidden_size}, "
        + (f"grid over {describe(cfg.descriptors)}, "
           if cfg.descriptors != DEFAULT_DESCRIPTORS else "")
        + (f"every elite re-scored on {cfg.rescore_envs} envs every {cfg.rescore_every} it, "
           if cfg.rescore_every else "")
        + (f"entrants confirmed on {cfg.confirm_envs} more envs, " if cfg.confirm_envs else "")
        + (f"at the end every elite and seed placed on {cfg.placement_envs} fresh battles, "
           if cfg.placement_envs else "")
        + f"seeds: {', '.join(seed_refs) or 'none'}, on {where}; writing to {out}")


def _evolve_with_progress(cfg: EvolveConfig, out: Path, seeds, seed_refs, resume: bool,
                          mesh) -> dict:
    from qd_core.repertoire import RUN_STATE_FILE, RepertoireError
    from qd_core.run import CONFIG_FILE, run_evolution

    fields = (TextColumn("{task.completed:,.0f}/{task.total:,.0f} it"),
              TextColumn("{task.fields[rate]:,.0f} steps/s"),
              TextColumn("cov {task.fields[cov]:.0f}% max {task.fields[best]:.2f} "
                         "QD {task.fields[qd]:.1f}"))
    with progress_bar(*fields) as bar:
        task = bar.add_task("evolve", total=cfg.total_iterations(100), rate=0.0, cov=0.0,
                            best=0.0, qd=0.0)

        def on_progress(p):
            bar.update(task, completed=p.iteration, rate=p.steps_per_second, cov=p.coverage,
                       best=p.max_fitness, qd=p.qd_score)
            if not console.is_terminal:  # a log file gets plain lines instead of a bar
                console.print(
                    f"iteration {p.iteration:,}/{p.total_iterations:,}, {p.env_steps:,} env "
                    f"steps, {p.steps_per_second:,.0f} steps/s, coverage {p.coverage:.0f}%, "
                    f"max fitness {p.max_fitness:.3f}, QD score {p.qd_score:.2f}"
                    + (" (checkpoint saved)" if p.checkpointed else ""))

        try:
            with user_errors(RepertoireError):
                return run_evolution(cfg, out, seeds, seed_refs, on_progress, resume=resume,
                                     mesh=mesh)
        except KeyboardInterrupt:
            bar.stop()
            if (out / RUN_STATE_FILE).is_file():
                advice = (f"the last checkpoint is in {out}; continue with "
                          f"`qd evolve --resume {out}`")
            elif discard_unstarted_run(out, (CONFIG_FILE,)):  # stopped while compiling
                advice = (f"stopped before the first checkpoint: nothing to keep, {out} "
                          f"removed; run the same command again")
            else:
                advice = (f"stopped before the first checkpoint: {out} holds nothing to "
                          f"continue from; start again with --overwrite")
            raise interrupted(advice) from None


def export_elite(
    run_dir: Path = typer.Argument(..., help="An evolve run directory (or repertoire file)."),
    cell: Optional[int] = typer.Option(None, help="Grid cell (column + columns x row; 10 columns on the thesis' grid); default the best."),
    out: Path = typer.Option(..., help="File to write (.safetensors, or .onnx with "
                                       "--format onnx)."),
    format: str = typer.Option(
        "safetensors", help="safetensors: a policy checkpoint for qmix_rl.load_policy and "
                            "--seed-policy; onnx: one ONNX graph of a whole team step for "
                            "game engines (docs/engines.md)."),
    team: int = typer.Option(0, help="With --format onnx: the SMAX side the graph plays, 0 "
                                     "(as trained) or 1 (the side adapter inside the graph)."),
    strong: bool = typer.Option(
        False, help="Write every strong team instead (one per cell where the re-evaluated "
                    "teams play, from reevaluation.csv) into the directory --out, which "
                    "--seed-policy and --init-policy read."),
    min_win_rate: float = typer.Option(
        STRONG_WIN_RATE, help="With --strong: the re-evaluated win rate a team needs."),
    overwrite: bool = typer.Option(False, help="Replace an existing --out."),
) -> None:
    """Write one elite as a policy checkpoint that qmix_rl.load_policy and --seed-policy read,
    or as an ONNX graph that a game engine runs; or, with --strong, every strong team.

    Example: qd export-elite runs/evo --cell 32 --out elite32.safetensors
    Example: qd export-elite runs/evo --cell 32 --format onnx --team 1 --out team.onnx
    Example: qd export-elite runs/evo --strong --out runs/evo_strong
    """
    from qd_core.repertoire import RepertoireError, export_elite as write_elite, load_repertoire

    if strong:
        return _export_strong(run_dir, out, min_win_rate, overwrite,
                              cell is not None or format != "safetensors" or team != 0)
    if format not in ("safetensors", "onnx"):
        raise CliError(f"--format must be safetensors or onnx, got {format!r}")
    if team not in (0, 1):
        raise CliError(f"--team must be 0 or 1, got {team}")
    if team and format != "onnx":
        raise CliError("--team applies to --format onnx; a checkpoint plays either side "
                       "through qmix_rl.load_policy(path, team=1)")
    if out.exists() and not overwrite:
        raise CliError(f"{out} already exists; pass --overwrite to replace it")
    try:
        repertoire = load_repertoire(run_dir)
        if cell is None:
            cells = repertoire.cells()
            if not len(cells):
                raise CliError(f"the repertoire in {run_dir} is empty")
            cell = int(cells[0])
        if format == "onnx":
            path = _export_onnx(repertoire, cell, team, out)
        else:
            path = write_elite(repertoire, cell, out)
    except RepertoireError as e:
        raise CliError(str(e)) from None
    except OSError as e:
        raise CliError(f"cannot write {out}: {e.strerror}") from None
    console.print(f"cell {cell} (fitness {repertoire.fitness[cell]:.3f}, descriptor "
                  f"{[round(float(x), 3) for x in repertoire.descriptor[cell]]}) written to {path}")


def _export_strong(run_dir: Path, out: Path, min_win_rate: float, overwrite: bool,
                   single_options: bool) -> None:
    from playstyle_eval.strong import TEAMS_FILE, export_strong_teams
    from qd_core.repertoire import RepertoireError

    if single_options:
        raise CliError("--strong writes every strong team as a policy checkpoint; drop --cell, "
                       "--format and --team (an ONNX graph is written one cell at a time)")
    if not 0.0 <= min_win_rate <= 1.0:
        raise CliError(f"--min-win-rate is a win rate in [0, 1], got {min_win_rate}")
    if out.exists() and not overwrite:
        raise CliError(f"{out} already exists; pass --overwrite to replace it")
    with user_errors(RepertoireError):
        teams = export_strong_teams(run_dir, out, min_win_rate)
    console.print(f"{len(teams)} strong teams (win rate >= {100 * min_win_rate:g}%, one per "
                  f"cell where they play: cells {', '.join(map(str, teams['played_cell']))}) "
                  f"written to {out} (listed in {TEAMS_FILE}); start from them with "
                  f"`--seed-policy {out}`")


def _export_onnx(repertoire, cell: int, team: int, out: Path) -> Path:
    from qd_core.repertoire import elite_checkpoint
    from qmix_rl.onnx_export import OnnxUnavailable, export_onnx
    from qmix_rl.policy import Policy
    from smax_runtime.sides import SideError

    try:
        return export_onnx(Policy(elite_checkpoint(repertoire, cell), team), out)
    except (SideError, OnnxUnavailable) as e:
        raise CliError(str(e)) from None
