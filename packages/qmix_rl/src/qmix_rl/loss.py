"""The QMIX TD loss with a target network and double-Q action choice."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qmix_rl.config import QmixLossConfig
from qmix_rl.networks import TeamNetworks, TeamParams, masked_q
from qmix_rl.replay import Segment


def time_major(x: jax.Array) -> jax.Array:
    return jnp.swapaxes(x, 0, 1)


def agent_q_values(nets: TeamNetworks, agent_params, batch: Segment) -> jax.Array:
    """Q-values (T, B, N, A) of every agent at every step of a batch of segments."""
    obs = time_major(batch.obs).astype(jnp.float32)  # buffers may store float16
    _, q = nets.agent_q(agent_params, batch.hidden, obs, time_major(batch.first), train=True)
    return q


def qmix_loss(
    params: TeamParams,
    target_mixer_params,
    target_q: jax.Array,
    batch: Segment,
    nets: TeamNetworks,
    cfg: QmixLossConfig,
) -> jax.Array:
    """Mean squared TD error of Q_tot over the valid steps of `batch` (B, T, ...).

    target_q (T, B, N, A) are the target agent network's Q-values on the same batch.
    Next actions come from the online network (double Q), their values from the target."""
    q = agent_q_values(nets, params.agent, batch)
    actions = time_major(batch.actions)
    state = time_major(batch.state).astype(jnp.float32)
    chosen = jnp.take_along_axis(q, actions[..., None], axis=-1)[..., 0]  # (T, B, N)
    q_tot = nets.mix(params.mixer, chosen, state)  # (T, B)

    online_next = masked_q(jax.lax.stop_gradient(q[1:]), time_major(batch.avail)[1:])
    next_actions = jnp.argmax(online_next, axis=-1)
    next_q = jnp.take_along_axis(target_q[1:], next_actions[..., None], axis=-1)[..., 0]
    next_q_tot = nets.mix(target_mixer_params, next_q, state[1:])

    reward = time_major(batch.reward)[:-1] * cfg.reward_scale
    not_done = 1.0 - time_major(batch.done)[:-1].astype(jnp.float32)
    td_target = jax.lax.stop_gradient(reward + cfg.gamma * not_done * next_q_tot)
    mask = time_major(batch.valid)[:-1].astype(jnp.float32)
    td = (q_tot[:-1] - td_target) * mask
    return jnp.sum(td**2) / jnp.maximum(jnp.sum(mask), 1.0)
