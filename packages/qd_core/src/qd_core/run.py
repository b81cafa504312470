"""A MAP-Elites run on disk: start, compiled chunks, checkpoints, resume.

Files in the run directory (all written atomically):
  config.json              the resolved EvolveConfig and the seed policies used
  metrics.csv              iteration, env_steps, coverage, max_fitness, qd_score, wall_time
  repertoire.safetensors   the grid of elites (see repertoire.py; `load_repertoire`)
  run_state.safetensors    everything needed to resume (repertoire, emitter state, replay
                           buffer, PRNG key, iteration, metrics), every `checkpoint_every`
  heatmap.png, curves.png  fitness over the grid; coverage, max fitness, QD score vs env steps
  placement.csv            with `placement_envs`: every elite and seed policy on the fresh
                           battles that placed them (qd_core.placement); the repertoire is
                           then one team per cell where they play, written when the run ends

Resuming from `run_state.safetensors` replays the same PRNG stream from the saved key, so a
killed and resumed run ends with the same repertoire as an uninterrupted one, on any number
of devices. In a multi-process run every process computes, only process 0 writes, and every
process reads the run directory, which must be on a file system they share.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh

from qd_core.config import EvolveConfig
from qd_core.evolve import METRIC_NAMES, compile_chunks, initial_population, make_evolution
from qd_core.grid import grid_shape
from qd_core.plots import grid_axes, plot_curves, plot_heatmap
from qd_core.repertoire import (
    REPERTOIRE_FILE, RUN_STATE_FILE, RepertoireError, load_repertoire, load_run_state,
    read_run_state_info, save_repertoire, save_run_state,
)
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint, policy_files
from smax_runtime.devices import is_writer, to_mesh
from smax_runtime.fileio import atomic_write_csv
from qmix_rl.config import NetworkConfig
from smax_runtime.memory import release_free_memory
from smax_runtime.runloop import (
    ChunkSchedule, RateMeter, fallback_advice, load_for_resume, run_chunks, write_run_config,
)
from qmix_rl.networks import TeamParams

CONFIG_FILE = "config.json"
METRICS_COLUMNS = ("iteration", "env_steps", *METRIC_NAMES, "wall_time")


@dataclass
class EvolveProgress:
    iteration: int
    total_iterations: int
    env_steps: int
    total_steps: int
    steps_per_second: float  # averaged since this call started evolving, checkpoints included
    coverage: float
    max_fitness: float
    qd_score: float
    checkpointed: bool  # this process saved the run state (only process 0 writes)


def load_seed_policies(refs: Sequence[str], scenario: str,
                       network: Optional[NetworkConfig] = None
                       ) -> tuple[list[TeamParams], Optional[NetworkConfig]]:
    """Load and check seed checkpoints (paths, `builtin:<scenario>`, or directories of a
    `qd pretrain` or `qd seeds` run: see qmix_rl's `policy_files`). The first one fixes the
    network sizes unless `network` is given; every one must match them and the scenario.
    Raises qmix_rl's CheckpointError with the reason."""
    params = []
    for ref in refs:
        for path in policy_files(ref):
            ckpt = load_policy_checkpoint(path, scenario=scenario, network=network)
            network = ckpt.network
            params.append(ckpt.params)
    return params, network


def seeds_and_network(refs: Sequence[str], scenario: str, sizes: dict[str, int]
                      ) -> tuple[list[TeamParams], NetworkConfig]:
    """The seed teams `refs` name and the network every genotype of the run has: the seeds'
    own sizes, which fix it (a size in `sizes` that differs is a ValueError), or without
    seeds `sizes` over NetworkConfig's defaults."""
    seeds, network = load_seed_policies(refs, scenario)
    if network is not None and any(getattr(network, k) != v for k, v in sizes.items()):
        raise ValueError(f"the seed policy fixes the network sizes {network.__dict__}; drop "
                         f"the size options or pass a seed policy with sizes {sizes}")
    return seeds, network or NetworkConfig(**sizes)


def read_run_config(run_dir: Path) -> tuple[EvolveConfig, dict]:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise RepertoireError(f"{str(run_dir)!r} is not an evolve run directory (no {CONFIG_FILE})")
    try:
        raw = json.loads(path.read_text())
        return EvolveConfig.from_dict(raw["evolve"]), raw
    except (KeyError, TypeError, ValueError) as e:
        raise RepertoireError(f"{str(path)!r} is damaged: {e}") from None


def write_metrics(out: Path, rows: list[dict]) -> None:
    if is_writer():
        atomic_write_csv(out / "metrics.csv", METRICS_COLUMNS, rows)


def _fallback(out: Path) -> str:
    return fallback_advice(lambda: load_repertoire(out), RepertoireError, "repertoire",
                           "checkpoint", out / REPERTOIRE_FILE, "re-evaluate or export its elites")


class _Evolution:
    """One MAP-Elites process's state and files: the chunk, checkpoint and figures that the
    run loop (smax_runtime.runloop) calls."""

    def __init__(self, cfg: EvolveConfig, out: Path, mesh: Optional[Mesh]):
        self.begin = time.perf_counter()
        self.cfg, self.out, self.writer = cfg, out, is_writer()
        self.ev = make_evolution(cfg, mesh)
        self.spec = self.ev.team_env.spec
        cfg.validate(self.spec.max_steps)
        self.per_iteration = cfg.env_steps_per_iteration(self.spec.max_steps)
        self.total = cfg.total_iterations(self.spec.max_steps)

    def resume(self) -> None:
        ev, out = self.ev, self.out
        key_shape = jax.eval_shape(lambda: jax.random.PRNGKey(0))
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct((1, *x.shape), x.dtype),
                           jax.eval_shape(ev.nets.init, key_shape))
        repertoire_t, emitter_t, _ = jax.eval_shape(ev.init, one, key_shape)
        # Compiled before the state is loaded (see compile_chunks), and only if a chunk is
        # left to run: resuming a complete run (as `qd run --resume` does) costs no compile.
        if read_run_state_info(out / RUN_STATE_FILE)["iteration"] < self.total:
            self.run_chunk = compile_chunks(ev, repertoire_t, emitter_t, key_shape)
        template = {"repertoire": repertoire_t, "emitter_state": emitter_t, "key": key_shape}
        state, info = load_for_resume(lambda: load_run_state(out / RUN_STATE_FILE, template),
                                      RepertoireError, lambda: _fallback(out))
        state = to_mesh(state, ev.mesh)
        self.repertoire, self.emitter_state, self.key = (
            state[k] for k in ("repertoire", "emitter_state", "key"))
        self.iteration, self.rows, self.wall_offset = (info["iteration"], info["metrics"],
                                                       info["wall_time"])
        self.seed_refs = info.get("seed_policies", [])
        self._write_config()

    def start(self, seeds: Sequence[TeamParams], seed_refs: Sequence[str]) -> None:
        ev, cfg = self.ev, self.cfg
        k_population, k_init, key = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
        population = initial_population(ev.nets, cfg.random_init, seeds, k_population)
        population, k_init, key = to_mesh((population, k_init, key), ev.mesh)
        repertoire_t, emitter_t, _ = jax.eval_shape(ev.init, population, k_init)
        self.run_chunk = compile_chunks(ev, repertoire_t, emitter_t, key)
        self.repertoire, self.emitter_state, m = ev.init(population, k_init)
        self.key = key
        release_free_memory()  # what compiling `init` freed
        self.iteration, self.wall_offset = 0, 0.0
        self.rows = [dict(iteration=0, env_steps=0, **{k: float(m[k]) for k in METRIC_NAMES},
                          wall_time=round(time.perf_counter() - self.begin, 3))]
        self.seed_refs = list(seed_refs)
        self._write_config()
        self.checkpoint()

    def _write_config(self) -> None:
        self.run_config = {"evolve": self.cfg.to_dict(), "seed_policies": list(self.seed_refs)}
        write_run_config(self.out / CONFIG_FILE, self.run_config)

    def wall(self) -> float:
        return round(self.wall_offset + time.perf_counter() - self.begin, 3)

    def advance(self, n: int) -> None:
        self.repertoire, self.emitter_state, self.key, metrics = self.run_chunk(
            self.repertoire, self.emitter_state, self.key, n, self.iteration)
        metrics = {k: np.asarray(v)[:n] for k, v in metrics.items()}
        now = self.wall()
        for i in range(n):
            it = self.iteration + i + 1
            self.rows.append(dict(iteration=it, env_steps=it * self.per_iteration,
                                  **{k: float(metrics[k][i]) for k in METRIC_NAMES},
                                  wall_time=now))
        self.iteration += n

    def checkpoint(self) -> None:
        if not self.writer:
            return
        save_run_state(self.out / RUN_STATE_FILE,
                       {"repertoire": self.repertoire, "emitter_state": self.emitter_state,
                        "key": self.key},
                       {"iteration": self.iteration, "metrics": self.rows,
                        "wall_time": self.wall(), "seed_policies": list(self.seed_refs)})
        save_repertoire(self.out / REPERTOIRE_FILE, self.repertoire, self.spec,
                        self.cfg.network, self.run_config)
        write_metrics(self.out, self.rows)

    def figures(self) -> None:
        if not self.writer:
            return
        title = f"MAP-Elites on {self.cfg.scenario}"
        plot_heatmap(self.out / "heatmap.png", np.asarray(self.repertoire.fitnesses),
                     f"{title}: fitness of the elites, iteration {self.iteration}",
                     grid_axes(self.cfg.descriptors), grid_shape(self.cfg.descriptors))
        plot_curves(self.out / "curves.png", self.rows, title)

    def at_checkpoint(self, done: int) -> None:
        self.checkpoint()
        self.figures()

    def place(self) -> int:
        """Write the repertoire where the teams play (`EvolveConfig.placement_envs`): the
        elites of MAP-Elites' grid, held in memory (the file may already be a placed one),
        and the seed policies, on fresh battles; an elite that loses the cell where it plays
        stays in its stored cell if no team plays there. Returns the cells it fills."""
        from qd_core.placement import run_placement_key, write_placed_repertoire
        from qd_core.repertoire import Repertoire

        rep = jax.device_get(self.repertoire)
        archive = Repertoire(jax.tree.map(np.asarray, rep.genotypes), np.asarray(rep.fitnesses),
                             np.asarray(rep.descriptors), np.asarray(rep.centroids), self.spec,
                             self.cfg.network, self.run_config, "")
        cells = [int(c) for c in np.flatnonzero(archive.filled)]
        seeds, _ = load_seed_policies(self.seed_refs, self.cfg.scenario, self.cfg.network)
        labels = [f"cell {c}" for c in cells] + seed_labels(self.seed_refs)
        placed = write_placed_repertoire(
            self.out, [archive.elite(c) for c in cells] + list(seeds), labels,
            cells + [-1] * len(seeds), archive, self.cfg.placement_envs,
            run_placement_key(self.cfg.seed),
            f"MAP-Elites on {self.cfg.scenario}: each team where it plays "
            f"({self.cfg.placement_envs} fresh battles)", keep_stored=True)
        return int(placed.filled.sum())

    def progress(self, due: bool, rate: float) -> EvolveProgress:
        last, it, per = self.rows[-1], self.iteration, self.per_iteration
        return EvolveProgress(it, self.total, it * per, self.total * per, rate,
                              last["coverage"], last["max_fitness"], last["qd_score"],
                              due and self.writer)


def seed_labels(refs: Sequence[str]) -> list[str]:
    """One label per seed team of `refs`: the reference, numbered within a directory."""
    labels = []
    for ref in refs:
        files = policy_files(ref)
        labels += [str(ref)] if len(files) == 1 else [f"{ref} #{i}" for i in range(len(files))]
    return labels


def run_evolution(
    cfg: EvolveConfig,
    out: Path,
    seeds: Sequence[TeamParams] = (),
    seed_refs: Sequence[str] = (),
    on_progress: Callable[[EvolveProgress], None] = lambda p: None,
    resume: bool = False,
    mesh: Optional[Mesh] = None,
) -> dict:
    """Run (or with `resume`, continue) MAP-Elites into `out`, which must exist, on `mesh`
    (default: every local device). Returns a summary dict. Raises KeyboardInterrupt
    through, with the last checkpoint intact."""
    out = Path(out)
    cfg = cfg.resolved()  # config.json records what "auto" meant here
    run = _Evolution(cfg, out, mesh)
    if resume:
        run.resume()
    else:
        run.start(seeds, seed_refs)
    write_metrics(out, run.rows)
    meter = RateMeter(run.iteration, run.per_iteration)
    schedule = ChunkSchedule(run.total, cfg.checkpoint_every, cfg.chunk_iterations)

    def after_chunk(done: int, due: bool) -> None:
        if not due:
            write_metrics(out, run.rows)
        on_progress(run.progress(due, meter.rate(done)))

    run_chunks(schedule, run.iteration, run.advance, run.at_checkpoint, after_chunk)
    placed = None
    if cfg.placement_envs and run.writer:
        placed = run.place()
    elif run.writer and not (out / "heatmap.png").exists():
        run.figures()  # a run that needed no chunk (resumed when already complete)
    it = run.iteration
    return dict(iteration=it, env_steps=it * run.per_iteration, wall_time=run.wall(),
                final=run.rows[-1], repertoire=str(out / REPERTOIRE_FILE), placed_cells=placed)


__all__ = ["run_evolution", "load_seed_policies", "seeds_and_network", "read_run_config", "EvolveProgress",
           "CheckpointError", "RepertoireError"]
