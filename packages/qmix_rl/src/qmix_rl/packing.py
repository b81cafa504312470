"""Packing complete episodes back to back, so gradient steps skip the padding after them.

A minibatch of B whole episodes is stored as B rows of max_steps steps, and most of a row is
padding: in 2s3z runs the mean episode lasts 37-58 of its 100 steps. The GRU already resets its
state where `first` is set, and the QMIX loss multiplies the next step's value by
(1 - done), so episodes can share a row ("lane") as long as each one starts from a zero state
and ends with `done`. Packing the B episodes into fewer, longer lanes gives exactly the TD
terms of the unpadded minibatch on a fraction of the GRU work.

Shapes must be static, so a `PackLevel` fixes the lane count and length; lengths vary per
minibatch, so `packed_levels` offers a few levels and the gradient step takes the smallest one
the minibatch fits (`lax.switch`), falling back to the unpacked rows, which always fit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from qmix_rl.replay import Segment


class PackLevel(NamedTuple):
    lanes: int
    lane_steps: int


def packed_levels(batch_episodes: int, max_steps: int,
                  capacity_shares: tuple[float, ...]) -> tuple[PackLevel, ...]:
    """Levels for minibatches of `batch_episodes` episodes, each holding the given share of the
    unpacked minibatch's steps, smallest first. A lane holds two full-length episodes plus the
    one step the loss needs after an episode's end (see `pack_episodes`)."""
    lane_steps = 2 * max_steps + 1
    lanes = sorted({max(1, math.ceil(s * batch_episodes * max_steps / lane_steps))
                    for s in capacity_shares if 0 < s < 1})
    unpacked = batch_episodes * max_steps
    return tuple(PackLevel(n, lane_steps) for n in lanes if n * lane_steps < unpacked)


def episode_lengths(batch: Segment) -> jax.Array:
    return jnp.sum(batch.valid, axis=-1).astype(jnp.int32)


def assign_lanes(lengths: jax.Array, lanes: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Longest-processing-time packing: longest episode first, each into the emptiest lane.
    Returns (lane, start step) per episode and the fullest lane's length."""
    order = jnp.argsort(-lengths, stable=True)

    def place(loads, i):
        lane = jnp.argmin(loads)
        return loads.at[lane].add(lengths[i]), (i, lane, loads[lane])

    loads, (idx, lane, start) = jax.lax.scan(place, jnp.zeros((lanes,), jnp.int32), order)
    lane_of = jnp.zeros_like(lengths).at[idx].set(lane)
    start_of = jnp.zeros_like(lengths).at[idx].set(start)
    return lane_of, start_of, jnp.max(loads)


def fits(batch: Segment, level: PackLevel) -> jax.Array:
    """Whether the episodes of `batch` (B, T, ...) fit `level`; strictly shorter than a lane,
    so that every episode's last step has a next step inside its lane."""
    return assign_lanes(episode_lengths(batch), level.lanes)[2] < level.lane_steps


def pack_episodes(batch: Segment, level: PackLevel) -> Segment:
    """Episodes (B, T, ...) -> lanes (lanes, lane_steps, ...), for a batch that `fits`.

    Each episode must be complete: it starts at t=0 from a zero GRU state and its last valid
    step has `done` set (true of scored QD episodes, not of pretraining's rollout segments).
    Unused lane steps are zeros with `valid` False. The unpacked loss never counts an
    episode's step T-1 (it has no next step in its row), so packing drops it too: both give
    the same TD terms."""
    b, t = batch.valid.shape
    lengths = episode_lengths(batch)
    lane, start, _ = assign_lanes(lengths, level.lanes)
    slots = level.lanes * level.lane_steps
    tau = jnp.arange(t)
    dest = lane[:, None] * level.lane_steps + start[:, None] + tau[None, :]
    dest = jnp.where(tau[None, :] < lengths[:, None], dest, slots)  # padding: dropped
    # source[slot] = flat index of the (episode, step) it holds; b * t is an all-zero row.
    source = jnp.full((slots,), b * t, jnp.int32).at[dest.reshape(-1)].set(
        jnp.arange(b * t, dtype=jnp.int32), mode="drop")
    counted = batch.valid & (tau < t - 1)[None, :]

    def gather(x):
        flat = x.reshape(b * t, *x.shape[2:])
        flat = jnp.concatenate([flat, jnp.zeros((1, *flat.shape[1:]), flat.dtype)])
        return flat[source].reshape(level.lanes, level.lane_steps, *x.shape[2:])

    packed = batch._replace(valid=counted)
    fields = {name: gather(getattr(packed, name))
              for name in Segment._fields if name != "hidden"}
    hidden = jnp.zeros((level.lanes, *batch.hidden.shape[1:]), batch.hidden.dtype)
    return Segment(**fields, hidden=hidden)
