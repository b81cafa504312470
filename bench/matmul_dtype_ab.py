"""Env steps/s of the pretraining loop with float32 against bfloat16 matmuls, side by side.

A shared 2-core machine's speed drifts by up to 25 % within an hour, so two runs of
`bench/pretrain_throughput.py` cannot tell a 1.3x question apart from the drift: here both
loops are compiled in one process and alternate, round by round, as `qd pretrain` runs them
(learning_starts 0, so every update takes its gradient steps).

    uv run python bench/matmul_dtype_ab.py                      # thesis size, 2 updates x 4 rounds
    uv run python bench/matmul_dtype_ab.py --hidden-size 64 --gradient-steps 2 \\
        --learning-rate 3e-4 --updates 20 --rounds 6
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from qmix_rl.config import NetworkConfig, PretrainConfig
from timing import warm_pretraining_loop

DTYPES = ("float32", "bfloat16")


_P = PretrainConfig()  # the defaults are the config's own

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=_P.scenario)
    ap.add_argument("--hidden-size", type=int, default=_P.network.hidden_size)
    ap.add_argument("--gradient-steps", type=int, default=_P.gradient_steps)
    ap.add_argument("--learning-rate", type=float, default=_P.learning_rate)
    ap.add_argument("--updates", type=int, default=2, help="updates per timed call")
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()
    loops = {}
    for dtype in DTYPES:
        cfg = PretrainConfig(
            scenario=a.scenario, learning_starts=0, gradient_steps=a.gradient_steps,
            learning_rate=a.learning_rate, network=NetworkConfig(hidden_size=a.hidden_size),
            train_matmul_dtype=dtype,
        )
        _, _, run_updates, state = warm_pretraining_loop(cfg, jax.random.PRNGKey(0))
        loops[dtype] = {"run": run_updates, "state": state, "rates": [],
                        "steps": cfg.steps_per_update * a.updates}
    for r in range(a.rounds):
        for loop in loops.values():
            start = time.perf_counter()
            loop["state"], _ = loop["run"](loop["state"], a.updates)
            jax.block_until_ready(loop["state"])
            loop["rates"].append(loop["steps"] / (time.perf_counter() - start))
        print(f"round {r + 1}/{a.rounds}: " + ", ".join(
            f"{d} {loops[d]['rates'][-1]:,.0f}" for d in DTYPES) + " env steps/s", flush=True)
    f32, bf16 = (np.array(loops[d]["rates"]) for d in DTYPES)
    ratios = bf16 / f32
    print(f"hidden {a.hidden_size}, {a.gradient_steps} gradient steps: median env steps/s "
          f"float32 {np.median(f32):,.0f}, bfloat16 {np.median(bf16):,.0f}; bfloat16/float32 "
          f"median {np.median(ratios):.2f} (rounds {ratios.min():.2f}-{ratios.max():.2f})")


if __name__ == "__main__":
    main()
