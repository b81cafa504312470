"""Every registered descriptor's raw value (before its range maps it to [0, 1]) for a set of
teams, and the share of their battles in which each named playstyle's tag fires: what a
range for `qd evolve --descriptors name:low:high` should cover, and which descriptor
separates which style (docs/descriptors.md).

    uv run python bench/descriptor_ranges.py [--teams builtin:2s3z_seeds] [--envs 128]

Plays every team of `--teams` (anything `--seed-policy` takes; repeatable) on the same
`--envs` fresh battles. Prints one line per team (win rate, raw descriptors, tag shares),
then each descriptor's minimum, median and maximum over the teams, and for each named style
the correlation of each descriptor with the share of battles that fire its tag.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from playstyle_eval.styles import NAMED_STYLES
from playstyle_eval.tags import TAG_NAMES, TagThresholds, UnitTable, tag_episodes
from qd_core.config import DescriptorSpec
from qd_core.descriptors import DESCRIPTORS, episode_measures
from qd_core.run import load_seed_policies
from qmix_rl.networks import TeamNetworks
from qmix_rl.rollout import Record, greedy_rollout
from smax_runtime.env import TeamEnv


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--teams", action="append", default=None)
    ap.add_argument("--scenario", default="2s3z")
    ap.add_argument("--envs", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    refs = a.teams or ["builtin:2s3z_seeds", "builtin:2s3z"]
    teams, network = load_seed_policies(refs, a.scenario)
    team_env = TeamEnv(a.scenario)
    nets = TeamNetworks(team_env.spec, network)
    n = team_env.spec.num_agents
    specs = tuple(DescriptorSpec(name, 0.0, 1.0) for name in DESCRIPTORS)
    measure = episode_measures(specs, team_env.env, n)
    table, th = UnitTable.from_env(team_env.env), TagThresholds()

    @jax.jit
    def play(params, key):
        result = greedy_rollout(team_env, nets, params, key, a.envs, Record(units=True), measure)
        raw = jnp.stack([jnp.sum(num) / jnp.maximum(jnp.sum(den), 1e-9)
                         for num, den in result.stats.measure_sums])
        fired = tag_episodes(result.units, table, th, n)  # (tags, E)
        return jnp.mean(result.stats.won), raw, jnp.mean(fired, axis=-1)

    key = jax.random.PRNGKey(a.seed)  # every team plays the same battles
    start = time.perf_counter()
    rows = [jax.device_get(play(p, key)) for p in teams]
    names = list(DESCRIPTORS)
    print(f"{len(teams)} teams of {', '.join(refs)} on {a.envs} battles each, "
          f"{time.perf_counter() - start:.0f} s")
    print("team  win   " + "  ".join(f"{x:>18}" for x in names) + "  tags fired (share)")
    for i, (won, raw, shares) in enumerate(rows):
        fired = ", ".join(f"{t} {100 * s:.0f}%" for t, s in zip(TAG_NAMES, shares) if s >= 0.1)
        print(f"{i:4d}  {100 * won:3.0f}%  " + "  ".join(f"{x:18.3f}" for x in raw)
              + f"  {fired}")
    raws = np.array([r[1] for r in rows])
    wins = np.array([r[0] for r in rows])
    shares = np.array([r[2] for r in rows])
    print("\nraw value over the teams: min / median / max")
    for j, name in enumerate(names):
        lo, med, hi = np.percentile(raws[:, j], [0, 50, 100])
        print(f"  {name:18} {lo:8.3f} {med:8.3f} {hi:8.3f}")
    print("\ncorrelation of each descriptor with the share of battles firing a style's tag")
    for style in NAMED_STYLES:
        s = shares[:, TAG_NAMES.index(style)]
        corr = [np.corrcoef(raws[:, j], s)[0, 1] if s.std() > 0 else float("nan")
                for j in range(len(names))]
        strong = wins >= 0.8
        print(f"  {style:20} fires in >= 50 %: {int(np.sum(s >= 0.5))} teams "
              f"({int(np.sum((s >= 0.5) & strong))} strong); "
              + ", ".join(f"{n_} {c:+.2f}" for n_, c in zip(names, corr)))


if __name__ == "__main__":
    main()
