"""A GRU over whole sequences with a hand-written backward pass.

Training time on a CPU is the GRU's time loop, and two things make a loop step slow there:
the small matmuls, and element-wise work that XLA cannot vectorise well inside a loop.
- Autodiff of a scanned GRU does two matmuls per step on the way back (input gradient and
  weight gradient) plus the transcendental functions; here the backward loop does only the
  input-gradient matmuls (one small one per gate) and the recurrent weight gradient is three
  large matmuls after the loop, which run at close to the CPU's peak.
- Every per-step input and output is its own contiguous (T, B, H) array, one per gate. Slicing
  the gates out of one (T, B, 3H) array inside the loop made XLA's fused element-wise code
  index element by element: the forward loop ran 1.5-1.7x slower for the same arithmetic
  (`bench/gru_loop.py`).

The equations are flax's GRUCell's (reset gate applied to the hidden-side candidate, bias on
that part only); gates are ordered r, z, n in the (H, 3H) recurrent kernel.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from qmix_rl.precision import product as _matmul


def _gate_columns(w_h: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    size = w_h.shape[0]
    return w_h[:, :size], w_h[:, size : 2 * size], w_h[:, 2 * size :]


def _forward(gates_x, h0, w_h, b_hn, keep, dtype):
    """gates_x: the input-side pre-activations (r, z, n), each (T, B, H) and with biases;
    keep (T, B) 0 where an episode starts (the hidden state is zeroed before that step)."""
    w_r, w_z, w_n = _gate_columns(w_h)

    def step(h, inputs):
        gx_r, gx_z, gx_n, k = inputs
        hp = h * k[:, None]
        r = jax.nn.sigmoid(gx_r + _matmul(hp, w_r, dtype))
        z = jax.nn.sigmoid(gx_z + _matmul(hp, w_z, dtype))
        u = _matmul(hp, w_n, dtype) + b_hn
        n = jnp.tanh(gx_n + r * u)
        h_new = n + z * (hp - n)
        return h_new, (h_new, hp, r, z, n, u)

    _, (hs, hp, r, z, n, u) = jax.lax.scan(step, h0, (*gates_x, keep))
    return hs, (hp, r, z, n, u)


@partial(jax.custom_vjp, nondiff_argnums=(5,))
def gru_sequence(gates_x, h0, w_h, b_hn, keep, dtype=jnp.float32):
    """Hidden states (T, B, H) of a GRU run over a sequence; see the module docstring.
    gates_x is a tuple (r, z, n) of (T, B, H) arrays; `dtype` is the matmuls' input
    precision (static)."""
    return _forward(gates_x, h0, w_h, b_hn, keep, dtype)[0]


def _fwd(gates_x, h0, w_h, b_hn, keep, dtype):
    hs, res = _forward(gates_x, h0, w_h, b_hn, keep, dtype)
    return hs, (res, w_h, keep)


def _bwd(dtype, saved, d_hs):
    (hp, r, z, n, u), w_h, keep = saved
    # Transposed per gate, once, outside the loop.
    w_rt, w_zt, w_nt = (w.T for w in _gate_columns(w_h))

    def step(d_h_next, inputs):
        d_out, hp, r, z, n, u, k = inputs
        d_h = d_out + d_h_next
        d_n = d_h * (1.0 - z)
        d_z = d_h * (hp - n)
        d_an = d_n * (1.0 - n * n)  # gradient of n's pre-activation
        d_u = d_an * r
        d_ar = d_an * u * r * (1.0 - r)
        d_az = d_z * z * (1.0 - z)
        d_hp = (d_h * z + _matmul(d_ar, w_rt, dtype) + _matmul(d_az, w_zt, dtype)
                + _matmul(d_u, w_nt, dtype))
        return d_hp * k[:, None], (d_ar, d_az, d_u, d_an)

    d_h0, (d_ar, d_az, d_u, d_an) = jax.lax.scan(
        step, jnp.zeros_like(hp[0]), (d_hs, hp, r, z, n, u, keep), reverse=True
    )
    size = hp.shape[-1]
    flat_hp_t = hp.reshape(-1, size).T
    d_w = jnp.concatenate(
        [_matmul(flat_hp_t, d.reshape(-1, size), dtype) for d in (d_ar, d_az, d_u)], axis=1)
    d_b = jnp.sum(d_u.reshape(-1, size), axis=0)
    return (d_ar, d_az, d_an), d_h0, d_w, d_b, jnp.zeros_like(keep)


gru_sequence.defvjp(_fwd, _bwd)
