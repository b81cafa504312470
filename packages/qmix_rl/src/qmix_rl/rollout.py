"""The one greedy rollout: every env plays exactly its first episode.

Pretraining tests, QD scoring, re-evaluation, rendering and playstyle tagging all call
`greedy_rollout`; what each needs beyond returns is switched on with `Record`, so that plain
evaluation does not pay for storing trajectories.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks, TeamParams

# SMAX discrete actions: 0-3 move, 4 stop, 5+i attack enemy i.
NUM_MOVE_ACTIONS = 4
STOP_ACTION = 4
FIRST_ATTACK_ACTION = 5


@dataclass(frozen=True)
class Record:
    """Which per-step quantities the rollout keeps (static: changes the compiled function)."""

    transitions: bool = False  # obs, state, avail, actions, rewards, dones: for replay
    units: bool = False  # positions, health, alive, attack targets: for tags and rendering


class EpisodeStats(NamedTuple):
    """Per-env totals over the first episode, accumulated in the scan carry."""

    episode_return: jax.Array  # (E,) unscaled
    won: jax.Array  # (E,) bool: all enemies dead with an ally alive
    allies_alive: jax.Array  # (E,) allies alive at the episode's end
    length: jax.Array  # (E,) env steps played
    # One (numerator (E,), denominator (E,)) pair per measure of the rollout's `measure`,
    # summed over the episode's steps: the descriptors' raw material (qd_core.descriptors).
    measure_sums: tuple = ()


class Transitions(NamedTuple):
    """Time-major (T, E, ...) episode data in the replay layout; `valid` marks real steps."""

    obs: jax.Array
    state: jax.Array
    avail: jax.Array
    actions: jax.Array
    reward: jax.Array
    done: jax.Array
    valid: jax.Array


class UnitTrace(NamedTuple):
    """Time-major (T, E, units, ...) unit quantities *before* each step, allies first."""

    positions: jax.Array
    health: jax.Array
    alive: jax.Array
    actions: jax.Array  # (T, E, allies)
    attack_target: jax.Array  # (T, E, allies) enemy index or -1
    active: jax.Array  # (T, E) the env's episode is still running at this step
    unit_types: jax.Array  # (E, units)
    unit_teams: jax.Array  # (E, units)


class RolloutResult(NamedTuple):
    stats: EpisodeStats
    transitions: Optional[Transitions]
    units: Optional[UnitTrace]


def mean_pairwise_distance(positions: jax.Array, alive: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean distance over pairs of alive units, and whether at least one pair exists."""
    diff = positions[:, None, :] - positions[None, :, :]
    dist = jnp.sqrt(jnp.sum(diff**2, axis=-1) + 1e-12)
    n = alive.shape[0]
    pair = alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)
    pairs = jnp.sum(pair)
    return jnp.sum(jnp.where(pair, dist, 0.0)) / jnp.maximum(pairs, 1), pairs > 0


# (units before, allies' actions, units after, units at the episode's start, step index)
# of one env -> one (numerator, denominator) pair per quantity; see `play_rollout`.
StepMeasure = Callable[..., tuple]


def _no_episodes(num_envs: int, num_measures: int) -> EpisodeStats:
    zeros = jnp.zeros((num_envs,))
    return EpisodeStats(episode_return=zeros, won=jnp.zeros((num_envs,), bool),
                        allies_alive=jnp.zeros((num_envs,)), length=zeros,
                        measure_sums=tuple((zeros, zeros) for _ in range(num_measures)))


def _add_step(stats: EpisodeStats, alive_after_step, n_allies: int, active, ends_now, reward,
              measured: tuple) -> EpisodeStats:
    """The totals after one step: `active` envs were still in their first episode,
    `alive_after_step` marks the units after it, `measured` is the step's measures."""
    alive_after = jnp.sum(alive_after_step[:, :n_allies], axis=-1)
    enemies_after = jnp.sum(alive_after_step[:, n_allies:], axis=-1)
    counted = lambda x: jnp.where(active, x, 0.0)
    return EpisodeStats(
        episode_return=stats.episode_return + jnp.where(active, reward, 0.0),
        won=jnp.where(ends_now, (enemies_after == 0) & (alive_after > 0), stats.won),
        allies_alive=jnp.where(ends_now, alive_after, stats.allies_alive),
        length=stats.length + active,
        measure_sums=tuple((num + counted(n), den + counted(d))
                           for (num, den), (n, d) in zip(stats.measure_sums, measured)),
    )


def greedy_rollout(
    team_env: TeamEnv,
    nets: TeamNetworks,
    params: TeamParams,
    key: jax.Array,
    num_envs: int,
    record: Record = Record(),
    measure: Optional[StepMeasure] = None,
) -> RolloutResult:
    """Play one episode in each of `num_envs` envs with greedy actions. Jittable;
    `num_envs`, `record` and `measure` must be static. Steps after an env's episode ended
    are played on the frozen terminal state and count for nothing."""

    def greedy(hidden, obs, avail, units, t):
        hidden, q = nets.act_step(params.agent, hidden, obs, avail)
        return hidden, jnp.argmax(q, axis=-1)

    return play_rollout(team_env, greedy, nets.initial_hidden((num_envs,)), key, num_envs,
                        record, measure)


def _count_measures(measure: Optional[StepMeasure], env_state, num_allies: int) -> int:
    if measure is None:
        return 0
    one = jax.tree.map(lambda x: x[0], env_state.state)
    actions = jnp.zeros((num_allies,), jnp.int32)
    return len(jax.eval_shape(measure, one, actions, one, one, jnp.int32(0)))


def play_rollout(team_env: TeamEnv, act: Callable, hidden, key: jax.Array, num_envs: int,
                 record: Record = Record(), measure: Optional[StepMeasure] = None
                 ) -> RolloutResult:
    """`greedy_rollout` with any actor: `act(hidden, obs, avail, units, t)` returns the next
    hidden state and the allies' actions (E, allies) from the batched observations, action
    masks and SMAX unit state (`units`: positions, health, alive, types, cooldowns) at step
    `t`; `hidden` is its initial state (any pytree). Scripted teams play through it, so their
    episodes are measured exactly as a policy's are.

    `measure(before, actions, after, start, t)` (optional) reads one env's SMAX unit states
    before and after step `t`, its allies' actions and the state its episode started from,
    and returns (numerator, denominator) pairs that `EpisodeStats.measure_sums` adds up over
    the episode: what the QD descriptors are made of, computed as the episode runs so that
    scoring stores no per-step unit states."""
    spec = team_env.spec
    n_allies = spec.num_agents
    reset_keys, step_key = jax.random.split(key)
    obs, world, avail, env_state = jax.vmap(team_env.reset)(jax.random.split(reset_keys, num_envs))
    stats = _no_episodes(num_envs, _count_measures(measure, env_state, n_allies))
    active = jnp.ones((num_envs,), bool)
    step_env = jax.vmap(lambda k, s, a: team_env.step(k, s, a, auto_reset=False))
    start = env_state.state

    def step(carry, xs):
        step_key_t, t = xs
        obs, world, avail, env_state, hidden, active, stats = carry
        units = env_state.state
        hidden, actions = act(hidden, obs, avail, units, t)
        is_attack = actions >= FIRST_ATTACK_ACTION
        n_obs, n_world, n_avail, n_state, reward, done = step_env(
            jax.random.split(step_key_t, num_envs), env_state, actions
        )
        ends_now = active & done
        measured = () if measure is None else jax.vmap(
            measure, in_axes=(0, 0, 0, 0, None))(units, actions, n_state.state, start, t)
        stats = _add_step(stats, n_state.state.unit_alive, n_allies, active, ends_now, reward,
                          measured)
        out = {}
        if record.transitions:
            out["transitions"] = Transitions(
                obs=obs, state=world, avail=avail, actions=actions,
                reward=jnp.where(active, reward, 0.0), done=ends_now, valid=active,
            )
        if record.units:
            out["units"] = (
                units.unit_positions, units.unit_health, units.unit_alive, actions,
                jnp.where(is_attack, actions - FIRST_ATTACK_ACTION, -1), active,
            )
        # A finished env keeps its terminal state so nothing of a next episode leaks in.
        keep = lambda new, old: jnp.where(
            active.reshape(-1, *([1] * (new.ndim - 1))), new, old
        )
        n_state = jax.tree.map(keep, n_state, env_state)
        carry = (n_obs, n_world, n_avail, n_state, hidden, active & ~done, stats)
        return carry, out

    carry = (obs, world, avail, env_state, hidden, active, stats)
    steps = (jax.random.split(step_key, spec.max_steps), jnp.arange(spec.max_steps))
    carry, out = jax.lax.scan(step, carry, steps)
    stats = carry[-1]
    trace = None
    if record.units:
        pos, health, alive, actions, target, act_ = out["units"]
        trace = UnitTrace(
            positions=pos, health=health, alive=alive, actions=actions, attack_target=target,
            active=act_, unit_types=env_state.state.unit_types,
            unit_teams=env_state.state.unit_teams,
        )
    return RolloutResult(stats=stats, transitions=out.get("transitions"), units=trace)
