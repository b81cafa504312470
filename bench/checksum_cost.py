"""What the checksum costs on a large run state: writing and loading a `save_state` file of
`--gb` GB (a float16 replay buffer plus float32 parameters, the shape of pretraining's train
state at the thesis size: 1.9 GiB), next to SHA-256 alone over the same bytes.

    uv run python bench/checksum_cost.py [--gb 2.0] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from qmix_rl.checkpoint import load_state, save_state


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gb", type=float, default=2.0)
    ap.add_argument("--dir", default=None)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    buffer_bytes = int(a.gb * 1e9) - 4 * 10_000_000
    state = {"buffer": {"obs": rng.standard_normal(buffer_bytes // 2, np.float32).astype(
        np.float16)}, "params": rng.standard_normal(10_000_000).astype(np.float32)}
    template = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        path = Path(d) / "state.safetensors"
        t = time.perf_counter()
        save_state(path, state, "bench.state", 1, {})
        written = time.perf_counter() - t
        t = time.perf_counter()
        loaded, _ = load_state(path, template, "bench.state", 1)
        jax.block_until_ready(loaded)
        read = time.perf_counter() - t
        size = path.stat().st_size
    t = time.perf_counter()
    for leaf in jax.tree.leaves(state):
        hashlib.sha256(memoryview(leaf.reshape(-1).view(np.uint8))).digest()
    hashing = time.perf_counter() - t
    print(f"{size / 1e9:.2f} GB state: save {written:.2f} s, load (checksum verified) "
          f"{read:.2f} s; SHA-256 alone over its bytes {hashing:.2f} s "
          f"({size / 1e9 / hashing:.2f} GB/s), paid once on each save and each load")


if __name__ == "__main__":
    main()
