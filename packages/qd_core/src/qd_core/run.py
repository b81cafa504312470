"""A MAP-Elites run on disk: start, compiled chunks, checkpoints, resume.

Files in the run directory (all written atomically):
  config.json              the resolved EvolveConfig and the seed policies used
  metrics.csv              iteration, env_steps, coverage, max_fitness, qd_score, wall_time
  repertoire.safetensors   the grid of elites (see repertoire.py; `load_repertoire`)
  run_state.safetensors    everything needed to resume (repertoire, emitter state, replay
                           buffer, PRNG key, iteration, metrics), every `checkpoint_every`
  heatmap.png, curves.png  fitness over the grid; coverage, max fitness, QD score vs env steps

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
from qd_core.plots import plot_curves, plot_heatmap
from qd_core.repertoire import (
    REPERTOIRE_FILE, RUN_STATE_FILE, RepertoireError, load_repertoire, load_run_state,
    read_run_state_info, save_repertoire, save_run_state,
)
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint, policy_files
from smax_runtime.devices import is_writer, to_mesh
from smax_runtime.fileio import atomic_write_csv, atomic_write_text
from qmix_rl.config import NetworkConfig
from smax_runtime.memory import release_free_memory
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
    """What is left to use when the run state cannot be: the last repertoire, if intact."""
    try:
        load_repertoire(out)
    except RepertoireError:
        return "No intact repertoire is left in the run either; start again with --overwrite."
    return (f"The repertoire of the last checkpoint, {out / REPERTOIRE_FILE}, is intact: "
            f"re-evaluate or export its elites, or start the run again with --overwrite.")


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
    start = time.perf_counter()
    cfg = cfg.resolved()  # config.json records what "auto" meant here
    ev = make_evolution(cfg, mesh)
    spec = ev.team_env.spec
    cfg.validate(spec.max_steps)
    per_iteration = cfg.env_steps_per_iteration(spec.max_steps)
    total = cfg.total_iterations(spec.max_steps)
    key_shape = jax.eval_shape(lambda: jax.random.PRNGKey(0))

    if resume:
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct((1, *x.shape), x.dtype),
                           jax.eval_shape(ev.nets.init, key_shape))
        repertoire_t, emitter_t, _ = jax.eval_shape(ev.init, one, key_shape)
        # Compiled before the state is loaded (see compile_chunks), and only if a chunk is
        # left to run: resuming a complete run (as `qd run --resume` does) costs no compile.
        if read_run_state_info(out / RUN_STATE_FILE)["iteration"] < total:
            run_chunk = compile_chunks(ev, repertoire_t, emitter_t, key_shape)
        template = {"repertoire": repertoire_t, "emitter_state": emitter_t, "key": key_shape}
        try:
            state, info = load_run_state(out / RUN_STATE_FILE, template)
        except RepertoireError as e:
            raise RepertoireError(f"cannot resume: {e}. {_fallback(out)}") from None
        state = to_mesh(state, ev.mesh)
        repertoire, emitter_state, key = (state[k] for k in ("repertoire", "emitter_state", "key"))
        iteration, rows, wall_offset = info["iteration"], info["metrics"], info["wall_time"]
        seed_refs = info.get("seed_policies", [])
    else:
        k_population, k_init, key = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
        population = initial_population(ev.nets, cfg.random_init, seeds, k_population)
        population, k_init, key = to_mesh((population, k_init, key), ev.mesh)
        repertoire_t, emitter_t, _ = jax.eval_shape(ev.init, population, k_init)
        run_chunk = compile_chunks(ev, repertoire_t, emitter_t, key)
        repertoire, emitter_state, m = ev.init(population, k_init)
        release_free_memory()  # what compiling `init` freed
        iteration, wall_offset = 0, 0.0
        rows = [dict(iteration=0, env_steps=0, **{k: float(m[k]) for k in METRIC_NAMES},
                     wall_time=round(time.perf_counter() - start, 3))]
    run_config = {"evolve": cfg.to_dict(), "seed_policies": list(seed_refs)}
    writer = is_writer()
    if writer:
        atomic_write_text(out / CONFIG_FILE, json.dumps(run_config, indent=2) + "\n")

    def wall() -> float:
        return round(wall_offset + time.perf_counter() - start, 3)

    def checkpoint() -> None:
        if not writer:
            return
        save_run_state(out / RUN_STATE_FILE,
                       {"repertoire": repertoire, "emitter_state": emitter_state, "key": key},
                       {"iteration": iteration, "metrics": rows, "wall_time": wall(),
                        "seed_policies": list(seed_refs)})
        save_repertoire(out / REPERTOIRE_FILE, repertoire, spec, cfg.network, run_config)
        write_metrics(out, rows)

    title = f"MAP-Elites on {cfg.scenario}"

    def figures() -> None:
        if not writer:
            return
        plot_heatmap(out / "heatmap.png", np.asarray(repertoire.fitnesses),
                     f"{title}: fitness of the elites, iteration {iteration}")
        plot_curves(out / "curves.png", rows, title)

    if not resume:
        checkpoint()
    write_metrics(out, rows)
    started_at, start_iteration = time.perf_counter(), iteration
    while iteration < total:
        next_checkpoint = (iteration // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        n = min(cfg.chunk_iterations, next_checkpoint - iteration, total - iteration)
        repertoire, emitter_state, key, metrics = run_chunk(repertoire, emitter_state, key, n,
                                                             iteration)
        metrics = {k: np.asarray(v)[:n] for k, v in metrics.items()}
        now = wall()
        for i in range(n):
            it = iteration + i + 1
            rows.append(dict(iteration=it, env_steps=it * per_iteration,
                             **{k: float(metrics[k][i]) for k in METRIC_NAMES}, wall_time=now))
        iteration += n
        due = iteration % cfg.checkpoint_every == 0 or iteration == total
        if due:
            checkpoint()
            figures()
        else:
            write_metrics(out, rows)
        t = time.perf_counter()
        rate = (iteration - start_iteration) * per_iteration / max(t - started_at, 1e-9)
        last = rows[-1]
        on_progress(EvolveProgress(iteration, total, iteration * per_iteration,
                                   total * per_iteration, rate, last["coverage"],
                                   last["max_fitness"], last["qd_score"], due and writer))
    if writer and not (out / "heatmap.png").exists():
        figures()  # a run that needed no chunk (resumed when already complete)
    return dict(iteration=iteration, env_steps=iteration * per_iteration, wall_time=wall(),
                final=rows[-1], repertoire=str(out / REPERTOIRE_FILE))


__all__ = ["run_evolution", "load_seed_policies", "read_run_config", "EvolveProgress",
           "CheckpointError", "RepertoireError"]
