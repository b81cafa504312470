"""Matmuls with bfloat16 inputs and float32 accumulation, forward *and* backward.

A CPU with AVX512-BF16 multiplies bfloat16 about 1.7x faster than float32. Casting a flax
layer's inputs is not enough: autodiff then meets a float32 cotangent and a bfloat16 weight
and does the backward matmuls (two thirds of the FLOPs) in float32. `matmul` rounds the
operands of all three products to `dtype`; results, parameters and gradients stay float32.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp

# "auto" picks bfloat16 only at or above this GRU hidden size. The bfloat16 pretraining loop
# against the float32 one (bench/matmul_dtype_ab.py, 2-core AVX512-BF16 CPU): 1.32x at the
# thesis size (256), 1.28x at 128, about 1.0x at 64, where the matmuls are too small a share
# of an update to pay for the rounding.
AUTO_BFLOAT16_MIN_HIDDEN = 128
# CPU features (Linux /proc/cpuinfo flags) that multiply bfloat16 natively. Without them
# the rounded products are emulated and can be slower than float32.
BFLOAT16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_flags() -> set[str]:
    """This CPU's feature flags, empty where /proc/cpuinfo is not there (not Linux)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


def resolve_matmul_dtype(name: str, hidden_size: int, *, backend: str | None = None,
                         flags: set[str] | None = None) -> str:
    """The training matmul dtype that `name` means on the machine running it: "float32" and
    "bfloat16" stay as they are; "auto" is "bfloat16" where that is measured to pay (JAX on a
    CPU with native bfloat16 products, hidden size at least AUTO_BFLOAT16_MIN_HIDDEN) and
    "float32" elsewhere, GPUs included (untested there in bfloat16, and XLA's float32 products on
    recent GPUs already use their reduced-precision units)."""
    if name != "auto":
        return name
    backend = jax.default_backend() if backend is None else backend
    flags = cpu_flags() if flags is None else flags
    native = backend == "cpu" and any(f in flags for f in BFLOAT16_CPU_FLAGS)
    return "bfloat16" if native and hidden_size >= AUTO_BFLOAT16_MIN_HIDDEN else "float32"


def product(a: jax.Array, b: jax.Array, dtype=jnp.float32) -> jax.Array:
    """a @ b with operands rounded to `dtype`, float32 result; no custom gradient (for code
    that writes its own backward pass, like gru.py)."""
    if jnp.dtype(dtype) == jnp.float32:
        return a @ b
    return jnp.matmul(a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _rounded_matmul(a, b, dtype):
    return product(a, b, dtype)


def _fwd(a, b, dtype):
    return product(a, b, dtype), (a, b)


def _bwd(dtype, saved, d_out):
    a, b = saved
    d_a = product(d_out, b.T, dtype)
    # The weight gradient over all leading (batch, time) rows at once: one large product.
    d_b = product(a.reshape(-1, a.shape[-1]).T, d_out.reshape(-1, d_out.shape[-1]), dtype)
    return d_a.astype(a.dtype), d_b.astype(b.dtype)


_rounded_matmul.defvjp(_fwd, _bwd)


def matmul(a: jax.Array, b: jax.Array, dtype=jnp.float32) -> jax.Array:
    """a @ b (b a 2-d weight) with operands rounded to `dtype` in both passes."""
    assert b.ndim == 2
    if jnp.dtype(dtype) == jnp.float32:
        return a @ b
    return _rounded_matmul(a, b, jnp.dtype(dtype))


def dense_dot_general(dtype):
    """A `dot_general` for flax's Dense that multiplies through `matmul`."""

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        (contract_l, contract_r), (batch_l, batch_r) = dimension_numbers
        assert tuple(contract_l) == (lhs.ndim - 1,) and tuple(contract_r) == (0,)
        assert not batch_l and not batch_r and rhs.ndim == 2
        return matmul(lhs, rhs, dtype)

    return dot_general
