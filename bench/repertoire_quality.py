"""How many *different strong* teams an approach finds in a fixed CPU-time budget.

Runs one approach for `--budget-s` seconds of wall-clock time (seed training, when the
approach has it, included; compilation included, since a user waits for it too) and, at
`--checkpoints` evenly spaced points, re-evaluates every filled cell on `--reeval-envs` fresh
envs (the clock stops meanwhile) and prints: strong cells (re-evaluated win rate >= 80 %),
the movement-share columns and spread rows they span, their distinct tag sets, coverage and
QD score. Compare approaches back to back on the same machine, at the same budget.

An approach is its seed policies (`--seed-policy`, repeatable; default builtin:2s3z), the
offspring mix (`--batch-size`, `--pg-offspring`), the scoring envs per offspring
(`--num-envs`), the re-scoring of elites (`--rescore-every`, `--rescore-envs`), the second
scoring of offspring that would take a cell (`--confirm-envs`), where PG parents come from
(`--pg-parents`, `--frontier-fitness`), the replay
size (`--buffer-episodes`), and optionally `--train-seeds STEPS`: a `qd seeds` run from
builtin:2s3z inside the budget, its seeds added to the others. The thesis' MAP-Elites is
the default (3 PG + 2 Iso+LineDD offspring, builtin:2s3z):

    uv run python bench/repertoire_quality.py --budget-s 240
    uv run python bench/repertoire_quality.py --budget-s 240 --seed-policy builtin:2s3z_seeds \
        --seed-policy builtin:2s3z

`--compare` runs three approaches back to back, each in a process of its own at the same
`--budget-s`, and prints their last counts side by side: the thesis' MAP-Elites from
builtin:2s3z, the demo's search from the bundled seeds (the `demo` preset's [evolve] table:
its seeds, offspring mix, scoring and confirming envs) and growth from builtin:2s3z:

    uv run python bench/repertoire_quality.py --compare --budget-s 900

`--grow` measures `qd grow` from the seed policies instead (its defaults, or
`--seeds-per-round`, `--seed-steps`, `--seed-learning-rate`, `--iterations`, `--reach`,
`--consolidate-from`), with `--budget-s` as its budget, and
prints the same counts for the repertoire the run would have left had it stopped after each
round it finished (`qd_core.growth.round_repertoire`; `--reeval-every K`: every K-th round
and the last), at the run time that round ended (re-evaluated after the run, not charged):

    uv run python bench/repertoire_quality.py --grow --budget-s 5400
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from playstyle_eval.config import ReevaluationConfig
from playstyle_eval.reevaluate import reevaluate
from playstyle_eval.summary import summarize_repertoire
from playstyle_eval.tags import TagThresholds
from qd_core.config import PG_PARENTS, EmitterConfig, EvolveConfig, GrowthConfig
from qd_core.evolve import compile_chunks, initial_population, make_evolution
from qd_core.repertoire import Repertoire
from qd_core.run import load_seed_policies
from smax_runtime.memory import release_free_memory
from qd_core.config import SeedsConfig, seed_pretrain_defaults
from qd_core.shaping import run_seeds


def as_repertoire(qdax_repertoire, spec, network) -> Repertoire:
    return Repertoire(
        genotypes=jax.tree.map(np.asarray, qdax_repertoire.genotypes),
        fitness=np.asarray(qdax_repertoire.fitnesses).reshape(-1),
        descriptor=np.asarray(qdax_repertoire.descriptors),
        centroid=np.asarray(qdax_repertoire.centroids), spec=spec, network=network,
        config={}, package_version="bench")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed-policy", action="append", default=None)
    ap.add_argument("--train-seeds", type=float, default=0,
                    help="env steps per seed of a qd seeds run inside the budget (0: none)")
    ap.add_argument("--budget-s", type=float, default=240.0)
    ap.add_argument("--checkpoints", type=int, default=3)
    ap.add_argument("--reeval-envs", type=int, default=512)
    ap.add_argument("--batch-size", type=int, default=EmitterConfig().batch_size)
    ap.add_argument("--pg-offspring", type=int, default=EmitterConfig().pg_offspring)
    ap.add_argument("--random-init", type=int, default=EvolveConfig().random_init)
    ap.add_argument("--num-envs", type=int, default=EvolveConfig().num_envs, help="scoring envs per offspring")
    ap.add_argument("--rescore-every", type=int, default=0,
                    help="iterations between re-scorings of every elite (0: never)")
    ap.add_argument("--rescore-envs", type=int, default=EvolveConfig().rescore_envs)
    ap.add_argument("--confirm-envs", type=int, default=0,
                    help="envs an offspring that would take a cell is scored on again (0: never)")
    ap.add_argument("--pg-parents", choices=PG_PARENTS, default=EmitterConfig().pg_parents)
    ap.add_argument("--frontier-fitness", type=float, default=EmitterConfig().frontier_fitness)
    ap.add_argument("--buffer-episodes", type=int, default=EmitterConfig().buffer_episodes)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--grow", action="store_true", help="measure qd grow (see the docstring)")
    ap.add_argument("--seeds-per-round", type=int, default=GrowthConfig().seeds_per_round)
    ap.add_argument("--seed-steps", type=float, default=GrowthConfig().seeds.train.total_steps)
    ap.add_argument("--seed-learning-rate", type=float,
                    default=GrowthConfig().seeds.train.learning_rate)
    ap.add_argument("--iterations", type=int, default=GrowthConfig().evolve_iterations)
    ap.add_argument("--reach", type=float, default=GrowthConfig().reach,
                    help="with --grow: how far a shaping target overshoots its cell's centre")
    ap.add_argument("--reeval-every", type=int, default=1,
                    help="with --grow: re-evaluate every K-th round's repertoire (and the last)")
    ap.add_argument("--consolidate-from", type=float, default=GrowthConfig().consolidate_from)
    ap.add_argument("--compare", action="store_true",
                    help="the thesis' MAP-Elites, the demo's search and growth at one budget")
    args = ap.parse_args()
    if args.compare:
        return compare(args)
    if args.grow:
        return measure_growth(args)

    start = time.perf_counter()
    paused = 0.0  # re-evaluation time, not charged to the approach
    refs = args.seed_policy or ["builtin:2s3z"]
    if args.train_seeds:
        out = tempfile.mkdtemp(prefix="bench-seeds-")
        cfg = SeedsConfig(train=replace(seed_pretrain_defaults(), total_steps=int(args.train_seeds),
                                        seed=args.seed))
        rows = run_seeds(cfg, out)
        print(f"seeds trained in {time.perf_counter() - start:.0f} s:", flush=True)
        for r in rows:
            print(f"  target movement share {r['target_movement_share']} -> "
                  f"({r['movement_share']:.2f}, {r['ally_spread']:.2f}), test win rate "
                  f"{100 * r['test_win_rate']:.0f}%", flush=True)
        refs = [out, *refs]
    seeds, network = load_seed_policies(refs, "2s3z")
    cfg = EvolveConfig(
        total_steps=10**12, num_envs=args.num_envs, random_init=args.random_init,
        seed=args.seed, chunk_iterations=5, rescore_every=args.rescore_every,
        rescore_envs=args.rescore_envs, confirm_envs=args.confirm_envs, network=network,
        emitter=EmitterConfig(
            pg_offspring=args.pg_offspring, ga_offspring=args.batch_size - args.pg_offspring,
            buffer_episodes=args.buffer_episodes, pg_parents=args.pg_parents,
            frontier_fitness=args.frontier_fitness))
    ev = make_evolution(cfg)
    k_pop, k_init, key = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    population = initial_population(ev.nets, cfg.random_init, seeds, k_pop)
    rep_t, emit_t, _ = jax.eval_shape(ev.init, population, k_init)
    run_chunk = compile_chunks(ev, rep_t, emit_t, key)
    repertoire, emitter_state, _ = ev.init(population, k_init)
    release_free_memory()
    thresholds = TagThresholds()
    reeval = ReevaluationConfig(num_envs=args.reeval_envs)
    print(f"seeds {refs} ({len(seeds)} policies), {args.num_envs} scoring envs, batch "
          f"{args.batch_size} "
          f"({args.pg_offspring} PG, parents {args.pg_parents}), random init {args.random_init}, "
          f"re-scoring every "
          f"{args.rescore_every} it on {args.rescore_envs} envs, entrants confirmed on "
          f"{args.confirm_envs} envs, budget "
          f"{args.budget_s:.0f} s, re-evaluation on {args.reeval_envs} envs", flush=True)
    print("elapsed_s,iterations,coverage,qd_score,strong_cells,columns,rows,tag_sets", flush=True)
    iteration, marks = 0, [args.budget_s * (i + 1) / args.checkpoints
                           for i in range(args.checkpoints)]
    for mark in marks:
        while time.perf_counter() - start - paused < mark:
            repertoire, emitter_state, key, metrics = run_chunk(repertoire, emitter_state, key,
                                                                cfg.chunk_iterations, iteration)
            jax.block_until_ready(repertoire)
            iteration += cfg.chunk_iterations
        elapsed = time.perf_counter() - start - paused
        t0 = time.perf_counter()
        rep = as_repertoire(repertoire, ev.team_env.spec, network)
        cells = [int(c) for c in rep.cells()]
        table = reevaluate(rep, cells, reeval, thresholds)
        s = summarize_repertoire(table, thresholds.min_episode_share)
        paused += time.perf_counter() - t0
        coverage = 100 * len(cells) / rep.fitness.size
        qd = float(np.sum(rep.fitness[cells] + 1.0))
        print(f"{elapsed:.0f},{iteration},{coverage:.0f},{qd:.2f},{len(s.strong_cells)},"
              f"{len(s.columns)},{len(s.rows)},{len(s.tag_sets)}", flush=True)
        print(f"  {s.line()}; cells {list(s.strong_cells)}", flush=True)


# The demo preset's [evolve] keys that this script takes as options of the same name.
DEMO_KEYS = ("seed_policy", "num_envs", "confirm_envs", "batch_size", "pg_offspring",
             "random_init")


def demo_options() -> list[str]:
    """The demo preset's search as options of this script, read from the preset file."""
    import tomllib

    from qd_cli.run_cmd import resolve_preset

    evolve = tomllib.loads(resolve_preset("demo").read_text())["evolve"]
    options = []
    for key in DEMO_KEYS:
        for value in evolve[key] if isinstance(evolve[key], list) else [evolve[key]]:
            options += [f"--{key.replace('_', '-')}", str(value)]
    return options


def compare(args) -> None:
    """Each approach in its own process, one after another, at the same budget; then the
    last counts of each (the strong cells where the teams play)."""
    import subprocess
    import sys

    common = ["--budget-s", str(args.budget_s), "--reeval-envs", str(args.reeval_envs),
              "--checkpoints", str(args.checkpoints), "--seed", str(args.seed)]
    approaches = {"thesis' MAP-Elites from builtin:2s3z": [],
                  "the demo's search from the bundled seeds": demo_options(),
                  "growth from builtin:2s3z": [
                      "--grow", "--seeds-per-round", str(args.seeds_per_round), "--seed-steps",
                      str(args.seed_steps), "--seed-learning-rate", str(args.seed_learning_rate),
                      "--iterations", str(args.iterations),
                      "--consolidate-from", str(args.consolidate_from)]}
    results = {}
    for name, options in approaches.items():
        print(f"== {name}: {' '.join(options) or 'defaults'}", flush=True)
        done = subprocess.run([sys.executable, __file__, *options, *common], text=True,
                              capture_output=True)
        print(done.stdout, end="", flush=True)
        if done.returncode:
            raise SystemExit(f"{name} failed:\n{done.stderr[-3000:]}")
        lines = done.stdout.splitlines()
        last = max(i for i, line in enumerate(lines) if line[:1].isdigit())
        results[name] = (lines[last].split(","), lines[last + 1].strip())
    print(f"\nat {args.budget_s:.0f} s each: approach | strong cells where the teams play | "
          f"columns | rows | tag sets | coverage %")
    for name, (row, line) in results.items():
        print(f"{name} | {row[4]} | {row[5]} | {row[6]} | {row[7]} | {row[2]}")
        print(f"  {line}")


def measure_growth(args) -> None:
    import json

    from qd_core.growth import GROW_STATE_FILE, round_repertoire, run_growth

    cfg = GrowthConfig(init_policies=tuple(args.seed_policy or ["builtin:2s3z"]), rounds=10**6,
                       budget_minutes=args.budget_s / 60, seed=args.seed).with_options(
        seeds_per_round=args.seeds_per_round, evolve_iterations=args.iterations,
        consolidate_from=args.consolidate_from, reach=args.reach, seed_steps=int(args.seed_steps),
        seed_learning_rate=args.seed_learning_rate)
    out = tempfile.mkdtemp(prefix="bench-grow-")
    print(f"qd grow from {list(cfg.init_policies)}: {cfg.seeds_per_round} seeds x "
          f"{cfg.seeds.train.total_steps:,} steps at learning rate "
          f"{cfg.seeds.train.learning_rate:g} and {cfg.evolve_iterations} iterations per "
          f"round, budget {args.budget_s:.0f} s, re-evaluation on {args.reeval_envs} envs; "
          f"files in {out}", flush=True)
    summary = run_growth(cfg, out, on_progress=lambda p: print(
        f"  [{p.elapsed_s:.0f} s] round {p.round} {p.stage}: {p.message}", flush=True))
    ended = json.loads((Path(out) / GROW_STATE_FILE).read_text())["round_ended_s"]
    thresholds, reeval = TagThresholds(), ReevaluationConfig(num_envs=args.reeval_envs)
    print("elapsed_s,round,coverage,qd_score,strong_cells,columns,rows,tag_sets", flush=True)
    for r in range(summary["rounds"]):
        if (r + 1) % args.reeval_every and r != summary["rounds"] - 1:
            continue
        # What the run would have left had it stopped after round r.
        rep = round_repertoire(out, r)
        cells = [int(c) for c in rep.cells()]
        s = summarize_repertoire(reevaluate(rep, cells, reeval, thresholds),
                                 thresholds.min_episode_share)
        qd = float(np.sum(rep.fitness[cells] + 1.0))
        print(f"{ended[str(r)]:.0f},{r},{100 * len(cells) / rep.fitness.size:.0f},{qd:.2f},"
              f"{len(s.strong_cells)},{len(s.columns)},{len(s.rows)},{len(s.tag_sets)}",
              flush=True)
        print(f"  {s.line()}; cells {list(s.strong_cells)}", flush=True)


if __name__ == "__main__":
    main()
