"""Env steps/s of the shaped seeds' training loop (qd_core.shaping), K seeds at once: one
after another in one program (`lax.map`, what `qd seeds` and `qd grow` run) against all
vmapped, and one seed alone. Compilation is excluded (one warm-up chunk first); the two
ways alternate in one process, so that both see the same CPU.

    uv run python bench/seed_throughput.py [--seeds 4] [--updates 20] [--rounds 2]

The seeds' recipe is `qd_core.config.seed_pretrain_defaults` (16 envs, 2 gradient steps per
update), from `builtin:2s3z`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import jax

from qd_core.config import SeedsConfig
from qd_core.shaping import ShapedTeamEnv, make_seed_trainer
from qmix_rl.checkpoint import load_policy_checkpoint
from qmix_rl.networks import TeamNetworks
from qmix_rl.train import make_pretrainer
from smax_runtime.devices import make_mesh
from smax_runtime.env import TeamEnv


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    base = load_policy_checkpoint("builtin:2s3z")
    cfg = SeedsConfig(targets=(0.3,) * a.seeds)
    # learning_starts 0: every timed update takes its gradient steps, as most of a run's do.
    cfg = replace(cfg, train=replace(cfg.train, scenario=base.spec.scenario, network=base.network,
                                     learning_starts=0).resolved())
    nets = TeamNetworks(TeamEnv(cfg.train.scenario).spec, cfg.train.network,
                        cfg.train.train_matmul_dtype)
    trainer = make_seed_trainer(cfg, nets)  # lax.map over the seeds
    inner = make_pretrainer(cfg.train, ShapedTeamEnv(cfg.train.scenario), nets, make_mesh(1))
    vmapped = jax.jit(lambda states, n: jax.vmap(inner.run_updates, in_axes=(0, None))(states, n))
    one = replace(cfg, targets=(0.3,))
    single = make_seed_trainer(one, nets)

    ways = {"one after another (lax.map)": (trainer.run_updates, a.seeds, trainer),
            "vmapped": (vmapped, a.seeds, trainer),
            "one seed alone": (single.run_updates, 1, single)}
    states = {}
    for name, (run, _, owner) in ways.items():
        s = owner.init(jax.random.PRNGKey(0), base.params)
        s, _ = run(s, 1)  # compiles
        states[name] = jax.block_until_ready(s)
    rates: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(a.rounds):
        for name, (run, k, _) in ways.items():
            start = time.perf_counter()
            states[name], _ = run(states[name], a.updates)
            jax.block_until_ready(states[name])
            rates[name].append(cfg.train.steps_per_update * k * a.updates
                               / (time.perf_counter() - start))
    print(f"{a.seeds} seeds, {cfg.train.num_envs} envs and {cfg.train.gradient_steps} gradient "
          f"steps per update each, {a.updates} updates per timing, {a.rounds} rounds")
    for name, r in rates.items():
        print(f"  {name:<30} {' '.join(f'{x:,.0f}' for x in r)} env steps/s over all seeds")


if __name__ == "__main__":
    main()
