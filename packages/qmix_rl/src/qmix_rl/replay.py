"""A circular replay buffer of fixed-length trajectory segments, with uniform sampling.

Our own rather than flashbax: its whole state is one flat pytree of arrays (easy to save in a
run state without pickle), a segment carries the GRU state it started from, and `valid`
marks padding after an episode's end so the loss ignores it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Segment(NamedTuple):
    """Batch-major (..., T, ...) trajectory segment of one env; see Transitions for fields."""

    obs: jax.Array  # (T, N, D)
    state: jax.Array  # (T, S)
    avail: jax.Array  # (T, N, A) bool
    actions: jax.Array  # (T, N) int32
    reward: jax.Array  # (T,) unscaled
    done: jax.Array  # (T,) the episode ended with this step
    first: jax.Array  # (T,) this step starts an episode: the GRU state is zeroed before it
    valid: jax.Array  # (T,) a real transition (False for padding after an episode)
    hidden: jax.Array  # (N, H) GRU state before the first step


class ReplayBuffer(NamedTuple):
    data: Segment  # every leaf has a leading capacity axis
    position: jax.Array  # next slot to write
    size: jax.Array  # filled slots

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init_buffer(example: Segment, capacity: int) -> ReplayBuffer:
    """An empty buffer shaped like `example` (one segment, no leading axis)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), example)
    return ReplayBuffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def half_precision(example: Segment) -> Segment:
    """`example` with observations and world states in float16, to shape a buffer that holds
    twice the episodes in the same memory (they are about 90 % of a stored step). SMAX's
    features lie within +-50, where float16 keeps 11 significant bits (relative error under
    5e-4); the networks read them back as float32."""
    return example._replace(obs=example.obs.astype(jnp.float16),
                            state=example.state.astype(jnp.float16))


def add(buffer: ReplayBuffer, segments: Segment) -> ReplayBuffer:
    """Write a batch of segments (leading batch axis), overwriting the oldest."""
    n = segments.reward.shape[0]
    idx = (buffer.position + jnp.arange(n)) % buffer.capacity
    data = jax.tree.map(lambda d, s: d.at[idx].set(s.astype(d.dtype)), buffer.data, segments)
    return ReplayBuffer(
        data=data,
        position=(buffer.position + n) % buffer.capacity,
        size=jnp.minimum(buffer.size + n, buffer.capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_shape: tuple[int, ...]) -> Segment:
    """Uniform sample (with replacement) of filled slots, shaped batch_shape + segment."""
    idx = jax.random.randint(key, batch_shape, 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[idx], buffer.data)
