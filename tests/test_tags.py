"""Every playstyle rule on hand-built 2s3z trajectories: one where it must fire, one where
it must not. Allies 0-1 are stalkers (ranged), 2-4 zealots (melee); the allies start at
x = 8 and the enemies at x = 24, so the battle axis is +x."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from playstyle_eval.tags import (
    RULES, TagConfigError, TagThresholds, UnitTable, load_tag_thresholds,
    describe_tags,
    EpisodeTrace,
)
from qmix_rl.rollout import FIRST_ATTACK_ACTION, STOP_ACTION

T, A, U = 20, 5, 10
TYPES = np.array([2, 2, 3, 3, 3] * 2)
# SMAX's tables: stalker (type 2) range 6 / health 160, zealot (type 3) range 2 / health 150.
TABLE = UnitTable(max_health=jnp.array([45.0, 125.0, 160, 150, 35, 80]),
                  attack_range=jnp.array([5.0, 6.0, 6.0, 2.0, 2.0, 5.0]))
TH = TagThresholds()
MOVE_EAST = 1  # any action below 4 is a movement


class Episode:
    """Mutable numpy builder; `.trace()` gives the EpisodeTrace the rules read."""

    def __init__(self):
        ys = np.arange(5) * 1.0 + 14
        self.pos = np.zeros((T, U, 2), np.float32)
        self.pos[:, :A, 0], self.pos[:, A:, 0] = 8.0, 24.0
        self.pos[:, :A, 1], self.pos[:, A:, 1] = ys, ys
        self.health = np.tile(np.array([160, 160, 150, 150, 150] * 2, np.float32), (T, 1))
        self.alive = np.ones((T, U), bool)
        self.actions = np.full((T, A), STOP_ACTION, np.int32)
        self.target = np.full((T, A), -1, np.int32)
        self.active = np.ones(T, bool)

    def attack(self, ally, enemy, steps=slice(None)):
        self.actions[steps, ally] = FIRST_ATTACK_ACTION + enemy
        self.target[steps, ally] = enemy

    def move(self, ally, steps=slice(None)):
        self.actions[steps, ally] = MOVE_EAST
        self.target[steps, ally] = -1

    def trace(self) -> EpisodeTrace:
        return EpisodeTrace(*(jnp.asarray(x) for x in (
            self.pos, self.health, self.alive, self.actions, self.target, self.active, TYPES)))


def fires(name: str, ep: Episode, th: TagThresholds = TH) -> bool:
    return bool(RULES[name](ep.trace(), TABLE, th, A))


def test_full_aggression():
    ep = Episode()
    for a in range(A):
        ep.attack(a, 0)
    ep.move(0, slice(0, 2))  # 2 moves against 98 attacks
    assert fires("full_aggression", ep)
    for a in range(A):
        ep.move(a, slice(0, 10))  # half the actions are moves
    assert not fires("full_aggression", ep)
    assert not fires("full_aggression", Episode())  # never attacks: not aggression


def test_mobile_ranged():
    ep = Episode()
    for a in (0, 1):  # stalkers weave: move on even steps, attack on odd ones
        ep.move(a, slice(0, None, 2))
        ep.attack(a, 0, slice(1, None, 2))
    assert fires("mobile_ranged", ep)
    still = Episode()
    for a in (0, 1):
        still.attack(a, 0)
    for a in (2, 3, 4):  # zealots weaving do not make the ranged units mobile
        still.move(a, slice(0, None, 2))
        still.attack(a, 0, slice(1, None, 2))
    assert not fires("mobile_ranged", still)


def _flanker(unit: int) -> Episode:
    ep = Episode()
    ep.pos[5:15, unit, 0] = 27.0  # 3 past the enemy centroid for 10 steps
    return ep


def test_flanking_melee_unit():
    ep = _flanker(2)
    assert fires("flanking_melee", ep)
    assert not fires("flanking_ranged", ep)
    assert not fires("flanking_melee", Episode())


def test_flanking_ranged_unit():
    ep = _flanker(0)
    assert fires("flanking_ranged", ep)
    assert not fires("flanking_melee", ep)


def test_flanking_is_not_the_whole_team_walking_through():
    ep = Episode()
    ep.pos[5:15, :A, 0] = 27.0
    assert not fires("flanking_melee", ep) and not fires("flanking_ranged", ep)


def test_flanking_needs_enough_steps_and_depth():
    ep = _flanker(2)
    assert not fires("flanking_melee", ep, TagThresholds(flank_depth=4.0))
    assert not fires("flanking_melee", ep, TagThresholds(flank_min_steps=11))


def _tank(damage_to_tank: bool) -> Episode:
    ep = Episode()
    ep.pos[:12, 2, 0] = 12.0  # zealot 2 runs 4 ahead of the others
    hit = 2 if damage_to_tank else 0
    ep.health[:, hit] -= np.minimum(np.arange(T) * 10.0, 140)
    return ep


def test_single_unit_tanking():
    assert fires("single_unit_tanking", _tank(True))
    # Ahead of the team, but another unit takes the damage: not tanking.
    assert not fires("single_unit_tanking", _tank(False))
    # Takes the damage but never separates.
    ep = Episode()
    ep.health[:, 2] -= np.arange(T) * 5.0
    assert not fires("single_unit_tanking", ep)
    # The tank draws the fire and dies at step 8; the team then takes more damage than it
    # did, still inside the window: the tanking was before its death.
    died = _tank(False)
    died.health[:, 0] = 160.0
    died.health[:9, 2] = 150.0 - np.arange(9) * 150.0 / 8
    died.health[9:, 2], died.alive[9:, 2] = 0.0, False
    died.health[9:, 0] = 160.0 - np.minimum((np.arange(T - 9) + 1) * 40.0, 160.0)
    assert fires("single_unit_tanking", died)
    # The same, but the others took as much as it while it lived: not tanking.
    died.health[1:9, 1] = 150.0 - np.arange(1, 9) * 150.0 / 8
    assert not fires("single_unit_tanking", died)


def test_focus_fire():
    ep = Episode()
    for a in range(A):
        ep.attack(a, 1)
    assert fires("focus_fire", ep)
    spread = Episode()
    for a in range(A):
        spread.attack(a, a)  # every ally on its own enemy
    assert not fires("focus_fire", spread)


def _retreat(health: float, attacks_after: bool) -> Episode:
    ep = Episode()
    # Stalker 0 walks up to 4 from enemy 0 (at y = 14), falls to `health`, backs off to 9.
    ep.pos[:, 0, 0] = np.concatenate([np.linspace(8, 20, 6), np.linspace(20, 15, 6),
                                      np.full(T - 12, 15.0)])
    ep.health[5:, 0] = health
    ep.attack(0, 0, slice(2, 5))
    ep.move(0, slice(5, 11))
    if attacks_after:
        ep.attack(0, 0, slice(13, 16))
    return ep


def test_retreat_and_reengage():
    assert fires("retreat_reengage", _retreat(40.0, attacks_after=True))
    assert not fires("retreat_reengage", _retreat(40.0, attacks_after=False))
    # Same movement at full health is repositioning, not a retreat.
    assert not fires("retreat_reengage", _retreat(160.0, attacks_after=True))


def test_rules_ignore_steps_after_the_episode_end():
    ep = Episode()
    for a in range(A):
        ep.attack(a, 1, slice(10, None))
    ep.active[10:] = False  # the focus fire only happens on frozen padding steps
    assert not fires("focus_fire", ep)


def test_threshold_file(tmp_path):
    path = tmp_path / "tags.toml"
    path.write_text("[tags]\nfocus_min_share = 0.9\nflank_min_steps = 3\n")
    th = load_tag_thresholds(path)
    assert th.focus_min_share == 0.9 and th.flank_min_steps == 3
    assert th.tank_lead == TagThresholds().tank_lead
    path.write_text("[tags]\nfocus_share = 0.9\n")
    with pytest.raises(TagConfigError, match="unknown tag threshold.*valid names"):
        load_tag_thresholds(path)
    path.write_text("[tags]\nflank_min_steps = 2.5\n")
    with pytest.raises(TagConfigError, match="must be a whole number"):
        load_tag_thresholds(path)
    path.write_text("[tags]\nfocus_min_share = 1.5\n")
    with pytest.raises(TagConfigError, match="share"):
        load_tag_thresholds(path)
    with pytest.raises(TagConfigError, match="does not exist"):
        load_tag_thresholds(tmp_path / "nope.toml")


def test_retreat_is_the_units_own_movement():
    # Low-health stalker 0 stands still while its nearest enemy dies: the next enemy is
    # farther away, but the unit did not retreat.
    ep = Episode()
    ep.pos[:, 0, 0] = 20.0
    ep.health[:, 0] = 40.0
    ep.pos[:, A + 1:, 0] = 28.0  # the other enemies stand 4 farther back
    ep.alive[6:, A + 0] = False
    ep.attack(0, 1, slice(8, 12))
    assert not fires("retreat_reengage", ep)


def test_describe_tags_lists_the_tags_above_the_episode_share_most_frequent_first():
    rates = np.zeros(len(RULES))
    rates[list(RULES).index("focus_fire")] = 0.6
    assert describe_tags(rates, TH) == "Focus fire 60%"
    assert describe_tags(rates, TagThresholds(min_episode_share=0.7)) == ""
    rates[0] = 0.9
    assert describe_tags(rates, TH) == "Full aggression 90%; Focus fire 60%"
