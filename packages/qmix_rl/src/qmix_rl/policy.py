"""The public way to use a trained team in your own loop: raw SMAX observations in, actions out."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp

from qmix_rl.checkpoint import load_policy_checkpoint
from smax_runtime.env import TeamEnv, make_two_sided_smax
from qmix_rl.networks import TeamNetworks
from smax_runtime.sides import SideAdapter


class Policy:
    """A greedy QMIX team, playing SMAX's team 0 (the allies) or team 1. Example::

        policy = qmix_rl.load_policy("builtin:2s3z")
        env = policy.make_env()
        obs, state = env.reset(key)
        hidden = policy.initial_hidden()
        actions, hidden = policy.act(hidden, obs, env.get_avail_actions(state))
        obs, state, rewards, dones, infos = env.step(key, state, actions)

    With `team=1` it controls the enemies of a two-sided SMAX (`make_env()` then gives
    JaxMARL's base `SMAX`, both teams acting); `act` reads the `enemy_<i>` entries and
    returns actions for them, through `smax_runtime.sides.SideAdapter`.

    `act` is jitted; reset `hidden` with `initial_hidden()` when an episode starts.
    """

    def __init__(self, checkpoint, team: int = 0):
        if team not in (0, 1):
            raise ValueError(f"team must be 0 or 1, got {team!r}")
        self.checkpoint = checkpoint
        self.params = checkpoint.params
        self.team = team
        self.team_env = TeamEnv(checkpoint.spec.scenario)
        self.nets = TeamNetworks(checkpoint.spec, checkpoint.network)
        self.scenario = checkpoint.spec.scenario
        if team == 0:
            self.agents = self.team_env.agents
        else:
            self._adapter = SideAdapter(make_two_sided_smax(self.scenario))
            self.agents = [f"enemy_{i}" for i in range(self.team_env.num_agents)]

    def make_env(self):
        """Team 0: the SMAX env this policy was trained on (JaxMARL's HeuristicEnemySMAX).
        Team 1: the same SMAX with both teams acting (JaxMARL's SMAX)."""
        return self.team_env.env if self.team == 0 else make_two_sided_smax(self.scenario)

    def initial_hidden(self) -> jax.Array:
        return self.nets.initial_hidden(())

    @partial(jax.jit, static_argnums=0)
    def act(self, hidden, obs: dict, avail_actions: dict):
        """Greedy actions {agent: int} of this policy's team for one env, and the next GRU
        state. `obs` and `avail_actions` are the env's dicts (other agents are ignored)."""
        rows = jnp.stack([obs[a] for a in self.agents])
        avail = self.team_env.policy_avail([avail_actions[a] for a in self.agents])
        actions, hidden, _ = self.step(hidden, rows, avail)
        return {a: actions[i] for i, a in enumerate(self.agents)}, hidden

    def step(self, hidden, rows, avail):
        """`act` on arrays, in this policy's side's frame: hidden (units, H), rows (units,
        raw_obs_size) of raw observations in `agents` order, avail (units, num_actions)
        bool -> (actions (units,), next hidden, masked Q-values in the frame the team was
        trained in). The ONNX export traces this (qmix_rl.onnx_export)."""
        if self.team == 1:
            rows, avail = self._adapter.observation(rows), self._adapter.avail(avail)
        hidden, q = self.nets.act_step(self.params.agent, hidden[None],
                                       self.team_env.policy_obs(rows)[None], avail[None])
        actions = jnp.argmax(q[0], axis=-1)
        if self.team == 1:
            actions = self._adapter.actions(actions)
        return actions, hidden[0], q[0]


def load_policy(ref: str | Path, team: int = 0) -> Policy:
    """Load a checkpoint path or `builtin:<scenario>` as a ready-to-act Policy for `team`
    (0: SMAX's allies, as trained; 1: the enemies of a two-sided SMAX)."""
    return Policy(load_policy_checkpoint(ref), team)
