"""Placing teams where they play: every team plays the same fresh battles, goes to the cell of
the descriptors measured on them, and a repertoire keeps one team per such cell, the one
that won most. Growth places its teams each round (qd_core.growth); a `qd evolve` run with
`placement_envs` places its elites and its starting teams once at the end (qd_core.run), so
that a strong team that a luckier, weaker offspring displaced from its stored cell during
the search is not lost."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec
from qd_core.grid import cell_index, grid_shape
from qd_core.repertoire import Repertoire, save_repertoire
from qd_core.scoring import descriptors_from_stats, fitness_from_stats, measured_rollout
from qmix_rl.config import NetworkConfig
from qmix_rl.networks import TeamNetworks, TeamParams
from smax_runtime.env import TeamEnv
from smax_runtime.fileio import atomic_write_csv

PLACEMENT_FILE = "placement.csv"
# Placement keys are folded away from every other stream, so its battles are fresh.
PLACEMENT_STREAM = 0x9A0
# A `qd evolve` run's one placement, away from growth's rounds (PLACEMENT_STREAM + round).
RUN_PLACEMENT_STREAM = PLACEMENT_STREAM + 0x10000


@dataclass(frozen=True)
class PlacedTeam:
    team: int  # index in the round's team list
    label: str
    stored_cell: int  # -1 for a team not yet in a repertoire
    played_cell: int
    win_rate: float
    fitness: float
    descriptor: tuple[float, float]  # the run's two descriptors on the placement's battles

    def row(self, names: Sequence[str]) -> dict:
        """Its row of placement.csv, whose descriptor columns are named `names`."""
        return dict(zip(placement_columns(names), (
            self.team, self.label, self.stored_cell, self.played_cell, self.win_rate,
            self.fitness, *self.descriptor)))


# placement.csv's and targets.csv's columns, with the descriptor columns named after the
# run's descriptors `names`.
def placement_columns(names: Sequence[str]) -> tuple[str, ...]:
    return ("team", "label", "stored_cell", "played_cell", "win_rate", "fitness", *names)


def played_view(placed: Sequence[PlacedTeam]) -> dict[int, PlacedTeam]:
    """One team per played cell: the highest win rate, then fitness, then lowest index."""
    best: dict[int, PlacedTeam] = {}
    for t in sorted(placed, key=lambda t: (-t.win_rate, -t.fitness, t.team)):
        best.setdefault(t.played_cell, t)
    return best


@lru_cache(maxsize=4)
def _placement_fn(scenario: str, network: NetworkConfig, num_envs: int,
                  descriptors: tuple[DescriptorSpec, ...]):
    team_env = TeamEnv(scenario)
    nets = TeamNetworks(team_env.spec, network)

    def one(params, key):
        stats = measured_rollout(team_env, nets, params, key, num_envs, descriptors).stats
        return (jnp.mean(stats.won), fitness_from_stats(stats, team_env.spec.num_agents),
                descriptors_from_stats(stats, descriptors))

    # Every team plays the same keys, so their differences are the policies'.
    return jax.jit(lambda stacked, key: jax.lax.map(lambda p: one(p, key), stacked))


def placement_key(seed: int, r: int) -> jax.Array:
    """The key of round `r`'s placement battles."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), PLACEMENT_STREAM + r)


def place_teams(teams: Sequence[TeamParams], labels: Sequence[str], stored: Sequence[int],
                scenario: str, network: NetworkConfig, num_envs: int, key,
                descriptors: tuple[DescriptorSpec, ...] = DEFAULT_DESCRIPTORS
                ) -> list[PlacedTeam]:
    """Play every team on the same `num_envs` fresh envs; padded to a multiple of 8 teams so
    that rounds of nearby sizes share one compiled program."""
    n = len(teams)
    padded = list(teams) + [teams[0]] * (-n % 8)
    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
                           *padded)
    won, fitness, desc = jax.device_get(
        _placement_fn(scenario, network, num_envs, tuple(descriptors))(stacked, key))
    cells = np.asarray(cell_index(jnp.asarray(desc[:n]), grid_shape(descriptors)))
    return [PlacedTeam(i, labels[i], int(stored[i]), int(cells[i]), float(won[i]),
                       float(fitness[i]), (float(desc[i, 0]), float(desc[i, 1])))
            for i in range(n)]


def placed_repertoire(teams: Sequence[TeamParams], placed: Sequence[PlacedTeam],
                      template: Repertoire, keep_stored: bool = False) -> Repertoire:
    """A repertoire holding, in every cell where one of `placed` plays, the strongest of
    them there (`played_view`) with the fitness and descriptors of its placement; the grid,
    team spec, network and config are `template`'s.

    With `keep_stored` (`template` the grid the teams were stored in), a cell where none of
    them plays keeps `template`'s team, if that team is not placed elsewhere: a team that
    lost the cell where it played to a stronger one stays in its stored cell rather than
    being dropped, since on other battles it may well play there."""
    view = played_view(placed)
    if keep_stored:
        fitness, descriptors = template.fitness.copy(), template.descriptor.copy()
        genotypes = jax.tree.map(np.array, template.genotypes)
        moved = {t.stored_cell for t in view.values() if t.stored_cell >= 0}
        for cell in moved - set(view):  # its team now holds the cell where it plays
            fitness[cell] = -np.inf
    else:
        fitness = np.full(template.fitness.shape, -np.inf, np.float32)
        descriptors = np.zeros(template.descriptor.shape, np.float32)
        genotypes = jax.tree.map(np.zeros_like, template.genotypes)
    for cell, team in view.items():
        fitness[cell] = team.fitness
        descriptors[cell] = team.descriptor
        for leaf, value in zip(jax.tree.leaves(genotypes), jax.tree.leaves(teams[team.team])):
            leaf[cell] = np.asarray(value)
    return replace(template, genotypes=genotypes, fitness=fitness, descriptor=descriptors,
                   path=None)


class _Cells(NamedTuple):
    """The fields `save_repertoire` reads, as QDax's repertoire names them."""

    genotypes: TeamParams
    fitnesses: np.ndarray
    descriptors: np.ndarray
    centroids: np.ndarray


def run_placement_key(seed: int) -> jax.Array:
    """The key of a `qd evolve` run's placement battles."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), RUN_PLACEMENT_STREAM)


def write_placed_repertoire(out: Path, teams: Sequence[TeamParams], labels: Sequence[str],
                            stored: Sequence[int], template: Repertoire, num_envs: int,
                            key, title: str, keep_stored: bool = False) -> Repertoire:
    """Place `teams` (labelled, `stored` their stored cells or -1) on `num_envs` fresh
    battles in `template`'s grid and write into `out` placement.csv, the repertoire holding
    one team per cell where they play (`placed_repertoire`; `template`'s spec, network and
    config; `keep_stored` as there) and its fitness heat map, titled `title`."""
    from qd_core.plots import grid_axes, plot_heatmap

    specs = template.descriptor_specs
    names = [d.name for d in specs]
    placed = place_teams(teams, labels, stored, template.spec.scenario, template.network,
                         num_envs, key, specs)
    atomic_write_csv(out / PLACEMENT_FILE, placement_columns(names),
                     [p.row(names) for p in placed])
    rep = placed_repertoire(teams, placed, template, keep_stored)
    save_repertoire(out / "repertoire.safetensors",
                    _Cells(rep.genotypes, rep.fitness, rep.descriptor, rep.centroid),
                    rep.spec, rep.network, rep.config)
    plot_heatmap(out / "heatmap.png", rep.fitness, title, grid_axes(specs), grid_shape(specs))
    return rep
