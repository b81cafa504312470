"""The side adapter: a team-0 policy sees team 1's side exactly as team 0 sees a mirror image."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smax_runtime.env import make_two_sided_smax
from smax_runtime.sides import SideAdapter, SideError, check_mirrored


@pytest.fixture(scope="module")
def smax():
    return make_two_sided_smax("2s3z")


def battle_state(smax, seed):
    """A mid-battle state: units close enough to see each other, two of them dead, the rest
    hurt, moving or attacking; positions on a 1/64 lattice so that mirroring them
    (x -> W - x) is exact in float32."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 6)
    _, state = smax.reset(keys[0])
    n_units, moves, n = smax.num_agents, smax.num_movement_actions, smax.num_allies
    pos = jnp.round(jax.random.uniform(keys[1], (n_units, 2), minval=12, maxval=20) * 64) / 64
    alive = jnp.ones(n_units, bool).at[jnp.array([1, n + 3])].set(False)
    health = jnp.where(alive, state.unit_health * jax.random.uniform(keys[2], (n_units,),
                                                                       minval=0.2), 0.0)
    directions = jnp.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.0, 0.0]])
    move = directions[jax.random.randint(keys[3], (n_units,), 0, 5)]
    attack = jax.random.randint(keys[4], (n_units,), moves - 1, moves + n)
    return state.replace(
        unit_positions=pos, unit_alive=alive, unit_health=health,
        prev_movement_actions=move, prev_attack_actions=jnp.where(attack >= moves, attack, 0),
        unit_weapon_cooldowns=jax.random.uniform(keys[5], (n_units,), maxval=0.5))


def mirror(smax, state):
    """The same battle with the teams swapped and x mirrored."""
    n, moves = smax.num_allies, smax.num_movement_actions
    perm = np.r_[n:2 * n, 0:n]
    pos = state.unit_positions[perm]
    move = state.prev_movement_actions[perm]
    attack = state.prev_attack_actions[perm]
    return state.replace(
        unit_positions=pos.at[:, 0].set(smax.map_width - pos[:, 0]),
        unit_alive=state.unit_alive[perm], unit_health=state.unit_health[perm],
        unit_types=state.unit_types[perm],
        unit_weapon_cooldowns=state.unit_weapon_cooldowns[perm],
        prev_movement_actions=move.at[:, 0].set(-move[:, 0]),
        prev_attack_actions=jnp.where(attack > 0, 2 * moves + n - 1 - attack, 0),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_team_1_adapted_sees_what_team_0_sees_in_the_mirror(smax, seed):
    adapter = SideAdapter(smax)
    state = battle_state(smax, seed)
    assert np.any(np.asarray(state.prev_attack_actions) > 0)
    mirrored = mirror(smax, state)
    obs, obs_m = smax.get_obs(state), smax.get_obs(mirrored)
    avail, avail_m = smax.get_avail_actions(state), smax.get_avail_actions(mirrored)
    team1 = lambda d: jnp.stack([d[f"enemy_{k}"] for k in range(smax.num_enemies)])
    team0 = lambda d: jnp.stack([d[f"ally_{k}"] for k in range(smax.num_allies)])
    np.testing.assert_array_equal(adapter.observation(team1(obs)), team0(obs_m))
    np.testing.assert_array_equal(adapter.avail(team1(avail)), team0(avail_m))
    assert not np.array_equal(team1(obs), team0(obs_m))  # the adapter did something


def test_adapted_actions_do_in_the_world_what_team_0_does_in_the_mirror(smax):
    adapter = SideAdapter(smax)
    n, moves = smax.num_allies, smax.num_movement_actions
    chosen = jnp.arange(moves + n)  # every move, stop and attack slot, in team 0's frame
    played = adapter.actions(chosen)
    move_m, target_m = smax._decode_discrete_actions(chosen)
    move, _ = smax._decode_discrete_actions(played)
    np.testing.assert_allclose(move, move_m * jnp.array([-1.0, 1.0]), atol=1e-6)
    # Team 0's attack slot t hits team 1's unit t; team 1's slot s hits team 0's n-1-s.
    attacks = chosen >= moves
    np.testing.assert_array_equal(n - 1 - (played[attacks] - moves), chosen[attacks] - moves)
    np.testing.assert_array_equal(adapter.actions(played), chosen)  # its own inverse


def test_a_scenario_with_unlike_teams_is_refused():
    with pytest.raises(SideError, match="differ in size"):
        check_mirrored(make_two_sided_smax("5m_vs_6m"))
