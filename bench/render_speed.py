"""Seconds to render one 2s3z episode as a GIF: ours (playstyle_eval.render) cold,
compilation included, and warm; and JaxMARL's stock SMAXVisualizer on the same episode.

The episode is the bundled seed policy's (`builtin:2s3z`) greedy episode for `--seed`; its
length depends on the policy (65 env steps for the bundled policy at seed 0), so the
speed-ups compare seconds per env step. The stock visualiser needs ~9 s per env step on a
2-core CPU, so it is timed on the first `--stock-steps` env steps (after one untimed warm-up step
that compiles what it uses) and extrapolated to a 100-step episode (SMAX's limit).

    uv run python bench/render_speed.py [--stock-steps 3] [--size 480]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

from playstyle_eval.render import (
    DEFAULT_TICKS_PER_FRAME,
    draw_frames,
    render_gif,
    simulate_episode,
)
from qmix_rl.policy import load_policy

CAPTION = "cell 32 | fitness 2.41 | Full aggression, Focus fire"


def stock_state_seq(team_env, nets, params, key, steps: int) -> list:
    """(key, state, actions) per env step, as SMAXVisualizer takes them, for the first
    `steps` env steps of the episode our renderer plays (same key handling)."""
    reset_keys, step_key = jax.random.split(key)
    obs, _, avail, state = jax.jit(team_env.reset)(jax.random.split(reset_keys, 1)[0])
    act = jax.jit(lambda h, o, a: nets.act_step(params.agent, h, o[None], a[None]))
    step = jax.jit(lambda k, s, a: team_env.step(k, s, a, auto_reset=False))
    hidden = nets.initial_hidden((1,))
    step_keys = jax.random.split(step_key, team_env.spec.max_steps)
    seq = []
    for t in range(steps):
        hidden, q = act(hidden, obs, avail)
        actions = jnp.argmax(q[0], axis=-1)
        k = jax.random.split(step_keys[t], 1)[0]
        seq.append((k, state, team_env.actions_dict(actions)))
        obs, _, avail, state, _, _ = step(k, state, actions)
    return seq


def time_stock(team_env, seq: list, out: Path) -> float:
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from jaxmarl.viz.visualizer import SMAXVisualizer

    def animate(states, name):
        viz = SMAXVisualizer(team_env.env, states)
        viz.animate(save_fname=str(out / name), view=False)
        plt.close(viz.fig)

    animate(seq[:1], "stock_warmup.gif")  # compiles its jitted step and eager ops
    t0 = time.perf_counter()
    animate(seq[1:], "stock.gif")
    return time.perf_counter() - t0


def run(a: argparse.Namespace, out: Path) -> None:
    t0 = time.perf_counter()
    policy = load_policy("builtin:2s3z")
    team_env, nets, params = policy.team_env, policy.nets, policy.params
    print(f"load builtin:2s3z (not counted): {time.perf_counter() - t0:.1f} s")

    def render(name: str, p, seed: int, compact: bool = False) -> float:
        t0 = time.perf_counter()
        render_gif(out / name, team_env, nets, p, jax.random.PRNGKey(seed), caption=CAPTION,
                   size=a.size, ticks_per_frame=a.ticks_per_frame, compact=compact)
        return time.perf_counter() - t0

    t_cold = render("ours_cold.gif", params, a.seed)
    t_warm = render("ours_warm.gif", params, a.seed2)
    t_compact = render("ours_compact.gif", params, a.seed2, compact=True)
    other = nets.init(jax.random.PRNGKey(1))  # a random team: new params, no recompile
    t_other = render("ours_other_params.gif", other, a.seed2)

    key = jax.random.PRNGKey(a.seed)
    t0 = time.perf_counter()
    ticks = simulate_episode(team_env, nets, params, key)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames = draw_frames(ticks, team_env, CAPTION, size=a.size, ticks_per_frame=a.ticks_per_frame)
    t_draw = time.perf_counter() - t0
    steps = int(ticks.env_step[-1])
    steps2 = int(simulate_episode(team_env, nets, params, jax.random.PRNGKey(a.seed2)).env_step[-1])
    steps3 = int(simulate_episode(team_env, nets, other, jax.random.PRNGKey(a.seed2)).env_step[-1])
    w = team_env.env.world_steps_per_env_step
    print(f"episode: seed {a.seed}, {steps} env steps, {len(frames)} frames "
          f"({w // a.ticks_per_frame} per env step), {a.size}x{a.size}")
    rows = [
        (f"ours, first call (compile included), {steps} steps", t_cold, ""),
        (f"ours, warm (seed {a.seed2}, {steps2} steps)", t_warm,
         f"alone: simulate {t_sim:.3f} s; draw_frames, RGB arrays, {t_draw:.2f} s"),
        ("ours, warm, compact=True", t_compact,
         "GIF {:.0f} KiB instead of {:.0f} KiB".format(
             *[(out / n).stat().st_size / 1024 for n in ("ours_compact.gif", "ours_warm.gif")])),
        (f"ours, warm, new params ({steps3} steps)", t_other, ""),
    ]
    for label, t, note in rows:
        print(f"{label:<46s}{t:6.2f} s" + (f"   ({note})" if note else ""))

    if a.stock_steps > 0:
        seq = stock_state_seq(team_env, nets, params, key, a.stock_steps + 1)
        same = max(float(np.abs(np.asarray(s.state.unit_positions) - ticks.positions[w * t]).max())
                   for t, (_, s, _) in enumerate(seq))
        t_stock = time_stock(team_env, seq, out)
        per_step = t_stock / a.stock_steps
        print(f"stock SMAXVisualizer: {t_stock:.1f} s for env steps 1-{a.stock_steps} "
              f"({a.stock_steps * (w + 1)} frames) = {per_step:.1f} s per env step; "
              f"EXTRAPOLATED to 100 env steps: {100 * per_step:.0f} s "
              f"(~{100 * per_step / 60:.0f} min)")
        print(f"  same env states as ours (max position difference {same:.1e}); its ticks "
              f"use the key split of its expand_state_seq, so enemy moves inside a step "
              f"may differ, not the work")
        print(f"speed-up per env step: {per_step * steps2 / t_warm:.0f}x warm, "
              f"{per_step * steps / t_cold:.0f}x cold")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=8, help="episode key")
    ap.add_argument("--seed2", type=int, default=109, help="warm call's key")
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--ticks-per-frame", type=int, default=DEFAULT_TICKS_PER_FRAME)
    ap.add_argument("--stock-steps", type=int, default=3, help="0 skips the stock visualiser")
    ap.add_argument("--out", type=Path, default=None, help="keep the GIFs here")
    a = ap.parse_args()
    if a.out is None:
        with tempfile.TemporaryDirectory(prefix="render_speed_") as tmp:
            run(a, Path(tmp))
    else:
        a.out.mkdir(parents=True, exist_ok=True)
        run(a, a.out)


if __name__ == "__main__":
    main()
