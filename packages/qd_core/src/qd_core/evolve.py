"""MAP-Elites over QMIX teams on QDax: the config, the scoring function, and the compiled
pieces of the loop (initial repertoire, chunks of iterations).

`run.py` drives these pieces and writes the run directory; this module holds no I/O.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from functools import lru_cache, partial
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from qdax.core.map_elites import MAPElites
from qdax.utils.metrics import default_qd_metrics

from qd_core.emitters import EmitterConfig, episodes_to_segments, make_emitter
from qd_core.grid import GRID_SHAPE, grid_centroids
from qd_core.scoring import score_team
from qmix_rl.config import NetworkConfig, QmixLossConfig, check_matmul_dtype
from qmix_rl.env import TeamEnv
from qmix_rl.memory import release_free_memory
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.precision import resolve_matmul_dtype
from qmix_rl.rollout import Record, greedy_rollout

QD_OFFSET = 1.0  # QD score = sum over filled cells of (fitness + 1), SPEC "QD part"
METRIC_NAMES = ("coverage", "max_fitness", "qd_score")


@dataclass(frozen=True)
class EvolveConfig:
    """One MAP-Elites run; defaults are the thesis' headline configuration."""

    scenario: str = "2s3z"
    total_steps: int = 100_000_000  # env steps = iterations x batch x num_envs x max_steps
    num_envs: int = 16  # scoring envs per offspring, one episode each
    random_init: int = 5  # random genotypes in the initial population (besides seeds)
    seed: int = 0
    checkpoint_every: int = 100  # iterations between saves of the full run state
    chunk_iterations: int = 10  # iterations per compiled call (progress granularity)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    emitter: EmitterConfig = field(default_factory=EmitterConfig)
    loss: QmixLossConfig = field(default_factory=QmixLossConfig)

    def env_steps_per_iteration(self, max_steps: int) -> int:
        # SPEC counts every scoring env as a full episode of max_steps steps.
        return self.emitter.batch_size * self.num_envs * max_steps

    def total_iterations(self, max_steps: int) -> int:
        return self.total_steps // self.env_steps_per_iteration(max_steps)

    def validate(self, max_steps: int = 100) -> None:
        """Raise ValueError naming the bad setting and what would be valid."""
        from qmix_rl.env import check_scenario

        check_scenario(self.scenario)
        e = self.emitter
        for name, value in (("num_envs", self.num_envs), ("checkpoint_every", self.checkpoint_every),
                            ("chunk_iterations", self.chunk_iterations),
                            ("batch_size", e.batch_size), ("gradient_steps", e.gradient_steps),
                            ("minibatch_episodes", e.minibatch_episodes),
                            ("buffer_episodes", e.buffer_episodes)):
            if value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value}")
        if e.pg_offspring < 0 or e.ga_offspring < 0:
            raise ValueError(
                f"offspring counts cannot be negative (pg {e.pg_offspring}, ga {e.ga_offspring})"
            )
        if self.random_init < 0:
            raise ValueError(f"random_init cannot be negative, got {self.random_init}")
        if not 0 < e.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {e.tau}")
        check_matmul_dtype(e.train_matmul_dtype)
        if not all(0 < s < 1 for s in e.pack_shares):
            raise ValueError(f"pack_shares must lie in (0, 1), got {list(e.pack_shares)}")
        if e.learning_rate <= 0 or e.iso_sigma < 0 or e.line_sigma < 0:
            raise ValueError("learning_rate must be positive and the GA sigmas non-negative")
        if e.pg_offspring and e.buffer_episodes < e.minibatch_episodes:
            raise ValueError(
                f"buffer_episodes ({e.buffer_episodes}) must hold at least one minibatch "
                f"({e.minibatch_episodes} episodes)"
            )
        per_iteration = self.env_steps_per_iteration(max_steps)
        if self.total_steps < per_iteration:
            raise ValueError(
                f"total_steps ({self.total_steps:,}) is less than one iteration "
                f"(batch {e.batch_size} x {self.num_envs} envs x {max_steps} steps = "
                f"{per_iteration:,})"
            )
        self.network.validate()

    def resolved(self) -> "EvolveConfig":
        """This config with "auto" settings replaced by what they mean on the machine running it."""
        dtype = resolve_matmul_dtype(self.emitter.train_matmul_dtype, self.network.hidden_size)
        return replace(self, emitter=replace(self.emitter, train_matmul_dtype=dtype))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EvolveConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown evolve settings: {sorted(unknown)}")
        for name, kind in (("network", NetworkConfig), ("emitter", EmitterConfig),
                           ("loss", QmixLossConfig)):
            if name in d:
                d[name] = kind(**d[name])
        return cls(**d)


class Evolution(NamedTuple):
    team_env: TeamEnv
    nets: TeamNetworks
    # (population, key) -> (repertoire, emitter_state, metrics)
    init: Callable
    # (repertoire, emitter_state, key, n) -> (repertoire, emitter_state, key, metrics); n is
    # traced, so one compiled program serves every chunk length; metrics have
    # `chunk_iterations` entries of which the first n are filled. Donates its state.
    run_iterations: Callable
    # (genotypes, key) -> (fitness, descriptors, extra_scores)
    score: Callable


def stack_genotypes(genotypes: Sequence[TeamParams]) -> TeamParams:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *genotypes)


def make_evolution(cfg: EvolveConfig) -> Evolution:
    """The compiled pieces for `cfg`; configs that differ only in settings the compiled code
    does not see (length, seed, checkpointing) share them, so a process compiles once."""
    return _make_evolution(replace(cfg, total_steps=0, seed=0, checkpoint_every=1, random_init=0))


@lru_cache(maxsize=4)
def _make_evolution(cfg: EvolveConfig) -> Evolution:
    team_env = TeamEnv(cfg.scenario)
    nets = TeamNetworks(team_env.spec, cfg.network, cfg.emitter.train_matmul_dtype)

    def scoring_function(genotypes: TeamParams, key):
        n = jax.tree.leaves(genotypes)[0].shape[0]
        keys = jax.random.split(key, n)
        scores, episodes = jax.vmap(
            lambda p, k: score_team(team_env, nets, p, k, cfg.num_envs)
        )(genotypes, keys)
        return scores.fitness, scores.descriptors, {"episodes": episodes}

    # One scored episode in the buffer's layout sizes the replay buffer.
    probe = jax.eval_shape(
        lambda k: greedy_rollout(team_env, nets, nets.init(k), k, 1, Record(transitions=True)),
        jax.random.PRNGKey(0),
    ).transitions
    example = jax.eval_shape(
        lambda t: jax.tree.map(lambda x: x[0], episodes_to_segments(
            jax.tree.map(lambda x: x[None], t), cfg.network.hidden_size)),
        probe,
    )
    example = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), example)
    map_elites = MAPElites(
        scoring_function=scoring_function,
        emitter=make_emitter(cfg.emitter, nets, cfg.loss, example),
        metrics_function=partial(default_qd_metrics, qd_offset=QD_OFFSET),
    )
    centroids = grid_centroids(GRID_SHAPE)

    @jax.jit
    def init(population: TeamParams, key):
        return map_elites.init(population, centroids, key)

    @partial(jax.jit, donate_argnums=(0, 1))
    def run_iterations(repertoire, emitter_state, key, n):
        metrics = {m: jnp.full((cfg.chunk_iterations,), jnp.nan) for m in METRIC_NAMES}

        def body(i, carry):
            repertoire, emitter_state, key, metrics = carry
            (repertoire, emitter_state, key), m = map_elites.scan_update(
                (repertoire, emitter_state, key), None
            )
            metrics = {k: v.at[i].set(m[k]) for k, v in metrics.items()}
            return repertoire, emitter_state, key, metrics

        return jax.lax.fori_loop(0, n, body, (repertoire, emitter_state, key, metrics))

    return Evolution(team_env, nets, init, run_iterations, jax.jit(scoring_function))


_COMPILED_CHUNKS: dict = {}


def compile_chunks(ev: Evolution, repertoire, emitter_state, key) -> Callable:
    """`ev.run_iterations` compiled for states shaped like the arguments (arrays or
    ShapeDtypeStructs). Compile it before the run state exists: the compiler's transient
    gigabyte is then freed before the replay buffer is allocated, instead of adding to it.
    Kept per Evolution and shapes, like jit's own cache, so a process compiles once."""
    leaves, treedef = jax.tree.flatten((repertoire, emitter_state, key))
    signature = (ev, treedef, tuple((x.shape, jnp.dtype(x.dtype), getattr(x, "weak_type", False))
                                    for x in leaves))
    if signature not in _COMPILED_CHUNKS:
        if len(_COMPILED_CHUNKS) >= 4:
            _COMPILED_CHUNKS.pop(next(iter(_COMPILED_CHUNKS)))
        _COMPILED_CHUNKS[signature] = ev.run_iterations.lower(
            repertoire, emitter_state, key, 1).compile()
        release_free_memory()
    return _COMPILED_CHUNKS[signature]


def initial_population(nets: TeamNetworks, random_init: int, seeds: Sequence[TeamParams],
                       key) -> TeamParams:
    """`random_init` fresh genotypes followed by the seed policies, stacked."""
    parts = []
    if random_init:
        # lax.map, not vmap: jaxlib 0.10's batched QR (the orthogonal initialiser under vmap)
        # splits its batch over XLA's intra-op pool from inside that pool and deadlocks
        # about every other run on a 2-core CPU. One QR at a time never does.
        parts.append(jax.jit(lambda ks: jax.lax.map(nets.init, ks))(
            jax.random.split(key, random_init)))
    if seeds:
        parts.append(stack_genotypes(
            [jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), s) for s in seeds]))
    if not parts:
        raise ValueError("the initial population is empty: give random_init > 0 or a seed policy")
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
