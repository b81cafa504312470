"""Re-evaluation: every chosen elite plays the same fresh envs, all elites in one compiled
call, and gets its fitness again, a win rate with a 95 % interval, its playstyle tags and
its descriptors measured on those same episodes, so that it can be counted in the cell
where it plays (`played_cell`), not only in the one its luckiest scoring stored it in.

The elites are mapped with `lax.map(..., batch_size=...)`: each batch of elites is vmapped
through the shared greedy rollout and tagged at once, so only one batch's unit traces
(T x envs x units) are alive at a time, whatever the number of elites.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from playstyle_eval.config import DEFAULT_FITNESS_THRESHOLD, ReevaluationConfig
from playstyle_eval.tags import (
    TAG_NAMES, TagThresholds, UnitTable, describe_tags, tag_episodes,
)
from qd_core.repertoire import Repertoire, RepertoireError
from qd_core.grid import cell_index
from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec
from qd_core.scoring import descriptors_from_stats, fitness_from_stats, measured_rollout
from smax_runtime.fileio import atomic_write_csv
from qmix_rl.config import NetworkConfig
from smax_runtime.env import TeamEnv, TeamSpec
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.rollout import Record

REEVALUATION_FILE = "reevaluation.csv"
# What every reader relies on, besides each descriptor's `<name>` and `stored_<name>` columns
# (named after the run's descriptors, `table_descriptors`); `played_cell` and the stored
# descriptors came with counting each elite where it plays, so older tables are refused
# with the command that remakes them.
REQUIRED_COLUMNS = ("cell", "played_cell", "fitness", "stored_fitness", "win_rate", "tags")
# Re-evaluation keys are folded away from the evolve stream so its envs are fresh.
REEVALUATION_STREAM = 0x5EE



class NoEliteError(RepertoireError):
    """No elite passes the selection (threshold too high, empty repertoire)."""


def select_elites(rep: Repertoire,
                  threshold: Optional[float] = DEFAULT_FITNESS_THRESHOLD,
                  top: Optional[int] = None, cells: Optional[Sequence[int]] = None,
                  all_cells: bool = False) -> list[int]:
    """Cells to re-evaluate, best first: every filled cell with `all_cells`, else explicit
    `cells`, else the `top` K, else every elite with fitness above `threshold`."""
    ranked = [int(c) for c in rep.cells()]
    if not ranked:
        raise NoEliteError(f"the repertoire {rep.path} has no elites at all")
    if all_cells:
        return ranked
    if cells is not None:
        for c in cells:
            rep.elite(c)  # clear error for an empty or out-of-grid cell
        return [int(c) for c in cells]
    if top is not None:
        if top < 1:
            raise ValueError(f"--top must be >= 1, got {top}")
        return ranked[:top]
    chosen = [c for c in ranked if rep.fitness[c] > threshold]
    if not chosen:
        best = rep.fitness[ranked[0]]
        raise NoEliteError(
            f"no elite has fitness above {threshold:g} (best is {best:.3f} in cell {ranked[0]}); "
            f"lower --threshold or use --top K"
        )
    return chosen


def reevaluation_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), REEVALUATION_STREAM)


@lru_cache(maxsize=8)
def make_reevaluator(spec: TeamSpec, network: NetworkConfig, num_envs: int, elite_batch: int,
                     thresholds: TagThresholds,
                     descriptors: tuple[DescriptorSpec, ...] = DEFAULT_DESCRIPTORS):
    """A jitted fn(stacked params, key) -> (stats with (K, E) leaves, (K, tags, E) fired).
    Cached on the (hashable) sizes, so re-evaluating again in one process compiles once."""
    team_env = TeamEnv(spec.scenario)
    nets = TeamNetworks(team_env.spec, network)
    table = UnitTable.from_env(team_env.env)
    n_allies = team_env.spec.num_agents

    def one(params: TeamParams, key):
        result = measured_rollout(team_env, nets, params, key, num_envs, descriptors,
                                  Record(units=True))
        return result.stats, tag_episodes(result.units, table, thresholds, n_allies)

    @jax.jit
    def evaluate(stacked: TeamParams, key):
        # Every elite plays the same keys, so differences are the policies'.
        return jax.lax.map(lambda p: one(p, key), stacked, batch_size=elite_batch)

    return evaluate


def wilson_interval(wins: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a win rate; sane at 0 % and 100 % unlike the normal one."""
    if n == 0:
        return 0.0, 1.0
    p = wins / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def reevaluate(rep: Repertoire, cells: Sequence[int], cfg: ReevaluationConfig = ReevaluationConfig(),
               thresholds: TagThresholds = TagThresholds()) -> pd.DataFrame:
    """One row per elite: stored and re-evaluated scores and descriptors, the cell of the
    re-evaluated descriptors (`played_cell`), win rate with its 95 % interval, and per tag
    the share of episodes in which it fired."""
    cfg.validate()
    specs = rep.descriptor_specs
    evaluate = make_reevaluator(rep.spec, rep.network, cfg.num_envs, cfg.elite_batch, thresholds,
                                specs)
    stacked = jax.tree.map(lambda x: jnp.asarray(x[np.asarray(cells)]), rep.genotypes)
    stats, fired = jax.device_get(evaluate(stacked, reevaluation_key(cfg.seed)))
    fitness = np.asarray(fitness_from_stats(stats, rep.spec.num_agents))
    rates = np.asarray(fired).mean(axis=-1)  # (K, tags)
    # Pooled over the re-evaluation episodes, as scoring pools over its own.
    played = np.asarray(descriptors_from_stats(stats, specs))  # (K, 2)
    played_cells = np.asarray(cell_index(played, rep.grid_shape))
    rows = []
    for i, cell in enumerate(cells):
        wins = int(np.sum(stats.won[i]))
        low, high = wilson_interval(wins, cfg.num_envs)
        row = {
            "cell": int(cell),
            "played_cell": int(played_cells[i]),
            **{f"stored_{s.name}": float(rep.descriptor[cell, j]) for j, s in enumerate(specs)},
            **{s.name: float(played[i, j]) for j, s in enumerate(specs)},
            "stored_fitness": float(rep.fitness[cell]),
            "fitness": float(fitness[i]),
            "win_rate": wins / cfg.num_envs,
            "win_rate_low": low,
            "win_rate_high": high,
            "mean_return": float(np.mean(stats.episode_return[i])),
            "mean_allies_alive": float(np.mean(stats.allies_alive[i])),
            "episodes": cfg.num_envs,
            "tags": describe_tags(rates[i], thresholds),
        }
        row.update({f"tag_{name}": float(rates[i, j]) for j, name in enumerate(TAG_NAMES)})
        rows.append(row)
    return pd.DataFrame(rows)


def write_reevaluation(table: pd.DataFrame, path: Path) -> Path:
    atomic_write_csv(Path(path), list(table.columns), table.to_dict("records"))
    return Path(path)


def win_rate_text(row) -> str:
    """'84.8% (81.4-87.6)': a table row's win rate with its 95 % interval."""
    return (f"{100 * row['win_rate']:.1f}% ({100 * row['win_rate_low']:.1f}-"
            f"{100 * row['win_rate_high']:.1f})")


def table_descriptors(table: pd.DataFrame) -> list[str]:
    """The names of a re-evaluation table's two descriptors, in the grid's order (each has a
    `<name>` column, measured on the re-evaluation's battles, and `stored_<name>`)."""
    return [c[len("stored_"):] for c in table.columns
            if c.startswith("stored_") and c != "stored_fitness"]


def read_reevaluation(path: Path) -> pd.DataFrame:
    """The CSV `reevaluate` wrote, with empty tag lists as empty strings."""
    try:
        table = pd.read_csv(path, keep_default_na=False)
    except (OSError, ValueError) as e:  # pandas' parser errors are ValueErrors
        raise RepertoireError(f"{str(path)!r} is not a readable re-evaluation table: {e}; "
                              f"re-create it with `qd reevaluate --overwrite`") from None
    missing = set(REQUIRED_COLUMNS) - set(table.columns)
    names = table_descriptors(table)
    if len(names) != 2:
        missing.add("the stored_<descriptor> columns of two descriptors")
    missing |= set(names) - set(table.columns)
    if missing:
        raise RepertoireError(f"{str(path)!r} is not a re-evaluation table of this version "
                              f"(missing {', '.join(sorted(missing))}); re-create it with "
                              f"`qd reevaluate --overwrite`")
    return table
