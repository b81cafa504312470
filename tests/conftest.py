"""Session-wide tiny configurations: JAX compilation dominates small tests, so every compiled
function is built once per session and shared.

A program is shared only if it is the same program: a fixture that calls a jitted function
directly, with inputs laid out otherwise than the product lays them out (`to_mesh`) or
outside the product's ahead-of-time compiles (`compile_updates`, `compile_chunks`), lowers
to another program, and the persistent cache compiles it again (25-45 s for a chunk of
MAP-Elites iterations). Fixtures therefore make their states with the product's paths."""

from __future__ import annotations

import atexit
import gc
import os
import shutil
import tempfile

# Runs, resumes and CLI subprocesses each build their own closures, which JAX would compile
# afresh although the programs are the same. A persistent compilation cache, fresh for each
# session and inherited by subprocesses, compiles each program once (it halves the pretraining
# tests' time). pytest-xdist's workers inherit it from the process that starts them, which
# imports this file first, so a program one worker compiled is read by the other; that
# process removes it at the end. Set before jax is imported, which reads these at import.
_JAX_CACHE = os.environ.get("QD_TESTS_JAX_CACHE")
if _JAX_CACHE is None:
    _JAX_CACHE = tempfile.mkdtemp(prefix="qd-tests-jax-cache-")
    os.environ["QD_TESTS_JAX_CACHE"] = _JAX_CACHE
    atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
# Most of the suite's time is XLA compiling tiny programs that then run for seconds; LLVM's
# optimisation level 1 instead of XLA's default 2 takes less of it. Level 0 took a third off
# the whole suite but changes floating-point results (the renderer's replay then differs from
# the rollout by one ulp), so the tests would no longer check the code users run; level 1
# leaves them exact, and gives the same bits as XLA's defaults (bench/compile_flags.py).
# Subprocesses inherit it; the product compiles at the default level.
os.environ["XLA_FLAGS"] = " ".join(
    [f for f in os.environ.get("XLA_FLAGS", "").split() if "backend_optimization_level" not in f]
    + ["--xla_backend_optimization_level=1"])

import jax  # noqa: E402
import pytest  # noqa: E402

from qmix_rl.config import NetworkConfig, PretrainConfig  # noqa: E402
from smax_runtime.env import TeamEnv  # noqa: E402
from qmix_rl.networks import TeamNetworks  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module. Each XLA:CPU executable holds
    memory mappings of its own, and jit keeps the executables of every function still alive;
    a whole run of the suite kept tens of thousands of mappings and reached the kernel's
    per-process limit (vm.max_map_count, 65,530 by default), at which point XLA crashed
    (segmentation fault, or abort) inside its next compilation. Session fixtures that are
    used again compile again, once per module (from the persistent cache)."""
    yield
    jax.clear_caches()
    gc.collect()
    _check_memory_mappings()


def _memory_mappings() -> tuple[int, int]:
    """This process's memory mappings and the kernel's limit on them (Linux; else 0, 0)."""
    try:
        with open("/proc/self/maps") as maps:
            count = sum(1 for _ in maps)
        with open("/proc/sys/vm/max_map_count") as limit:
            return count, int(limit.read())
    except OSError:
        return 0, 0


def _check_memory_mappings() -> None:
    """Fail the module that leaves the process with more than half the kernel's mappings: the
    suite once crashed inside XLA's compile when compiled programs accumulated to the limit,
    in whichever test came next, far from the cause."""
    count, limit = _memory_mappings()
    if limit and count > limit // 2:
        pytest.fail(f"{count:,} memory mappings after this module's compiled programs were "
                    f"freed, over half of vm.max_map_count ({limit:,}): something keeps "
                    f"compiled programs alive across modules", pytrace=False)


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
def tiny_trained():
    """A TrainState after a few updates, with a filled replay buffer. Made by the programs
    `run_pretraining(tiny_config())` compiles, laid out as it lays out its inputs: the same
    programs, so the persistent cache compiles them once for both."""
    from qmix_rl.pretrain import pretraining_programs
    from qmix_rl.train import compile_updates
    from smax_runtime.devices import to_mesh

    _, trainer = pretraining_programs(tiny_config())
    key = jax.random.PRNGKey(0)
    run_updates = compile_updates(trainer, jax.eval_shape(trainer.init, key))
    ts, _ = run_updates(trainer.init(to_mesh(key, trainer.mesh)), 4)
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
