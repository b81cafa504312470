"""A GRU over whole sequences with a hand-written backward pass.

Training time on a CPU is the GRU's time loop. Autodiff of a scanned GRU does two matmuls per
step on the way back (input gradient and weight gradient) plus the transcendental functions;
here the backward loop does one small matmul per step and the recurrent weight gradient is a
single large matmul after the loop, which runs at close to the CPU's peak. The equations are
flax's GRUCell's (reset gate applied to the hidden-side candidate, bias on that part only).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from qmix_rl.precision import product as _matmul


def _split(x, h):
    return x[..., :h], x[..., h : 2 * h], x[..., 2 * h :]


def _forward(gates_x, h0, w_h, b_hn, keep, dtype):
    """gates_x (T,B,3H) input-side pre-activations incl. biases; keep (T,B) 0 where an
    episode starts (the hidden state is zeroed before that step)."""
    size = h0.shape[-1]

    def step(h, inputs):
        gx, k = inputs
        hp = h * k[:, None]
        gh = _matmul(hp, w_h, dtype)
        gx_r, gx_z, gx_n = _split(gx, size)
        gh_r, gh_z, gh_n = _split(gh, size)
        r = jax.nn.sigmoid(gx_r + gh_r)
        z = jax.nn.sigmoid(gx_z + gh_z)
        u = gh_n + b_hn
        n = jnp.tanh(gx_n + r * u)
        h_new = n + z * (hp - n)
        return h_new, (h_new, hp, r, z, n, u)

    _, (hs, hp, r, z, n, u) = jax.lax.scan(step, h0, (gates_x, keep))
    return hs, (hp, r, z, n, u)


@partial(jax.custom_vjp, nondiff_argnums=(5,))
def gru_sequence(gates_x, h0, w_h, b_hn, keep, dtype=jnp.float32):
    """Hidden states (T,B,H) of a GRU run over a sequence; see module docstring. `dtype` is
    the matmuls' input precision (static)."""
    return _forward(gates_x, h0, w_h, b_hn, keep, dtype)[0]


def _fwd(gates_x, h0, w_h, b_hn, keep, dtype):
    hs, res = _forward(gates_x, h0, w_h, b_hn, keep, dtype)
    return hs, (res, w_h, keep)


def _bwd(dtype, saved, d_hs):
    (hp, r, z, n, u), w_h, keep = saved
    w_t = w_h.T

    def step(d_h_next, inputs):
        d_out, hp, r, z, n, u, k = inputs
        d_h = d_out + d_h_next
        d_n = d_h * (1.0 - z)
        d_z = d_h * (hp - n)
        d_an = d_n * (1.0 - n * n)
        d_u = d_an * r
        d_ar = d_an * u * r * (1.0 - r)
        d_az = d_z * z * (1.0 - z)
        d_gh = jnp.concatenate([d_ar, d_az, d_u], axis=-1)
        d_gx = jnp.concatenate([d_ar, d_az, d_an], axis=-1)
        d_hp = d_h * z + _matmul(d_gh, w_t, dtype)
        return d_hp * k[:, None], (d_gx, d_gh)

    d_h0, (d_gx, d_gh) = jax.lax.scan(
        step, jnp.zeros_like(hp[0]), (d_hs, hp, r, z, n, u, keep), reverse=True
    )
    size = hp.shape[-1]
    flat_hp = hp.reshape(-1, size)
    flat_gh = d_gh.reshape(-1, 3 * size)
    d_w = _matmul(flat_hp.T, flat_gh, dtype)
    d_b = jnp.sum(flat_gh[:, 2 * size :], axis=0)
    return d_gx, d_h0, d_w, d_b, jnp.zeros_like(keep)


gru_sequence.defvjp(_fwd, _bwd)
