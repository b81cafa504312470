"""The descriptor registry: each measure on a hand-built step, the pooling and mapping, the
choice of descriptors in a config, and the rollout's in-scan sums against a numpy rewrite."""

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec, EmitterConfig, EvolveConfig
from qd_core.grid import cell_index, grid_shape
from qd_core.descriptors import (
    DESCRIPTORS, StepView, UnitTypes, UnknownDescriptorError, descriptors_from_sums,
    episode_measures, parse_descriptors,
)
from helpers.trace_descriptors import raw_values
from qmix_rl.rollout import Record, greedy_rollout

N = 5  # allies, then 5 enemies: 2s3z's layout


def step(positions, alive=None, actions=(4,) * N, health=None, health_after=None, t=0,
         melee=(True, True, False, False, False)):
    """A step of 5 allies and 5 enemies; allies start at x = 0, enemies at x = 10, so the
    battle axis is +x. Types 0-4 are the allies', 5-9 the enemies' (all ranged)."""
    positions = jnp.asarray(positions, jnp.float32)
    alive = jnp.ones(10, bool) if alive is None else jnp.asarray(alive)
    health = jnp.full(10, 10.0) if health is None else jnp.asarray(health, jnp.float32)
    after = health if health_after is None else jnp.asarray(health_after, jnp.float32)
    start = jnp.array([[0.0, y] for y in range(5)] + [[10.0, y] for y in range(5)])
    types = UnitTypes(melee=jnp.asarray(list(melee) + [False] * 5))
    return StepView(positions, alive, health, jnp.arange(10), jnp.asarray(actions), alive,
                    after, start, jnp.ones(10, bool), jnp.int32(t), N, types)


def measure(name, view):
    num, den = DESCRIPTORS[name].measure(view)
    return float(num), float(den)


ENEMIES = [[10.0, y] for y in range(5)]  # their centroid: x = 10


def test_movement_share_counts_the_alive_allies_moves_and_attacks():
    # move, attack, stop, (dead) move, attack: 1 move of 3 acting allies.
    view = step([[0.0, 0.0]] * 5 + ENEMIES, alive=[True, True, True, False, True] + [True] * 5,
                actions=[0, 5, 4, 1, 6])
    assert measure("movement_share", view) == (1.0, 3.0)


def test_ally_spread_is_the_mean_pairwise_distance_of_the_alive_allies():
    allies = [[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [50.0, 50.0], [50.0, 50.0]]
    view = step(allies + ENEMIES, alive=[True, True, True, False, False] + [True] * 5)
    num, den = measure("ally_spread", view)  # distances 3, 4, 5
    assert (num, den) == (pytest.approx(4.0), 1.0)
    lone = step(allies + ENEMIES, alive=[True] + [False] * 4 + [True] * 5)
    assert measure("ally_spread", lone) == (0.0, 0.0)


def test_melee_depth_is_the_deepest_melee_ally_past_the_enemy_centroid():
    # Melee allies 0 and 1 at x = 12 and 5; the ranged ally 2 stands deeper but is not melee.
    allies = [[12.0, 2.0], [5.0, 2.0], [20.0, 2.0], [0.0, 0.0], [0.0, 1.0]]
    assert measure("melee_depth", step(allies + ENEMIES)) == (pytest.approx(2.0), 1.0)
    no_melee_alive = step(allies + ENEMIES, alive=[False, False] + [True] * 8)
    assert measure("melee_depth", no_melee_alive) == (0.0, 0.0)
    # Short of the centroid: negative.
    behind = [[4.0, 2.0], [3.0, 2.0]] + allies[2:]
    assert measure("melee_depth", step(behind + ENEMIES))[0] == pytest.approx(-6.0)


def test_front_lead_is_how_far_the_foremost_ally_leads_early_in_the_battle():
    allies = [[1.0, 0.0], [4.0, 1.0], [1.0, 2.0], [1.0, 3.0], [1.0, 4.0]]
    assert measure("front_lead", step(allies + ENEMIES, t=3)) == (pytest.approx(3.0), 1.0)
    assert measure("front_lead", step(allies + ENEMIES, t=30)) == (0.0, 0.0)


def test_front_damage_share_is_the_foremost_allys_part_of_the_damage():
    allies = [[1.0, 0.0], [4.0, 1.0], [1.0, 2.0], [1.0, 3.0], [1.0, 4.0]]
    before = [10.0] * 10
    after = [9.0, 4.0, 10.0, 10.0, 10.0] + [10.0] * 5  # the front ally (1) took 6 of 7
    view = step(allies + ENEMIES, health=before, health_after=after)
    assert measure("front_damage_share", view) == (pytest.approx(6.0), pytest.approx(7.0))


def test_melee_flank_marks_a_step_with_a_melee_ally_behind_the_enemy_and_few_with_it():
    base = [[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0]]
    zealot_behind = [[11.5, 2.0]] + base[1:]  # melee ally 0 is 1.5 past x = 10
    assert measure("melee_flank", step(zealot_behind + ENEMIES)) == (1.0, 1.0)
    stalker_behind = base[:2] + [[11.5, 2.0]] + base[3:]  # ranged: not a melee flank
    assert measure("melee_flank", step(stalker_behind + ENEMIES)) == (0.0, 1.0)
    three_behind = [[11.5, 2.0], [11.5, 1.0], [11.5, 3.0]] + base[3:]  # a charge, not a flank
    assert measure("melee_flank", step(three_behind + ENEMIES)) == (0.0, 1.0)
    won = step(zealot_behind + ENEMIES, alive=[True] * 5 + [False] * 5)
    assert measure("melee_flank", won) == (0.0, 0.0)  # no enemy left: not a fighting step


def test_lead_damage_share_counts_the_damage_of_allies_well_ahead_early_on():
    allies = [[4.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 3.0], [1.0, 4.0]]  # ally 0 leads by 3
    after = [5.0, 8.0, 10.0, 10.0, 10.0] + [10.0] * 5  # it takes 5 of the 7 damage
    view = step(allies + ENEMIES, health_after=after, t=10)
    assert measure("lead_damage_share", view) == (pytest.approx(5.0), pytest.approx(7.0))
    assert measure("lead_damage_share", step(allies + ENEMIES, health_after=after, t=30)) == (
        0.0, 0.0)  # after the opening
    close = [[2.5, 0.0]] + allies[1:]  # 1.5 ahead: not a tank's lead
    assert measure("lead_damage_share", step(close + ENEMIES, health_after=after, t=10))[0] == 0


def test_pooled_values_are_mapped_by_their_range_and_clipped():
    specs = (DescriptorSpec("melee_depth", -8.0, 4.0), DescriptorSpec("front_lead", 0.0, 6.0))
    # Two envs: depth sums -4 over 2 steps and 1 over 2 (mean -0.75); lead 60 over 5 (12).
    sums = ((jnp.array([-4.0, 1.0]), jnp.array([2.0, 2.0])),
            (jnp.array([60.0, 0.0]), jnp.array([5.0, 0.0])))
    np.testing.assert_allclose(descriptors_from_sums(sums, specs), [7.25 / 12, 1.0], rtol=1e-6)
    never = ((jnp.zeros(2), jnp.zeros(2)), (jnp.zeros(2), jnp.zeros(2)))
    np.testing.assert_array_equal(descriptors_from_sums(never, specs), [0.0, 0.0])


def test_descriptors_are_chosen_by_name_with_their_own_or_a_given_range():
    assert parse_descriptors("movement_share,ally_spread") == DEFAULT_DESCRIPTORS
    assert parse_descriptors("melee_depth:-4:6, front_lead") == (
        DescriptorSpec("melee_depth", -4.0, 6.0), DescriptorSpec("front_lead", 0.0, 8.0))
    for bad, says in (("movement_share,bogus", "unknown descriptor 'bogus'"),
                      ("movement_share", "exactly two"),
                      ("front_lead,front_lead", "twice"),
                      ("movement_share,melee_depth:2:1", "low < high"),
                      ("movement_share,melee_depth:a:b", "name:low:high"),
                      ("movement_share:0,ally_spread", "1 to 50 bins"),
                      ("movement_share:0:1:51,ally_spread", "1 to 50 bins"),
                      ("movement_share:2.5,ally_spread", "whole number"),
                      ("movement_share:0:1:5:5,ally_spread", r"write name\[:low:high\]\[:bins\]")):
        with pytest.raises(UnknownDescriptorError, match=says):
            parse_descriptors(bad)


def test_bins_are_chosen_per_descriptor_and_number_the_cells_column_first():
    specs = parse_descriptors("movement_share:3,melee_flank:0:0.3:2")
    assert specs == (DescriptorSpec("movement_share", 0.0, 1.0, 3),
                     DescriptorSpec("melee_flank", 0.0, 0.3, 2))
    shape = grid_shape(specs)
    assert shape == (3, 2) and grid_shape(DEFAULT_DESCRIPTORS) == (10, 10)
    # cell = column + 3 x row: the first descriptor picks the column.
    points = jnp.array([[0.1, 0.1], [0.5, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])
    assert np.asarray(cell_index(points, shape)).tolist() == [0, 1, 2, 3, 5]


def test_a_run_config_records_its_descriptors_and_an_older_one_reads_as_the_thesis():
    cfg = EvolveConfig(descriptors=parse_descriptors("movement_share,melee_depth"))
    again = EvolveConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.descriptors[1] == DescriptorSpec("melee_depth", -4.0, 2.0)
    older = cfg.to_dict()
    del older["descriptors"]
    assert EvolveConfig.from_dict(older).descriptors == DEFAULT_DESCRIPTORS
    with pytest.raises(ValueError, match="unknown descriptor"):
        replace(cfg, descriptors=(DescriptorSpec("bogus", 0, 1),) + cfg.descriptors[1:]
                ).validate()
    aimed = replace(cfg, emitter=EmitterConfig(pg_aim="neighbours"))
    with pytest.raises(ValueError, match="default descriptors"):
        aimed.validate()


def test_the_rollout_sums_agree_with_a_numpy_rewrite_of_the_formulas(team_env, tiny_nets):
    """Every registered descriptor, measured in the rollout's scan, against the same
    formulas computed from the recorded unit trace (tests/helpers/trace_descriptors.py)."""
    specs = tuple(DescriptorSpec(name, 0.0, 1.0) for name in DESCRIPTORS)
    measure = episode_measures(specs, team_env.env, team_env.spec.num_agents)
    params = tiny_nets.init(jax.random.PRNGKey(2))
    result = jax.jit(lambda p, k: greedy_rollout(team_env, tiny_nets, p, k, 8,
                                                 Record(units=True), measure))(
        params, jax.random.PRNGKey(3))
    melee = np.asarray(team_env.env.unit_type_attack_ranges) < 3.0
    expected = raw_values(result.units, team_env.spec.num_agents, melee)
    for spec, (num, den) in zip(specs, result.stats.measure_sums):
        num, den = float(np.sum(num)), float(np.sum(den))
        want = expected[spec.name]
        if want is None:
            assert den == 0.0, spec.name
        else:
            assert den > 0 and num / den == pytest.approx(want, rel=1e-4, abs=1e-4), spec.name
    # The random team's battles exercise every measure.
    assert all(v is not None for v in expected.values()), expected
