"""Packing complete episodes into lanes: the same TD terms, the same gradients, less work."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qmix_rl.config import QmixLossConfig
from qmix_rl.loss import agent_q_values, qmix_loss
from qmix_rl.packing import PackLevel, assign_lanes, fits, pack_episodes, packed_levels
from qmix_rl.replay import Segment
from qmix_rl.train import episode_gradient_updates, gradient_updates

LOSS = QmixLossConfig()


def episodes(spec, hidden_size, lengths, seed=0, steps=None) -> Segment:
    """Complete episodes of the given lengths in (B, T) rows as the QD scorer stores them:
    valid prefix, `done` on the last valid step, random content."""
    t = steps or spec.max_steps
    b, n = len(lengths), spec.num_agents
    ks = jax.random.split(jax.random.PRNGKey(seed), 5)
    tau = np.arange(t)[None, :]
    lengths = np.asarray(lengths)[:, None]
    valid = tau < lengths
    avail = np.array(jax.random.uniform(ks[2], (b, t, n, spec.num_actions)) < 0.6)
    avail[..., 4] = True  # stop is always available
    return Segment(
        obs=jax.random.normal(ks[0], (b, t, n, spec.obs_size)) * valid[..., None, None],
        state=jax.random.normal(ks[1], (b, t, spec.state_size)) * valid[..., None],
        avail=jnp.asarray(avail & valid[..., None, None]),
        # A random available action per agent and step.
        actions=jnp.argmax(jax.random.uniform(ks[4], avail.shape) * avail, axis=-1).astype(
            jnp.int32),
        reward=jax.random.uniform(ks[3], (b, t)) * valid,
        done=jnp.asarray(tau == lengths - 1),
        first=jnp.asarray(np.broadcast_to(tau == 0, (b, t))),
        valid=jnp.asarray(valid),
        hidden=jnp.zeros((b, n, hidden_size)),
    )


MIXED = [100, 3, 57, 40, 100, 1, 20, 80]  # two timeouts, a one-step episode


def test_levels_hold_the_given_shares_and_fewer_steps_than_unpacked():
    levels = packed_levels(32, 100, (0.5, 0.625, 0.75))
    assert levels == (PackLevel(8, 201), PackLevel(10, 201), PackLevel(12, 201))
    assert packed_levels(32, 100, ()) == ()
    # Shares that would round up to the unpacked size are dropped, duplicates merged.
    assert packed_levels(2, 100, (0.5, 0.6, 0.99)) == ()


def test_longest_first_packing_balances_lanes():
    lane, start, fullest = assign_lanes(jnp.array(MIXED), 3)
    # Longest first into the emptiest lane: 100, 100, 80 open the lanes; 57 joins the 80;
    # 40 the first 100; 20, 3 and 1 the second 100.
    assert np.asarray(lane).tolist() == [0, 1, 2, 0, 1, 1, 1, 2]
    assert np.asarray(start).tolist() == [0, 120, 80, 100, 0, 123, 100, 0]
    assert int(fullest) == 140


def test_packing_moves_every_counted_step_exactly_once(team_env, tiny_nets):
    batch = episodes(team_env.spec, tiny_nets.net.hidden_size, MIXED)
    level = PackLevel(lanes=3, lane_steps=150)
    assert bool(fits(batch, level)) and not bool(fits(batch, PackLevel(2, 201)))
    # Tag each step with (episode, step) to see where it lands.
    b, t = batch.valid.shape
    tag = np.zeros(batch.obs.shape, np.float32)
    tag[..., 0, 0] = np.arange(b)[:, None] + 1
    tag[..., 0, 1] = np.arange(t)[None, :]
    packed = pack_episodes(batch._replace(obs=jnp.asarray(tag)), level)
    assert packed.obs.shape[:2] == (3, 150) and packed.hidden.shape[0] == 3
    valid = np.asarray(packed.valid)
    seen = {(int(e) - 1, int(s)) for e, s in np.asarray(packed.obs)[valid][:, 0, :2]}
    # Every step the unpacked loss counts (valid and not the row's last), once each.
    expected = {(i, s) for i, n in enumerate(MIXED) for s in range(n) if s < t - 1}
    assert seen == expected and valid.sum() == len(expected)
    # An episode starts (first) where its step 0 landed and ends (done) on its last step.
    step = np.asarray(packed.obs)[..., 0, 1]
    episode = np.asarray(packed.obs)[..., 0, 0]
    assert np.array_equal(np.asarray(packed.first), (step == 0) & (episode > 0))
    assert int(np.asarray(packed.done).sum()) == len(MIXED)


def test_packed_loss_and_gradients_equal_the_unpacked_ones(team_env, tiny_nets):
    batch = episodes(team_env.spec, tiny_nets.net.hidden_size, MIXED, seed=1)
    params = tiny_nets.init(jax.random.PRNGKey(0))
    target = tiny_nets.init(jax.random.PRNGKey(1))

    def loss(p, b):
        return qmix_loss(p, target.mixer, agent_q_values(tiny_nets, target.agent, b), b,
                         tiny_nets, LOSS)

    grad = jax.jit(jax.value_and_grad(loss))
    plain_loss, plain_grads = grad(params, batch)
    packed_loss, packed_grads = grad(params, pack_episodes(batch, PackLevel(3, 150)))
    assert float(plain_loss) > 0
    np.testing.assert_allclose(float(packed_loss), float(plain_loss), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(packed_grads), jax.tree.leaves(plain_grads)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=1e-6)


@pytest.fixture(scope="module")
def packed_updates(tiny_nets):
    tx = optax.adam(1e-3)
    levels = (PackLevel(2, 201), PackLevel(3, 201))

    @jax.jit
    def run(params, target, minibatches):
        packed = episode_gradient_updates(params, target, tx.init(params), minibatches,
                                          tiny_nets, LOSS, tx, levels)
        plain = gradient_updates(params, target, tx.init(params), minibatches, tiny_nets,
                                 LOSS, tx)
        return packed, plain

    return run


def test_gradient_steps_pack_when_they_can_and_match_unpacked_training(
        team_env, tiny_nets, packed_updates):
    h = tiny_nets.net.hidden_size
    short = episodes(team_env.spec, h, [30, 50, 10, 60, 20, 5, 40, 30], seed=2)  # 245 steps
    mixed = episodes(team_env.spec, h, MIXED, seed=3)  # 401 steps: 3 lanes of 201
    timeouts = episodes(team_env.spec, h, [100] * 8, seed=4)  # only the unpacked rows fit
    minibatches = jax.tree.map(lambda *x: jnp.stack(x), short, mixed, timeouts)
    params = tiny_nets.init(jax.random.PRNGKey(5))
    target = tiny_nets.init(jax.random.PRNGKey(6))
    (p_packed, _, losses, levels), (p_plain, _, plain_losses) = packed_updates(
        params, target, minibatches)
    assert np.asarray(levels).tolist() == [0, 1, 2]
    np.testing.assert_allclose(np.asarray(losses), np.asarray(plain_losses), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(p_packed), jax.tree.leaves(p_plain)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


def test_pack_shares_are_checked_and_survive_a_json_round_trip():
    import json

    from qd_core.config import EmitterConfig, EvolveConfig

    cfg = EvolveConfig(emitter=EmitterConfig(pack_shares=(0.5, 0.75)))
    back = EvolveConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and hash(back) == hash(cfg)  # a list would break the compile cache
    with pytest.raises(ValueError, match=r"pack_shares must lie in \(0, 1\)"):
        EvolveConfig(emitter=EmitterConfig(pack_shares=(0.5, 1.5))).validate()
