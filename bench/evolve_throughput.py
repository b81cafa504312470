"""Seconds per MAP-Elites iteration, env steps/s, where the time goes, and peak memory.

Default: the thesis' final configuration (2s3z, hidden 256, mixer 16/64, 16 scoring envs,
batch 5 = 3 PG offspring x 10 gradient steps on 32-episode minibatches + 2 Iso+LineDD),
seeded with random teams and a replay buffer of `--buffer-episodes` episodes. Compilation
is reported separately and excluded from the rates.

    uv run python bench/evolve_throughput.py [--hidden-size 64] [--iterations 5]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax

from qd_core.emitters import EmitterConfig, QmixPGEmitter
from qd_core.evolve import EvolveConfig, initial_population, make_evolution
from qmix_rl.config import NetworkConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hidden-size", type=int, default=256)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument("--pg-offspring", type=int, default=3)
    ap.add_argument("--ga-offspring", type=int, default=2)
    ap.add_argument("--gradient-steps", type=int, default=10)
    ap.add_argument("--minibatch-episodes", type=int, default=32)
    ap.add_argument("--buffer-episodes", type=int, default=4000)
    ap.add_argument("--iterations", type=int, default=5)
    a = ap.parse_args()
    cfg = EvolveConfig(
        num_envs=a.num_envs, random_init=5, chunk_iterations=a.iterations,
        network=NetworkConfig(hidden_size=a.hidden_size),
        emitter=EmitterConfig(pg_offspring=a.pg_offspring, ga_offspring=a.ga_offspring,
                              gradient_steps=a.gradient_steps,
                              minibatch_episodes=a.minibatch_episodes,
                              buffer_episodes=a.buffer_episodes),
    )
    t0 = time.perf_counter()
    ev = make_evolution(cfg)
    population = initial_population(ev.nets, cfg.random_init, [], jax.random.PRNGKey(1))
    repertoire, emitter_state, _ = jax.block_until_ready(ev.init(population, jax.random.PRNGKey(0)))
    t_init = time.perf_counter() - t0
    key = jax.random.PRNGKey(2)

    t0 = time.perf_counter()
    repertoire, emitter_state, key, _ = jax.block_until_ready(
        ev.run_iterations(repertoire, emitter_state, key, 1))
    t_first = time.perf_counter() - t0  # compilation + one iteration

    t0 = time.perf_counter()
    repertoire, emitter_state, key, m = jax.block_until_ready(
        ev.run_iterations(repertoire, emitter_state, key, a.iterations))
    per_iteration = (time.perf_counter() - t0) / a.iterations
    rss_loop = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # the loop alone

    # Where the time goes: the PG offspring alone, and scoring the whole batch alone.
    pg_state = emitter_state.emitter_states[0]
    example = jax.tree.map(lambda x: x[0], pg_state.buffer.data)
    pg = QmixPGEmitter(cfg.emitter, ev.nets, cfg.loss, example)
    emit = jax.jit(pg.emit)
    jax.block_until_ready(emit(repertoire, pg_state, key))
    t0 = time.perf_counter()
    for i in range(3):
        out = emit(repertoire, pg_state, jax.random.fold_in(key, i))
    jax.block_until_ready(out)
    t_pg = (time.perf_counter() - t0) / 3

    batch = jax.tree.map(lambda x: x[: cfg.emitter.batch_size], repertoire.genotypes)
    jax.block_until_ready(ev.score(batch, key))
    t0 = time.perf_counter()
    for i in range(3):
        out = ev.score(batch, jax.random.fold_in(key, i))
    jax.block_until_ready(out)
    t_score = (time.perf_counter() - t0) / 3

    steps = cfg.env_steps_per_iteration(ev.team_env.spec.max_steps)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"config: hidden {a.hidden_size}, {a.num_envs} envs, batch {cfg.emitter.batch_size} "
          f"({a.pg_offspring} PG x {a.gradient_steps} steps x {a.minibatch_episodes} episodes), "
          f"buffer {a.buffer_episodes} episodes; devices {jax.devices()}")
    print(f"init (compile + score initial population): {t_init:.1f} s; first chunk "
          f"(compile + 1 iteration): {t_first:.1f} s")
    print(f"per iteration: {per_iteration:.2f} s  ->  {steps / per_iteration:,.0f} env steps/s "
          f"({steps:,} env steps per iteration, SPEC's count)")
    # (No GFLOP/s here: XLA's cost analysis counts a loop body once, which would understate it.)
    print(f"  PG offspring ({a.pg_offspring} x {a.gradient_steps} gradient steps): {t_pg:.2f} s")
    print(f"  scoring {cfg.emitter.batch_size} x {a.num_envs} episodes: {t_score:.2f} s")
    print(f"  rest (GA, buffer insert, repertoire): {max(per_iteration - t_pg - t_score, 0):.2f} s")
    print(f"coverage after {a.iterations + 1} iterations: {float(m['coverage'][-1]):.0f}%")
    print(f"peak resident memory: {rss_loop:.2f} GiB after the loop, {rss:.2f} GiB at the end "
          f"(the breakdown compiles and runs extra copies)")


if __name__ == "__main__":
    main()
