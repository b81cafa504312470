"""The agent Q-network shared by all allies (Dense+ReLU -> GRU -> Dense) and the QMIX mixer."""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from qmix_rl.config import NetworkConfig
from smax_runtime.env import TeamSpec
from qmix_rl.gru import gru_layer
from smax_runtime.precision import dense_dot_general, resolve_matmul_dtype


# flax's automatic name of AgentQNetwork's last Dense layer, the Q head (one output per
# action); fixed by the checkpoints, so written here once.
Q_HEAD = "Dense_1"


class GateInputs(nn.Module):
    """The params of the GRU's input-side projection, a Dense layer's (kernel (in, 3H) with
    r, z, n column blocks, bias (3H,)); gru_layer applies them, so that its backward pass
    covers the projection too (see gru.py)."""

    hidden_size: int

    @nn.compact
    def __call__(self, in_features: int) -> tuple[jax.Array, jax.Array]:
        h = self.hidden_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (in_features, 3 * h))
        bias = self.param("bias", nn.initializers.zeros_init(), (3 * h,))
        return kernel, bias


class AgentQNetwork(nn.Module):
    """Recurrent per-agent Q-network over a whole sequence.

    The GRU follows flax's GRUCell equations, but its input-side gate projections are large
    matmuls over all time steps outside the time loop; only the hidden-side matmul is
    sequential, and its backward pass is hand-written (see gru.py). On a CPU this loop is
    where most of the training time goes.
    """

    hidden_size: int
    num_actions: int
    # Input precision of the matmuls before the Q head (float32 accumulation either way);
    # params are float32 whatever it is.
    matmul_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, hidden: jax.Array, obs: jax.Array, resets: jax.Array):
        """hidden (B, H); obs (T, B, obs_size); resets (T, B) True where an episode starts,
        which zeroes the hidden state before that step. Returns (last hidden, q (T, B, A))."""
        h_size, dtype = self.hidden_size, self.matmul_dtype
        dense = nn.Dense if dtype == jnp.float32 else partial(
            nn.Dense, dot_general=dense_dot_general(dtype))
        x = nn.relu(dense(h_size, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(obs))
        w_x, b_x = GateInputs(h_size, name="gru_input")(x.shape[-1])
        w_h = self.param("gru_hidden_kernel", nn.initializers.orthogonal(), (h_size, 3 * h_size))
        b_hn = self.param("gru_hidden_bias_n", nn.initializers.zeros_init(), (h_size,))

        keep = 1.0 - resets.astype(x.dtype)
        hs = gru_layer(x, w_x, b_x, hidden, w_h, b_hn, keep, jnp.dtype(dtype))
        hidden = hs[-1]
        q = nn.Dense(self.num_actions, kernel_init=nn.initializers.orthogonal(1.0))(hs)
        return hidden, q


class HyperNetwork(nn.Module):
    hidden: int
    out: int
    init_scale: float

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal(self.init_scale)
        x = nn.relu(nn.Dense(self.hidden, kernel_init=init)(x))
        return nn.Dense(self.out, kernel_init=init)(x)


class Mixer(nn.Module):
    """QMIX: Q_tot = elu(q . |w1| + b1) . |w2| + b2, weights from hypernetworks on the state."""

    num_agents: int
    embed_dim: int
    hypernet_hidden: int
    init_scale: float

    @nn.compact
    def __call__(self, agent_qs: jax.Array, state: jax.Array) -> jax.Array:
        """agent_qs (..., num_agents), state (..., state_size) -> Q_tot (...)."""
        e, n = self.embed_dim, self.num_agents
        w1 = jnp.abs(HyperNetwork(self.hypernet_hidden, n * e, self.init_scale)(state))
        b1 = nn.Dense(e, kernel_init=nn.initializers.orthogonal(self.init_scale))(state)
        w2 = jnp.abs(HyperNetwork(self.hypernet_hidden, e, self.init_scale)(state))
        b2 = HyperNetwork(self.embed_dim, 1, self.init_scale)(state)[..., 0]
        w1 = w1.reshape(*w1.shape[:-1], n, e)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", agent_qs, w1) + b1)
        return jnp.einsum("...e,...e->...", hidden, w2) + b2


class TeamParams(NamedTuple):
    """One team: the shared agent network and its own mixer (a QD genotype)."""

    agent: dict
    mixer: dict


class TeamNetworks:
    """Builds and applies the two networks for one TeamSpec and NetworkConfig."""

    def __init__(self, spec: TeamSpec, net: NetworkConfig, train_matmul_dtype: Any = "float32"):
        self.spec = spec
        self.net = net
        self.agent = AgentQNetwork(hidden_size=net.hidden_size, num_actions=spec.num_actions)
        # Gradient steps may multiply in bfloat16; acting, scoring and evaluation never do,
        # so a genotype's fitness does not depend on how fast it was trained.
        if isinstance(train_matmul_dtype, str):  # "auto" resolves per machine
            train_matmul_dtype = resolve_matmul_dtype(train_matmul_dtype, net.hidden_size)
        self.train_matmul_dtype = jnp.dtype(train_matmul_dtype)
        self.train_agent = self.agent.clone(matmul_dtype=self.train_matmul_dtype)
        self.mixer = Mixer(
            num_agents=spec.num_agents,
            embed_dim=net.mixer_embed_dim,
            hypernet_hidden=net.mixer_hypernet_hidden,
            init_scale=net.mixer_init_scale,
        )

    def init(self, key: jax.Array) -> TeamParams:
        k_agent, k_mixer = jax.random.split(key)
        hidden = jnp.zeros((1, self.net.hidden_size))
        obs = jnp.zeros((1, 1, self.spec.obs_size))
        resets = jnp.zeros((1, 1), bool)
        agent = self.agent.init(k_agent, hidden, obs, resets)
        mixer = self.mixer.init(
            k_mixer, jnp.zeros((self.spec.num_agents,)), jnp.zeros((self.spec.state_size,))
        )
        return TeamParams(agent=agent, mixer=mixer)

    def initial_hidden(self, batch_shape: tuple[int, ...]) -> jax.Array:
        return jnp.zeros((*batch_shape, self.spec.num_agents, self.net.hidden_size))

    def agent_q(self, agent_params, hidden, obs, resets, train: bool = False):
        """Team-shaped wrapper: hidden (B, N, H), obs (T, B, N, D), resets (T, B).
        Agents fold into the batch so all allies share one matmul. `train`: in the
        gradient steps' precision."""
        t, b, n, _ = obs.shape
        h_last, q = (self.train_agent if train else self.agent).apply(
            agent_params,
            hidden.reshape(b * n, -1),
            obs.reshape(t, b * n, -1),
            jnp.repeat(resets, n, axis=1),
        )
        return h_last.reshape(b, n, -1), q.reshape(t, b, n, -1)

    def act_step(self, agent_params, hidden, obs, avail):
        """One greedy step for a batch of teams: hidden (B, N, H), obs (B, N, D),
        avail (B, N, A) -> (hidden, q (B, N, A) with unavailable actions masked)."""
        resets = jnp.zeros((1, obs.shape[0]), bool)
        hidden, q = self.agent_q(agent_params, hidden, obs[None], resets)
        return hidden, masked_q(q[0], avail)

    def mix(self, mixer_params, agent_qs, state):
        return self.mixer.apply(mixer_params, agent_qs, state)


# Finite rather than -inf so that masked values never turn into NaN in later arithmetic.
UNAVAILABLE_Q = -1e10


def masked_q(q: jax.Array, avail: jax.Array) -> jax.Array:
    return jnp.where(avail, q, UNAVAILABLE_Q)
