"""Seconds per MAP-Elites iteration, env steps/s, where the time goes, and peak memory.

Default: the thesis' final configuration (2s3z, hidden 256, mixer 16/64, 16 scoring envs,
batch 5 = 3 PG offspring x 10 gradient steps on 32-episode minibatches + 2 Iso+LineDD),
seeded with random teams and a replay buffer of `--buffer-episodes` episodes. Compilation
is reported separately and excluded from the rates. The process follows `qd evolve`'s order
(compile, then allocate the run state), so its peak memory is the CLI's, checkpoints aside.

Gradient steps pack the minibatch's episodes (qmix_rl.packing), so their cost follows episode
lengths: random teams' episodes are short. `--replay-from RUN_DIR` fills the buffer with the
episodes of another run's `run_state.safetensors` (any network size) for a realistic mix;
only runs with PG offspring keep episodes (e.g. `qd evolve --seed-policy builtin:2s3z`, the
CLI's defaults), not the demo and `hour` presets.

    uv run python bench/evolve_throughput.py [--hidden-size 64] [--iterations 5]
        [--replay-from runs/evo] [--no-packing] [--matmul-dtype bfloat16]
        [--pg-aim neighbours]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors import safe_open

from qd_core.config import EmitterConfig, EvolveConfig
from qd_core.emitters import QmixPGEmitter
from qd_core.evolve import compile_chunks, initial_population, make_evolution
from qd_core.grid import GRID_SHAPE
from qd_core.repertoire import RUN_STATE_FILE
from qmix_rl.config import NetworkConfig
from smax_runtime.memory import release_free_memory
from qmix_rl.packing import fits, packed_levels
from qmix_rl.replay import Segment, add, sample
from timing import timed_in_one_call


_E = EmitterConfig()  # the defaults are the configs' own

def peak_gib() -> float:
    """Peak resident memory so far (Linux's VmHWM, which `reset_peak` can lower)."""
    try:
        with open("/proc/self/status") as f:
            line = next(x for x in f if x.startswith("VmHWM:"))
        return int(line.split()[1]) / 2**20
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def fill_buffer(run_dir: Path, buffer, chunk: int = 250):
    """`buffer`, emptied and refilled with the episodes stored in another run's
    `run_state.safetensors` (any network size: the GRU's stored hidden states are zeroed), read
    a slice at a time so that loading does not raise the peak memory a bench reports. The
    buffer is donated: it is overwritten in place rather than a second one allocated."""
    prefix = "['emitter_state'].emitter_states[0].buffer."
    buffer = buffer._replace(position=jnp.int32(0), size=jnp.int32(0))
    add_in_place = jax.jit(add, donate_argnums=0)
    with safe_open(str(run_dir / RUN_STATE_FILE), framework="numpy") as f:
        if prefix + "size" not in f.keys():
            # Runs without PG offspring (the demo and `hour` presets) keep no episodes.
            raise SystemExit(f"{run_dir / RUN_STATE_FILE} holds no replay buffer: give a run "
                             "with PG offspring (--pg-offspring 1 or more)")
        n = min(buffer.capacity, int(f.get_tensor(prefix + "size")))
        for start in range(0, n, chunk):
            part = slice(start, min(start + chunk, n))
            fields = {name: jnp.asarray(f.get_slice(prefix + "data." + name)[part])
                      for name in Segment._fields if name != "hidden"}
            hidden = jnp.zeros((part.stop - part.start, *buffer.data.hidden.shape[1:]))
            buffer = add_in_place(buffer, Segment(**fields, hidden=hidden))
    return buffer


def replay_from(run_dir: Path, emitter_state):
    """The emitter state with its buffer holding another run's stored episodes."""
    pg = emitter_state.emitter_states[0]
    return emitter_state.replace(emitter_states=(pg.replace(buffer=fill_buffer(run_dir, pg.buffer)),
                                                 *emitter_state.emitter_states[1:]))


def level_usage(buffer, levels, batch: int, draws: int = 100) -> list[float]:
    """Share of random minibatches that pack at each level (last: unpacked)."""
    minibatches = sample(buffer, jax.random.PRNGKey(7), (draws, batch))
    fit = jax.vmap(lambda b: jnp.stack([fits(b, lv) for lv in levels] + [jnp.bool_(True)]))(
        minibatches)
    chosen = np.asarray(jnp.argmax(fit, axis=1))
    return [float(np.mean(chosen == i)) for i in range(len(levels) + 1)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hidden-size", type=int, default=NetworkConfig().hidden_size)
    ap.add_argument("--num-envs", type=int, default=EvolveConfig().num_envs)
    ap.add_argument("--pg-offspring", type=int, default=_E.pg_offspring)
    ap.add_argument("--ga-offspring", type=int, default=_E.ga_offspring)
    ap.add_argument("--gradient-steps", type=int, default=_E.gradient_steps)
    ap.add_argument("--minibatch-episodes", type=int, default=_E.minibatch_episodes)
    ap.add_argument("--buffer-episodes", type=int, default=_E.buffer_episodes)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--replay-from", type=Path, default=None)
    ap.add_argument("--no-packing", action="store_true")
    ap.add_argument("--pg-aim", default="return", choices=("return", "neighbours"))
    ap.add_argument("--matmul-dtype", default="float32", choices=("float32", "bfloat16"))
    a = ap.parse_args()
    cfg = EvolveConfig(
        num_envs=a.num_envs, random_init=5, chunk_iterations=a.iterations,
        network=NetworkConfig(hidden_size=a.hidden_size),
        emitter=EmitterConfig(pg_offspring=a.pg_offspring, ga_offspring=a.ga_offspring,
                              gradient_steps=a.gradient_steps,
                              minibatch_episodes=a.minibatch_episodes,
                              buffer_episodes=a.buffer_episodes,
                              pack_shares=() if a.no_packing else EmitterConfig.pack_shares,
                              train_matmul_dtype=a.matmul_dtype, pg_aim=a.pg_aim),
    )
    ev = make_evolution(cfg)
    population = initial_population(ev.nets, cfg.random_init, [], jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    t0 = time.perf_counter()
    shapes = jax.eval_shape(ev.init, population, jax.random.PRNGKey(0))
    run_chunk = compile_chunks(ev, shapes[0], shapes[1], key)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    repertoire, emitter_state, _ = jax.block_until_ready(ev.init(population, jax.random.PRNGKey(0)))
    release_free_memory()
    t_init = time.perf_counter() - t0
    if a.replay_from:
        peak_before = peak_gib()
        emitter_state = replay_from(a.replay_from, emitter_state)
        reset_peak()  # the mapped file's pages are not the loop's memory

    t0 = time.perf_counter()
    repertoire, emitter_state, key, _ = jax.block_until_ready(
        run_chunk(repertoire, emitter_state, key, 1, 0))
    t_first = time.perf_counter() - t0  # one iteration, warming up

    t0 = time.perf_counter()
    repertoire, emitter_state, key, m = jax.block_until_ready(
        run_chunk(repertoire, emitter_state, key, a.iterations, 1))
    per_iteration = (time.perf_counter() - t0) / a.iterations
    rss_loop = max(peak_gib(), peak_before if a.replay_from else 0.0)  # the loop alone
    buffer = emitter_state.emitter_states[0].buffer
    levels = packed_levels(a.minibatch_episodes, ev.team_env.spec.max_steps, cfg.emitter.pack_shares)
    usage = level_usage(buffer, levels, a.minibatch_episodes)

    # Where the time goes: the PG offspring alone, and scoring the whole batch alone.
    pg_state = emitter_state.emitter_states[0]
    example = jax.tree.map(lambda x: x[0], pg_state.buffer.data)
    pg = QmixPGEmitter(cfg.emitter, ev.nets, cfg.loss, example, ev.mesh, GRID_SHAPE)
    t_pg = timed_in_one_call(pg.emit, (repertoire, pg_state), key)
    batch = jax.tree.map(lambda x: x[: cfg.emitter.batch_size], repertoire.genotypes)
    t_score = timed_in_one_call(ev.score, (batch,), key)

    steps = cfg.env_steps_per_iteration(ev.team_env.spec.max_steps)
    rss = peak_gib()
    print(f"config: hidden {a.hidden_size}, {a.num_envs} envs, batch {cfg.emitter.batch_size} "
          f"({a.pg_offspring} PG x {a.gradient_steps} steps x {a.minibatch_episodes} episodes), "
          f"buffer {a.buffer_episodes} episodes, {a.matmul_dtype} matmuls, packing "
          f"{'off' if a.no_packing else 'on'}, PG aim {a.pg_aim}; devices {jax.devices()}")
    print(f"compile the chunk: {t_compile:.1f} s; init (compile + score initial population): "
          f"{t_init:.1f} s; first iteration {t_first:.1f} s")
    lengths = np.asarray(buffer.data.valid[: int(buffer.size)].sum(axis=1))
    print(f"replay: {int(buffer.size)} episodes"
          f"{f' from {a.replay_from}' if a.replay_from else ''}, mean length "
          f"{lengths.mean():.1f} of {ev.team_env.spec.max_steps} steps")
    packed = [f"{lv.lanes}x{lv.lane_steps} steps: {share:.0%}" for lv, share in zip(levels, usage)]
    print("minibatches packed at " + ", ".join([*packed, f"unpacked: {usage[-1]:.0%}"]))
    print(f"per iteration: {per_iteration:.2f} s  ->  {steps / per_iteration:,.0f} env steps/s "
          f"({steps:,} env steps per iteration, the thesis' count)")
    # GFLOP/s from an analytic count (XLA's cost analysis counts a loop body once): agent-net
    # matmuls over the steps of the shapes actually run, online forward + backward (3x) plus
    # the target's forward (1x); the mixer is negligible.
    spec, h = ev.team_env.spec, a.hidden_size
    per_step = 2 * spec.num_agents * (spec.obs_size * h + 2 * h * 3 * h + h * spec.num_actions)
    shapes = [lv.lanes * lv.lane_steps for lv in levels] + [a.minibatch_episodes * spec.max_steps]
    steps_per_minibatch = sum(u * n for u, n in zip(usage, shapes))
    flops = a.pg_offspring * a.gradient_steps * 4 * per_step * steps_per_minibatch
    print(f"  PG offspring ({a.pg_offspring} x {a.gradient_steps} gradient steps): {t_pg:.2f} s, "
          f"{flops / t_pg / 1e9:.0f} GFLOP/s on {steps_per_minibatch:,.0f} lane steps per "
          f"minibatch (unpacked: {shapes[-1]:,})")
    print(f"  scoring {cfg.emitter.batch_size} x {a.num_envs} episodes: {t_score:.2f} s")
    print(f"  rest (GA, buffer insert, repertoire; by difference, so it carries the timing "
          f"noise): {per_iteration - t_pg - t_score:.2f} s")
    print(f"coverage after {a.iterations + 1} iterations: {float(m['coverage'][-1]):.0f}%")
    print(f"peak resident memory: {rss_loop:.2f} GiB after the loop, {rss:.2f} GiB at the end "
          f"(the breakdown compiles and runs extra copies)")


if __name__ == "__main__":
    main()
