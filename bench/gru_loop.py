"""Time of the GRU layer at the thesis training size, against autodiff of the plain layout.

`qmix_rl.gru` keeps one contiguous (T, B, H) array per gate in its forward loop and has a
hand-written backward pass (see its docstring). The reference here is the same arithmetic
written plainly: the input projection to one (T, B, 3H) array, the gates sliced out of it
inside each step, and autodiff for the backward pass. Both run interleaved in one process,
four sequences per compiled call (as the 8 gradient steps of an update reuse their buffers),
so that slow phases of a shared machine hit both alike; medians of `--repeats` calls.

    uv run python bench/gru_loop.py [--batch 160] [--hidden-size 256] [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from qmix_rl.config import NetworkConfig
from qmix_rl.gru import gru_layer

SEQUENCES_PER_CALL = 4


def plain_gru(x, w_x, b_x, h0, w_h, b_hn, keep):
    """The reference layout: gates sliced from one (T, B, 3H) array inside the loop."""
    size = h0.shape[-1]
    gates_x = x @ w_x + b_x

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
    def call(x, w_h):
        def body(_, acc):
            return acc + 1e-9 * jnp.sum(fn(x, w_h + acc * 1e-9)[-1])
        return jax.lax.fori_loop(0, SEQUENCES_PER_CALL, body, jnp.float32(0.0))
    return jax.jit(call)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--batch", type=int, default=160, help="32 segments x 5 agents")
    ap.add_argument("--hidden-size", type=int, default=NetworkConfig().hidden_size)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    t, b, h = a.steps, a.batch, a.hidden_size
    keys = jax.random.split(jax.random.PRNGKey(0), 5)
    x = jax.random.normal(keys[0], (t, b, h))
    w_x = jax.random.normal(keys[4], (h, 3 * h)) / jnp.sqrt(h)
    b_x = jnp.zeros((3 * h,))
    w_h = jax.random.normal(keys[1], (h, 3 * h)) / jnp.sqrt(h)
    b_hn = 0.1 * jax.random.normal(keys[2], (h,))
    keep = (jax.random.uniform(keys[3], (t, b)) > 0.05).astype(jnp.float32)
    h0 = jnp.zeros((b, h))

    def ours(x, w_h):
        return gru_layer(x, w_x, b_x, h0, w_h, b_hn, keep)

    def reference(x, w_h):
        return plain_gru(x, w_x, b_x, h0, w_h, b_hn, keep)

    def grads(fn):
        # Gradients of every input a training step needs: inputs, both kernels.
        def loss(x, w_x_, w_h):
            return jnp.sum(jnp.sin(fn(x, w_x_, w_h)))

        def grad_fn(x, w_h):
            d_x, d_wx, d_wh = jax.grad(loss, argnums=(0, 1, 2))(x, w_x, w_h)
            return d_wh + d_wx + jnp.sum(d_x)
        return grad_fn

    ours_full = grads(lambda x, wx, wh: gru_layer(x, wx, b_x, h0, wh, b_hn, keep))
    reference_full = grads(lambda x, wx, wh: plain_gru(x, wx, b_x, h0, wh, b_hn, keep))
    cases = {
        "forward, plain layout (reference)": (repeated(reference), x),
        "forward, qmix_rl.gru": (repeated(ours), x),
        "forward + backward, autodiff of the plain layout (reference)": (
            repeated(reference_full), x),
        "forward + backward, qmix_rl.gru": (repeated(ours_full), x),
    }
    def relative_difference(a, b):
        return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))

    print(f"T {t}, B {b}, H {h}; largest difference relative to the largest value, forward: "
          f"{relative_difference(ours(x, w_h), reference(x, w_h)):.1e}, gradients: "
          f"{relative_difference(ours_full(x, w_h), reference_full(x, w_h)):.1e}")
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
    print(f"forward speed-up: {medians[names[0]] / medians[names[1]]:.2f}x; "
          f"forward + backward: {medians[names[2]] / medians[names[3]]:.2f}x")


if __name__ == "__main__":
    main()
