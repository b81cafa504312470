"""Playing a team trained as team 0 on SMAX's other side, team 1.

SMAX does not present its two teams alike:
  - team 0 spawns around x = W/4, team 1 around x = 3W/4;
  - a unit sees its own team first, then the other, but team 1's units list the other units
    in reverse index order;
  - unit features are positions relative to the observer over its sight range, and the
    unit's own position over the map size; movement features and actions are absolute
    directions (0 north, 1 east, 2 south, 3 west);
  - team 1's attack action on slot t hits team 0's unit (n - 1 - t).

`SideAdapter` maps a team-1 unit's view into the frame a team-0 policy knows, the world
mirrored in x with the teams swapped: the other units back in index order, x features
negated (own x: 1 - x / W), east and west swapped in movement features and masks, attack
slots and observed attack actions reversed. It maps the chosen actions back the same way.
For a state and its mirror image, the adapted team-1 view equals team 0's exactly (a test
checks it bit for bit); that needs teams of the same unit types in the same order, which
`check_mirrored` asks for.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

EAST, WEST = 1, 3


class SideError(ValueError):
    """A scenario whose two teams differ, so one team's policy cannot play the other side."""


def check_mirrored(smax) -> None:
    """Raise SideError unless both teams of the SMAX env have the same units in order."""
    if smax.num_allies != smax.num_enemies:
        raise SideError(f"the teams differ in size ({smax.num_allies} vs {smax.num_enemies} "
                        f"units): a team-0 policy cannot play team 1 on this scenario")
    types = np.asarray(smax.scenario) if smax.scenario is not None else None
    if types is not None and not np.array_equal(types[:smax.num_allies],
                                                types[smax.num_allies:]):
        raise SideError("the teams have different unit types: a team-0 policy cannot play "
                        "team 1 on this scenario")


class SideAdapter:
    """Team-1 observations, availability masks and actions in team 0's frame, for one
    mirrored-teams SMAX env (JaxMARL's base `SMAX`). Pure functions on arrays, vmappable."""

    def __init__(self, smax):
        check_mirrored(smax)
        self.n = smax.num_allies  # units per team
        self.moves = smax.num_movement_actions  # 4 directions + stop
        self.f = len(smax.unit_features)  # per other unit, unit-type bits included
        self.others = 2 * self.n - 1
        names = smax.unit_features
        self._x = names.index("position_x")
        self._move_x = names.index("last_movement_x")
        self._attack = names.index("last_targeted")
        self._own_x = smax.own_features.index("position_x")
        self._own_health = smax.own_features.index("health")
        self._max_action = float(smax.num_ally_actions - 1)

    def _mirror_attack_feature(self, value: jax.Array) -> jax.Array:
        # The feature is (attack action) / (number of actions - 1), 0 when not attacking.
        action = jnp.round(value * self._max_action)
        mirrored = 2 * self.moves + self.n - 1 - action
        return jnp.where(value > 0, mirrored / self._max_action, value)

    def observation(self, obs: jax.Array) -> jax.Array:
        """(n, obs_size) raw SMAX observations of team 1's units -> team 0's frame."""
        others = obs[:, :self.others * self.f].reshape(self.n, self.others, self.f)
        own = obs[:, self.others * self.f:]
        # Team 1 lists its own team (less itself) from the highest index down, then team 0
        # from the highest down: reversing each block restores index order.
        others = jnp.concatenate(
            [others[:, :self.n - 1][:, ::-1], others[:, self.n - 1:][:, ::-1]], axis=1)
        others = others.at[..., self._x].set(-others[..., self._x])
        others = others.at[..., self._move_x].set(-others[..., self._move_x])
        others = others.at[..., self._attack].set(
            self._mirror_attack_feature(others[..., self._attack]))
        # A dead unit observes zeros; its mirror must too, not 1 - 0.
        alive = own[:, self._own_health] > 0
        own = own.at[:, self._own_x].set(jnp.where(alive, 1.0 - own[:, self._own_x], 0.0))
        return jnp.concatenate([others.reshape(self.n, -1), own], axis=-1)

    def avail(self, avail: jax.Array) -> jax.Array:
        """(n, num_actions) team-1 availability -> team 0's frame (same action layout)."""
        # One gather, east and west swapped and the attack slots reversed, rather than
        # `.at[...].set(avail[..., ::-1])`: inside a larger jitted program (the ONNX team
        # step's), XLA on CPU (jax 0.10.2) computed that in-place reversal from already
        # overwritten slots and left an unavailable attack unmasked; eager JAX did not.
        order = np.arange(avail.shape[-1])
        order[EAST], order[WEST] = WEST, EAST
        order[self.moves:] = order[self.moves:][::-1]
        return avail[..., order]

    def actions(self, actions: jax.Array) -> jax.Array:
        """(n,) actions chosen in team 0's frame -> the team-1 actions that do the same."""
        actions = jnp.where(actions == EAST, WEST, jnp.where(actions == WEST, EAST, actions))
        return jnp.where(actions >= self.moves, 2 * self.moves + self.n - 1 - actions, actions)
