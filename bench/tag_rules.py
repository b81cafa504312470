"""The tag rules against hand-steered teams: for each named playstyle's script
(playstyle_eval.scripted), the share of `--envs` fresh 2s3z battles in which each rule
fires, with the script's win rate against the heuristic enemy. A rule recognises its style
when it fires for its own script; a repertoire in which it never fires lacks the style.

    uv run python bench/tag_rules.py [--envs 128] [--seed 0] [--gifs DIR]

`--gifs DIR` also writes each script's first battle as DIR/<style>.gif, the frames a reader
can check the rules against.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

from playstyle_eval.render import write_gif
from playstyle_eval.scripted import scripted_episode, scripted_rollout
from playstyle_eval.styles import NAMED_STYLES
from playstyle_eval.tags import TAG_LABELS, TAG_NAMES, TagThresholds, UnitTable, tag_episodes
from smax_runtime.env import TeamEnv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gifs", type=Path, default=None)
    args = ap.parse_args()
    env, th = TeamEnv("2s3z"), TagThresholds()
    table = UnitTable.from_env(env.env)
    print("script | win rate | " + " | ".join(TAG_LABELS[n] for n in TAG_NAMES))
    for style in NAMED_STYLES:
        play = jax.jit(lambda k, style=style: (lambda r: (r.stats.won, tag_episodes(
            r.units, table, th, env.spec.num_agents)))(
                scripted_rollout(env, style, k, args.envs, th.melee_max_range)))
        won, fired = jax.device_get(play(jax.random.PRNGKey(args.seed)))
        shares = np.asarray(fired).mean(axis=-1)
        print(f"{TAG_LABELS[style]} | {100 * np.mean(won):.0f}% | "
              + " | ".join(f"{100 * s:.0f}%" for s in shares), flush=True)
        if args.gifs is not None:
            args.gifs.mkdir(parents=True, exist_ok=True)
            ticks = scripted_episode(env, style, jax.random.PRNGKey(args.seed),
                                     th.melee_max_range)
            write_gif(args.gifs / f"{style}.gif", ticks, env,
                      caption=f"script: {TAG_LABELS[style]}", compact=True)


if __name__ == "__main__":
    main()
