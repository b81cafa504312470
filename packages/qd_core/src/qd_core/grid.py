"""The thesis' 10 x 10 grid over [0, 1]^2 (docs/thesis.md).

Cell index = col + 10 * row, col from the first descriptor (movement share), row from the
second (ally spread): cell 0 bottom-left, 99 top-right. QDax's Euclidean centroids for a
(10, 10) grid come out in exactly this order; a test pins that down.

A descriptor belongs to the cell of the nearest centroid: the rule QDax's repertoire inserts
by, and the only one used here, so a cell index printed, plotted or passed to `--cells`
always names the cell the repertoire stored the team in. Inside a cell that is the floor
binning col = floor(10 x movement share); a descriptor exactly on a cell boundary (0.5 is a
common movement share: one move per attack) goes to whichever centroid float32 arithmetic
finds nearer, which need not be the upper cell.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from qdax.core.containers.mapelites_repertoire import (
    compute_euclidean_centroids, get_cells_indices,
)

GRID_SHAPE = (10, 10)


def grid_centroids(grid_shape: tuple[int, int] = GRID_SHAPE) -> jax.Array:
    return compute_euclidean_centroids(grid_shape=grid_shape, minval=0.0, maxval=1.0)


def cell_index(descriptor: jax.Array, grid_shape: tuple[int, int] = GRID_SHAPE) -> jax.Array:
    """The cell (int32) of descriptors (..., 2), as QDax's repertoire assigns it."""
    d = jnp.asarray(descriptor, jnp.float32)
    cells = get_cells_indices(d.reshape(-1, 2), grid_centroids(grid_shape))
    return cells.astype(jnp.int32).reshape(d.shape[:-1])
