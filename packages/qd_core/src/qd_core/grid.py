"""The thesis' 10 x 10 grid over [0, 1]^2 (SPEC "QD part").

Cell index = col + 10 * row, col from the first descriptor (movement share), row from the
second (ally spread): cell 0 bottom-left, 99 top-right. QDax's Euclidean centroids for a
(10, 10) grid come out in exactly this order; a test pins that down.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from qdax.core.containers.mapelites_repertoire import compute_euclidean_centroids

GRID_SHAPE = (10, 10)


def grid_centroids(grid_shape: tuple[int, int] = GRID_SHAPE) -> jax.Array:
    return compute_euclidean_centroids(grid_shape=grid_shape, minval=0.0, maxval=1.0)


def cell_index(descriptor: jax.Array, grid_shape: tuple[int, int] = GRID_SHAPE) -> jax.Array:
    """The SPEC's cell index of descriptors (..., 2) in [0, 1]^2."""
    cols, rows = grid_shape
    col = jnp.clip(jnp.floor(descriptor[..., 0] * cols), 0, cols - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor(descriptor[..., 1] * rows), 0, rows - 1).astype(jnp.int32)
    return col + cols * row
