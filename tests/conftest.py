"""Session-wide tiny configurations: JAX compilation dominates small tests, so every compiled
function is built once per session and shared."""

from __future__ import annotations

import jax
import pytest

from qmix_rl.config import NetworkConfig, PretrainConfig
from qmix_rl.env import TeamEnv
from qmix_rl.networks import TeamNetworks
from qmix_rl.train import make_pretrainer

TINY_NET = NetworkConfig(hidden_size=32, mixer_embed_dim=8, mixer_hypernet_hidden=16)


def tiny_config(**overrides) -> PretrainConfig:
    base = dict(
        scenario="2s3z", total_steps=8 * 32 * 6, num_envs=8, rollout_steps=32, buffer_size=64,
        batch_size=8, gradient_steps=2, learning_rate=1e-3, learning_starts=0, test_every=0.5,
        test_envs=16, network=TINY_NET,
    )
    base.update(overrides)
    return PretrainConfig(**base)


@pytest.fixture(scope="session")
def team_env() -> TeamEnv:
    return TeamEnv("2s3z")


@pytest.fixture(scope="session")
def tiny_nets(team_env) -> TeamNetworks:
    return TeamNetworks(team_env.spec, TINY_NET)


@pytest.fixture(scope="session")
def tiny_pretrainer(team_env, tiny_nets):
    return make_pretrainer(tiny_config(), team_env, tiny_nets)


@pytest.fixture(scope="session")
def tiny_trained(tiny_pretrainer):
    """A TrainState after a few updates, with a filled replay buffer."""
    ts = tiny_pretrainer.init(jax.random.PRNGKey(0))
    ts, _ = tiny_pretrainer.run_updates(ts, 4)
    return ts
