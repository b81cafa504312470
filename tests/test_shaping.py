"""Behaviour-shaped seeds: the bonus measures what the descriptor measures, targets survive
episode ends, and shaping moves a tiny team's movement share and ally spread the way their
targets say."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import TINY_NET, tiny_config
from qmix_rl.networks import TeamNetworks
from qmix_rl.config import QmixLossConfig
from qd_core.config import DescriptorSpec, SeedsConfig
from qd_core.descriptors import SPREAD_SCALE
from qd_core.scoring import descriptors_from_stats, measured_rollout
from qmix_rl.rollout import (
    FIRST_ATTACK_ACTION, NUM_MOVE_ACTIONS, STOP_ACTION, Record, mean_pairwise_distance,
)
from qd_core.shaping import (
    ShapedTeamEnv, make_seed_trainer, stored_behaviour_bonus, stored_step_behaviour,
)


@pytest.fixture(scope="module")
def shaped_env():
    return ShapedTeamEnv("2s3z")


def _shaped(env, state, target, weight, spread_target=0.0, spread_weight=0.0):
    f = jnp.float32
    return state._replace(target=f(target), weight=f(weight), spread_target=f(spread_target),
                          spread_weight=f(spread_weight))


def test_the_movement_term_of_a_hand_made_step(shaped_env):
    _, _, _, state = shaped_env.reset(jax.random.PRNGKey(0))
    smax = state.smax
    n = shaped_env.num_agents
    alive = smax.state.unit_alive.at[:n].set(jnp.array([True, True, True, True, False]))
    smax = smax.replace(state=smax.state.replace(unit_alive=alive))
    state = state._replace(smax=smax)
    # Two moves, one stop (neither), one attack; the dead ally's move does not count:
    # share 2 / 3. No spread weight: the bonus is the movement term alone.
    actions = jnp.array([0, 2, STOP_ACTION, FIRST_ATTACK_ACTION, 1])
    bonus = shaped_env.bonus(_shaped(shaped_env, state, 0.25, 0.3), actions, smax)
    np.testing.assert_allclose(float(bonus), -0.3 * (2 / 3 - 0.25), rtol=1e-5)
    stopped = jnp.full((n,), STOP_ACTION)  # nobody moved or attacked: no bonus either way
    assert float(shaped_env.bonus(_shaped(shaped_env, state, 1.0, 1.0), stopped, smax)) == 0.0


def test_the_spread_term_measures_the_alive_allies_after_the_step(shaped_env):
    _, _, _, state = shaped_env.reset(jax.random.PRNGKey(0))
    smax = state.smax
    n = shaped_env.num_agents
    # Allies 0, 1, 2 alive at (0, 0), (4, 0), (0, 3) after the step: pair distances 4, 3, 5,
    # mean 4 -> 0.5 (over 8).
    positions = smax.state.unit_positions.at[:3].set(jnp.array([[0., 0.], [4., 0.], [0., 3.]]))
    alive = smax.state.unit_alive.at[:n].set(jnp.array([True, True, True, False, False]))
    after = smax.replace(state=smax.state.replace(unit_positions=positions, unit_alive=alive))
    stopped = jnp.full((n,), STOP_ACTION)  # no movement term: the bonus is the spread term
    shaped = _shaped(shaped_env, state, 0.0, 1.0, 0.2, 0.3)
    np.testing.assert_allclose(float(shaped_env.bonus(shaped, stopped, after)),
                               -0.3 * (0.5 - 0.2), rtol=1e-5)
    lone = after.replace(state=after.state.replace(unit_alive=alive.at[1:n].set(False)))
    assert float(shaped_env.bonus(shaped, stopped, lone)) == 0.0  # one ally: no spread term


def test_shaping_pulls_toward_any_descriptor_the_run_chose():
    """With melee depth as the second descriptor, the second term is its step value after
    the step, mapped by the run's range and not clipped: a zealot 3 past the enemy centroid
    along the battle axis, over the range -4 to 2, is at 7 / 6."""
    specs = (DescriptorSpec("movement_share", 0.0, 1.0), DescriptorSpec("melee_depth", -4.0, 2.0))
    env = ShapedTeamEnv("2s3z", specs)
    _, _, _, state = env.reset(jax.random.PRNGKey(0))
    n = env.num_agents
    units = state.smax.state
    melee = np.flatnonzero(np.asarray(env.env.unit_type_attack_ranges)[
        np.asarray(units.unit_types[:n])] < 3.0)
    start_allies = np.asarray(units.unit_positions[:n]).mean(0)
    start_enemies = np.asarray(units.unit_positions[n:]).mean(0)
    axis = (start_enemies - start_allies) / np.linalg.norm(start_enemies - start_allies)
    positions = units.unit_positions
    for i in melee:  # every melee ally short of the enemies but one, 3 past their centroid
        positions = positions.at[i].set(start_allies)
    positions = positions.at[melee[0]].set(start_enemies + 3.0 * axis)
    after = state.smax.replace(state=units.replace(unit_positions=positions))
    stopped = jnp.full((n,), STOP_ACTION)
    shaped = _shaped(env, state, 0.0, 0.0, 0.5, 0.2)
    np.testing.assert_allclose(float(env.bonus(shaped, stopped, after)),
                               -0.2 * abs((3.0 + 4.0) / 6.0 - 0.5), rtol=1e-4)


def test_stored_episodes_give_the_terms_the_env_measures(team_env, tiny_nets):
    """The PG emitter's bonus is computed from replayed episodes (actions and float16 world
    states), not from env states: on a recorded rollout it gives, step by step, the movement
    share of the allies the env had alive (so the descriptor's, pooled) and after each step
    their spread."""
    n, units = team_env.num_agents, team_env.num_agents + team_env.spec.num_enemies
    params = tiny_nets.init(jax.random.PRNGKey(2))
    result = measured_rollout(team_env, tiny_nets, params, jax.random.PRNGKey(3), 8,
                              record=Record(transitions=True, units=True))
    tr, trace = result.transitions, result.units
    batch_major = lambda x: jnp.swapaxes(x, 0, 1)  # the replay layout (E, T, ...)
    actions, states = batch_major(tr.actions), batch_major(tr.state).astype(jnp.float16)
    share, defined, spread, has_pair = map(np.asarray, stored_step_behaviour(actions, states, n,
                                                                             units))
    valid = np.asarray(batch_major(tr.valid))
    # The env's own count, over the allies it had alive (the stored terms see actions only).
    acts, alive = np.asarray(actions), np.asarray(batch_major(trace.alive[:, :, :n]))
    moves = (alive & (acts < NUM_MOVE_ACTIONS)).sum(-1)
    acted = moves + (alive & (acts >= FIRST_ATTACK_ACTION)).sum(-1)
    np.testing.assert_array_equal(defined[valid], (acted > 0)[valid])
    np.testing.assert_allclose(share[valid], (moves / np.maximum(acted, 1))[valid], rtol=1e-6)
    np.testing.assert_allclose(moves[valid].sum() / acted[valid].sum(),
                               float(descriptors_from_stats(result.stats)[0]), rtol=1e-6)
    assert (~alive[valid]).any()  # allies died: their forced stops are left out
    env_spread, env_pair = jax.vmap(jax.vmap(mean_pairwise_distance))(
        trace.positions[:, :, :n], trace.alive[:, :, :n])
    after = lambda x: np.asarray(batch_major(x))[:, 1:]  # the state stored before step t + 1
    np.testing.assert_array_equal(has_pair[:, :-1], after(env_pair))
    np.testing.assert_allclose(spread[:, :-1], after(env_spread) / SPREAD_SCALE, atol=3e-3)
    assert spread.std() > 0.05  # positions really change over the episodes
    bonus = np.asarray(stored_behaviour_bonus(actions, states, batch_major(tr.valid), 0.2, 0.5,
                                              0.6, 0.3, n, units))
    expected = (-0.5 * np.where(defined, np.abs(share - 0.2), 0)
                - 0.3 * np.where(has_pair, np.abs(spread - 0.6), 0))
    np.testing.assert_allclose(bonus[valid], expected[valid], rtol=1e-5)
    assert not defined[valid].all()  # some steps nobody moved or attacked: no movement term
    assert (bonus[~valid] == 0).all() and (~valid).any()  # padding after an episode: nothing


FLANK_GRID = (DescriptorSpec("movement_share", 0.0, 1.0), DescriptorSpec("melee_flank", 0.0, 0.3))


@pytest.fixture(scope="module")
def episode_env():
    return ShapedTeamEnv("2s3z", FLANK_GRID, shaping="episode")


def test_auto_shaping_takes_what_the_descriptors_ask_for():
    """A 0-or-1 step descriptor (melee_flank) gets episode shaping; the thesis' two keep the
    step shaping that made the bundled seeds; a growth run recorded before the choice
    existed resumes with step shaping."""
    from qd_core.config import DEFAULT_DESCRIPTORS, GrowthConfig
    from qd_core.descriptors import resolve_shaping

    assert resolve_shaping("auto", DEFAULT_DESCRIPTORS) == "step"
    assert resolve_shaping("auto", FLANK_GRID) == "episode"
    assert resolve_shaping("step", FLANK_GRID) == "step"
    assert SeedsConfig().shaping == "auto"
    recorded = GrowthConfig().to_dict()
    del recorded["seeds"]["shaping"]
    assert GrowthConfig.from_dict(recorded).seeds.shaping == "step"
    with pytest.raises(ValueError, match="unknown shaping"):
        SeedsConfig(shaping="often").validate()


def test_episode_shaping_of_a_hand_made_step(episode_env):
    """The bonus is how much the step brings the episode's running movement share toward the
    target: from 1 move in 4 actions (share 0.25, target 0.5: |1 - 0.5 x 4| = 1), two moves
    and one attack make 3 in 7 (|3 - 3.5| = 0.5), so the bonus is +weight x 0.5."""
    _, _, _, state = episode_env.reset(jax.random.PRNGKey(0))
    smax = state.smax
    n = episode_env.num_agents
    alive = smax.state.unit_alive.at[:n].set(jnp.array([True, True, True, True, False]))
    smax = smax.replace(state=smax.state.replace(unit_alive=alive))
    state = _shaped(episode_env, state._replace(smax=smax, sums=jnp.array([[1., 4.], [0., 0.]])),
                    0.5, 0.3)
    actions = jnp.array([0, 2, STOP_ACTION, FIRST_ATTACK_ACTION, 1])
    np.testing.assert_allclose(float(episode_env.bonus(state, actions, smax)), 0.3 * 0.5,
                               rtol=1e-5)
    # The same step toward a share of 0.1 (|1 - 0.4| = 0.6 -> |3 - 0.7| = 2.3) is penalised.
    np.testing.assert_allclose(float(episode_env.bonus(state._replace(target=jnp.float32(0.1)),
                                                       actions, smax)),
                               -0.3 * (2.3 - 0.6), rtol=1e-5)


def test_episode_shaping_adds_up_to_the_episodes_distance_from_its_targets(episode_env):
    """Over a whole episode of random play the bonuses telescope: their sum is -weight x
    |numerator - raw target x denominator| / range per descriptor, on the episode's sums."""
    _, _, avail, state = episode_env.reset(jax.random.PRNGKey(4))
    state = _shaped(episode_env, state, 0.4, 0.5, 0.6, 0.7)
    step = jax.jit(lambda k, s, a: episode_env.step(k, s, a, False))
    bonus = jax.jit(episode_env.bonus)
    total, key = 0.0, jax.random.PRNGKey(5)
    for _ in range(200):
        key, k_act, k_env = jax.random.split(key, 3)
        actions = jax.random.categorical(k_act, jnp.where(avail, 0.0, -1e10))
        _, _, avail, new, _, done = step(k_env, state, actions)
        total += float(bonus(state, actions, new.smax))
        state = new
        if bool(done):
            break
    assert bool(done), "the episode did not end"
    sums = np.asarray(state.sums, np.float64)
    assert (sums[:, 1] > 0).all()  # both descriptors measured something
    expected = -0.5 * abs(sums[0, 0] - 0.4 * sums[0, 1]) - 0.7 * abs(
        sums[1, 0] - 0.6 * 0.3 * sums[1, 1]) / 0.3
    np.testing.assert_allclose(total, expected, rtol=1e-4, atol=1e-4)


def test_targets_survive_the_batched_auto_reset(episode_env):
    """... and a fresh episode starts its running sums from zero."""
    shaped_env = episode_env
    envs = 4
    _, _, avail, states = jax.vmap(shaped_env.reset)(jax.random.split(jax.random.PRNGKey(1), envs))
    targets = jnp.linspace(0, 1, envs)
    states = states._replace(target=targets, weight=jnp.ones(envs),
                             spread_target=targets[::-1], spread_weight=jnp.ones(envs))
    step = jax.jit(shaped_env.step_batch_auto_reset)
    ended = np.zeros(envs, bool)
    key = jax.random.PRNGKey(2)
    for _ in range(100):
        key, k_act, k_env = jax.random.split(key, 3)
        actions = jax.random.categorical(k_act, jnp.where(avail, 0.0, -1e10))
        _, _, avail, states, reward, done = step(jax.random.split(k_env, envs), states, actions)
        ended |= np.asarray(done)
        sums = np.asarray(states.sums)
        assert (sums[np.asarray(done)] == 0).all() and (sums[~np.asarray(done), :, 1] > 0).all()
        np.testing.assert_array_equal(np.asarray(states.target), np.asarray(targets))
        np.testing.assert_array_equal(np.asarray(states.spread_target),
                                      np.asarray(targets[::-1]))
    assert ended.any(), "no episode ended: the test would not exercise a reset"


def test_shaping_moves_the_movement_share_toward_each_target(team_env):
    """Two seeds of one tiny team, targets 0 and 1: after a short training, on the same
    evaluation keys, the high target's seed moves clearly more than the low one's. (The
    untrained team only moves, share 1.0, so the low target is the one that must change.)"""
    cfg = SeedsConfig(
        targets=(0.0, 1.0), weight=1.0,
        train=tiny_config(num_envs=8, buffer_size=128, batch_size=16, eps_start=0.3,
                          eps_decay=0.3, total_steps=8 * 32 * 40, test_envs=32))
    nets = TeamNetworks(team_env.spec, TINY_NET)
    params = nets.init(jax.random.PRNGKey(4))
    trainer = make_seed_trainer(cfg, nets)
    states = trainer.init(jax.random.PRNGKey(0), params)
    key = jax.random.PRNGKey(9)
    start = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    _, before = jax.device_get(trainer.evaluate(start, key))
    states, loss = trainer.run_updates(states, trainer.num_updates)
    assert np.isfinite(np.asarray(loss)).all()
    _, after = jax.device_get(trainer.evaluate(states.params, key))
    low, high = after[:, 0]
    assert high > low + 0.2, after
    assert low < before[0, 0] - 0.2, (before, after)


def test_spread_shaping_moves_the_ally_spread_toward_each_target(team_env):
    """Two seeds of one tiny team, spread targets 0 and 1, the movement term all but off:
    after a short training, on the same evaluation keys, the target-1 seed spreads out far
    wider than the target-0 one, which ends tighter than the team started. Trained again with
    the targets swapped and everything else the same, the two seeds swap: the target, not the
    seed's keys, decides which one spreads.

    The learner is myopic (gamma 0, unscaled rewards) so that a test's budget shows the
    term's direction. (At gamma 0.99 and this budget both seeds spread out alike, as any team
    that learns to live longer does.) The term with its sign flipped fails here."""
    cfg = SeedsConfig(
        targets=(0.5, 0.5), weight=1e-4, spread_targets=(0.0, 1.0), spread_weight=1.0,
        train=tiny_config(num_envs=8, buffer_size=128, batch_size=16, gradient_steps=8,
                          eps_start=0.3, eps_decay=0.3, total_steps=8 * 32 * 40, test_envs=32,
                          loss=QmixLossConfig(gamma=0.0, reward_scale=1.0)))
    nets = TeamNetworks(team_env.spec, TINY_NET)
    params = nets.init(jax.random.PRNGKey(5))
    trainer = make_seed_trainer(cfg, nets)
    key = jax.random.PRNGKey(9)
    start = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    _, before = jax.device_get(trainer.evaluate(start, key))

    def trained_spreads(spread_targets):
        states = trainer.init(jax.random.PRNGKey(1), params)
        env_state = states.envs.env_state
        env_state = env_state._replace(spread_target=jnp.broadcast_to(
            jnp.asarray(spread_targets)[:, None], env_state.spread_target.shape))
        states = states._replace(envs=states.envs._replace(env_state=env_state))
        states, loss = trainer.run_updates(states, trainer.num_updates)
        assert np.isfinite(np.asarray(loss)).all()
        return jax.device_get(trainer.evaluate(states.params, key))[1][:, 1]

    tight, wide = trained_spreads((0.0, 1.0))
    assert wide > tight + 0.3, (before, tight, wide)
    assert tight < before[0, 1] - 0.1, (before, tight, wide)
    wide_now, tight_now = trained_spreads((1.0, 0.0))  # the same seeds, targets swapped
    assert wide_now > tight_now + 0.3, (wide_now, tight_now)


def test_runs_that_differ_only_in_targets_or_seed_share_their_programs():
    """A growth run's rounds and a pipeline's stages train again with other targets, seeds
    and start files: they build (and compile) the programs once per process. Another count
    of seeds or another training size is another program."""
    from dataclasses import replace

    from qd_core.shaping import _program_config, _seed_programs
    from qmix_rl.pretrain import pretraining_programs

    cfg = SeedsConfig(targets=(0.2, 0.6), spread_targets=(0.3, 0.5), train=tiny_config())
    other = replace(cfg, targets=(0.9, 0.1), spread_targets=(0.8, 0.2),
                    train=replace(cfg.train, seed=5), init_policy="elsewhere/policy.safetensors")
    programs = _seed_programs(_program_config(cfg))
    assert _seed_programs(_program_config(other)) is programs
    assert _seed_programs(_program_config(replace(cfg, targets=(0.2,), spread_targets=(0.3,)))
                          ) is not programs
    assert pretraining_programs(tiny_config()) is pretraining_programs(
        tiny_config(seed=3, test_every=0.25))
    assert pretraining_programs(tiny_config(num_envs=16)) is not pretraining_programs(
        tiny_config())


def test_a_compiled_program_is_kept_per_owner_and_shapes_and_the_oldest_goes_first():
    from smax_runtime.memory import CompiledPrograms

    programs, compiled = CompiledPrograms(size=2), []

    def compile_as(name):
        return lambda: compiled.append(name) or name

    small, large = {"w": np.zeros((2, 3), np.float32)}, {"w": np.zeros((4, 3), np.float32)}
    assert programs.get("a", small, compile_as("a-small")) == "a-small"
    assert programs.get("a", {"w": np.ones((2, 3), np.float32)}, compile_as("x")) == "a-small"
    assert programs.get("a", large, compile_as("a-large")) == "a-large"  # other shapes
    assert programs.get("b", small, compile_as("b-small")) == "b-small"  # another owner
    assert programs.get("a", small, compile_as("a-small")) == "a-small"  # dropped, again
    assert compiled == ["a-small", "a-large", "b-small", "a-small"]
