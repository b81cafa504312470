import jax
import jax.numpy as jnp
import numpy as np

from qmix_rl.networks import AgentQNetwork


def test_mixer_is_monotonic_in_agent_qs(tiny_nets):
    params = tiny_nets.init(jax.random.PRNGKey(1))
    spec = tiny_nets.spec
    state = jax.random.normal(jax.random.PRNGKey(2), (spec.state_size,))
    qs = jax.random.normal(jax.random.PRNGKey(3), (spec.num_agents,))
    grad = jax.grad(lambda q: tiny_nets.mix(params.mixer, q, state))(qs)
    assert np.all(np.asarray(grad) >= 0)


def test_gru_reset_zeroes_hidden_state():
    net = AgentQNetwork(hidden_size=8, num_actions=3)
    obs = jax.random.normal(jax.random.PRNGKey(0), (4, 2, 5))
    resets = jnp.zeros((4, 2), bool)
    params = net.init(jax.random.PRNGKey(1), jnp.zeros((2, 8)), obs, resets)
    warm = jnp.ones((2, 8))
    # A reset at step 0 must make the warm start irrelevant ...
    _, q_reset = net.apply(params, warm, obs, resets.at[0].set(True))
    _, q_zero = net.apply(params, jnp.zeros((2, 8)), obs, resets)
    np.testing.assert_allclose(q_reset, q_zero, rtol=1e-6)
    # ... and without one the hidden state carries information.
    _, q_warm = net.apply(params, warm, obs, resets)
    assert not np.allclose(q_warm, q_zero)


def test_bfloat16_training_matmuls_approximate_float32_and_leave_acting_alone(team_env):
    from qmix_rl.config import NetworkConfig
    from qmix_rl.networks import TeamNetworks

    net = NetworkConfig(hidden_size=32, mixer_embed_dim=8, mixer_hypernet_hidden=16)
    f32, bf16 = TeamNetworks(team_env.spec, net), TeamNetworks(team_env.spec, net, "bfloat16")
    params = f32.init(jax.random.PRNGKey(0))
    t, b, n = 6, 3, team_env.spec.num_agents
    obs = jax.random.normal(jax.random.PRNGKey(1), (t, b, n, team_env.spec.obs_size))
    resets = jnp.zeros((t, b), bool).at[0].set(True)
    hidden = f32.initial_hidden((b,))

    def q_sum(p, nets, train):
        return jnp.sum(nets.agent_q(p, hidden, obs, resets, train=train)[1] ** 2)

    # Acting and scoring: the same float32 computation whatever the training precision.
    np.testing.assert_array_equal(f32.agent_q(params.agent, hidden, obs, resets)[1],
                                  bf16.agent_q(params.agent, hidden, obs, resets)[1])
    q32 = f32.agent_q(params.agent, hidden, obs, resets, train=True)[1]
    q16 = bf16.agent_q(params.agent, hidden, obs, resets, train=True)[1]
    assert q16.dtype == jnp.float32 and not np.array_equal(q16, q32)  # really rounded
    np.testing.assert_allclose(q16, q32, rtol=0.05, atol=0.02)
    # Gradients (through the hand-written GRU backward pass) agree to bfloat16 precision.
    g32 = jax.grad(q_sum)(params.agent, f32, True)
    g16 = jax.grad(q_sum)(params.agent, bf16, True)
    for a, c in zip(jax.tree.leaves(g16), jax.tree.leaves(g32)):
        assert a.dtype == jnp.float32
        rel = float(jnp.linalg.norm(a - c) / (jnp.linalg.norm(c) + 1e-12))
        assert rel < 0.05
