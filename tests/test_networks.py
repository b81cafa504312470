import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def test_agent_network_matches_flax_gru_cell_and_its_autodiff_gradients():
    """The hand-written GRU (per-gate loops, custom backward pass) against flax's GRUCell
    scanned step by step and differentiated by JAX, on the same params and resets."""
    import flax.linen as nn

    h, t, b, d, a = 8, 6, 3, 5, 4
    net = AgentQNetwork(hidden_size=h, num_actions=a)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(keys[0], (t, b, d))
    resets = jax.random.uniform(keys[1], (t, b)) < 0.3
    hidden0 = jax.random.normal(keys[2], (b, h))
    params = net.init(keys[3], hidden0, obs, resets)
    # Non-zero biases, so that a bias in the wrong gate would show.
    params = jax.tree.map(lambda x: x + 0.1 * jnp.cos(jnp.arange(x.size).reshape(x.shape)),
                          params)

    def reference(p, hidden):
        p = p["params"]
        k_in, b_in = p["gru_input"]["kernel"], p["gru_input"]["bias"]
        k_h = p["gru_hidden_kernel"]
        cols = {g: slice(i * h, (i + 1) * h) for i, g in enumerate("rzn")}
        cell_params = {"params": {
            **{f"i{g}": {"kernel": k_in[:, c], "bias": b_in[c]} for g, c in cols.items()},
            "hr": {"kernel": k_h[:, cols["r"]]}, "hz": {"kernel": k_h[:, cols["z"]]},
            "hn": {"kernel": k_h[:, cols["n"]], "bias": p["gru_hidden_bias_n"]},
        }}
        cell = nn.GRUCell(features=h)

        def step(carry, inputs):
            x, reset = inputs
            carry = jnp.where(reset[:, None], 0.0, carry)
            x = nn.relu(x @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"])
            carry, out = cell.apply(cell_params, carry, x)
            return carry, out

        last, hs = jax.lax.scan(step, hidden, (obs, resets))
        return last, hs @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]

    ours_last, ours_q = net.apply(params, hidden0, obs, resets)
    ref_last, ref_q = reference(params, hidden0)
    np.testing.assert_allclose(ours_q, ref_q, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours_last, ref_last, rtol=1e-5, atol=1e-6)

    def objective(fn):
        return lambda p, hid: jnp.sum(jnp.sin(fn(p, hid)[1])) + jnp.sum(fn(p, hid)[0] ** 2)

    ours = jax.grad(objective(lambda p, hid: net.apply(p, hid, obs, resets)), (0, 1))(
        params, hidden0)
    ref = jax.grad(objective(reference), (0, 1))(params, hidden0)
    for got, want in zip(jax.tree.leaves(ours), jax.tree.leaves(ref)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    "name, hidden, backend, flags, expected",
    [
        ("auto", 256, "cpu", {"avx2", "avx512f", "avx512_bf16"}, "bfloat16"),
        ("auto", 128, "cpu", {"amx_bf16"}, "bfloat16"),
        ("auto", 64, "cpu", {"avx512_bf16", "amx_bf16"}, "float32"),  # too small to pay
        ("auto", 256, "cpu", {"avx2", "avx512f"}, "float32"),  # no native bfloat16
        ("auto", 256, "gpu", {"avx512_bf16"}, "float32"),
        ("float32", 256, "cpu", {"avx512_bf16"}, "float32"),  # explicit choices stay
        ("bfloat16", 32, "cpu", set(), "bfloat16"),
    ],
)
def test_auto_matmul_dtype_picks_bfloat16_only_where_it_pays(name, hidden, backend, flags,
                                                               expected):
    from smax_runtime.precision import resolve_matmul_dtype

    assert resolve_matmul_dtype(name, hidden, backend=backend, flags=flags) == expected
