"""The grid over [0, 1]^2 that a run places its teams in: the bins of each of its two
descriptors (`DescriptorSpec.bins`; the thesis' 10 x 10 by default, docs/thesis.md).

Shape (b1, b2): b1 columns from the first descriptor (movement share by default), b2 rows
from the second (ally spread). Cell index = col + b1 * row: cell 0 bottom-left, the last
top-right. QDax's Euclidean centroids for a (b1, b2) grid come out in exactly this order; a
test pins that down.

A descriptor belongs to the cell of the nearest centroid: the rule QDax's repertoire inserts
by, and the only one used here, so a cell index printed, plotted or passed to `--cells`
always names the cell the repertoire stored the team in. Inside a cell that is the floor
binning col = floor(b1 x descriptor); a descriptor exactly on a cell boundary (0.5 is a
common movement share: one move per attack) goes to whichever centroid float32 arithmetic
finds nearer, which need not be the upper cell.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
from qdax.core.containers.mapelites_repertoire import (
    compute_euclidean_centroids, get_cells_indices,
)

from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec

GridShape = tuple[int, int]  # (columns: bins of the first descriptor, rows: of the second)


def grid_shape(descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS) -> GridShape:
    first, second = descriptors
    return (first.bins, second.bins)


# The thesis' grid.
GRID_SHAPE: GridShape = grid_shape(DEFAULT_DESCRIPTORS)


def grid_centroids(shape: GridShape = GRID_SHAPE) -> jax.Array:
    return compute_euclidean_centroids(grid_shape=tuple(shape), minval=0.0, maxval=1.0)


def cell_index(descriptor: jax.Array, shape: GridShape = GRID_SHAPE) -> jax.Array:
    """The cell (int32) of descriptors (..., 2), as QDax's repertoire assigns it."""
    d = jnp.asarray(descriptor, jnp.float32)
    cells = get_cells_indices(d.reshape(-1, 2), grid_centroids(shape))
    return cells.astype(jnp.int32).reshape(d.shape[:-1])

