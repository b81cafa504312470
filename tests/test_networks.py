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
