"""Time of the GRU's time loop at the thesis training size, against the gates-sliced layout.

`qmix_rl.gru` keeps one contiguous (T, B, H) array per gate in its loops. The reference here is
the same forward loop with the three gates sliced out of one (T, B, 3H) array inside each step,
the layout used before (same arithmetic). Both run interleaved in one process, four sequences
per compiled call (as the 8 gradient steps of an update reuse their buffers), so that slow
phases of a shared machine hit both alike; medians of `--repeats` calls.

    uv run python bench/gru_loop.py [--batch 160] [--hidden-size 256] [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from qmix_rl.gru import gru_sequence

SEQUENCES_PER_CALL = 4


def sliced_forward(gates_x, h0, w_h, b_hn, keep):
    """The reference layout: gates sliced from one (T, B, 3H) array inside the loop."""
    size = h0.shape[-1]

    def step(h, inputs):
        gx, k = inputs
        hp = h * k[:, None]
        gh = hp @ w_h
        r = jax.nn.sigmoid(gx[:, :size] + gh[:, :size])
        z = jax.nn.sigmoid(gx[:, size:2 * size] + gh[:, size:2 * size])
        n = jnp.tanh(gx[:, 2 * size:] + r * (gh[:, 2 * size:] + b_hn))
        h_new = n + z * (hp - n)
        return h_new, h_new

    return jax.lax.scan(step, h0, (gates_x, keep))[1]


def repeated(fn):
    """`fn` run SEQUENCES_PER_CALL times in one compiled call, each run depending on the last
    so that XLA cannot merge them."""
    def call(gates_x, w_h):
        def body(_, acc):
            return acc + 1e-9 * jnp.sum(fn(gates_x, w_h + acc * 1e-9)[-1])
        return jax.lax.fori_loop(0, SEQUENCES_PER_CALL, body, jnp.float32(0.0))
    return jax.jit(call)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--batch", type=int, default=160, help="32 segments x 5 agents")
    ap.add_argument("--hidden-size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    t, b, h = a.steps, a.batch, a.hidden_size
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    gates_x = jax.random.normal(keys[0], (t, b, 3 * h))
    gates = (gates_x[..., :h], gates_x[..., h:2 * h], gates_x[..., 2 * h:])
    w_h = jax.random.normal(keys[1], (h, 3 * h)) / jnp.sqrt(h)
    b_hn = 0.1 * jax.random.normal(keys[2], (h,))
    keep = (jax.random.uniform(keys[3], (t, b)) > 0.05).astype(jnp.float32)
    h0 = jnp.zeros((b, h))

    def loss(gates, w_h):
        return jnp.sum(jnp.sin(gru_sequence(gates, h0, w_h, b_hn, keep)))

    def grads(gates, w_h):
        return jax.grad(loss, argnums=(0, 1))(gates, w_h)

    cases = {
        "forward, gates sliced in the loop (reference)": (
            repeated(lambda g, w: sliced_forward(g, h0, w, b_hn, keep)), gates_x),
        "forward, one array per gate (qmix_rl.gru)": (
            repeated(lambda g, w: gru_sequence(g, h0, w, b_hn, keep)), gates),
        "forward + backward (qmix_rl.gru)": (
            repeated(lambda g, w: grads(g, w)[1]), gates),
    }
    ref = sliced_forward(gates_x, h0, w_h, b_hn, keep)
    ours = gru_sequence(gates, h0, w_h, b_hn, keep)
    print(f"T {t}, B {b}, H {h}; max |difference| of the two forward layouts: "
          f"{float(jnp.max(jnp.abs(ref - ours))):.1e}")
    times = {name: [] for name in cases}
    for fn, x in cases.values():
        jax.block_until_ready(fn(x, w_h))
    for _ in range(a.repeats):
        for name, (fn, x) in cases.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(x, w_h))
            times[name].append((time.perf_counter() - start) / SEQUENCES_PER_CALL)
    medians = {name: sorted(v)[len(v) // 2] * 1e3 for name, v in times.items()}
    for name, ms in medians.items():
        print(f"{name}: {ms:.1f} ms per sequence")
    names = list(medians)
    print(f"forward speed-up of the per-gate layout: {medians[names[0]] / medians[names[1]]:.2f}x")


if __name__ == "__main__":
    main()
