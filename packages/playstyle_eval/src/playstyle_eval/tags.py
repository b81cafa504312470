"""Playstyle tags: documented rules on the trajectory features of the shared rollout.

Each rule looks at ONE episode (`EpisodeTrace`, time-major) and says whether the behaviour
happened in it; `tag_episodes` applies every rule to every episode of a re-evaluation, and
an elite carries a tag when the rule fired in at least `min_episode_share` of its episodes.
All thresholds live in `TagThresholds`; users change them in a TOML file (`[tags]` table,
see `load_tag_thresholds`) without touching code.

Geometry. The "battle axis" is the unit vector from the allies' starting centroid to the
enemies' starting centroid; "behind the enemy" and "ahead of the team" are measured along
it, so the rules do not depend on which side of the map a team spawns. A unit is melee
when its attack range is below `melee_max_range` (2s3z: zealots melee, stalkers ranged).

The rules (steps are env steps while the episode runs; "acting" = alive ally that moved
or attacked):
- full_aggression: movement actions / (movement + attack actions) of alive allies over
  the episode <= `aggression_max_move_share`, with at least one attack.
- mobile_ranged: at least `mobile_min_unit_share` of the ranged allies each spend at least
  `mobile_min_move_share` of their acting steps moving AND `mobile_min_attack_share`
  attacking, switching between moving and attacking at least `mobile_min_switches` times.
- flanking_melee / flanking_ranged: a melee (ranged) ally stands at least `flank_depth`
  past the current enemy centroid along the battle axis for `flank_min_steps` steps while
  enemies live, and at most `flank_max_units` allies do so (a manoeuvre of one or two units,
  not the whole team walking through the enemy).
- single_unit_tanking: in the first `tank_window` steps the ally that leads most often is
  `tank_lead` ahead of the other allies' centroid for `tank_min_steps` steps and takes at
  least `tank_min_damage_share` of the damage the team takes in that window while it lives.
- focus_fire: on steps where at least two allies attack, the share of attackers aiming at
  the most-targeted enemy averages >= `focus_min_share`, over >= `focus_min_steps` steps.
- retreat_reengage: an ally below `retreat_low_health` of its maximum health moves itself
  at least `retreat_distance` away from its nearest enemy (net of moving back towards it,
  while low) and afterwards attacks again.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qmix_rl.rollout import FIRST_ATTACK_ACTION, NUM_MOVE_ACTIONS, UnitTrace

TAG_LABELS: dict[str, str] = {
    "full_aggression": "Full aggression",
    "mobile_ranged": "Mobile ranged units",
    "flanking_melee": "Flanking melee unit",
    "flanking_ranged": "Flanking ranged unit",
    "single_unit_tanking": "Single unit tanking",
    "focus_fire": "Focus fire",
    "retreat_reengage": "Retreat and re-engage",
}


class TagConfigError(ValueError):
    """A tag-threshold file that is missing, unreadable or has unknown or bad keys."""


@dataclass(frozen=True)
class TagThresholds:
    min_episode_share: float = 0.5
    melee_max_range: float = 3.0
    aggression_max_move_share: float = 0.2
    mobile_min_move_share: float = 0.25
    mobile_min_attack_share: float = 0.2
    mobile_min_switches: int = 4
    mobile_min_unit_share: float = 0.5
    flank_depth: float = 1.0
    flank_min_steps: int = 5
    flank_max_units: int = 2
    tank_window: int = 30
    tank_lead: float = 2.0
    tank_min_steps: int = 5
    tank_min_damage_share: float = 0.5
    focus_min_share: float = 0.75
    focus_min_steps: int = 5
    retreat_low_health: float = 0.4
    retreat_distance: float = 2.0

    def validate(self) -> "TagThresholds":
        for f in fields(self):
            value = getattr(self, f.name)
            if value < 0:
                raise TagConfigError(f"tag threshold {f.name} must be >= 0, got {value}")
        for name in ("min_episode_share", "aggression_max_move_share", "mobile_min_move_share",
                     "mobile_min_attack_share", "mobile_min_unit_share", "tank_min_damage_share",
                     "focus_min_share", "retreat_low_health"):
            if getattr(self, name) > 1:
                raise TagConfigError(f"tag threshold {name} is a share in [0, 1], got "
                                     f"{getattr(self, name)}")
        return self

    @classmethod
    def from_dict(cls, values: dict) -> "TagThresholds":
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise TagConfigError(
                f"unknown tag threshold(s) {', '.join(unknown)}; valid names: {', '.join(known)}"
            )
        out = {}
        for name, value in values.items():
            kind = int if known[name].type in (int, "int") else float
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                kind is int and not float(value).is_integer()
            ):
                what = "whole number" if kind is int else "number"
                raise TagConfigError(f"tag threshold {name} must be a {what}, got {value!r}")
            out[name] = kind(value)
        return cls(**out).validate()


def load_tag_thresholds(path: str | Path | None) -> TagThresholds:
    """Defaults, overridden by the `[tags]` table of a TOML file when `path` is given."""
    if path is None:
        return TagThresholds()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise TagConfigError(f"tag config {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise TagConfigError(f"tag config {str(path)!r} is not readable TOML: {e}") from None
    table = data.get("tags", data)
    if not isinstance(table, dict):
        raise TagConfigError(f"{str(path)!r}: [tags] must be a table of thresholds")
    return TagThresholds.from_dict(table)


class UnitTable(NamedTuple):
    """Per unit type, from the SMAX env (index = unit type)."""

    max_health: jax.Array
    attack_range: jax.Array

    @classmethod
    def from_env(cls, smax) -> "UnitTable":
        return cls(jnp.asarray(smax.unit_type_health, jnp.float32),
                   jnp.asarray(smax.unit_type_attack_ranges, jnp.float32))


class EpisodeTrace(NamedTuple):
    """One episode of `qmix_rl.rollout.UnitTrace` (the env axis taken out)."""

    positions: jax.Array  # (T, U, 2)
    health: jax.Array  # (T, U)
    alive: jax.Array  # (T, U) bool
    actions: jax.Array  # (T, A) allies' discrete actions
    attack_target: jax.Array  # (T, A) enemy index or -1
    active: jax.Array  # (T,) the episode is still running
    unit_types: jax.Array  # (U,)


# --- shared geometry ------------------------------------------------------------------

def _centroid(positions: jax.Array, mask: jax.Array) -> jax.Array:
    w = mask.astype(jnp.float32)
    return jnp.sum(positions * w[..., None], axis=-2) / jnp.maximum(jnp.sum(w, -1), 1.0)[..., None]


def _battle_axis(ep: EpisodeTrace, n_allies: int) -> jax.Array:
    start_allies = _centroid(ep.positions[0, :n_allies], ep.alive[0, :n_allies])
    start_enemies = _centroid(ep.positions[0, n_allies:], ep.alive[0, n_allies:])
    d = start_enemies - start_allies
    return d / jnp.maximum(jnp.linalg.norm(d), 1e-6)


def _acting(ep: EpisodeTrace, n_allies: int):
    alive = ep.alive[:, :n_allies] & ep.active[:, None]
    moving = alive & (ep.actions < NUM_MOVE_ACTIONS)
    attacking = alive & (ep.actions >= FIRST_ATTACK_ACTION)
    return alive, moving, attacking


def _melee(ep: EpisodeTrace, table: UnitTable, th: TagThresholds) -> jax.Array:
    return table.attack_range[ep.unit_types] < th.melee_max_range


# --- the rules (one episode each; jittable, vmap over episodes) -----------------------

def full_aggression(ep, table, th, n_allies):
    _, moving, attacking = _acting(ep, n_allies)
    moves, attacks = jnp.sum(moving), jnp.sum(attacking)
    share = moves / jnp.maximum(moves + attacks, 1)
    return (attacks > 0) & (share <= th.aggression_max_move_share)


def mobile_ranged(ep, table, th, n_allies):
    _, moving, attacking = _acting(ep, n_allies)
    ranged = ~_melee(ep, table, th)[:n_allies]
    acting = jnp.maximum(jnp.sum(moving | attacking, axis=0), 1)
    move_share = jnp.sum(moving, axis=0) / acting
    attack_share = jnp.sum(attacking, axis=0) / acting
    # 1 = moving, 2 = attacking, 0 = anything else; a switch is a move next to an attack.
    kind = moving.astype(jnp.int32) + 2 * attacking.astype(jnp.int32)
    switches = jnp.sum((kind[1:] > 0) & (kind[:-1] > 0) & (kind[1:] != kind[:-1]), axis=0)
    mobile = (
        (move_share >= th.mobile_min_move_share)
        & (attack_share >= th.mobile_min_attack_share)
        & (switches >= th.mobile_min_switches)
    )
    n_ranged = jnp.sum(ranged)
    share = jnp.sum(mobile & ranged) / jnp.maximum(n_ranged, 1)
    return (n_ranged > 0) & (share >= th.mobile_min_unit_share)


def _flankers(ep, th, n_allies):
    axis = _battle_axis(ep, n_allies)
    enemy_alive = ep.alive[:, n_allies:]
    enemy_centre = _centroid(ep.positions[:, n_allies:], enemy_alive)  # (T, 2)
    depth = jnp.einsum("tad,d->ta", ep.positions[:, :n_allies] - enemy_centre[:, None], axis)
    fighting = ep.active & jnp.any(enemy_alive, axis=-1)
    behind = (depth >= th.flank_depth) & ep.alive[:, :n_allies] & fighting[:, None]
    return jnp.sum(behind, axis=0) >= th.flank_min_steps  # (A,)


def _flanking(ep, table, th, n_allies, melee_kind: bool):
    flank = _flankers(ep, th, n_allies)
    of_kind = _melee(ep, table, th)[:n_allies] == melee_kind
    return jnp.any(flank & of_kind) & (jnp.sum(flank) <= th.flank_max_units)


def flanking_melee(ep, table, th, n_allies):
    return _flanking(ep, table, th, n_allies, True)


def flanking_ranged(ep, table, th, n_allies):
    return _flanking(ep, table, th, n_allies, False)


def single_unit_tanking(ep, table, th, n_allies):
    axis = _battle_axis(ep, n_allies)
    pos, alive = ep.positions[:, :n_allies], ep.alive[:, :n_allies]
    t = jnp.arange(pos.shape[0])
    early = (t < th.tank_window) & ep.active
    # Centroid of the *other* alive allies, for each ally.
    others = alive[:, None, :] & ~jnp.eye(n_allies, dtype=bool)[None]
    w = others.astype(jnp.float32)
    rest = jnp.einsum("tab,tbd->tad", w, pos) / jnp.maximum(w.sum(-1), 1.0)[..., None]
    lead = jnp.einsum("tad,d->ta", pos - rest, axis)
    leading = (lead >= th.tank_lead) & alive & early[:, None] & jnp.any(others, axis=-1)
    lead_steps = jnp.sum(leading, axis=0)
    tank = jnp.argmax(lead_steps)
    # Damage taken between consecutive steps, inside the early window and while the tank is
    # alive: a charging zealot draws the fire for a dozen steps and dies, and the fight
    # that follows its death is not its tanking (a hand-steered tank took 79-100 % of the
    # team's damage while it lived and 35-40 % of the whole window's:
    # playstyle_eval.scripted).
    health = ep.health[:, :n_allies]
    counted = early[:-1] & alive[:-1, tank]
    damage = jnp.maximum(health[:-1] - health[1:], 0.0) * counted[:, None]
    total = jnp.sum(damage)
    share = jnp.sum(damage[:, tank]) / jnp.maximum(total, 1e-6)
    return (lead_steps[tank] >= th.tank_min_steps) & (total > 0) & (
        share >= th.tank_min_damage_share)


def focus_fire(ep, table, th, n_allies):
    _, _, attacking = _acting(ep, n_allies)
    n_enemies = ep.positions.shape[1] - n_allies
    onehot = (ep.attack_target[..., None] == jnp.arange(n_enemies)) & attacking[..., None]
    per_enemy = jnp.sum(onehot, axis=1)  # (T, enemies)
    attackers = jnp.sum(attacking, axis=1)
    counted = attackers >= 2
    share = jnp.max(per_enemy, axis=1) / jnp.maximum(attackers, 1)
    steps = jnp.sum(counted)
    mean_share = jnp.sum(jnp.where(counted, share, 0.0)) / jnp.maximum(steps, 1)
    return (steps >= th.focus_min_steps) & (mean_share >= th.focus_min_share)


def retreat_reengage(ep, table, th, n_allies):
    alive, _, attacking = _acting(ep, n_allies)
    max_health = table.max_health[ep.unit_types[:n_allies]]
    pos = ep.positions[:, :n_allies]
    enemy_alive = ep.alive[:, n_allies:]
    gap = pos[:, :, None] - ep.positions[:, None, n_allies:]  # (T, A, enemies, 2)
    dist = jnp.where(enemy_alive[:, None], jnp.linalg.norm(gap, axis=-1), jnp.inf)
    nearest = jnp.argmin(dist, axis=-1)
    # Distance the unit itself moves away from its nearest enemy in each step. Measured on
    # the unit's own displacement, so the nearest enemy dying (the next one being farther)
    # is not mistaken for a retreat.
    away_dir = jnp.take_along_axis(gap, nearest[..., None, None], axis=2)[:, :, 0]
    away_dir = away_dir / jnp.maximum(jnp.linalg.norm(away_dir, axis=-1, keepdims=True), 1e-6)
    step = jnp.concatenate([pos[1:] - pos[:-1], jnp.zeros_like(pos[:1])])
    away = jnp.sum(step * away_dir, axis=-1)
    low = (alive & jnp.any(enemy_alive, axis=-1)[:, None]
           & (ep.health[:, :n_allies] / max_health < th.retreat_low_health))

    def scan_step(carry, x):
        backed_off, retreated, reengaged = carry
        is_low, moved_away, attacks = x
        # Moving back towards the enemy cancels earlier backing off; never below zero.
        backed_off = jnp.where(is_low, jnp.maximum(backed_off + moved_away, 0.0), 0.0)
        # The attack must come after the retreat, hence the retreat flag of earlier steps.
        reengaged = reengaged | (retreated & attacks)
        retreated = retreated | (backed_off >= th.retreat_distance)
        return (backed_off, retreated, reengaged), None

    init = (jnp.zeros(n_allies), jnp.zeros(n_allies, bool), jnp.zeros(n_allies, bool))
    (_, _, reengaged), _ = jax.lax.scan(scan_step, init, (low, away, attacking))
    return jnp.any(reengaged)


RULES: dict[str, Callable] = {
    "full_aggression": full_aggression,
    "mobile_ranged": mobile_ranged,
    "flanking_melee": flanking_melee,
    "flanking_ranged": flanking_ranged,
    "single_unit_tanking": single_unit_tanking,
    "focus_fire": focus_fire,
    "retreat_reengage": retreat_reengage,
}
TAG_NAMES: tuple[str, ...] = tuple(RULES)  # column order of every table


def episode_traces(units: UnitTrace) -> EpisodeTrace:
    """The rollout's (T, E, ...) trace as an EpisodeTrace with a leading env axis."""
    move = lambda x: jnp.moveaxis(x, 1, 0)
    return EpisodeTrace(
        positions=move(units.positions), health=move(units.health), alive=move(units.alive),
        actions=move(units.actions), attack_target=move(units.attack_target),
        active=move(units.active), unit_types=units.unit_types,
    )


def tag_episodes(units: UnitTrace, table: UnitTable, th: TagThresholds,
                 n_allies: int) -> jax.Array:
    """(num_tags, E) bool: which rule fired in which episode. Jittable."""
    eps = episode_traces(units)
    return jnp.stack([
        jax.vmap(lambda ep, rule=rule: rule(ep, table, th, n_allies))(eps)
        for rule in RULES.values()
    ])


def describe_tags(rates: np.ndarray, th: TagThresholds) -> str:
    """'Focus fire 92%; Full aggression 61%': the tags an elite carries, with how often
    each fired, most frequent first."""
    fired = [(float(r), TAG_LABELS[n]) for n, r in zip(TAG_NAMES, np.asarray(rates))
             if r >= th.min_episode_share]
    return "; ".join(f"{label} {100 * r:.0f}%" for r, label in sorted(fired, reverse=True))
