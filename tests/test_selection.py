"""Where PG parents come from (the frontier of the strong region) and where aimed offspring
are trained to go (a weaker neighbouring cell), on hand-built repertoires."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qdax.core.containers.mapelites_repertoire import MapElitesRepertoire

from qd_core.aiming import aim_targets
from qd_core.config import EmitterConfig, EvolveConfig
from qd_core.grid import GRID_SHAPE, cell_index, grid_centroids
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


# --- where aimed PG offspring are trained to go (qd_core.aiming) ---------------------------


def aimed_cells(parent_cell: int, parent_fit: float, fitness_of: dict[int, float], n=2000):
    """The cells an aimed offspring of `parent_cell`'s elite is sent to over n draws, and
    whether it has any to go to."""
    cell_fit = np.full(100, -np.inf, np.float32)
    for c, f in fitness_of.items():
        cell_fit[c] = f
    desc = jnp.broadcast_to(grid_centroids()[parent_cell], (n, 2))
    targets, aimed = jax.jit(aim_targets, static_argnums=(4, 5))(
        jax.random.PRNGKey(0), desc, jnp.full((n,), parent_fit), jnp.asarray(cell_fit),
        GRID_SHAPE, THRESHOLD)
    assert bool(jnp.all(aimed)) == bool(jnp.any(aimed))  # one parent: all draws alike
    cells = set(np.asarray(cell_index(targets)).tolist()) if bool(aimed[0]) else set()
    return cells, bool(aimed[0])


def test_aimed_offspring_go_to_weaker_neighbours_that_are_not_yet_strong():
    # Parent in cell 33 at 2.5: right (34) strong, left (32) weak, above (43) empty, below (23)
    # stronger than the parent; cell 44 (diagonal) empty but not a neighbour.
    fits = {33: 2.5, 34: 2.3, 32: 1.0, 23: 2.7}
    cells, aimed = aimed_cells(33, 2.5, fits)
    assert aimed and cells == {32, 43}
    # Targets are cell centroids: the offspring is trained toward the middle of its cell.
    targets, _ = aim_targets(jax.random.PRNGKey(1), grid_centroids()[jnp.array([33])],
                             jnp.array([2.5]), jnp.full((100,), -jnp.inf), GRID_SHAPE, THRESHOLD)
    assert int(cell_index(targets)[0]) in {23, 32, 34, 43}
    np.testing.assert_allclose(np.asarray(targets[0]) * 10 % 1, 0.5, atol=1e-5)


def test_a_weak_parent_aims_only_below_itself_and_never_off_the_grid():
    # Corner cell 0 (neighbours 1 and 10 only) at 1.0: cell 1 weaker, cell 10 stronger.
    assert aimed_cells(0, 1.0, {0: 1.0, 1: 0.5, 10: 1.5}) == ({1}, True)
    # Inside the strong region, or the weakest of its neighbourhood: return only.
    assert aimed_cells(0, 2.5, {0: 2.5, 1: 2.4, 10: 2.3}) == (set(), False)
    assert aimed_cells(0, 0.2, {0: 0.2, 1: 0.5, 10: 1.5}) == (set(), False)


def test_pg_aim_is_checked():
    with pytest.raises(ValueError, match="pg_aim must be one of return, neighbours"):
        EvolveConfig(emitter=EmitterConfig(pg_aim="cells")).validate()
    with pytest.raises(ValueError, match="aim_weight and aim_spread_weight must be >= 0"):
        EvolveConfig(emitter=EmitterConfig(aim_spread_weight=-0.1)).validate()
