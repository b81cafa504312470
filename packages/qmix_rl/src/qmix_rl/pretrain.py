"""The pretraining run: chunks of compiled updates, tests, and the files a run leaves.

Files in the run directory (all written atomically):
  policy.safetensors       the last good policy (see checkpoint.py), rewritten after every chunk
  config.json              the resolved PretrainConfig
  learning_curve.csv       env_steps, test_return, test_win_rate, loss, wall_time
  learning_curve.png       test return and win rate against env steps
  train_state.safetensors  while the run is unfinished: the whole training state at a recent
                           test (params, target, optimiser, replay buffer, envs, PRNG key),
                           to resume from; removed when the run completes

Resuming replays the same PRNG stream from the saved state, so a killed and resumed run ends
with the same policy and learning curve (wall times aside) as an uninterrupted one.
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import jax
import numpy as np
from jax.sharding import Mesh

from qmix_rl.checkpoint import (
    CheckpointError, load_policy_checkpoint, load_state, read_state_info, save_policy,
    save_state,
)
from smax_runtime.devices import is_writer, to_mesh
from smax_runtime.fileio import atomic_write_bytes, atomic_write_csv, atomic_write_text
from qmix_rl.config import PretrainConfig
from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks
from smax_runtime.memory import release_free_memory
from qmix_rl.train import compile_updates, make_pretrainer

POLICY_FILE = "policy.safetensors"
CONFIG_FILE = "config.json"
TRAIN_STATE_FILE = "train_state.safetensors"
TRAIN_STATE_FORMAT = "qmix_rl.train_state"
TRAIN_STATE_VERSION = 2  # 2: with a checksum (smax_runtime.fileio)
STATE_SAVE_GAP = 19.0  # see save_train_state
CURVE_COLUMNS = ("env_steps", "test_return", "test_win_rate", "loss", "wall_time")


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclass
class Progress:
    env_steps: int
    total_steps: int
    # Averaged since this call started training, tests and checkpoints included: a chunk's
    # own rate swings with the test and the saves that end it (to a quarter of the others).
    steps_per_second: float
    last_win_rate: Optional[float]
    last_return: Optional[float]
    loss: Optional[float]
    resumed: bool = False  # the one report made on resuming, before any training


def write_learning_curve(out: Path, rows: list[dict]) -> None:
    if is_writer():
        atomic_write_csv(out / "learning_curve.csv", CURVE_COLUMNS, rows)


def plot_learning_curve(out: Path, rows: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["env_steps"] for r in rows]
    fig, ax1 = plt.subplots(figsize=(7, 4))
    ax1.plot(steps, [r["test_return"] for r in rows], color="tab:blue", marker="o", ms=3)
    ax1.set_xlabel("env steps")
    ax1.set_ylabel("test return (max 2.0)", color="tab:blue")
    ax2 = ax1.twinx()
    ax2.plot(steps, [100 * r["test_win_rate"] for r in rows], color="tab:red", marker="s", ms=3)
    ax2.set_ylabel("test win rate (%)", color="tab:red")
    ax2.set_ylim(0, 100)
    ax1.set_title(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(out / "learning_curve.png", buf.getvalue())


def read_run_config(out: Path) -> PretrainConfig:
    """The config of the pretraining run in `out`, for resuming it."""
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{str(out)!r} is not a pretraining run directory (no {CONFIG_FILE})")
    try:
        return PretrainConfig.from_dict(json.loads(path.read_text()))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{str(path)!r} is damaged: {e}") from None


def check_resumable(out: Path) -> Path:
    """The train state of the run in `out`, or CheckpointError saying why there is none."""
    path = Path(out) / TRAIN_STATE_FILE
    if not path.is_file():
        raise CheckpointError(
            f"{str(out)!r} has no {TRAIN_STATE_FILE} to resume from: the run finished (its "
            f"policy is {Path(out) / POLICY_FILE}) or never reached its first test")
    return path


def _fallback(out: Path) -> str:
    """What is left to use when the train state cannot be: the last good policy, if intact."""
    try:
        load_policy_checkpoint(Path(out) / POLICY_FILE)
    except CheckpointError:
        return "No intact policy is left in the run either; start again with --overwrite."
    return (f"The policy of the last test, {Path(out) / POLICY_FILE}, is intact: use it "
            f"(e.g. as --seed-policy), or start the run again with --overwrite.")


def run_pretraining(
    cfg: PretrainConfig,
    out: Path,
    on_progress: Callable[[Progress], None] = lambda p: None,
    progress_chunks_per_test: int = 5,
    resume: bool = False,
    mesh: Optional[Mesh] = None,
) -> dict:
    """Train, test every `cfg.test_every` of training on `cfg.test_envs` envs, write the
    files above into `out` (which must exist). With `resume`, continue the unfinished run
    in `out` from its train_state.safetensors (`cfg` must be the run's own, see
    `read_run_config`). Returns a summary dict. Raises KeyboardInterrupt through, with the
    last policy and train state intact; CheckpointError for a state that cannot resume."""
    cfg.validate()
    cfg = cfg.resolved()  # config.json and the checkpoint record what "auto" meant here
    out = Path(out)
    team_env = TeamEnv(cfg.scenario)
    nets = TeamNetworks(team_env.spec, cfg.network, cfg.train_matmul_dtype)
    trainer = make_pretrainer(cfg, team_env, nets, mesh)
    writer = is_writer()

    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_test = jax.random.split(key)
    start = time.perf_counter()
    total_updates = cfg.num_updates
    per_test = cfg.updates_per_test
    per_chunk = max(1, per_test // max(1, progress_chunks_per_test))
    template = jax.eval_shape(trainer.init, k_init)
    if resume:
        state_path = check_resumable(out)
        info = read_state_info(state_path, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION)
        if info.get("config") != cfg.to_dict():
            raise CheckpointError(
                f"{str(state_path)!r} was written by another config than {out / CONFIG_FILE} "
                f"holds; was config.json edited? Start a new run instead")
    run_updates = compile_updates(trainer, template)  # before the replay buffer exists
    if resume:
        try:
            state, info = load_state(state_path, template, TRAIN_STATE_FORMAT,
                                     TRAIN_STATE_VERSION)
        except CheckpointError as e:
            raise CheckpointError(f"cannot resume: {e}. {_fallback(out)}") from None
        state = to_mesh(state, trainer.mesh)
        rows, done_updates, wall_offset = info["rows"], info["done_updates"], info["wall_time"]
    else:
        if writer:
            atomic_write_text(out / CONFIG_FILE, json.dumps(cfg.to_dict(), indent=2) + "\n")
        state = trainer.init(to_mesh(k_init, trainer.mesh))
        release_free_memory()  # what compiling `init` freed
        rows, done_updates, wall_offset = [], 0, 0.0

    def wall() -> float:
        return round(wall_offset + time.perf_counter() - start, 3)

    def test(env_steps: int, loss: float) -> dict:
        # Every test uses its own fixed key, independent of training, so that two policies
        # tested at the same point face the same episodes.
        test_key = to_mesh(jax.random.fold_in(k_test, len(rows)), trainer.mesh)
        stats = trainer.test(state.params, test_key).stats
        row = dict(
            env_steps=env_steps,
            test_return=float(np.mean(stats.episode_return)),
            test_win_rate=float(np.mean(stats.won)),
            loss=loss,
            wall_time=wall(),
        )
        rows.append(row)
        write_learning_curve(out, rows)
        return row

    def checkpoint() -> None:
        if not writer:
            return
        save_policy(
            out / POLICY_FILE, state.params, team_env.spec, cfg.network, cfg.to_dict(),
            extra={"env_steps": int(state.env_steps), "learning_curve": rows[-1:]},
        )

    last_save = {"at": None, "took": 0.0}

    def save_train_state() -> None:
        # Only at tests: there the loss average restarts, so the state is all there is. The
        # 2 GB replay buffer of the default size takes 2-11 s to write and sync, which
        # would be 6 % of a CPU-sized run testing every 2 minutes: after the first save of
        # this process, save only once the training since the last one is STATE_SAVE_GAP
        # times what that save took (at most ~5 % of the time goes to saving).
        now = time.perf_counter()
        if not writer or (last_save["at"] is not None
                          and now - last_save["at"] < STATE_SAVE_GAP * last_save["took"]):
            return
        save_state(out / TRAIN_STATE_FILE, state, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION,
                   {"config": cfg.to_dict(), "rows": rows, "done_updates": done_updates,
                    "wall_time": wall()})
        last_save["at"] = time.perf_counter()
        last_save["took"] = last_save["at"] - now

    if not resume:  # (no train state yet: resuming from step 0 would be starting over)
        test(0, float("nan"))
        checkpoint()
    last_test = rows[-1]
    total_steps = total_updates * cfg.steps_per_update
    if resume:
        on_progress(Progress(int(state.env_steps), total_steps, 0.0, last_test["test_win_rate"],
                             last_test["test_return"], None, resumed=True))
    loss_sum, loss_n = 0.0, 0
    started_at, start_steps = time.perf_counter(), int(state.env_steps)
    while done_updates < total_updates:
        next_test = min(total_updates, (done_updates // per_test + 1) * per_test)
        n = min(per_chunk, next_test - done_updates)
        new_state, metrics = run_updates(state, n)
        trained = int(metrics.trained_updates)
        chunk_loss = float(metrics.loss_sum) / trained if trained else 0.0
        if not math.isfinite(chunk_loss):
            raise TrainingDiverged(
                f"the QMIX loss became {chunk_loss} after {int(new_state.env_steps)} env steps; "
                f"the last good policy is kept in {out / POLICY_FILE}. Try a lower "
                f"--learning-rate."
            )
        state = new_state
        done_updates += n
        loss_sum += float(metrics.loss_sum)
        loss_n += trained
        checkpoint()
        env_steps = int(state.env_steps)
        if done_updates == next_test:
            last_test = test(env_steps, loss_sum / loss_n if loss_n else float("nan"))
            loss_sum, loss_n = 0.0, 0
            checkpoint()
            if done_updates < total_updates:
                save_train_state()
        now = time.perf_counter()
        rate = (env_steps - start_steps) / max(now - started_at, 1e-9)
        on_progress(Progress(env_steps, total_steps, rate, last_test["test_win_rate"],
                             last_test["test_return"], chunk_loss))
    if writer:
        plot_learning_curve(out, rows, f"QMIX pretraining on {cfg.scenario}")
        # The policy and curve are final; the state (GBs at the thesis size) has no use left.
        (out / TRAIN_STATE_FILE).unlink(missing_ok=True)
    return dict(
        env_steps=int(state.env_steps), wall_time=wall(), final=rows[-1],
        mean_last3_win_rate=float(np.mean([r["test_win_rate"] for r in rows[-3:]])),
        policy=str(out / POLICY_FILE),
    )
