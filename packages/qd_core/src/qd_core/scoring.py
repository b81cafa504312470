"""Fitness and behaviour descriptors of a team, from the shared greedy rollout.

fitness (thesis eq 3.2) = mean(R) - var(R) + allies alive at the end / (allies x envs),
R the unscaled episode returns over the E envs; at most 3.0.
The descriptors are the run's two (qd_core.descriptors; by default the thesis' movement
share, eq 3.3-3.4, and ally spread, eq 3.5), pooled over all E episodes of a genotype. The
rollout accumulates their sums in its scan carry, so scoring never stores per-step unit
states.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.rollout import EpisodeStats, Record, Transitions, greedy_rollout

from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec
from qd_core.descriptors import descriptors_from_sums, episode_measures

__all__ = ["Scores", "fitness_from_stats", "descriptors_from_stats", "score_team",
           "measured_rollout", "score_team_again", "score_team_fitness", "team_measure"]


class Scores(NamedTuple):
    fitness: jax.Array  # (...,)
    descriptors: jax.Array  # (..., 2): the run's two descriptors


def fitness_from_stats(stats: EpisodeStats, num_allies: int) -> jax.Array:
    """Eq 3.2 over the env axis (last axis) of `stats`."""
    returns = stats.episode_return
    survivors = jnp.sum(stats.allies_alive, axis=-1) / (num_allies * returns.shape[-1])
    return jnp.mean(returns, axis=-1) - jnp.var(returns, axis=-1) + survivors


def descriptors_from_stats(stats: EpisodeStats,
                           descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS
                           ) -> jax.Array:
    """The QD descriptors pooled over the env axis (last axis), from a rollout that measured
    `descriptors` (`team_measure`)."""
    return descriptors_from_sums(stats.measure_sums, descriptors)


def team_measure(team_env: TeamEnv, descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS):
    """The rollout's `measure` for `descriptors` on `team_env`'s scenario."""
    return episode_measures(descriptors, team_env.env, team_env.spec.num_agents)


def measured_rollout(team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array,
                     num_envs: int, descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS,
                     record: Record = Record()):
    """`greedy_rollout` that also measures `descriptors` (for `descriptors_from_stats`)."""
    return greedy_rollout(team_env, nets, params, key, num_envs, record,
                          team_measure(team_env, descriptors))


def score_team(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int,
    descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS,
) -> tuple[Scores, Transitions]:
    """Score one genotype over `num_envs` envs (one first episode each); also returns its
    episodes (time-major) for the replay buffer. vmap over genotypes for a batch."""
    result = measured_rollout(team_env, nets, params, key, num_envs, descriptors,
                              Record(transitions=True))
    scores = Scores(
        fitness=fitness_from_stats(result.stats, team_env.spec.num_agents),
        descriptors=descriptors_from_stats(result.stats, descriptors),
    )
    return scores, result.transitions


def score_team_again(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int,
    descriptors: Sequence[DescriptorSpec] = DEFAULT_DESCRIPTORS,
) -> Scores:
    """Fitness and descriptors of one genotype over `num_envs` fresh envs, recording no
    episodes: a second look at a team already scored."""
    stats = measured_rollout(team_env, nets, params, key, num_envs, descriptors).stats
    return Scores(fitness=fitness_from_stats(stats, team_env.spec.num_agents),
                  descriptors=descriptors_from_stats(stats, descriptors))


def score_team_fitness(
    team_env: TeamEnv, nets: TeamNetworks, params: TeamParams, key: jax.Array, num_envs: int
) -> jax.Array:
    """Eq 3.2 of one genotype over `num_envs` fresh envs, recording no episodes."""
    result = greedy_rollout(team_env, nets, params, key, num_envs)
    return fitness_from_stats(result.stats, team_env.spec.num_agents)
