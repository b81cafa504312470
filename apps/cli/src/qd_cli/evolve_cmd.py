"""`qd evolve`: MAP-Elites over QMIX teams, seeded with pretrained policies, resumable;
`qd export-elite`: one elite of a run as a standalone policy checkpoint."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, List, Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from qd_cli.common import (
    DEVICE_OPTIONS, CliError, console, coordinator_option, describe_mesh, devices_option,
    discard_unstarted_run, flags_given, format_count, num_processes_option, on_command_line,
    open_devices, parse_count, prepare_out_dir, process_id_option,
)
from qd_core.config import EmitterConfig, EvolveConfig
from qmix_rl.config import NetworkConfig

# Defaults live in the config dataclasses; the options only show them.
_D, _E, _N = EvolveConfig(), EmitterConfig(), NetworkConfig()
# On --resume the run's own config.json fixes every option but these.
_FREE_ON_RESUME = ("total_steps", "resume", *DEVICE_OPTIONS)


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
    out = Annotated[Path, typer.Option(
        help="Run directory to write.")]
    resume = Annotated[Optional[Path], typer.Option(
        help="Continue the run in this directory.")]
    overwrite = Annotated[bool, typer.Option(
        help="Replace an existing --out.")]


def evolve(
    ctx: typer.Context,
    scenario: EvolveOptions.scenario = _D.scenario,
    total_steps: EvolveOptions.total_steps = format_count(_D.total_steps),
    num_envs: EvolveOptions.num_envs = _D.num_envs,
    rescore_every: EvolveOptions.rescore_every = _D.rescore_every,
    rescore_envs: EvolveOptions.rescore_envs = _D.rescore_envs,
    confirm_envs: EvolveOptions.confirm_envs = _D.confirm_envs,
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
    """Fill a 10x10 grid of (movement share, ally spread) with strong QMIX teams.

    Writes metrics.csv, repertoire.safetensors, run_state.safetensors, heatmap.png and
    curves.png into --out.

    Example: qd evolve --seed-policy builtin:2s3z --total-steps 2e6 --out runs/evo
    """
    # First: joining a multi-host run must come before anything starts JAX (JaxMARL's
    # import does).
    mesh = open_devices(devices, coordinator, num_processes, process_id)
    from smax_runtime.devices import DeviceError, check_divides, is_writer
    from qd_core.repertoire import RUN_STATE_FILE, RepertoireError
    from qd_core.run import CONFIG_FILE, load_seed_policies, read_run_config, run_evolution
    from qmix_rl.checkpoint import CheckpointError
    from smax_runtime.env import UnknownScenarioError

    seeds = []
    try:
        steps = parse_count(total_steps, "--total-steps")
        if resume is not None:
            if given := flags_given(ctx, [n for n in ctx.params if n not in _FREE_ON_RESUME]):
                raise CliError(f"{given} cannot be changed on --resume: the run's own "
                               f"config.json fixes them (only --total-steps may extend it)")
            out = Path(resume)
            cfg, run_config = read_run_config(out)
            if not (out / RUN_STATE_FILE).is_file():
                raise CliError(f"{out} has no {RUN_STATE_FILE} to resume from")
            if on_command_line(ctx, "total_steps"):
                cfg = replace(cfg, total_steps=steps)
            seed_refs = run_config.get("seed_policies", [])
        else:
            if batch_size < pg_offspring + head_offspring:
                raise CliError(f"--batch-size ({batch_size}) must be at least --pg-offspring "
                               f"+ --head-offspring ({pg_offspring} + {head_offspring}); the "
                               f"rest are Iso+LineDD offspring")
            if pg_offspring < 0 or head_offspring < 0:
                raise CliError(f"--pg-offspring and --head-offspring cannot be negative, got "
                               f"{pg_offspring} and {head_offspring}")
            from smax_runtime.env import check_scenario

            check_scenario(scenario)
            sizes = {k: v for k, v in (("hidden_size", hidden_size),
                                       ("mixer_embed_dim", mixer_embed_dim),
                                       ("mixer_hypernet_hidden", mixer_hypernet_hidden))
                     if v is not None}
            seeds, network = load_seed_policies(seed_policy, scenario)
            if network is not None and any(getattr(network, k) != v for k, v in sizes.items()):
                raise CliError(
                    f"the seed policy fixes the network sizes {network.__dict__}; drop the "
                    f"size options or pass a seed policy with sizes {sizes}")
            network = network or NetworkConfig(**sizes)
            cfg = EvolveConfig(
                scenario=scenario, total_steps=steps, num_envs=num_envs,
                random_init=random_init, seed=seed, checkpoint_every=checkpoint_every,
                rescore_every=rescore_every, rescore_envs=rescore_envs,
                confirm_envs=confirm_envs,
                chunk_iterations=chunk_iterations, network=network,
                emitter=EmitterConfig(
                    pg_offspring=pg_offspring, head_offspring=head_offspring,
                    ga_offspring=batch_size - pg_offspring - head_offspring,
                    head_sigma=head_sigma,
                    gradient_steps=gradient_steps, minibatch_episodes=minibatch_episodes,
                    buffer_episodes=buffer_episodes, learning_rate=learning_rate,
                    iso_sigma=iso_sigma, line_sigma=line_sigma,
                    pg_parents=pg_parents, frontier_fitness=frontier_fitness,
                    pg_aim=pg_aim, aim_weight=aim_weight, aim_spread_weight=aim_spread_weight,
                    train_matmul_dtype=matmul_dtype,
                    **({} if packing else {"pack_shares": ()}),
                ),
            )
            if random_init + len(seeds) == 0:
                raise CliError("the initial population is empty: give --random-init > 0 "
                               "or a --seed-policy")
            seed_refs = list(seed_policy)
        cfg.validate()
        check_divides(mesh, **{"--batch-size": cfg.emitter.batch_size,
                               "--pg-offspring": cfg.emitter.pg_offspring})
    except (UnknownScenarioError, DeviceError) as e:
        raise CliError(str(e)) from None
    except (CheckpointError, RepertoireError) as e:
        raise CliError(str(e)) from None
    except ValueError as e:
        raise CliError(f"bad option: {e}") from None
    if resume is None and is_writer():  # the other processes of a run write nothing
        out = prepare_out_dir(out, overwrite)

    per_iteration = cfg.env_steps_per_iteration(100)
    total_iterations = cfg.total_iterations(100)
    console.print(
        f"{'resuming' if resume else 'evolving'} on [bold]{cfg.scenario}[/]: "
        f"{total_iterations:,} iterations x {per_iteration:,} env steps, batch "
        f"{cfg.emitter.batch_size} ({cfg.emitter.pg_offspring} PG, "
        f"{cfg.emitter.head_offspring} head"
        + (f" from the frontier of fitness {cfg.emitter.frontier_fitness:g}"
           if cfg.emitter.pg_parents == "frontier" else "")
        + (" aimed at weaker neighbouring cells" if cfg.emitter.pg_aim == "neighbours" else "")
        + "), hidden "
        f"{cfg.network.hidden_size}, "
        + (f"every elite re-scored on {cfg.rescore_envs} envs every {cfg.rescore_every} it, "
           if cfg.rescore_every else "")
        + (f"entrants confirmed on {cfg.confirm_envs} more envs, " if cfg.confirm_envs else "")
        + f"seeds: {', '.join(seed_refs) or 'none'}, on "
        f"{describe_mesh(mesh)}; writing to {out}"
    )
    columns = (
        TextColumn("[progress.description]{task.description}"), BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} it"),
        TextColumn("{task.fields[rate]:,.0f} steps/s"),
        TextColumn("cov {task.fields[cov]:.0f}% max {task.fields[best]:.2f} "
                   "QD {task.fields[qd]:.1f}"),
        TimeElapsedColumn(), TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task("evolve", total=total_iterations, rate=0.0, cov=0.0, best=0.0, qd=0.0)

        def on_progress(p):
            bar.update(task, completed=p.iteration, rate=p.steps_per_second, cov=p.coverage,
                       best=p.max_fitness, qd=p.qd_score)
            if not console.is_terminal:  # a log file gets plain lines instead of a bar
                console.print(
                    f"iteration {p.iteration:,}/{p.total_iterations:,}, {p.env_steps:,} env "
                    f"steps, {p.steps_per_second:,.0f} steps/s, coverage {p.coverage:.0f}%, "
                    f"max fitness {p.max_fitness:.3f}, QD score {p.qd_score:.2f}"
                    + (" (checkpoint saved)" if p.checkpointed else "")
                )

        try:
            summary = run_evolution(cfg, out, seeds, seed_refs, on_progress,
                                    resume=resume is not None, mesh=mesh)
        except RepertoireError as e:
            raise CliError(str(e)) from None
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
            console.print(f"[yellow]interrupted[/]: {advice}")
            raise typer.Exit(code=130) from None
    final = summary["final"]
    console.print(
        f"done: {summary['iteration']:,} iterations, {summary['env_steps']:,} env steps in "
        f"{summary['wall_time']:.0f} s; coverage {final['coverage']:.0f}%, max fitness "
        f"{final['max_fitness']:.3f}, QD score {final['qd_score']:.2f}. "
        f"Repertoire: {summary['repertoire']}"
    )


def export_elite(
    run_dir: Path = typer.Argument(..., help="An evolve run directory (or repertoire file)."),
    cell: Optional[int] = typer.Option(None, help="Grid cell (col + 10*row); default the best."),
    out: Path = typer.Option(..., help="File to write (.safetensors, or .onnx with "
                                       "--format onnx)."),
    format: str = typer.Option(
        "safetensors", help="safetensors: a policy checkpoint for qmix_rl.load_policy and "
                            "--seed-policy; onnx: one ONNX graph of a whole team step for "
                            "game engines (docs/engines.md)."),
    team: int = typer.Option(0, help="With --format onnx: the SMAX side the graph plays, 0 "
                                     "(as trained) or 1 (the side adapter inside the graph)."),
    overwrite: bool = typer.Option(False, help="Replace an existing --out."),
) -> None:
    """Write one elite as a policy checkpoint that qmix_rl.load_policy and --seed-policy read,
    or as an ONNX graph that a game engine runs.

    Example: qd export-elite runs/evo --cell 32 --out elite32.safetensors
    Example: qd export-elite runs/evo --cell 32 --format onnx --team 1 --out team.onnx
    """
    from qd_core.repertoire import RepertoireError, export_elite as write_elite, load_repertoire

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


def _export_onnx(repertoire, cell: int, team: int, out: Path) -> Path:
    from qd_core.repertoire import elite_checkpoint
    from qmix_rl.onnx_export import OnnxUnavailable, export_onnx
    from qmix_rl.policy import Policy
    from smax_runtime.sides import SideError

    try:
        return export_onnx(Policy(elite_checkpoint(repertoire, cell), team), out)
    except (SideError, OnnxUnavailable) as e:
        raise CliError(str(e)) from None
