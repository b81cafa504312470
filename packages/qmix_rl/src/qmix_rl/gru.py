"""A GRU layer over whole sequences (input projection and time loop) with a hand-written
backward pass.

Training time on a CPU is the GRU's time loop and its weight gradients, and a few things make
them slow there:
- Autodiff of a scanned GRU does two matmuls per step on the way back (input gradient and
  weight gradient) plus the transcendental functions; here the backward loop does only the
  input-gradient matmuls (one small one per gate), and the weight gradients are large
  matmuls after the loop.
- Those weight gradients contract over every (time, batch) row (20,480 at the thesis size)
  into a small output, a shape CPU matmul kernels run at under half their usual rate. Against
  the three gates' gradients side by side, a (rows, 3H) array, one product with a 3x wider
  output recovers much of it: autodiff of three column-sliced products took 2.2x longer at
  hidden 64. So the backward loop writes each step's gate gradients side by side, which also
  saves concatenating them after the loop (5 % of the backward pass at hidden 256, 20 % at 64).
- The forward loop reads each gate's input-side pre-activations as its own contiguous
  (T, B, H) array. Slicing the gates out of one (T, B, 3H) array inside the loop made XLA's
  fused element-wise code index element by element: the forward loop ran 1.5-1.7x slower for
  the same arithmetic (`bench/gru_loop.py`). Writing side by side is not hit by this.

The equations are flax's GRUCell's (reset gate applied to the hidden-side candidate, bias on
that part only); gates are ordered r, z, n in the (in, 3H) input kernel and the (H, 3H)
recurrent kernel.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from smax_runtime.precision import product as _matmul


def _gate_columns(w: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    size = w.shape[1] // 3
    return w[:, :size], w[:, size : 2 * size], w[:, 2 * size :]


def input_gates(x, w_x, b_x, dtype=jnp.float32):
    """The input-side pre-activations (r, z, n) of every step, each (T, B, H): three large
    matmuls outside the time loop."""
    size = w_x.shape[1] // 3
    return tuple(_matmul(x, w, dtype) + b_x[i * size:(i + 1) * size]
                 for i, w in enumerate(_gate_columns(w_x)))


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


@partial(jax.custom_vjp, nondiff_argnums=(7,))
def gru_layer(x, w_x, b_x, h0, w_h, b_hn, keep, dtype=jnp.float32):
    """Hidden states (T, B, H) of a GRU run over inputs x (T, B, in) from h0 (B, H).

    w_x (in, 3H) and b_x (3H,) project the inputs to the gates; w_h (H, 3H) is the recurrent
    kernel and b_hn (H,) the bias of its candidate part; keep (T, B) is 0 where an episode
    starts. `dtype` is the matmuls' input precision (static), in both passes."""
    return _forward(input_gates(x, w_x, b_x, dtype), h0, w_h, b_hn, keep, dtype)[0]


def _fwd(x, w_x, b_x, h0, w_h, b_hn, keep, dtype):
    hs, res = _forward(input_gates(x, w_x, b_x, dtype), h0, w_h, b_hn, keep, dtype)
    return hs, (x, w_x, w_h, keep, res)


def _bwd(dtype, saved, d_hs):
    x, w_x, w_h, keep, (hp, r, z, n, u) = saved
    size = hp.shape[-1]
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
        # Side by side for the weight gradients (see the module docstring): the recurrent
        # kernel's n part gets d_u, the input kernel's gets d_an.
        return d_hp * k[:, None], (jnp.concatenate([d_ar, d_az, d_u], axis=-1),
                                   jnp.concatenate([d_ar, d_az, d_an], axis=-1))

    d_h0, (d_hidden_gates, d_input_gates) = jax.lax.scan(
        step, jnp.zeros_like(hp[0]), (d_hs, hp, r, z, n, u, keep), reverse=True
    )
    d_hidden_gates = d_hidden_gates.reshape(-1, 3 * size)
    d_input_gates = d_input_gates.reshape(-1, 3 * size)
    d_w_h = _matmul(hp.reshape(-1, size).T, d_hidden_gates, dtype)
    d_b_hn = jnp.sum(d_hidden_gates[:, 2 * size:], axis=0)
    flat_x = x.reshape(-1, x.shape[-1])
    d_w_x = _matmul(flat_x.T, d_input_gates, dtype)
    d_b_x = jnp.sum(d_input_gates, axis=0)
    d_x = _matmul(d_input_gates, w_x.T, dtype).astype(x.dtype).reshape(x.shape)
    return d_x, d_w_x, d_b_x, d_h0, d_w_h, d_b_hn, jnp.zeros_like(keep)


gru_layer.defvjp(_fwd, _bwd)
