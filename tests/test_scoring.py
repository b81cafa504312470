"""Fitness and descriptors against the thesis' equations worked by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qd_core.grid import cell_index, grid_centroids
from qd_core.scoring import descriptors_from_stats, fitness_from_stats, score_team
from qmix_rl.rollout import EpisodeStats


def stats(moves=None, acted=None, spread_sum=None, spread_steps=None, **fields):
    """Episode totals of E envs; the two descriptors' (numerator, denominator) sums are
    (moves, moves + attacks) and (summed spread, steps with a pair)."""
    zeros = jnp.zeros(len(fields["episode_return"]))
    as_sum = lambda x: zeros if x is None else jnp.asarray(x, jnp.float32)
    base = dict(won=zeros.astype(bool), allies_alive=zeros, length=zeros,
                measure_sums=((as_sum(moves), as_sum(acted)),
                              (as_sum(spread_sum), as_sum(spread_steps))))
    base.update({k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})
    return EpisodeStats(**base)


def test_fitness_is_mean_minus_variance_plus_survivor_share():
    # Two envs of a 5-ally team; the second finished early with 1 survivor.
    s = stats(episode_return=[1.5, 0.5], allies_alive=[3, 1])
    # mean 1.0, population variance 0.25, survivors 4 / 10
    assert float(fitness_from_stats(s, 5)) == pytest.approx(1.0 - 0.25 + 0.4)


def test_perfect_team_has_fitness_three():
    s = stats(episode_return=[2.0, 2.0, 2.0], allies_alive=[5, 5, 5])
    assert float(fitness_from_stats(s, 5)) == pytest.approx(3.0)


def test_descriptors_pool_counts_and_spread_over_envs():
    s = stats(
        episode_return=[0.0, 0.0],
        moves=[30, 10], acted=[40, 60],  # 40 of 100
        spread_sum=[40.0, 8.0], spread_steps=[10, 2],  # 48 / 12 = 4.0 -> 0.5
    )
    np.testing.assert_allclose(descriptors_from_stats(s), [0.4, 0.5], rtol=1e-6)


def test_spread_is_clipped_and_idle_team_has_zero_movement_share():
    s = stats(episode_return=[0.0], spread_sum=[200.0], spread_steps=[10])
    np.testing.assert_allclose(descriptors_from_stats(s), [0.0, 1.0])


def test_cell_index_follows_the_thesis_layout():
    assert int(cell_index(jnp.array([0.224, 0.319]))) == 32
    assert int(cell_index(jnp.array([0.0, 0.0]))) == 0
    assert int(cell_index(jnp.array([1.0, 1.0]))) == 99
    # QDax's centroids are in the same order: each centroid lies in its own cell.
    centroids = grid_centroids()
    np.testing.assert_array_equal(cell_index(centroids), np.arange(100))


def test_cell_index_is_the_cell_the_repertoire_stores_a_team_in():
    """On cell boundaries too, which ratios of action counts hit exactly (0.5, 0.2...)."""
    from qdax.core.containers.mapelites_repertoire import MapElitesRepertoire

    boundary = [[0.1, 0.0], [0.5, 0.5], [0.3, 0.2], [0.2, 0.7], [1.0, 1.0], [0.0, 0.0]]
    descriptors = jnp.concatenate([
        jnp.array(boundary, jnp.float32),
        jnp.round(jax.random.uniform(jax.random.PRNGKey(0), (200, 2)) * 20) / 20,
        jax.random.uniform(jax.random.PRNGKey(1), (200, 2)),
    ])
    for d in descriptors:  # one team per repertoire: where did it go?
        rep = MapElitesRepertoire.init(
            genotypes=jnp.zeros((1, 1)), fitnesses=jnp.zeros(1), descriptors=d[None],
            centroids=grid_centroids())
        stored = int(jnp.argmax(jnp.isfinite(rep.fitnesses.reshape(-1))))
        assert int(cell_index(d)) == stored, d
    assert cell_index(descriptors.reshape(2, -1, 2)).shape == (2, descriptors.shape[0] // 2)


def test_scoring_a_team_matches_its_rollout(team_env, tiny_nets):
    params = tiny_nets.init(jax.random.PRNGKey(0))
    scores, episodes = jax.jit(lambda p, k: score_team(team_env, tiny_nets, p, k, 4))(
        params, jax.random.PRNGKey(1))
    returns = np.asarray(episodes.reward).sum(0)
    assert np.all(np.asarray(episodes.done).sum(0) == 1)  # one episode per env
    assert float(scores.fitness) <= 3.0
    assert float(scores.fitness) >= float(np.mean(returns) - np.var(returns)) - 1e-5
    assert ((np.asarray(scores.descriptors) >= 0) & (np.asarray(scores.descriptors) <= 1)).all()
