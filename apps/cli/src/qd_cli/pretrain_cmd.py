"""`qd pretrain`: train one recurrent QMIX team against the heuristic enemy."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.progress import TextColumn

from qd_cli.common import (
    RunDirOption, OverwriteOption,
    DEVICE_OPTIONS, CliError, console, coordinator_option, describe_mesh, devices_option,
    discard_unstarted_run, flags_given, format_count, interrupted, num_processes_option,
    open_devices, parse_count, prepare_out_dir, process_id_option, progress_bar, user_errors,
)
from qmix_rl.config import PretrainConfig

# Defaults live in the config dataclass; the options only show them.
_D = PretrainConfig()


class PretrainOptions:
    """The options of `qd pretrain`: type and help; the defaults, which the
    config dataclasses hold, are in the signature."""

    scenario = Annotated[str, typer.Option(
        help="SMAX scenario.")]
    total_steps = Annotated[str, typer.Option(
        help="Env steps to train for (e.g. 2e6).")]
    num_envs = Annotated[int, typer.Option(
        help="Parallel training envs.")]
    hidden_size = Annotated[int, typer.Option(
        help="GRU hidden size of the agent network.")]
    gradient_steps = Annotated[int, typer.Option(
        help="Gradient steps per update (JaxMARL epochs).")]
    learning_rate = Annotated[float, typer.Option(
        help="RAdam learning rate.")]
    batch_size = Annotated[int, typer.Option(
        help=f"Segments of {_D.rollout_steps} steps per minibatch.")]
    learning_starts = Annotated[int, typer.Option(
        help="Env steps collected before the first gradient step.")]
    buffer_size = Annotated[int, typer.Option(
        help=f"Replay capacity in {_D.rollout_steps}-step segments.")]
    target_update = Annotated[str, typer.Option(
        help=f"'soft' (tau {_D.tau:g} per update) or 'hard'.")]
    matmul_dtype = Annotated[str, typer.Option(
        help=("Input precision of the gradient steps' matmuls: float32, bfloat16 (1.3x faster "
              "at hidden 256 on CPUs with AVX512-BF16/AMX; acting and tests stay float32), or "
              "auto: bfloat16 on such a CPU from hidden 128 up, else float32."))]
    seed = Annotated[int, typer.Option(
        help="PRNG seed: same seed and options, same policy.")]
    test_every = Annotated[float, typer.Option(
        help="Share of training between tests.")]
    test_envs = Annotated[int, typer.Option(
        help="Envs per test (one episode each).")]
    out = RunDirOption
    overwrite = OverwriteOption
    resume = Annotated[Optional[Path], typer.Option(
        help=("Continue the unfinished run in this directory from its last saved test, with the"
              " run's own config (no other option but the device options may be given)."))]


def pretrain(
    ctx: typer.Context,
    scenario: PretrainOptions.scenario = _D.scenario,
    total_steps: PretrainOptions.total_steps = format_count(_D.total_steps),
    num_envs: PretrainOptions.num_envs = _D.num_envs,
    hidden_size: PretrainOptions.hidden_size = _D.network.hidden_size,
    gradient_steps: PretrainOptions.gradient_steps = _D.gradient_steps,
    learning_rate: PretrainOptions.learning_rate = _D.learning_rate,
    batch_size: PretrainOptions.batch_size = _D.batch_size,
    learning_starts: PretrainOptions.learning_starts = _D.learning_starts,
    buffer_size: PretrainOptions.buffer_size = _D.buffer_size,
    target_update: PretrainOptions.target_update = _D.target_update,
    matmul_dtype: PretrainOptions.matmul_dtype = _D.train_matmul_dtype,
    seed: PretrainOptions.seed = _D.seed,
    test_every: PretrainOptions.test_every = _D.test_every,
    test_envs: PretrainOptions.test_envs = _D.test_envs,
    out: PretrainOptions.out = Path("runs/pretrain"),
    overwrite: PretrainOptions.overwrite = False,
    resume: PretrainOptions.resume = None,
    devices: Optional[int] = devices_option(),
    coordinator: Optional[str] = coordinator_option(),
    num_processes: Optional[int] = num_processes_option(),
    process_id: Optional[int] = process_id_option(),
) -> None:
    """Train a QMIX team and write policy.safetensors, config.json, learning_curve.csv/.png.

    Until the run completes, train_state.safetensors holds what --resume continues from.

    Example: qd pretrain --total-steps 2e5 --hidden-size 64 --out runs/try
    """
    # First: joining a multi-host run must come before anything starts JAX (JaxMARL's
    # import does).
    mesh = open_devices(devices, coordinator, num_processes, process_id)
    from smax_runtime.devices import is_writer

    cfg, out = _plan(ctx, mesh)
    if resume is None and is_writer():  # the other processes of a run write nothing
        out = prepare_out_dir(out, overwrite)
    console.print(
        f"{'resuming' if resume else 'pretraining'} on [bold]{cfg.scenario}[/]: "
        f"{cfg.num_updates * cfg.steps_per_update:,} env steps, {cfg.num_envs} envs, hidden "
        f"{cfg.network.hidden_size}, {cfg.train_matmul_dtype} gradient matmuls, on "
        f"{describe_mesh(mesh)}; writing to {out}"
    )
    summary = _pretrain_with_progress(cfg, out, resume is not None, mesh)
    final = summary["final"]
    console.print(
        f"done in {summary['wall_time']:.0f} s: test return {final['test_return']:.3f}, "
        f"win rate {100 * final['test_win_rate']:.1f}% (mean of last 3 tests "
        f"{100 * summary['mean_last3_win_rate']:.1f}%). Policy: {summary['policy']}"
    )


def _plan(ctx: typer.Context, mesh) -> tuple[PretrainConfig, Path]:
    """The run's resolved config and directory, from the options or (--resume) from the
    run's own config.json; CliError for anything wrong."""
    from qmix_rl.checkpoint import CheckpointError
    from qmix_rl.config import NetworkConfig
    from qmix_rl.pretrain import check_resumable, read_run_config
    from smax_runtime.devices import DeviceError, check_divides
    from smax_runtime.env import UnknownScenarioError

    o = ctx.params
    with user_errors(UnknownScenarioError, DeviceError, CheckpointError):
        if o["resume"] is not None:
            free = ("resume", *DEVICE_OPTIONS)
            if given := flags_given(ctx, [n for n in ctx.params if n not in free]):
                raise CliError(f"{given} cannot be given with --resume: the run's own "
                               f"config.json fixes every setting but the devices")
            out = Path(o["resume"])
            cfg = read_run_config(out)
            check_resumable(out)
        else:
            out = o["out"]
            cfg = PretrainConfig(
                total_steps=parse_count(o["total_steps"], "--total-steps"),
                network=NetworkConfig(hidden_size=o["hidden_size"]),
                train_matmul_dtype=o["matmul_dtype"],
                **{k: o[k] for k in ("scenario", "num_envs", "seed", "test_every", "test_envs",
                                     "gradient_steps", "learning_rate", "buffer_size",
                                     "batch_size", "learning_starts", "target_update")})
        cfg.validate()
        cfg = cfg.resolved()
        check_divides(mesh, **{"--num-envs": cfg.num_envs, "--batch-size": cfg.batch_size})
    return cfg, Path(out)


def _pretrain_with_progress(cfg: PretrainConfig, out: Path, resume: bool, mesh) -> dict:
    from qmix_rl.checkpoint import CheckpointError
    from qmix_rl.pretrain import TrainingDiverged, run_pretraining

    fields = (TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
              TextColumn("{task.fields[rate]:,.0f} steps/s"), TextColumn("win {task.fields[win]}"))
    with progress_bar(*fields) as bar:
        task = bar.add_task("pretrain", total=cfg.num_updates * cfg.steps_per_update,
                            rate=0.0, win="-")

        def on_progress(p):
            win = f"{100 * p.last_win_rate:.1f}%" if p.last_win_rate is not None else "-"
            if p.resumed:  # start the bar (and its ETA) at the resumed point
                bar.reset(task, completed=p.env_steps, rate=0.0, win=win)
                console.print(f"resumed at {p.env_steps:,} env steps (last test win rate {win})")
                return
            bar.update(task, completed=p.env_steps, rate=p.steps_per_second, win=win)
            if not console.is_terminal:  # a log file gets plain lines instead of a bar
                console.print(
                    f"{p.env_steps:,}/{p.total_steps:,} env steps, {p.steps_per_second:,.0f} "
                    f"steps/s, loss {p.loss:.4g}, last test win rate {win}"
                )

        try:
            with user_errors(TrainingDiverged, CheckpointError):
                return run_pretraining(cfg, out, on_progress, resume=resume, mesh=mesh)
        except KeyboardInterrupt:
            bar.stop()
            raise interrupted(interrupted_advice(out)) from None


def interrupted_advice(out: Path) -> str:
    """What an interrupted run kept in `out` and how to go on. A run stopped while it was
    still compiling, before its first test, has nothing worth keeping: it is removed."""
    from qmix_rl.pretrain import CONFIG_FILE, POLICY_FILE, TRAIN_STATE_FILE

    if not (out / POLICY_FILE).is_file():
        if discard_unstarted_run(out, (CONFIG_FILE,)):
            return (f"stopped before the first test: nothing to keep, {out} removed; run the "
                    f"same command again")
        return (f"stopped before the first test: {out} holds no policy; start again with "
                f"--overwrite")
    if not (out / TRAIN_STATE_FILE).is_file():
        return (f"the last good policy is {out / POLICY_FILE}; no training state was saved yet "
                f"(the first is at the first test after training), so to train further, start "
                f"again with --overwrite")
    return (f"the last good policy is {out / POLICY_FILE}; continue from the last saved test "
            f"with `qd pretrain --resume {out}`")
