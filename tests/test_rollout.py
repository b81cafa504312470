import jax
import numpy as np
import pytest

from qd_core.scoring import measured_rollout
from qmix_rl.rollout import Record


@pytest.fixture(scope="module")
def recorded(team_env, tiny_nets):
    params = tiny_nets.init(jax.random.PRNGKey(0))
    # The default descriptors' measures: (moves, moves + attacks), (spread, pair steps).
    fn = jax.jit(lambda p, k: measured_rollout(team_env, tiny_nets, p, k, 8,
                                               record=Record(transitions=True, units=True)))
    return fn(params, jax.random.PRNGKey(5))


def test_each_env_plays_exactly_its_first_episode(recorded, team_env):
    stats, tr, units = recorded
    valid = np.asarray(tr.valid)  # (T, E)
    # Valid steps form one prefix per env, its length is the episode length ...
    lengths = valid.sum(0)
    np.testing.assert_array_equal(lengths, np.asarray(stats.length))
    for e in range(valid.shape[1]):
        assert valid[: lengths[e], e].all() and not valid[lengths[e]:, e].any()
    # ... ending on the only `done`, and the return only counts that episode.
    done = np.asarray(tr.done)
    np.testing.assert_array_equal(done.sum(0), np.ones(valid.shape[1]))
    np.testing.assert_allclose(np.asarray(tr.reward).sum(0), np.asarray(stats.episode_return),
                               rtol=1e-5)
    assert (np.asarray(stats.episode_return) <= 2.0 + 1e-5).all()


def test_survivors_and_wins_come_from_the_terminal_state(recorded, team_env):
    stats, _, units = recorded
    n = team_env.spec.num_agents
    alive = np.asarray(units.alive)  # before each step
    length = np.asarray(stats.length).astype(int)
    for e in range(alive.shape[1]):
        # Survivors at the end can never exceed those alive before the last step.
        assert stats.allies_alive[e] <= alive[length[e] - 1, e, :n].sum()
    won = np.asarray(stats.won)
    assert (np.asarray(stats.allies_alive)[won] > 0).all()


def test_movement_and_attack_counts_match_actions(recorded, team_env):
    stats, _, units = recorded
    n = team_env.spec.num_agents
    acts = np.asarray(units.actions)
    counted = np.asarray(units.alive)[:, :, :n] & np.asarray(units.active)[:, :, None]
    moves, acted = stats.measure_sums[0]
    np.testing.assert_array_equal(((acts < 4) & counted).sum((0, 2)), moves)
    np.testing.assert_array_equal(((acts != 4) & counted).sum((0, 2)), acted)
