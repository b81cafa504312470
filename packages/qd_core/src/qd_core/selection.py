"""Which elites the PG emitter trains its offspring from.

The thesis draws every parent uniformly from the filled cells. Once the strong region of the
grid has formed, most of those draws land inside it, where the neighbours are strong already,
or in losing regions far from it. A cell that is not yet strong mostly gains a strong team at
the edge of that region: an offspring of a strong neighbour drifting over, or the weak elite
of a cell next to strong ones trained into a stronger one. The frontier selector spends the PG
draws there:

    a filled cell is on the frontier when its elite's fitness and that of one of its four
    neighbours lie on different sides of `threshold`, an empty neighbour counting as below.

So it keeps both sides of the edge (strong cells next to weak or empty ones, and weak cells
next to strong ones) and leaves out the inside of the strong region and weak regions far
from it. When no cell is on the frontier (all filled cells strong, or none), it draws
uniformly from the filled cells, as the thesis does. Only the choice of parents changes:
every offspring is scored and judged as before. In the bundled presets it ties with uniform
parents (docs/repertoire.md), so they keep those.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from qdax.core.emitters.repertoire_selectors.selector import Selector, unfold_repertoire


def frontier_cells(fitnesses: jax.Array, grid_shape: tuple[int, int],
                   threshold: float) -> jax.Array:
    """Bool (cells,): the filled cells on the frontier (module docstring). `fitnesses` is
    (cells,) in the grid's order (cell = col + cols * row), -inf for an empty cell."""
    cols, rows = grid_shape
    fit = fitnesses.reshape(rows, cols)
    filled = fit > -jnp.inf
    high = fit >= threshold  # an empty cell (-inf) is below
    # Pad with a border that is never a neighbour, so edge cells compare only inside the grid.
    high_p = jnp.pad(high, 1)
    inside = jnp.pad(jnp.ones_like(high), 1)
    differs = jnp.zeros_like(high)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        nb_high = high_p[1 + dr:1 + dr + rows, 1 + dc:1 + dc + cols]
        nb_inside = inside[1 + dr:1 + dr + rows, 1 + dc:1 + dc + cols]
        differs = differs | (nb_inside & (nb_high != high))
    return (filled & differs).reshape(-1)


class FrontierSelector(Selector):
    """Parents drawn uniformly, with replacement, from the frontier cells' elites."""

    def __init__(self, grid_shape: tuple[int, int], threshold: float):
        self.grid_shape = tuple(grid_shape)
        self.threshold = float(threshold)

    def select(self, repertoire, key, num_samples: int):
        unfolded = unfold_repertoire(repertoire)
        fit = unfolded.fitnesses.reshape(-1)
        filled = fit > -jnp.inf
        frontier = frontier_cells(fit, self.grid_shape, self.threshold)
        pool = jnp.where(jnp.any(frontier), frontier, filled).astype(jnp.float32)
        picked = jax.random.choice(key, fit.shape[0], shape=(num_samples,),
                                   p=pool / jnp.sum(pool), replace=True)
        return jax.tree.map(lambda x: x[picked], unfolded)
