"""Seconds to load and check the seed policies that the demo and hour presets start from
(`builtin:2s3z_seeds` and `builtin:2s3z`), as `qd evolve` does before it compiles anything.

Each checkpoint is checked against the env sizes of its scenario and the parameter shapes of
its network; the first load of a process also pays for tracing those once.

    uv run python bench/seed_loading.py [--refs builtin:2s3z_seeds builtin:2s3z] [--repeat 2]
"""

from __future__ import annotations

import argparse
import time

from qd_core.run import load_seed_policies


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--refs", nargs="+", default=["builtin:2s3z_seeds", "builtin:2s3z"])
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    for round_ in range(a.repeat):
        start = time.perf_counter()
        params, network = load_seed_policies(a.refs, "2s3z")
        seconds = time.perf_counter() - start
        print(f"round {round_ + 1}: {len(params)} policies (hidden {network.hidden_size}) in "
              f"{seconds:.2f} s, {1000 * seconds / len(params):.1f} ms each")


if __name__ == "__main__":
    main()
