"""Session-wide tiny configurations: JAX compilation dominates small tests, so every compiled
function is built once per session and shared."""

from __future__ import annotations

# No persistent compilation cache: jaxlib 0.10.2 crashed (a segmentation fault in
# compilation_cache.put_executable_and_time) while writing a seed trainer's executable late
# in a full run of the suite, which passed when that test ran alone. Compiling afresh is
# slower but cannot crash that way.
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


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The run directory of one complete, uninterrupted `run_pretraining(tiny_config())`."""
    from qmix_rl.pretrain import run_pretraining

    out = tmp_path_factory.mktemp("tiny_run")
    run_pretraining(tiny_config(), out)
    return out


class _GridOf:
    """The fields of a QDax repertoire that `save_repertoire` reads."""

    def __init__(self, genotypes, fitnesses, descriptors, centroids):
        self.genotypes, self.fitnesses = genotypes, fitnesses
        self.descriptors, self.centroids = descriptors, centroids


# cell -> (how the elite is made, stored fitness): the bundled policy, a perturbed copy
# of it and an untrained team.
SYNTHETIC_ELITES = {32: ("builtin", 2.6), 5: ("perturbed", 2.2), 77: ("random", 1.0)}


@pytest.fixture(scope="session")
def builtin_run(tmp_path_factory):
    """A run directory holding a repertoire at the bundled policy's network size, so that
    re-evaluation, rendering and tags see a team that really wins."""
    import numpy as np

    from qd_core.grid import grid_centroids
    from qd_core.repertoire import REPERTOIRE_FILE, save_repertoire
    from qmix_rl.checkpoint import load_policy_checkpoint

    ck = load_policy_checkpoint("builtin:2s3z")
    nets = TeamNetworks(ck.spec, ck.network)
    made = {
        "builtin": ck.params,
        "perturbed": jax.tree.map(
            lambda x: x + 0.005 * np.random.default_rng(0).standard_normal(x.shape).astype(x.dtype),
            ck.params),
        "random": nets.init(jax.random.PRNGKey(3)),
    }
    cells = 100
    genotypes = jax.tree.map(lambda x: np.zeros((cells, *x.shape), np.float32), ck.params)
    fitness = np.full(cells, -np.inf, np.float32)
    centroids = np.asarray(grid_centroids(), np.float32)
    descriptors = np.zeros((cells, 2), np.float32)
    for cell, (kind, fit) in SYNTHETIC_ELITES.items():
        for stored, leaf in zip(jax.tree.leaves(genotypes), jax.tree.leaves(made[kind])):
            stored[cell] = np.asarray(leaf)
        fitness[cell], descriptors[cell] = fit, centroids[cell]
    out = tmp_path_factory.mktemp("builtin_run")
    save_repertoire(out / REPERTOIRE_FILE, _GridOf(genotypes, fitness, descriptors, centroids),
                    ck.spec, ck.network, {"synthetic": True})
    return out
