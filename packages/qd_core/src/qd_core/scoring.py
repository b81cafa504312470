"""Fitness and behaviour descriptors of a team, from the shared greedy rollout.

fitness (thesis eq 3.2) = mean(R) - var(R) + allies alive at the end / (allies x envs),
R the unscaled episode returns over the E envs; at most 3.0.
movement share (eq 3.3-3.4) = movement / (movement + attack) actions of alive allies,
"stop" counting as neither; ally spread (eq 3.5) = mean over steps of the mean pairwise
distance between alive allies, divided by 8 (a quarter of the map) and clipped to [0, 1].
Both descriptors are pooled over all E episodes of a genotype. The rollout accumulates the
counts and sums in its scan carry, so scoring never stores per-step unit states.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.rollout import EpisodeStats, Record, Transitions, greedy_rollout

SPREAD_SCALE = 8.0  # ally spread is the mean pairwise distance over a quarter of the map

__all__ = ["SPREAD_SCALE", "Scores", "fitness_from_stats", "descriptors_from_stats", "score_team",
           "score_team_again", "score_team_fitness"]


class Scores(NamedTuple):
    fitness: jax.Array  # (...,)
    descriptors: jax.Array  # (..., 2): movement share, ally spread


def fitness_from_stats(stats: EpisodeStats, num_allies: int) -> jax.Array:
    """Eq 3.2 over the env axis (last axis) of `stats`."""
    returns = stats.episode_return
    survivors = jnp.sum(stats.allies_alive, axis=-1) / (num_allies * returns.shape[-1])
    return jnp.mean(returns, axis=-1) - jnp.var(returns, axis=-1) + survivors


def descriptors_from_stats(stats: EpisodeStats) -> jax.Array:
    """(movement share, ally spread) pooled over the env axis (last axis): the QD
    descriptors (thesis eq 3.3-3.5)."""
    moves = jnp.sum(stats.move_actions, axis=-1)
    acted = moves + jnp.sum(stats.attack_actions, axis=-1)
    # A team that only ever stops has no movement share to speak of; 0 places it with
    # the teams that never move.
    movement_share = jnp.where(acted > 0, moves / jnp.maximum(acted, 1.0), 0.0)
    steps = jnp.sum(stats.spread_steps, axis=-1)
    spread = jnp.sum(stats.spread_sum, axis=-1) / jnp.maximum(steps, 1.0)
    ally_spread = jnp.clip(spread / SPREAD_SCALE, 0.0, 1.0)
    return jnp.stack([movement_share, ally_spread], axis=-1)


def score_team(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int
) -> tuple[Scores, Transitions]:
    """Score one genotype over `num_envs` envs (one first episode each); also returns its
    episodes (time-major) for the replay buffer. vmap over genotypes for a batch."""
    result = greedy_rollout(team_env, nets, params, key, num_envs, Record(transitions=True))
    scores = Scores(
        fitness=fitness_from_stats(result.stats, team_env.spec.num_agents),
        descriptors=descriptors_from_stats(result.stats),
    )
    return scores, result.transitions


def score_team_again(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int
) -> Scores:
    """Fitness and descriptors of one genotype over `num_envs` fresh envs, recording no
    episodes: a second look at a team already scored."""
    stats = greedy_rollout(team_env, nets, params, key, num_envs).stats
    return Scores(fitness=fitness_from_stats(stats, team_env.spec.num_agents),
                  descriptors=descriptors_from_stats(stats))


def score_team_fitness(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int
) -> jax.Array:
    """Eq 3.2 of one genotype over `num_envs` fresh envs, recording no episodes."""
    result = greedy_rollout(team_env, nets, params, key, num_envs)
    return fitness_from_stats(result.stats, team_env.spec.num_agents)
