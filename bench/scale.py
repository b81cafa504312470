"""Env steps/s of pretraining and of MAP-Elites on 1, 2 and 4 devices.

Each device count runs in its own process. On a CPU machine the host is split into that many
devices with XLA's `--xla_force_host_platform_device_count`: the same cores shared by more
devices, so these figures test the code path and say nothing about speed. On a machine with
that many GPUs they are the real figures.

    uv run python bench/scale.py [--devices 1 2 4] [--size cpu|gpu|thesis]

Sizes (batch sizes are multiples of 4, so that every count splits them):
  cpu     hidden 64; evolve 8 offspring (4 PG) x 16 envs; pretrain 16 envs, minibatch 32
  gpu     hidden 256; evolve 64 offspring (8 PG) x 64 envs, no packing (the `gpu` preset);
          pretrain 128 envs, minibatch 128
  thesis  the thesis' evolve (hidden 256, 5 offspring (3 PG) x 16 envs) on one device, and
          the time 1e8 of its env steps would take; pretrain as in the thesis (16 envs)

Compilation is excluded: each loop is compiled and run once before it is timed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace

SIZES = {
    "cpu": dict(hidden=64, pg=4, ga=4, envs=16, packing=True, pre_envs=16, pre_batch=32,
                pre_gradient_steps=2),
    "gpu": dict(hidden=256, pg=8, ga=56, envs=64, packing=False, pre_envs=128, pre_batch=128,
                pre_gradient_steps=8),
    "thesis": dict(hidden=256, pg=3, ga=2, envs=16, packing=True, pre_envs=16, pre_batch=32,
                   pre_gradient_steps=8),
}


def measure(devices: int, size: str, iterations: int, updates: int) -> dict:
    """In a process whose devices are set up: time both loops on a mesh of `devices`."""
    import jax

    from qd_core.config import EmitterConfig, EvolveConfig
    from qd_core.evolve import compile_chunks, initial_population, make_evolution
    from qmix_rl.config import NetworkConfig, PretrainConfig
    from smax_runtime.devices import make_mesh, to_mesh
    from smax_runtime.env import TeamEnv
    from qmix_rl.networks import TeamNetworks
    from qmix_rl.train import compile_updates, make_pretrainer

    s = SIZES[size]
    mesh = make_mesh(devices)
    network = NetworkConfig(hidden_size=s["hidden"])
    cfg = EvolveConfig(
        num_envs=s["envs"], random_init=s["pg"] + s["ga"], chunk_iterations=iterations,
        network=network,
        emitter=EmitterConfig(pg_offspring=s["pg"], ga_offspring=s["ga"],
                              pack_shares=EmitterConfig.pack_shares if s["packing"] else ()),
    )
    ev = make_evolution(cfg, mesh)
    population = initial_population(ev.nets, cfg.random_init, [], jax.random.PRNGKey(1))
    population, k_init, key = to_mesh((population, jax.random.PRNGKey(0),
                                       jax.random.PRNGKey(2)), mesh)
    shapes = jax.eval_shape(ev.init, population, k_init)
    run_chunk = compile_chunks(ev, shapes[0], shapes[1], key)
    repertoire, emitter_state, _ = ev.init(population, k_init)
    repertoire, emitter_state, key, _ = jax.block_until_ready(
        run_chunk(repertoire, emitter_state, key, iterations, 0))  # warm-up
    start = time.perf_counter()
    jax.block_until_ready(run_chunk(repertoire, emitter_state, key, iterations,
                                    iterations))
    evolve_s = (time.perf_counter() - start) / iterations
    evolve_steps = cfg.env_steps_per_iteration(ev.team_env.spec.max_steps)
    del repertoire, emitter_state

    pre = replace(PretrainConfig(), num_envs=s["pre_envs"], batch_size=s["pre_batch"],
                  gradient_steps=s["pre_gradient_steps"], network=network,
                  train_matmul_dtype="float32").resolved()
    team_env = TeamEnv(pre.scenario)
    nets = TeamNetworks(team_env.spec, pre.network, pre.train_matmul_dtype)
    trainer = make_pretrainer(pre, team_env, nets, mesh)
    k = to_mesh(jax.random.PRNGKey(0), mesh)
    run_updates = compile_updates(trainer, jax.eval_shape(trainer.init, k))
    state = trainer.init(k)
    # learning_starts passes within the warm-up, so the timed updates all take gradient steps
    warm = max(updates, -(-pre.learning_starts // pre.steps_per_update) + 1)
    state, _ = jax.block_until_ready(run_updates(state, warm))
    start = time.perf_counter()
    state, _ = jax.block_until_ready(run_updates(state, updates))
    pretrain_s = (time.perf_counter() - start) / updates
    return dict(devices=mesh.size, platform=mesh.devices.flat[0].platform,
                evolve_steps_per_s=evolve_steps / evolve_s, evolve_s_per_iteration=evolve_s,
                pretrain_steps_per_s=pre.steps_per_update / pretrain_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--size", choices=sorted(SIZES), default="cpu")
    ap.add_argument("--iterations", type=int, default=3, help="Timed MAP-Elites iterations.")
    ap.add_argument("--updates", type=int, default=10, help="Timed pretraining updates.")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker is not None:
        print(json.dumps(measure(a.worker, a.size, a.iterations, a.updates)))
        return

    import jax  # only to list the devices present; each worker starts its own JAX

    gpus = [d for d in jax.devices() if d.platform != "cpu"]
    print(f"machine: {len(gpus)} GPU(s) {gpus[0].device_kind if gpus else ''}, size {a.size}; "
          f"{'real devices' if gpus else 'CPU split into N host devices (tests the code, not speed)'}")
    rows = []
    for n in a.devices:
        env = dict(os.environ)
        if not gpus:
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                                f" --xla_force_host_platform_device_count={n}").strip()
        elif n > len(gpus):
            print(f"{n} devices: only {len(gpus)} GPU(s) present; skipped")
            continue
        done = subprocess.run([sys.executable, __file__, "--worker", str(n), "--size", a.size,
                               "--iterations", str(a.iterations), "--updates", str(a.updates)],
                              env=env, capture_output=True, text=True)
        if done.returncode:
            print(f"{n} devices failed:\n{done.stderr[-3000:]}")
            continue
        r = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"{r['devices']} {r['platform']} device(s): evolve {r['evolve_steps_per_s']:,.0f} "
              f"env steps/s ({r['evolve_s_per_iteration']:.2f} s per iteration), pretrain "
              f"{r['pretrain_steps_per_s']:,.0f} env steps/s", flush=True)
    if a.size == "thesis" and rows:
        hours = 1e8 / rows[0]["evolve_steps_per_s"] / 3600
        print(f"1e8 evolve env steps of the thesis' configuration on {rows[0]['devices']} "
              f"device(s): {hours:.1f} h")


if __name__ == "__main__":
    main()
