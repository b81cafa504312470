"""Batched re-evaluation agrees with the plain rollout, and picks elites as asked."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from conftest import SYNTHETIC_ELITES
from playstyle_eval.reevaluate import (
    NoEliteError, ReevaluationConfig, reevaluate, reevaluation_key, select_elites, wilson_interval,
)
from playstyle_eval.tags import TAG_NAMES
from qd_core.repertoire import load_repertoire
from helpers.trace_descriptors import raw_values
from qd_core.scoring import fitness_from_stats
from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks
from qd_core.grid import cell_index
from qmix_rl.rollout import Record, greedy_rollout

ENVS = 32


@pytest.fixture(scope="module")
def rep(builtin_run):
    return load_repertoire(builtin_run)


@pytest.fixture(scope="module")
def table(rep):
    # elite_batch 2 < 3 elites: the batched map must also handle a ragged last batch.
    return reevaluate(rep, [32, 5, 77], ReevaluationConfig(num_envs=ENVS, elite_batch=2))


def test_reevaluation_matches_an_independent_rollout(rep, table):
    team_env = TeamEnv(rep.spec.scenario)
    nets = TeamNetworks(rep.spec, rep.network)
    # One compiled plain rollout, not the re-evaluation's code path; the descriptors from
    # its unit trace by the numpy rewrite of their formulas.
    plain_rollout = jax.jit(lambda p, k: greedy_rollout(team_env, nets, p, k, ENVS,
                                                        Record(units=True)))
    melee = np.asarray(team_env.env.unit_type_attack_ranges) < 3.0
    for i, cell in enumerate([32, 5, 77]):
        result = plain_rollout(rep.elite(cell), reevaluation_key(0))
        plain = result.stats
        raw = raw_values(result.units, 5, melee)
        row = table.iloc[i]
        assert row["cell"] == cell
        assert row["win_rate"] == pytest.approx(float(np.mean(plain.won)))
        assert row["mean_return"] == pytest.approx(float(np.mean(plain.episode_return)), abs=1e-5)
        assert row["mean_allies_alive"] == pytest.approx(float(np.mean(plain.allies_alive)))
        assert row["fitness"] == pytest.approx(float(fitness_from_stats(plain, 5)), abs=1e-5)
        # The descriptors of the same episodes, and the cell they fall in; the stored ones
        # (the synthetic repertoire stores each cell's centre) are kept beside them.
        played = np.array([raw["movement_share"] or 0.0,
                           min((raw["ally_spread"] or 0.0) / 8.0, 1.0)])
        assert [row["movement_share"], row["ally_spread"]] == pytest.approx(played.tolist(),
                                                                           abs=1e-5)
        assert row["played_cell"] == int(cell_index(played))
        assert [row["stored_movement_share"], row["stored_ally_spread"]] == pytest.approx(
            rep.descriptor[cell].tolist())


def test_the_trained_team_wins_and_the_random_one_does_not(table):
    by_cell = table.set_index("cell")
    assert by_cell.loc[32, "win_rate"] > 0.5
    assert by_cell.loc[77, "win_rate"] < 0.1
    lo, hi = by_cell.loc[32, ["win_rate_low", "win_rate_high"]]
    assert lo < by_cell.loc[32, "win_rate"] < hi
    assert by_cell.loc[32, "stored_fitness"] == pytest.approx(SYNTHETIC_ELITES[32][1])
    rates = by_cell[[f"tag_{n}" for n in TAG_NAMES]].to_numpy()
    assert ((rates >= 0) & (rates <= 1)).all()
    # Each rate is a share of ENVS episodes.
    np.testing.assert_allclose(rates * ENVS, np.round(rates * ENVS), atol=1e-4)


def test_wilson_interval():
    lo, hi = wilson_interval(0, 512)
    assert lo == 0.0 and 0 < hi < 0.01
    lo, hi = wilson_interval(256, 512)
    assert lo == pytest.approx(0.457, abs=1e-3) and hi == pytest.approx(0.543, abs=1e-3)


def test_selection(rep):
    assert select_elites(rep, threshold=2.0) == [32, 5]
    assert select_elites(rep, top=1) == [32]
    assert select_elites(rep, cells=[77]) == [77]
    with pytest.raises(NoEliteError, match="no elite has fitness above 2.9.*best is 2.600"):
        select_elites(rep, threshold=2.9)
    with pytest.raises(Exception, match="cell 40 is empty"):
        select_elites(rep, cells=[40])
