"""The behaviour descriptors a run can place its teams by, and how an episode measures them.

Every descriptor is a ratio of two sums over a team's episodes: each env step contributes a
numerator and a denominator (`Measure`), the shared rollout adds them up in its scan carry
(qmix_rl.rollout), and the descriptor is

    value = sum of numerators / sum of denominators   (pooled over all the team's episodes)
    descriptor = clip((value - low) / (high - low), 0, 1)

with `low` and `high` the run's range for it (`DescriptorSpec`), 0 where the denominator
never grew. The grid's bins per descriptor (10 unless the run chose others) cover [0, 1]
after that mapping. A step after
an env's episode ended counts for nothing. The quantities (map units, SMAX's 32 x 32 map):

- `movement_share` (thesis eq 3.3-3.4): movement / (movement + attack) actions of the alive
  allies; "stop" counts as neither.
- `ally_spread` (thesis eq 3.5): the mean pairwise distance between the alive allies, over
  the steps with at least two of them alive.
- `melee_depth`: how far the deepest alive melee ally stands past the enemies' current
  centroid along the battle axis (negative: short of it), over the steps on which a melee
  ally and an enemy are alive. A flanking melee unit stands behind the enemy.
- `front_lead`: how far the foremost alive ally stands ahead of the centroid of the other
  alive allies along the battle axis, over the first `EARLY_STEPS` steps with at least two
  allies alive. A tanking unit leads the others into the fight.
- `front_damage_share`: the damage taken by the foremost ally of the step / the damage taken
  by all allies, summed over the steps (a damage-weighted share). Near 1: one front unit
  draws the fire.
- `melee_flank`: the share of the fighting steps (an ally and an enemy alive) on which a melee
  ally stands at least `FLANK_DEPTH` past the enemies' current centroid along the battle
  axis while at most `FLANK_MAX_UNITS` allies do: the Flanking melee unit tag's condition,
  step by step.
- `lead_damage_share`: over the first `EARLY_STEPS` steps, the damage taken by allies that
  stand at least `TANK_LEAD` ahead of the other alive allies' centroid along the battle axis
  / the damage taken by all allies: the Single unit tanking tag's condition, as a share.

The battle axis is the unit vector from the allies' starting centroid to the enemies', as
the playstyle tags measure it (playstyle_eval.tags); "melee" is an attack range under
`MELEE_MAX_RANGE` (2s3z: zealots).

A new descriptor is one `Descriptor` in `DESCRIPTORS`: its measure of one step of one env,
and its default range.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from qd_core.config import DEFAULT_DESCRIPTORS, SHAPINGS, DescriptorSpec

# SMAX discrete actions: 0-3 move, 4 stop, 5+i attack enemy i (qmix_rl.rollout).
from qmix_rl.rollout import FIRST_ATTACK_ACTION, NUM_MOVE_ACTIONS, mean_pairwise_distance

# An attack range under this is melee (the playstyle tags' default, melee_max_range).
MELEE_MAX_RANGE = 3.0
# The thesis' scale of ally spread: a quarter of the map.
SPREAD_SCALE = 8.0
# `front_lead` and `lead_damage_share` look at the opening of a battle, as the tanking tag's
# 30-step window does.
EARLY_STEPS = 30
# The flanking and tanking tags' default geometry (playstyle_eval.tags.TagThresholds): a
# flanker stands at least FLANK_DEPTH past the enemy centroid, and at most FLANK_MAX_UNITS
# allies do so; a tank leads the other allies' centroid by at least TANK_LEAD.
FLANK_DEPTH = 1.0
FLANK_MAX_UNITS = 2
TANK_LEAD = 2.0
# Bins per axis, at most: a grid of 50 x 50 holds 2,500 teams' parameters in memory.
MAX_BINS = 50


class UnitTypes(NamedTuple):
    """What a measure needs of the scenario, per unit type (index = SMAX unit type)."""

    melee: jax.Array  # bool


class StepView(NamedTuple):
    """One step of one env, as a measure sees it: SMAX unit states before and after the step
    (`positions` (U, 2), `alive` (U,), `health` (U,), `types` (U,), allies first), the
    allies' actions, the state the episode started from and the step's index."""

    positions: jax.Array
    alive: jax.Array
    health: jax.Array
    types: jax.Array
    actions: jax.Array  # (allies,)
    alive_after: jax.Array
    health_after: jax.Array
    start_positions: jax.Array
    start_alive: jax.Array
    t: jax.Array
    num_allies: int
    unit_types: UnitTypes


# (step) -> (numerator, denominator), both float32 scalars.
Measure = Callable[[StepView], tuple[jax.Array, jax.Array]]


@dataclass(frozen=True)
class Descriptor:
    name: str
    label: str  # an axis title
    default_low: float
    default_high: float
    measure: Measure
    summary: str  # one line for --help and error messages
    # A shaping bonus rewards what a step did: a descriptor of where the units stand is
    # measured for it on the state *after* the step, one of the step's actions or damage
    # on the step itself (qd_core.shaping).
    shaped_after: bool = False
    # What `--shaping auto` shapes a seed toward it by (qd_core.shaping): "episode" for a
    # descriptor whose step value is mostly 0 or 1 (a share of steps, or of one step's
    # damage), which per-step shaping pulls away from any target between the two.
    shaping: str = "step"


def _centroid(positions: jax.Array, mask: jax.Array) -> jax.Array:
    w = mask.astype(jnp.float32)
    return (w @ positions) / jnp.maximum(jnp.sum(w), 1.0)


def battle_axis(v: StepView) -> jax.Array:
    n = v.num_allies
    d = (_centroid(v.start_positions[n:], v.start_alive[n:])
         - _centroid(v.start_positions[:n], v.start_alive[:n]))
    return d / jnp.maximum(jnp.linalg.norm(d), 1e-6)


def _movement_share(v: StepView):
    alive = v.alive[:v.num_allies]
    moves = jnp.sum(alive & (v.actions < NUM_MOVE_ACTIONS))
    attacks = jnp.sum(alive & (v.actions >= FIRST_ATTACK_ACTION))
    return moves.astype(jnp.float32), (moves + attacks).astype(jnp.float32)


def _ally_spread(v: StepView):
    spread, has_pair = mean_pairwise_distance(v.positions[:v.num_allies], v.alive[:v.num_allies])
    return jnp.where(has_pair, spread, 0.0), has_pair.astype(jnp.float32)


def _along_axis(v: StepView) -> jax.Array:
    """(allies,) each ally's position along the battle axis."""
    return v.positions[:v.num_allies] @ battle_axis(v)


def _melee_depth(v: StepView):
    n = v.num_allies
    enemy_centre = _centroid(v.positions[n:], v.alive[n:])
    depth = (v.positions[:n] - enemy_centre) @ battle_axis(v)
    melee = v.alive[:n] & v.unit_types.melee[v.types[:n]]
    counted = jnp.any(melee) & jnp.any(v.alive[n:])
    deepest = jnp.max(jnp.where(melee, depth, -jnp.inf))
    return jnp.where(counted, deepest, 0.0), counted.astype(jnp.float32)


def _front_lead(v: StepView):
    n = v.num_allies
    alive = v.alive[:n]
    along = _along_axis(v)
    front = jnp.argmax(jnp.where(alive, along, -jnp.inf))
    others = alive & (jnp.arange(n) != front)
    rest = jnp.sum(jnp.where(others, along, 0.0)) / jnp.maximum(jnp.sum(others), 1)
    counted = (v.t < EARLY_STEPS) & (jnp.sum(alive) >= 2)
    return jnp.where(counted, along[front] - rest, 0.0), counted.astype(jnp.float32)


def _melee_flank(v: StepView):
    n = v.num_allies
    enemy_centre = _centroid(v.positions[n:], v.alive[n:])
    behind = v.alive[:n] & ((v.positions[:n] - enemy_centre) @ battle_axis(v) >= FLANK_DEPTH)
    melee = v.unit_types.melee[v.types[:n]]
    flanking = jnp.any(behind & melee) & (jnp.sum(behind) <= FLANK_MAX_UNITS)
    fighting = jnp.any(v.alive[n:]) & jnp.any(v.alive[:n])
    return (flanking & fighting).astype(jnp.float32), fighting.astype(jnp.float32)


def _others_centroid_lead(v: StepView) -> jax.Array:
    """(allies,) how far each alive ally stands ahead of the other alive allies' centroid
    along the battle axis (0 for an ally with no other alive)."""
    n = v.num_allies
    alive = v.alive[:n]
    along = _along_axis(v)
    others = alive[None, :] & ~jnp.eye(n, dtype=bool)
    rest = (others.astype(jnp.float32) @ along) / jnp.maximum(jnp.sum(others, axis=1), 1)
    return jnp.where(alive & jnp.any(others, axis=1), along - rest, 0.0)


def _lead_damage_share(v: StepView):
    n = v.num_allies
    alive = v.alive[:n]
    damage = jnp.where(alive, jnp.maximum(v.health[:n] - v.health_after[:n], 0.0), 0.0)
    leading = _others_centroid_lead(v) >= TANK_LEAD
    early = v.t < EARLY_STEPS
    return (jnp.where(early, jnp.sum(jnp.where(leading, damage, 0.0)), 0.0),
            jnp.where(early, jnp.sum(damage), 0.0))


def _front_damage_share(v: StepView):
    n = v.num_allies
    alive = v.alive[:n]
    front = jnp.argmax(jnp.where(alive, _along_axis(v), -jnp.inf))
    damage = jnp.where(alive, jnp.maximum(v.health[:n] - v.health_after[:n], 0.0), 0.0)
    return damage[front], jnp.sum(damage)


DESCRIPTORS: dict[str, Descriptor] = {d.name: d for d in (
    Descriptor("movement_share", "movement share", 0.0, 1.0, _movement_share,
               "movement / (movement + attack) actions of the alive allies"),
    Descriptor("ally_spread", "ally spread", 0.0, SPREAD_SCALE, _ally_spread,
               "mean pairwise distance between the alive allies", shaped_after=True),
    # The default ranges cover the bundled 2s3z teams and room beyond them: over the 50 of
    # builtin:2s3z_seeds and builtin:2s3z (bench/descriptor_ranges.py) melee depth runs
    # from -3.4 to -0.1, front lead from 1.4 to 6.5, front damage share from 0.19 to 0.53,
    # melee flank from 0.01 to 0.19, lead damage share from 0.07 to 0.42.
    Descriptor("melee_depth", "melee depth", -4.0, 2.0, _melee_depth,
               "how far the deepest melee ally stands past the enemy centroid",
               shaped_after=True),
    Descriptor("front_lead", "front lead", 0.0, 8.0, _front_lead,
               f"how far the foremost ally leads the others in the first {EARLY_STEPS} steps",
               shaped_after=True),
    Descriptor("front_damage_share", "front damage share", 0.0, 1.0, _front_damage_share,
               "share of the allies' damage taken by the foremost ally", shaping="episode"),
    Descriptor("melee_flank", "melee flank", 0.0, 0.3, _melee_flank,
               "share of the fighting steps on which a melee ally flanks the enemy",
               shaped_after=True, shaping="episode"),
    Descriptor("lead_damage_share", "lead damage share", 0.0, 1.0, _lead_damage_share,
               f"share of the first {EARLY_STEPS} steps' damage taken by an ally "
               f"{TANK_LEAD:g} ahead of the others", shaping="episode"),
)}


class UnknownDescriptorError(ValueError):
    """A descriptor name that is not in the registry, or a bad range."""


def _known(name: str) -> Descriptor:
    if name not in DESCRIPTORS:
        raise UnknownDescriptorError(
            f"unknown descriptor {name!r}; known descriptors are: " + ", ".join(DESCRIPTORS))
    return DESCRIPTORS[name]


def check_descriptors(specs: Sequence[DescriptorSpec]) -> None:
    if len(specs) != 2:
        raise UnknownDescriptorError(
            f"the grid has two axes: give exactly two descriptors, got {len(specs)}")
    names = [s.name for s in specs]
    if names[0] == names[1]:
        raise UnknownDescriptorError(f"give two different descriptors, got {names[0]} twice")
    for s in specs:
        _known(s.name)
        if not s.low < s.high:
            raise UnknownDescriptorError(
                f"the range of {s.name} must have low < high, got {s.low:g} to {s.high:g}")
        if not 1 <= s.bins <= MAX_BINS:
            raise UnknownDescriptorError(
                f"{s.name} must have 1 to {MAX_BINS} bins, got {s.bins}")


def parse_descriptors(text: str) -> tuple[DescriptorSpec, ...]:
    """`name[:low:high][:bins],name[:low:high][:bins]`: `name` alone takes the descriptor's
    own range and 10 bins, `name:bins` its own range, `name:low:high` 10 bins."""
    specs = []
    for part in (p.strip() for p in text.split(",")):
        name, *fields = part.split(":")
        d = _known(name)
        example = f"{name}:{d.default_low:g}:{d.default_high:g}:10"
        if len(fields) not in (0, 1, 2, 3):
            raise UnknownDescriptorError(
                f"{part!r}: write name[:low:high][:bins], for example {example}")
        try:
            low, high = ((float(fields[0]), float(fields[1])) if len(fields) >= 2
                         else (d.default_low, d.default_high))
            bins = int(fields[-1]) if len(fields) in (1, 3) else 10
        except ValueError:
            raise UnknownDescriptorError(
                f"{part!r}: a range is written name:low:high and bins as a whole number, for "
                f"example {example}") from None
        specs.append(DescriptorSpec(name, low, high, bins))
    specs = tuple(specs)
    check_descriptors(specs)
    return specs


def descriptor_label(name: str) -> str:
    """An axis title for a descriptor's name."""
    return DESCRIPTORS[name].label if name in DESCRIPTORS else name.replace("_", " ")


def axis_title(name: str, low: float, high: float) -> str:
    """A heat map's axis title: the descriptor and the raw range its bins cover."""
    return f"{descriptor_label(name)} ({low:g} to {high:g})"


def resolve_shaping(shaping: str, specs: Sequence[DescriptorSpec]) -> str:
    """The shaping a seed over `specs` trains with: `shaping` itself, or for "auto"
    "episode" if one of the descriptors asks for it (`Descriptor.shaping`), else "step".
    A name not in SHAPINGS is a ValueError."""
    if shaping not in SHAPINGS:
        raise ValueError(f"unknown shaping {shaping!r}; choose one of " + ", ".join(SHAPINGS))
    if shaping != "auto":
        return shaping
    return "episode" if any(DESCRIPTORS[s.name].shaping == "episode" for s in specs) else "step"


def describe(specs: Sequence[DescriptorSpec]) -> str:
    return ", ".join(f"{s.name} over [{s.low:g}, {s.high:g}]"
                     + ("" if s.bins == 10 else f" in {s.bins} bins") for s in specs)


def unit_types_of(smax) -> UnitTypes:
    return UnitTypes(melee=jnp.asarray(smax.unit_type_attack_ranges) < MELEE_MAX_RANGE)


def episode_measures(specs: Sequence[DescriptorSpec], smax, num_allies: int) -> Callable:
    """The rollout's per-step measures of `specs` for the SMAX env `smax`: a function of
    (units before, allies' actions, units after, units at the start, step index), one env's
    SMAX unit states, returning one (numerator, denominator) per descriptor."""
    measures = tuple(DESCRIPTORS[s.name].measure for s in specs)
    types = unit_types_of(smax)

    def measure(before, actions, after, start, t):
        v = _view(before, actions, after, start, t, num_allies, types)
        return tuple(_as_sums(m(v)) for m in measures)

    return measure


def _view(at, actions, after, start, t, num_allies: int, types: UnitTypes) -> StepView:
    """The StepView of SMAX unit states: `at` the units the measure reads as the step's,
    `after` those after the step, `start` those at the episode's start."""
    return StepView(at.unit_positions, at.unit_alive, at.unit_health, at.unit_types, actions,
                    after.unit_alive, after.unit_health, start.unit_positions,
                    start.unit_alive, t, num_allies, types)


def _as_sums(pair) -> tuple[jax.Array, jax.Array]:
    num, den = pair
    return jnp.asarray(num, jnp.float32), jnp.asarray(den, jnp.float32)


def mapped_ratio(num, den, spec: DescriptorSpec) -> jax.Array:
    """num / den mapped by the spec's range, not clipped (0 / 0 maps `low`)."""
    return (num / jnp.where(den > 0, den, 1.0) - spec.low) / (spec.high - spec.low)


def step_sums(specs: Sequence[DescriptorSpec], smax, num_allies: int) -> Callable:
    """What a shaping bonus reads of one env step, per descriptor of `specs`: the step's raw
    (numerator, denominator). A function of (SMAX unit states before and after the step,
    allies' actions, units at the episode's start, step index); see
    `Descriptor.shaped_after`."""
    chosen = tuple(DESCRIPTORS[s.name] for s in specs)
    types = unit_types_of(smax)

    def sums(before, actions, after, start, t):
        return tuple(_as_sums(d.measure(
            _view(after, actions, after, start, t + 1, num_allies, types) if d.shaped_after
            else _view(before, actions, after, start, t, num_allies, types))) for d in chosen)

    return sums


def descriptors_from_sums(sums, specs: Sequence[DescriptorSpec]) -> jax.Array:
    """(..., D) descriptors from the rollout's per-env (numerator, denominator) sums, pooled
    over the env axis (the last axis of each sum)."""
    out = []
    for (num, den), s in zip(sums, specs):
        num, den = jnp.sum(num, axis=-1), jnp.sum(den, axis=-1)
        out.append(jnp.where(den > 0, jnp.clip(mapped_ratio(num, den, s), 0.0, 1.0), 0.0))
    return jnp.stack(out, axis=-1)


__all__ = ["DEFAULT_DESCRIPTORS", "DESCRIPTORS", "SPREAD_SCALE", "Descriptor", "DescriptorSpec", "Measure",
           "StepView", "UnknownDescriptorError", "check_descriptors", "describe",
           "axis_title", "descriptor_label", "descriptors_from_sums", "episode_measures", "mapped_ratio", "resolve_shaping", "step_sums", "parse_descriptors"]
