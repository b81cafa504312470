"""The public way to use a trained team in your own loop: raw SMAX observations in, actions out."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp

from qmix_rl.checkpoint import load_policy_checkpoint
from qmix_rl.env import TeamEnv
from qmix_rl.networks import TeamNetworks


class Policy:
    """A greedy QMIX team. Example::

        policy = qmix_rl.load_policy("builtin:2s3z")
        env = policy.make_env()
        obs, state = env.reset(key)
        hidden = policy.initial_hidden()
        actions, hidden = policy.act(hidden, obs, env.get_avail_actions(state))
        obs, state, rewards, dones, infos = env.step(key, state, actions)

    `act` is jitted; reset `hidden` with `initial_hidden()` when an episode starts.
    """

    def __init__(self, checkpoint):
        self.checkpoint = checkpoint
        self.params = checkpoint.params
        self.team_env = TeamEnv(checkpoint.spec.scenario)
        self.nets = TeamNetworks(checkpoint.spec, checkpoint.network)
        self.scenario = checkpoint.spec.scenario
        self.agents = self.team_env.agents

    def make_env(self):
        """The SMAX env (JaxMARL HeuristicEnemySMAX) this policy was trained on."""
        return self.team_env.env

    def initial_hidden(self) -> jax.Array:
        return self.nets.initial_hidden(())

    @partial(jax.jit, static_argnums=0)
    def act(self, hidden, obs: dict, avail_actions: dict):
        """Greedy actions {agent: int} for one env, and the next GRU state."""
        team_obs = self.team_env.team_obs(obs)
        avail = jnp.stack(
            [jnp.pad(avail_actions[a], (0, self.team_env.num_actions - avail_actions[a].shape[-1]))
             for a in self.agents]
        ).astype(bool)
        hidden, q = self.nets.act_step(self.params.agent, hidden[None], team_obs[None], avail[None])
        actions = jnp.argmax(q[0], axis=-1)
        return self.team_env.actions_dict(actions), hidden[0]


def load_policy(ref: str | Path) -> Policy:
    """Load a checkpoint path or `builtin:<scenario>` as a ready-to-act Policy."""
    return Policy(load_policy_checkpoint(ref))
