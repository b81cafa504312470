"""Where a shaped seed plays along its training, not only where it ends: the cells and win
rates of every seed after each `--points`-th of its training, on the same fresh battles.
What `qd grow --path-snapshots` keeps comes from this (docs/findings.md, "What a seed
passes on its way").

    uv run python bench/seed_path.py [--steps 1e6] [--points 10] [--envs 128]
        [--learning-rate LR] [--gradient-steps G] [--num-envs N]

Four seeds from `builtin:2s3z` with growth's shaping recipe (`growth_seed_defaults`), aimed
two cells away with growth's reach of 1.5: at (0.54, 0.48), (0.24, 0.78), (0.24, 0.18) and
(0.54, 0.18). `--learning-rate`, `--gradient-steps` and `--num-envs` change that recipe's
training (docs/findings.md, "A growth seed's learning rate"). Prints one line per seed and
point, then the strong cells (win rate at least `STRONG_WIN_RATE`) at the end and over the
whole path.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import jax
import numpy as np

from qd_core.config import STRONG_WIN_RATE, growth_seed_defaults
from qd_core.growth import place_teams
from qd_core.shaping import make_seed_trainer
from qmix_rl.checkpoint import load_policy_checkpoint
from qmix_rl.networks import TeamNetworks
from smax_runtime.env import TeamEnv

AIMS = [(0.535, 0.475), (0.235, 0.775), (0.235, 0.175), (0.535, 0.175)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=float, default=growth_seed_defaults().train.total_steps)
    ap.add_argument("--points", type=int, default=10)
    ap.add_argument("--envs", type=int, default=128)
    recipe = growth_seed_defaults().train
    ap.add_argument("--learning-rate", type=float, default=recipe.learning_rate)
    ap.add_argument("--gradient-steps", type=int, default=recipe.gradient_steps)
    ap.add_argument("--num-envs", type=int, default=recipe.num_envs, help="training envs")
    a = ap.parse_args()
    base = load_policy_checkpoint("builtin:2s3z")
    cfg = replace(growth_seed_defaults(), targets=tuple(x for x, _ in AIMS),
                  spread_targets=tuple(y for _, y in AIMS))
    cfg = replace(cfg, train=replace(cfg.train, total_steps=int(a.steps),
                                     learning_rate=a.learning_rate,
                                     gradient_steps=a.gradient_steps, num_envs=a.num_envs,
                                     scenario=base.spec.scenario,
                                     network=base.network).resolved())
    nets = TeamNetworks(TeamEnv(cfg.train.scenario).spec, cfg.train.network,
                        cfg.train.train_matmul_dtype)
    trainer = make_seed_trainer(cfg, nets)
    states = trainer.init(jax.random.PRNGKey(cfg.train.seed), base.params)
    chunk = max(1, trainer.num_updates // a.points)
    key = jax.random.PRNGKey(77)  # the same battles at every point
    start, done, rows = time.perf_counter(), 0, []
    while done < trainer.num_updates:
        n = min(chunk, trainer.num_updates - done)
        states, _ = trainer.run_updates(states, n)
        done += n
        teams = [jax.tree.map(lambda x, i=i: np.asarray(x[i]), states.params)
                 for i in range(len(AIMS))]
        placed = place_teams(teams, [f"seed {i}" for i in range(len(AIMS))], [-1] * len(AIMS),
                             cfg.train.scenario, cfg.train.network, a.envs, key)
        steps = done * cfg.train.steps_per_update
        for p in placed:
            rows.append((steps, p.team, p.played_cell, p.win_rate))
            print(f"{steps:>9,} steps  seed {p.team}  cell {p.played_cell:>2}  win "
                  f"{100 * p.win_rate:5.1f} %  movement share {p.descriptor[0]:.2f}  "
                  f"spread {p.descriptor[1]:.2f}", flush=True)
    last = rows[-1][0]
    end = sorted({c for s, _, c, w in rows if s == last and w >= STRONG_WIN_RATE})
    path = sorted({c for _, _, c, w in rows if w >= STRONG_WIN_RATE})
    print(f"strong cells at the end: {end}; over the path: {path}; "
          f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
