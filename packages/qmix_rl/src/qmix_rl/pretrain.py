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
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Callable, Optional

import jax
import numpy as np
from jax.sharding import Mesh

from qmix_rl.checkpoint import (
    CheckpointError, load_policy_checkpoint, load_state, read_state_info, save_policy,
    save_state,
)
from smax_runtime.devices import is_writer, make_mesh, to_mesh
from smax_runtime.fileio import atomic_write_bytes, atomic_write_csv
from qmix_rl.config import PretrainConfig
from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks
from smax_runtime.memory import release_free_memory
from smax_runtime.runloop import (
    ChunkSchedule, RateMeter, fallback_advice, load_for_resume, run_chunks, write_run_config,
)
from qmix_rl.train import Pretrainer, compile_test, compile_updates, make_pretrainer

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
    return fallback_advice(lambda: load_policy_checkpoint(Path(out) / POLICY_FILE),
                           CheckpointError, "policy", "test", Path(out) / POLICY_FILE,
                           "use it (e.g. as --seed-policy)")


def _check_same_config(state_path: Path, cfg: PretrainConfig, out: Path) -> None:
    info = read_state_info(state_path, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION)
    if info.get("config") != cfg.to_dict():
        raise CheckpointError(
            f"{str(state_path)!r} was written by another config than {out / CONFIG_FILE} "
            f"holds; was config.json edited? Start a new run instead")


@lru_cache(maxsize=4)
def _built(cfg: PretrainConfig, mesh: Mesh) -> tuple[TeamEnv, Pretrainer]:
    """The env and the jitted pieces of a run of `cfg` on `mesh`. Runs whose configs differ
    only in what the programs do not see (the seed, the test schedule) share them, so that
    a process that runs again (a resume, a pipeline, a test suite) traces and compiles once."""
    team_env = TeamEnv(cfg.scenario)
    nets = TeamNetworks(team_env.spec, cfg.network, cfg.train_matmul_dtype)
    return team_env, make_pretrainer(cfg, team_env, nets, mesh)


def pretraining_programs(cfg: PretrainConfig, mesh: Optional[Mesh] = None
                         ) -> tuple[TeamEnv, Pretrainer]:
    """The env and jitted pieces of a run of `cfg` on `mesh` (default: every local device),
    built once per process for every config that differs from `cfg` only in its seed or
    test schedule."""
    return _built(replace(cfg, seed=0, test_every=1.0), make_mesh() if mesh is None else mesh)


class _Pretraining:
    """One pretraining process's state and files: the step, test, checkpoint and train
    state that the run loop (smax_runtime.runloop) calls at its chunks and boundaries."""

    def __init__(self, cfg: PretrainConfig, out: Path, mesh: Optional[Mesh]):
        self.cfg, self.out, self.writer = cfg, out, is_writer()
        self.team_env, self.trainer = pretraining_programs(cfg, mesh)
        self.k_init, self.k_test = jax.random.split(jax.random.PRNGKey(cfg.seed))
        self.template = jax.eval_shape(self.trainer.init, self.k_init)
        self.begin = time.perf_counter()
        self.loss_sum, self.loss_n, self.chunk_loss = 0.0, 0, float("nan")
        self.last_save = {"at": None, "took": 0.0}

    def start(self, resume: bool) -> None:
        cfg, out = self.cfg, self.out
        if resume:
            state_path = check_resumable(out)
            _check_same_config(state_path, cfg, out)
        self.run_updates = compile_updates(self.trainer, self.template)  # before the buffer
        self.run_test = compile_test(self.trainer, self.template.params, self.k_test)
        if resume:
            state, info = load_for_resume(
                lambda: load_state(state_path, self.template, TRAIN_STATE_FORMAT,
                                   TRAIN_STATE_VERSION), CheckpointError, lambda: _fallback(out))
            self.state = to_mesh(state, self.trainer.mesh)
            self.rows, self.done, self.wall_offset = (info["rows"], info["done_updates"],
                                                      info["wall_time"])
        else:
            write_run_config(out / CONFIG_FILE, cfg.to_dict())
            self.state = self.trainer.init(to_mesh(self.k_init, self.trainer.mesh))
            release_free_memory()  # what compiling `init` freed
            self.rows, self.done, self.wall_offset = [], 0, 0.0
            self.test(float("nan"))  # (no train state yet: resuming at 0 is starting over)
            self.checkpoint()

    def wall(self) -> float:
        return round(self.wall_offset + time.perf_counter() - self.begin, 3)

    def test(self, loss: float) -> None:
        # Every test uses its own fixed key, independent of training, so that two policies
        # tested at the same point face the same episodes.
        test_key = to_mesh(jax.random.fold_in(self.k_test, len(self.rows)), self.trainer.mesh)
        stats = self.run_test(self.state.params, test_key).stats
        self.rows.append(dict(
            env_steps=int(self.state.env_steps),
            test_return=float(np.mean(stats.episode_return)),
            test_win_rate=float(np.mean(stats.won)), loss=loss, wall_time=self.wall()))
        write_learning_curve(self.out, self.rows)

    def checkpoint(self) -> None:
        if self.writer:
            save_policy(self.out / POLICY_FILE, self.state.params, self.team_env.spec,
                        self.cfg.network, self.cfg.to_dict(),
                        extra={"env_steps": int(self.state.env_steps),
                               "learning_curve": self.rows[-1:]})

    def advance(self, n: int) -> None:
        new_state, metrics = self.run_updates(self.state, n)
        trained = int(metrics.trained_updates)
        self.chunk_loss = float(metrics.loss_sum) / trained if trained else 0.0
        if not math.isfinite(self.chunk_loss):
            raise TrainingDiverged(
                f"the QMIX loss became {self.chunk_loss} after {int(new_state.env_steps)} env "
                f"steps; the last good policy is kept in {self.out / POLICY_FILE}. Try a lower "
                f"--learning-rate.")
        self.state, self.done = new_state, self.done + n
        self.loss_sum += float(metrics.loss_sum)
        self.loss_n += trained
        self.checkpoint()

    def at_test(self, done: int) -> None:
        self.test(self.loss_sum / self.loss_n if self.loss_n else float("nan"))
        self.loss_sum, self.loss_n = 0.0, 0
        self.checkpoint()
        if done < self.cfg.num_updates:
            self.save_train_state()

    def save_train_state(self) -> None:
        # Only at tests: there the loss average restarts, so the state is all there is. The
        # 2 GB replay buffer of the default size takes 2-11 s to write and sync, which
        # would be 6 % of a CPU-sized run testing every 2 minutes: after the first save of
        # this process, save only once the training since the last one is STATE_SAVE_GAP
        # times what that save took (at most ~5 % of the time goes to saving).
        now, last = time.perf_counter(), self.last_save
        if not self.writer or (last["at"] is not None
                               and now - last["at"] < STATE_SAVE_GAP * last["took"]):
            return
        save_state(self.out / TRAIN_STATE_FILE, self.state, TRAIN_STATE_FORMAT,
                   TRAIN_STATE_VERSION,
                   {"config": self.cfg.to_dict(), "rows": self.rows, "done_updates": self.done,
                    "wall_time": self.wall()})
        last["at"] = time.perf_counter()
        last["took"] = last["at"] - now

    def progress(self, total_steps: int, rate: float, resumed: bool = False) -> Progress:
        last = self.rows[-1]
        return Progress(int(self.state.env_steps), total_steps, rate, last["test_win_rate"],
                        last["test_return"], None if resumed else self.chunk_loss, resumed)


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
    run = _Pretraining(cfg, out, mesh)
    run.start(resume)
    total_steps = cfg.num_updates * cfg.steps_per_update
    if resume:
        on_progress(run.progress(total_steps, 0.0, resumed=True))
    per_test = cfg.updates_per_test
    schedule = ChunkSchedule(cfg.num_updates, per_test,
                             max(1, per_test // max(1, progress_chunks_per_test)))
    meter = RateMeter(int(run.state.env_steps))
    run_chunks(schedule, run.done, run.advance, run.at_test,
               lambda done, _: on_progress(run.progress(
                   total_steps, meter.rate(int(run.state.env_steps)))))
    if run.writer:
        plot_learning_curve(out, run.rows, f"QMIX pretraining on {cfg.scenario}")
        # The policy and curve are final; the state (GBs at the thesis size) has no use left.
        (out / TRAIN_STATE_FILE).unlink(missing_ok=True)
    rows = run.rows
    return dict(
        env_steps=int(run.state.env_steps), wall_time=run.wall(), final=rows[-1],
        mean_last3_win_rate=float(np.mean([r["test_win_rate"] for r in rows[-3:]])),
        policy=str(out / POLICY_FILE),
    )
