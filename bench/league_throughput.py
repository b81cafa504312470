"""Battles/s of the league (`qd league`): P participants play every ordered pair, E battles
each, all pairs in one compiled call; and peak memory.

The participants are the K best elites of an evolve run (`--run-dir`, as `qd league --top K`
chooses them) or, without one, the bundled `builtin:2s3z` and `builtin:2s3z_seeds` teams and
slightly perturbed copies of them; `--include-heuristic` adds JaxMARL's heuristic. The first
call includes compilation; the second plays other keys.

    uv run python bench/league_throughput.py [--teams 10] [--include-heuristic]
        [--num-envs 256] [--pair-batch 16] [--run-dir runs/demo/evolve]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import numpy as np

from playstyle_eval.config import LeagueConfig
from playstyle_eval.league import Participant, play_league, side_check
from qmix_rl.checkpoint import load_policy_checkpoint, policy_files


def bundled_teams(count: int):
    files = [*policy_files("builtin:2s3z"), *policy_files("builtin:2s3z_seeds")]
    checkpoints = [load_policy_checkpoint(p) for p in files]
    rng = np.random.default_rng(0)
    params = []
    for i in range(count):
        base = checkpoints[i % len(checkpoints)].params
        scale = 0.001 * (i // len(checkpoints))
        params.append(jax.tree.map(
            lambda x, s=scale: x + s * rng.standard_normal(x.shape).astype(x.dtype), base))
    c = checkpoints[0]
    names = [files[i % len(files)].stem + (f"+{i // len(files)}" if i >= len(files) else "")
             for i in range(count)]
    return params, names, c.spec, c.network


def run_teams(run_dir: str, count: int):
    from qd_core.repertoire import load_repertoire

    rep = load_repertoire(run_dir)
    cells = [int(c) for c in rep.cells()[:count]]
    return [rep.elite(c) for c in cells], [f"cell {c}" for c in cells], rep.spec, rep.network


def table_rate(table, row: str, column: str, what: str = "wins") -> float:
    r = table[(table["row"] == row) & (table["column"] == column)].iloc[0]
    return r[what] / r["episodes"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--teams", type=int, default=10)
    ap.add_argument("--include-heuristic", action="store_true")
    ap.add_argument("--num-envs", type=int, default=LeagueConfig().num_envs)
    ap.add_argument("--pair-batch", type=int, default=LeagueConfig().pair_batch)
    ap.add_argument("--run-dir", default=None)
    a = ap.parse_args()
    params, names, spec, network = (run_teams(a.run_dir, a.teams) if a.run_dir
                                    else bundled_teams(a.teams))
    participants = [Participant(n) for n in names]
    if a.include_heuristic:
        params.append(None)
        participants.append(Participant("heuristic"))
    battles = len(participants) ** 2 * a.num_envs
    print(f"{len(participants)} teams, {len(participants) ** 2} ordered pairs x {a.num_envs} "
          f"battles = {battles:,}, pair batch {a.pair_batch}, hidden {network.hidden_size}, "
          f"{jax.devices()[0].platform}")
    for label, seed in (("first call (compile + run)", 0), ("second call (other keys)", 1)):
        cfg = LeagueConfig(num_envs=a.num_envs, seed=seed, pair_batch=a.pair_batch)
        start = time.perf_counter()
        table = play_league(params, participants, spec, network, cfg)
        seconds = time.perf_counter() - start
        decided = table["wins"].sum() + table["losses"].sum()
        print(f"{label}: {seconds:.1f} s, {battles / seconds:,.0f} battles/s; "
              f"{100 * decided / battles:.0f}% decided")
    check = side_check(table)
    inside = sum(low <= 0.5 <= high for _, low, high in check.self_play.values())
    print(f"self-play: {inside} of {len(check.self_play)} teams win a share of their decided "
          f"games against themselves whose 95 % interval holds 50 %; "
          + ", ".join(f"{n} {100 * w:.0f}%" for n, (w, _, _) in check.self_play.items()))
    gaps = np.abs(list(check.side_gap.values()))
    print(f"sides: |win rate as team 0 - as team 1| against the same opponent, over "
          f"{len(gaps)} ordered pairs: mean {100 * gaps.mean():.1f} points, max "
          f"{100 * gaps.max():.1f}")
    if a.include_heuristic:
        for n in names:
            as_0 = table_rate(table, n, "heuristic")
            as_1 = table_rate(table, "heuristic", n, "losses")  # the row's losses are its wins
            print(f"  {n} beats the heuristic in {100 * as_0:.1f}% as team 0, "
                  f"{100 * as_1:.1f}% as team 1")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak resident set: {peak:.2f} GiB")


if __name__ == "__main__":
    main()
