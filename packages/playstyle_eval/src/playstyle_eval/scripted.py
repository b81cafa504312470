"""Hand-steered teams, one per named playstyle, to check each tag rule against what it names.

A script reads the SMAX unit state and picks every ally's action each step, as a designer
steering the team would: it plays through `qmix_rl.rollout.play_rollout`, so its episodes
are measured, tagged and drawn exactly as a policy's are. If a style's script makes its rule
fire and the other named styles' scripts do not, the rule recognises the style, and a
repertoire in which the rule never fires lacks the style rather than the rule missing it.

Every script builds on `engage`: attack the nearest enemy that is in range, else walk
toward the nearest enemy. SMAX's discrete moves go north, east, south and west (actions 0 to
3); `toward` picks the one closest to a wanted direction.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from playstyle_eval.render import EpisodeTicks, episode_program, simulate_ticks
from qmix_rl.rollout import FIRST_ATTACK_ACTION, STOP_ACTION, RolloutResult, Record, play_rollout
from smax_runtime.env import TeamEnv

# SMAX's four moves as unit vectors (qmix_rl.rollout: actions 0-3).
MOVES = jnp.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])
# How far past the enemy centroid a flanker walks (the flanking rules ask for 1.0).
FLANK_GOAL = 3.0
# How long the rest of a tanking team holds back (the tanking rule looks at 30 steps).
TANK_HOLD_STEPS = 30


def toward(direction: jax.Array) -> jax.Array:
    """The move action closest to `direction` (..., 2)."""
    return jnp.argmax(direction @ MOVES.T, axis=-1)


class _View:
    """One env's units, allies first, and the geometry the scripts share."""

    def __init__(self, units, avail, n_allies: int, melee: jax.Array,
                 weapon_cooldown: jax.Array):
        self.pos = units.unit_positions
        self.alive = units.unit_alive
        self.cooldown = units.unit_weapon_cooldowns
        self.avail = avail  # (allies, actions)
        self.n = n_allies
        self.melee = melee[units.unit_types]  # (units,) bool
        self.weapon_cooldown = weapon_cooldown[units.unit_types]  # (units,) full reload
        enemy = self.alive[n_allies:].astype(jnp.float32)
        ally = self.alive[:n_allies].astype(jnp.float32)
        self.enemy_centre = (enemy @ self.pos[n_allies:]) / jnp.maximum(enemy.sum(), 1.0)
        self.ally_centre = (ally @ self.pos[:n_allies]) / jnp.maximum(ally.sum(), 1.0)
        # (allies, enemies) distances
        self.distance = jnp.linalg.norm(self.pos[:n_allies, None] - self.pos[None, n_allies:],
                                        axis=-1)

    def nearest_enemy(self) -> jax.Array:
        """(allies,) index of each ally's nearest alive enemy."""
        return jnp.argmin(jnp.where(self.alive[None, self.n:], self.distance, jnp.inf), axis=-1)

    def engage(self) -> jax.Array:
        """Attack the nearest enemy in range, else walk toward the nearest enemy."""
        n_enemies = self.pos.shape[0] - self.n
        attack_ok = self.avail[:, FIRST_ATTACK_ACTION:FIRST_ATTACK_ACTION + n_enemies]
        in_range = jnp.where(attack_ok.astype(bool), self.distance, jnp.inf)
        target = jnp.argmin(in_range, axis=-1)
        nearest = self.pos[self.n:][self.nearest_enemy()]
        walk = toward(nearest - self.pos[:self.n])
        return jnp.where(jnp.isfinite(in_range.min(axis=-1)), FIRST_ATTACK_ACTION + target,
                         walk)

    def first(self, melee: bool) -> jax.Array:
        """The first ally that is melee (ranged): the one a one-unit manoeuvre uses."""
        return jnp.argmax(self.melee[:self.n] == melee)

    def allowed(self, actions: jax.Array) -> jax.Array:
        """Each action if its mask allows it, else stop (a dead unit can only stop)."""
        ok = jnp.take_along_axis(self.avail, actions[:, None], axis=-1)[:, 0]
        return jnp.where(ok.astype(bool), actions, STOP_ACTION)


def full_aggression(v: _View, t) -> jax.Array:
    return v.engage()


def mobile_ranged(v: _View, t) -> jax.Array:
    """Ranged allies step back from the nearest enemy in the first half of each reload and
    shoot (or close in) otherwise; melee allies engage."""
    away = toward(v.pos[:v.n] - v.pos[v.n:][v.nearest_enemy()])
    reloading = v.cooldown[:v.n] > 0.5 * v.weapon_cooldown[:v.n]
    engage = v.engage()
    return jnp.where(v.melee[:v.n] | ~reloading, engage, away)


def _flank(v: _View, melee: bool) -> jax.Array:
    """One ally of the kind walks to FLANK_GOAL past the enemy centroid, along the line from
    the allies' centroid through it, and fights from there; the others engage."""
    axis = v.enemy_centre - v.ally_centre
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-6)
    flanker = v.first(melee)
    goal = v.enemy_centre + FLANK_GOAL * axis
    there = jnp.dot(v.pos[flanker] - v.enemy_centre, axis) >= FLANK_GOAL - 0.5
    engage = v.engage()
    own = jnp.where(there, engage[flanker], toward(goal - v.pos[flanker]))
    return engage.at[flanker].set(own)


def flanking_melee(v: _View, t) -> jax.Array:
    return _flank(v, melee=True)


def flanking_ranged(v: _View, t) -> jax.Array:
    return _flank(v, melee=False)


def single_unit_tanking(v: _View, t) -> jax.Array:
    """One melee ally charges while for TANK_HOLD_STEPS the others hold their ground and
    shoot only what comes into range, so that it takes the enemies' fire; then all engage.
    (Falling back would walk them into the map's edge, where SMAX kills a unit.)"""
    tank = v.first(melee=True)
    engage = v.engage()
    hold = jnp.where(engage >= FIRST_ATTACK_ACTION, engage, STOP_ACTION).at[tank].set(
        engage[tank])
    return jnp.where(t < TANK_HOLD_STEPS, hold, engage)


SCRIPTS: dict[str, Callable] = {
    "full_aggression": full_aggression,
    "mobile_ranged": mobile_ranged,
    "flanking_melee": flanking_melee,
    "flanking_ranged": flanking_ranged,
    "single_unit_tanking": single_unit_tanking,
}


def script_actor(team_env: TeamEnv, style: str, melee_max_range: float) -> Callable:
    """`style`'s script as a `play_rollout` actor over a batch of envs."""
    script = SCRIPTS[style]
    melee = jnp.asarray(team_env.env.unit_type_attack_ranges) < melee_max_range
    reload = jnp.asarray(team_env.env.unit_type_weapon_cooldowns, jnp.float32)
    n_allies = team_env.spec.num_agents

    def one_env(units, avail, t):
        view = _View(units, avail, n_allies, melee, reload)
        return view.allowed(script(view, t))

    def act(hidden, obs, avail, units, t):
        return hidden, jax.vmap(one_env, in_axes=(0, 0, None))(units, avail, t)

    return act


def scripted_rollout(team_env: TeamEnv, style: str, key: jax.Array, num_envs: int,
                     melee_max_range: float, record: Record = Record(units=True)
                     ) -> RolloutResult:
    """`num_envs` episodes of the team steered by `style`'s script (SCRIPTS). Jittable with
    `style`, `num_envs` and `record` static."""
    act = script_actor(team_env, style, melee_max_range)
    return play_rollout(team_env, act, jnp.zeros((num_envs,)), key, num_envs, record)


def scripted_episode(team_env: TeamEnv, style: str, key: jax.Array,
                     melee_max_range: float) -> EpisodeTicks:
    """Every world tick of env 0 of `scripted_rollout(..., key, 1, ...)`, for a GIF
    (`playstyle_eval.render.write_gif`)."""
    act = script_actor(team_env, style, melee_max_range)
    program = episode_program(team_env, lambda _, *a: act(*a), jnp.zeros((1,)))
    return simulate_ticks(program, None, key)
