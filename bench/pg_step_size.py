"""How far one PG offspring lands from its parent, per learning rate of the PG emitter.

Takes a finished run's best elites as parents and its replay buffer as their data (a run
with PG offspring: the demo and `hour` presets have none and keep no replay buffer), trains one
offspring of each at every `--learning-rate` (the same minibatches and keys for all rates,
the run's other emitter settings, tau included), and plays parents and offspring on the same
`--envs` fresh envs. Prints, per rate, how far the weights moved, how far the behaviour
moved, how often the offspring lands in another cell, and what it does to the win rate.

    uv run python bench/pg_step_size.py --run runs/evo [--parents 16] [--envs 256]
        [--learning-rate 5e-5 --learning-rate 5e-4 ...]
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evolve_throughput import fill_buffer
from qd_core.emitters import QmixPGEmitter, episode_segment_example
from qd_core.grid import GRID_SHAPE, cell_index
from qd_core.repertoire import REPERTOIRE_FILE, load_repertoire
from qd_core.run import read_run_config
from qd_core.scoring import descriptors_from_stats, fitness_from_stats, measured_rollout
from smax_runtime.devices import make_mesh
from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks
from qmix_rl.replay import half_precision, init_buffer

DEFAULT_RATES = (5e-5, 5e-4, 3e-3, 1e-2)


def offspring(emitter: QmixPGEmitter, buffer, parents, keys):
    """One PG offspring of each parent, one after another as the emitter trains them (its
    docstring says why not vmapped)."""
    return jax.jit(lambda ps, ks: jax.lax.map(
        lambda pk: emitter.improve(pk[0], buffer, pk[1]), (ps, ks)))(parents, keys)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, required=True, help="a run's evolve directory")
    ap.add_argument("--parents", type=int, default=16, help="the best elites by stored fitness")
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--learning-rate", type=float, action="append")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rates = a.learning_rate or DEFAULT_RATES

    rep = load_repertoire(a.run / REPERTOIRE_FILE)
    cfg, _ = read_run_config(a.run)
    team_env = TeamEnv(rep.spec.scenario)
    nets = TeamNetworks(team_env.spec, rep.network)
    cells = [int(c) for c in rep.cells()[: a.parents]]
    parents = jax.tree.map(lambda x: jnp.asarray(x[np.asarray(cells)]), rep.genotypes)

    example = episode_segment_example(team_env, nets, cfg.network.hidden_size)
    buffer = fill_buffer(a.run, init_buffer(half_precision(example), cfg.emitter.buffer_episodes))
    print(f"{len(cells)} parents (cells {', '.join(map(str, cells))}), {int(buffer.size)} "
          f"replayed episodes from {a.run}; emitter: {cfg.emitter.gradient_steps} steps, tau "
          f"{cfg.emitter.tau}, PG aim {cfg.emitter.pg_aim} (trained toward return here); "
          f"{a.envs} envs per team")

    key = jax.random.PRNGKey(a.seed)
    train_keys = jax.random.split(jax.random.fold_in(key, 1), len(cells))
    play_key = jax.random.fold_in(key, 2)  # every team plays the same envs

    @jax.jit
    def play(teams):
        stats = jax.vmap(lambda p: measured_rollout(team_env, nets, p, play_key, a.envs).stats)(teams)
        return (jnp.mean(stats.won, axis=-1), fitness_from_stats(stats, team_env.spec.num_agents),
                descriptors_from_stats(stats))

    won0, fit0, desc0 = jax.device_get(play(parents))
    cell0 = np.asarray(cell_index(desc0))
    print(f"parents: win rate {100 * won0.mean():.1f} % (mean), fitness {fit0.mean():.3f}")
    print("learning rate | max / RMS weight change | |d movement share| | |d spread| | "
          "other cell | win rate | d win rate (min, max) | d fitness")
    for lr in rates:
        emitter = QmixPGEmitter(replace(cfg.emitter, learning_rate=lr, pg_aim="return"), nets,
                                cfg.loss, example, make_mesh(1), GRID_SHAPE)
        children = offspring(emitter, buffer, parents, train_keys)
        moved = [np.abs(np.asarray(c) - np.asarray(p)).reshape(len(cells), -1)
                 for c, p in zip(jax.tree.leaves(children), jax.tree.leaves(parents))]
        moved = np.concatenate(moved, axis=1)
        won, fit, desc = jax.device_get(play(children))
        d_won = won - won0
        print(f"{lr:g} | {moved.max(axis=1).mean():.1e} / {np.sqrt((moved ** 2).mean()):.1e} | "
              f"{np.abs(desc[:, 0] - desc0[:, 0]).mean():.3f} | "
              f"{np.abs(desc[:, 1] - desc0[:, 1]).mean():.3f} | "
              f"{np.mean(np.asarray(cell_index(desc)) != cell0):.0%} | "
              f"{100 * won.mean():.1f} % | {100 * d_won.mean():+.1f} ({100 * d_won.min():+.1f}, "
              f"{100 * d_won.max():+.1f}) | {(fit - fit0).mean():+.3f}")


if __name__ == "__main__":
    main()
