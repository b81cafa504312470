"""Where an aimed PG offspring is trained to go: a neighbouring cell that is not yet strong.

Strong cells appear next to strong ones, and the cells just past the strong region's edge
stay weak because the offspring that reach them are trained toward return only, and drift
back to the behaviour that wins (docs/repertoire.md). An aimed offspring is trained toward
return *and* toward a weaker neighbouring cell's behaviour, with the shaping bonus of
`qd_core.shaping` added to the replayed rewards, in the spirit of DCRL-ME's descriptor-
conditioned actor:

    its target is the centroid of one of its parent's four neighbouring cells (inside the
    grid) whose elite's stored fitness lies below both `strong_fitness` and the parent's
    own, an empty cell counting as below; drawn uniformly among them.

A parent with no such neighbour (inside the strong region, or the weakest of its
neighbourhood) trains toward return only. The bonus changes how the offspring is *trained*
only: it is scored and judged on the unshaped fitness like every other genotype.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qd_core.grid import cell_index

# (column, row) steps to the four neighbours of a cell.
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def aim_targets(key: jax.Array, parent_descriptors: jax.Array, parent_fitness: jax.Array,
                cell_fitness: jax.Array, grid_shape: tuple[int, int],
                strong_fitness: float) -> tuple[jax.Array, jax.Array]:
    """Targets (P, 2) for parents with descriptors (P, 2) and stored fitnesses (P,), and
    whether each parent has a neighbour to aim at (P,) bool (module docstring).
    `cell_fitness` is (cells,) in the grid's order, -inf for an empty cell."""
    cols, rows = grid_shape
    cells = cell_index(parent_descriptors, grid_shape)
    col, row = cells % cols, cells // cols
    n_col = jnp.stack([col + dc for dc, _ in _NEIGHBOURS], axis=-1)  # (P, 4)
    n_row = jnp.stack([row + dr for _, dr in _NEIGHBOURS], axis=-1)
    inside = (n_col >= 0) & (n_col < cols) & (n_row >= 0) & (n_row < rows)
    n_fit = cell_fitness[jnp.clip(n_col + cols * n_row, 0, cols * rows - 1)]
    eligible = inside & (n_fit < strong_fitness) & (n_fit < parent_fitness[:, None])
    # Uniform over the eligible neighbours (Gumbel-max over a mask); a parent with none
    # picks an arbitrary one that the caller ignores.
    noise = jax.random.gumbel(key, eligible.shape)
    pick = jnp.argmax(jnp.where(eligible, noise, -jnp.inf), axis=-1)
    take = lambda x: jnp.take_along_axis(x, pick[:, None], axis=-1)[:, 0]
    target = jnp.stack([(take(n_col) + 0.5) / cols, (take(n_row) + 0.5) / rows], axis=-1)
    return target.astype(jnp.float32), jnp.any(eligible, axis=-1)
