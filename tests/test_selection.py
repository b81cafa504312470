"""Where PG parents come from: the frontier of the strong region, on hand-built repertoires."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qdax.core.containers.mapelites_repertoire import MapElitesRepertoire

from qd_core.config import EmitterConfig, EvolveConfig
from qd_core.grid import GRID_SHAPE, grid_centroids
from qd_core.selection import FrontierSelector, frontier_cells

THRESHOLD = 2.2


def repertoire(fitness_of: dict[int, float]) -> MapElitesRepertoire:
    """A repertoire holding one team per given cell; each genotype is its cell's index."""
    centroids = grid_centroids()
    cells = np.array(sorted(fitness_of))
    return MapElitesRepertoire.init(
        genotypes=jnp.asarray(cells, jnp.float32)[:, None],
        fitnesses=jnp.asarray([fitness_of[c] for c in cells], jnp.float32),
        descriptors=centroids[cells], centroids=centroids)


def drawn_cells(rep, n=4000) -> set[int]:
    picked = jax.jit(lambda r, k: FrontierSelector(GRID_SHAPE, THRESHOLD).select(r, k, n))(
        rep, jax.random.PRNGKey(0))
    return set(np.asarray(picked.genotypes[:, 0]).astype(int).tolist())


def test_parents_come_from_both_sides_of_the_strong_regions_edge_only():
    # A strong 3 x 3 block (cells 22-24, 32-34, 42-44) with cell 33 inside it; a weak cell 25
    # against its right side; weak cells 88 and 89 far from it, next to each other.
    strong = {c: 2.5 for c in (22, 23, 24, 32, 33, 34, 42, 43, 44)}
    weak = {25: 1.0, 88: 0.4, 89: 0.6}
    rep = repertoire({**strong, **weak})
    edge = {22, 23, 24, 32, 34, 42, 43, 44, 25}
    fit = rep.fitnesses.reshape(-1)
    assert set(np.flatnonzero(np.asarray(frontier_cells(fit, GRID_SHAPE, THRESHOLD)))) == edge
    # 4,000 draws from 9 cells: every edge cell is drawn, and nothing else.
    assert drawn_cells(rep) == edge


def test_the_edge_is_measured_in_four_neighbours_inside_the_grid():
    # Cell 0 (bottom-left corner, strong) touches only cells 1 and 10. Both strong: it is
    # inside. Cell 1 touches the empty cell 2, cell 10 the empty cell 20: both on the edge.
    # Cell 11 is strong, diagonal to cell 0 and next to the empty cells 12 and 21.
    rep = repertoire({0: 2.5, 1: 2.5, 10: 2.5, 11: 2.5})
    fit = rep.fitnesses.reshape(-1)
    assert set(np.flatnonzero(np.asarray(frontier_cells(fit, GRID_SHAPE, THRESHOLD)))) == {1, 10, 11}
    # The same block one step in from the corner: cell 11's neighbours 1 and 10 are empty.
    rep = repertoire({11: 2.5, 12: 2.5, 21: 2.5, 22: 2.5})
    fit = rep.fitnesses.reshape(-1)
    assert set(np.flatnonzero(np.asarray(frontier_cells(fit, GRID_SHAPE, THRESHOLD)))) == {
        11, 12, 21, 22}


@pytest.mark.parametrize("fitness_of", [
    {50: 1.0, 51: 1.5, 77: 0.2},  # nothing strong: no edge
    {c: 2.5 for c in range(100)},  # everything strong: no edge either
])
def test_without_an_edge_parents_are_drawn_from_every_filled_cell(fitness_of):
    assert drawn_cells(repertoire(fitness_of)) == set(fitness_of)


def test_an_unknown_parent_rule_is_refused():
    cfg = EvolveConfig(emitter=EmitterConfig(pg_parents="nearest"))
    with pytest.raises(ValueError, match="pg_parents must be one of uniform, frontier"):
        cfg.validate()
