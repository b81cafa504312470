"""Behaviour-shaped seeds: the bonus measures what the descriptors measure, targets survive
episode ends, and shaping moves a tiny team's behaviour the way its target says."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_NET, tiny_config
from qmix_rl.networks import TeamNetworks
from qmix_rl.rollout import FIRST_ATTACK_ACTION, STOP_ACTION
from qmix_rl.shaping import (
    SeedsConfig, ShapedTeamEnv, behaviour_bonus, make_seed_trainer, step_behaviour,
)


@pytest.fixture(scope="module")
def shaped_env():
    return ShapedTeamEnv("2s3z")


def test_step_behaviour_and_bonus_on_a_hand_placed_team(shaped_env):
    _, _, _, state = shaped_env.reset(jax.random.PRNGKey(0))
    smax = state.smax
    units = smax.state
    n = shaped_env.num_agents
    # Allies 0-3 alive on a 3-4-5 right triangle's corners and one more point; ally 4 dead.
    pos = units.unit_positions.at[:n].set(
        jnp.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [3.0, 4.0], [9.0, 9.0]]))
    alive = units.unit_alive.at[:n].set(jnp.array([True, True, True, True, False]))
    smax = smax.replace(state=units.replace(unit_positions=pos, unit_alive=alive))
    # Two moves, one stop (neither), one attack; the dead ally's move does not count.
    actions = jnp.array([0, 2, STOP_ACTION, FIRST_ATTACK_ACTION, 1])
    (share, has_share), (spread, has_spread) = step_behaviour(smax, actions, n)
    assert bool(has_share) and bool(has_spread)
    np.testing.assert_allclose(float(share), 2 / 3, rtol=1e-6)
    # Pairwise distances of the four: 3, 4, 5, 5, 4, 3 -> mean 4, over the scale 8.
    np.testing.assert_allclose(float(spread), 0.5, rtol=1e-5)
    bonus = behaviour_bonus(smax, actions, jnp.array([1.0, 0.25]), jnp.array([0.3, 0.1]), n)
    np.testing.assert_allclose(float(bonus), -(0.3 * (1 / 3) + 0.1 * 0.25), rtol=1e-5)


def test_targets_survive_the_batched_auto_reset(shaped_env):
    envs = 4
    _, _, avail, states = jax.vmap(shaped_env.reset)(jax.random.split(jax.random.PRNGKey(1), envs))
    targets = jnp.linspace(0, 1, 2 * envs).reshape(envs, 2)
    states = states._replace(target=targets, weights=jnp.ones((envs, 2)))
    step = jax.jit(shaped_env.step_batch_auto_reset)
    ended = np.zeros(envs, bool)
    key = jax.random.PRNGKey(2)
    for _ in range(100):
        key, k_act, k_env = jax.random.split(key, 3)
        actions = jax.random.categorical(k_act, jnp.where(avail, 0.0, -1e10))
        _, _, avail, states, reward, done = step(jax.random.split(k_env, envs), states, actions)
        ended |= np.asarray(done)
        np.testing.assert_array_equal(np.asarray(states.target), np.asarray(targets))
    assert ended.any(), "no episode ended: the test would not exercise a reset"


def test_shaping_moves_each_descriptor_toward_its_target(team_env):
    """From one tiny team, four seeds: low and high movement-share targets (movement term
    only), low and high spread targets (spread term only). After a short training the high
    target's seed must sit clearly above the low one's, on the same evaluation keys."""
    cfg = SeedsConfig(
        targets=((0.0, 0.5), (1.0, 0.5), (0.5, 0.0), (0.5, 1.0)), weights=(0.0, 0.0),
        train=tiny_config(num_envs=8, buffer_size=128, batch_size=16, eps_start=0.3,
                          eps_decay=0.3, total_steps=8 * 32 * 40, test_envs=32))
    nets = TeamNetworks(team_env.spec, TINY_NET)
    params = nets.init(jax.random.PRNGKey(4))
    results = {}
    for name, weights in (("movement", (1.0, 0.0)), ("spread", (0.0, 1.0))):
        trainer = make_seed_trainer(replace(cfg, weights=weights), nets)
        states = trainer.init(jax.random.PRNGKey(0), params)
        states, loss = trainer.run_updates(states, trainer.num_updates)
        assert np.isfinite(np.asarray(loss)).all()
        _, desc = jax.device_get(trainer.evaluate(states.params, jax.random.PRNGKey(9)))
        results[name] = desc
    move, spread = results["movement"][:, 0], results["spread"][:, 1]
    assert move[1] > move[0] + 0.2, move
    assert spread[3] > spread[2] + 0.05, spread
