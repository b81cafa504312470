import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qmix_rl.env import SCENARIOS, TeamEnv, UnknownScenarioError, check_scenario


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(UnknownScenarioError) as info:
        check_scenario("2s4z")
    message = str(info.value)
    assert "2s4z" in message
    for name in SCENARIOS:
        assert name in message


def test_team_obs_pads_and_appends_agent_id(team_env):
    obs, world, avail, _ = team_env.reset(jax.random.PRNGKey(0))
    spec = team_env.spec
    assert obs.shape == (spec.num_agents, spec.obs_size)
    np.testing.assert_array_equal(obs[:, -spec.num_agents:], np.eye(spec.num_agents))
    assert world.shape == (spec.state_size,)
    assert avail.dtype == jnp.bool_ and avail.shape == (spec.num_agents, spec.num_actions)


def test_other_scenario_has_its_own_sizes():
    spec = TeamEnv("3s_vs_5z").spec
    assert spec.num_agents == 3 and spec.num_enemies == 5
    assert spec.obs_size == TeamEnv("3s_vs_5z").raw_obs_size + 3
