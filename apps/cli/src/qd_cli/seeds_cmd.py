"""`qd seeds`: strong teams spread over the grid, to start MAP-Elites from."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, List

import typer
from rich.progress import TextColumn

from qd_cli.common import (
    OverwriteOption,
    CliError, console, discard_unstarted_run, format_count, interrupted, parse_count,
    prepare_out_dir,
    progress_bar, user_errors,
)
from qd_core.config import DEFAULT_DESCRIPTOR_TEXT, SeedsConfig, seed_pretrain_defaults

# Defaults live in the config dataclasses; the options only show them.
_SEEDS, _TRAIN = SeedsConfig(), seed_pretrain_defaults()


class SeedsOptions:
    """The options of `qd seeds`: type and help; the defaults, which the
    config dataclasses hold, are in the signature."""

    init_policy = Annotated[str, typer.Option(
        help=("The strong team every seed starts from (checkpoint path or builtin:<scenario>); "
              "its network sizes are kept."))]
    target = Annotated[List[float], typer.Option(
        help="A target of the first descriptor (movement share) in [0, 1] for one seed; "
             "repeatable. Default: " + ", ".join(f"{t:g}" for t in _SEEDS.targets) + ".")]
    weight = Annotated[float, typer.Option(
        help="Per-step shaping weight: reward - weight x |movement share - target|.")]
    spread_target = Annotated[List[float], typer.Option(
        help=("A target of the second descriptor (ally spread) in [0, 1] for the seed of the "
              "same position; give one per --target or none (no second term)."))]
    spread_weight = Annotated[float, typer.Option(
        help=("Per-step spread shaping weight: reward - spread_weight x |ally spread - spread "
              "target|."))]
    descriptors = Annotated[str, typer.Option(
        help=("The two descriptors the targets are of, name[:low:high][:bins] each (as qd "
              "evolve's); "
              "each target is in the descriptor's range mapped to [0, 1] (docs/descriptors.md)."))]
    shaping = Annotated[str, typer.Option(
        help=("How the bonus measures the distance to a target: 'step' (each step's value), "
              "'episode' (the episode's running value; for a descriptor that is 0 or 1 on each "
              "step, such as melee_flank) or 'auto' (what the descriptors ask for: 'step' on "
              "the thesis' two)."))]
    total_steps = Annotated[str, typer.Option(
        help="Env steps per seed.")]
    num_envs = Annotated[int, typer.Option(
        help="Training envs per seed.")]
    gradient_steps = Annotated[int, typer.Option(
        help="Gradient steps per update.")]
    learning_rate = Annotated[float, typer.Option(
        help="RAdam learning rate.")]
    buffer_size = Annotated[int, typer.Option(
        help="Replay capacity per seed in 128-step segments.")]
    test_envs = Annotated[int, typer.Option(
        help="Plain (unshaped) envs each seed is tested on at the end.")]
    seed = Annotated[int, typer.Option(
        help="PRNG seed: same seed and options, same seeds.")]
    out = Annotated[Path, typer.Option(
        help="Directory to write.")]
    overwrite = OverwriteOption


def seeds(
    init_policy: SeedsOptions.init_policy = _SEEDS.init_policy,
    target: SeedsOptions.target = [],
    weight: SeedsOptions.weight = _SEEDS.weight,
    spread_target: SeedsOptions.spread_target = [],
    spread_weight: SeedsOptions.spread_weight = _SEEDS.spread_weight,
    descriptors: SeedsOptions.descriptors = DEFAULT_DESCRIPTOR_TEXT,
    shaping: SeedsOptions.shaping = _SEEDS.shaping,
    total_steps: SeedsOptions.total_steps = format_count(_TRAIN.total_steps),
    num_envs: SeedsOptions.num_envs = _TRAIN.num_envs,
    gradient_steps: SeedsOptions.gradient_steps = _TRAIN.gradient_steps,
    learning_rate: SeedsOptions.learning_rate = _TRAIN.learning_rate,
    buffer_size: SeedsOptions.buffer_size = _TRAIN.buffer_size,
    test_envs: SeedsOptions.test_envs = _TRAIN.test_envs,
    seed: SeedsOptions.seed = _TRAIN.seed,
    out: SeedsOptions.out = Path("runs/seeds"),
    overwrite: SeedsOptions.overwrite = False,
) -> None:
    """Train copies of a strong team toward different movement shares, all at once:
    seed_<i>.safetensors, seeds.csv and config.json in --out. Give the
    directory to `qd evolve --seed-policy` to start MAP-Elites from all of them.

    Example: qd seeds --init-policy builtin:2s3z --target 0.05 --target 0.7 --out runs/seeds
    """
    from qd_core.descriptors import UnknownDescriptorError, parse_descriptors, resolve_shaping
    from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint

    with user_errors(CheckpointError, UnknownDescriptorError):
        train = replace(_TRAIN, total_steps=parse_count(total_steps, "--total-steps"),
                        num_envs=num_envs, gradient_steps=gradient_steps,
                        learning_rate=learning_rate, buffer_size=buffer_size,
                        test_envs=test_envs, seed=seed)
        cfg = SeedsConfig(init_policy=init_policy, weight=weight, train=train,
                          targets=tuple(target) or _SEEDS.targets,
                          spread_targets=tuple(spread_target), spread_weight=spread_weight,
                          descriptors=parse_descriptors(descriptors), shaping=shaping)
        cfg.validate()
        load_policy_checkpoint(init_policy)  # a clear error before the directory is made
    out = prepare_out_dir(out, overwrite)
    per_seed = train.num_updates * train.steps_per_update
    spread = f", spread weight {spread_weight:g}" if spread_target else ""
    console.print(f"training {len(cfg.targets)} seeds from {init_policy} for {per_seed:,} "
                  f"env steps each (all at once), "
                  f"{resolve_shaping(cfg.shaping, cfg.descriptors)} shaping, weight "
                  f"{weight:g}{spread}; writing to {out}")
    rows = _seeds_with_progress(cfg, out, per_seed * len(cfg.targets))
    for r in rows:
        console.print(_seed_line(r, cfg))
    console.print(f"done: {len(rows)} seeds in {out}; evolve from them with "
                  f"`qd evolve --seed-policy {out}`")


def _seeds_with_progress(cfg: SeedsConfig, out: Path, total: int) -> list[dict]:
    from qd_core.shaping import SEEDS_CONFIG_FILE, run_seeds
    from qmix_rl.checkpoint import CheckpointError
    from qmix_rl.pretrain import TrainingDiverged

    fields = (TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
              TextColumn("{task.fields[rate]:,.0f} steps/s"))
    with progress_bar(*fields) as bar:
        task = bar.add_task("seeds", total=total, rate=0.0)

        def on_progress(p):
            bar.update(task, completed=p.env_steps, rate=p.steps_per_second)
            if not console.is_terminal:
                console.print(f"{p.env_steps:,}/{p.total_steps:,} env steps (all seeds), "
                              f"{p.steps_per_second:,.0f} steps/s, mean loss {p.loss:.4g}")

        try:
            return run_seeds(cfg, out, on_progress)
        except (TrainingDiverged, CheckpointError) as e:
            discard_unstarted_run(out, (SEEDS_CONFIG_FILE,))
            raise CliError(str(e)) from None
        except KeyboardInterrupt:
            bar.stop()
            gone = discard_unstarted_run(out, (SEEDS_CONFIG_FILE,))
            kept = f"nothing kept, {out} removed" if gone else "nothing kept"
            raise interrupted(f"seeds are written only when all are trained; {kept}; run the "
                              f"same command again") from None


def _seed_line(r: dict, cfg: SeedsConfig) -> str:
    import jax.numpy as jnp

    from qd_core.descriptors import descriptor_label
    from qd_core.grid import cell_index, grid_shape

    first, second = (d.name for d in cfg.descriptors)
    cell = int(cell_index(jnp.array([r[first], r[second]]), grid_shape(cfg.descriptors)))
    goal = r[f"target_{second}"]
    second_goal = "" if goal == "" else f"target {descriptor_label(second)} {goal:g} -> "
    return (f"seed {r['seed']}: target {descriptor_label(first)} {r[f'target_{first}']:g} "
            f"-> {r[first]:.2f}, {second_goal}{descriptor_label(second)} {r[second]:.2f} "
            f"(cell {cell}), test win rate {100 * r['test_win_rate']:.1f}%")

