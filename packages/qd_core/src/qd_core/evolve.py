"""MAP-Elites over QMIX teams on QDax: the scoring function and the compiled pieces of the
loop (initial repertoire, chunks of iterations); the config is `qd_core.config.EvolveConfig`.

The pieces run on a mesh of devices (smax_runtime.devices): each device scores and trains its
share of an iteration's offspring, and the repertoire and emitter state are replicated.
`run.py` drives these pieces and writes the run directory; this module holds no I/O.
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache, partial
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec
from qdax.core.containers.mapelites_repertoire import MapElitesRepertoire, get_cells_indices
from qdax.core.map_elites import MAPElites
from qdax.utils.metrics import default_qd_metrics

from qd_core.config import EvolveConfig
from qd_core.emitters import episode_segment_example, make_emitter
from qd_core.grid import grid_centroids, grid_shape
from qd_core.scoring import score_team, score_team_again, score_team_fitness
from smax_runtime.devices import AXIS, check_divides, make_mesh, replicated, replicated_shapes
from smax_runtime.env import TeamEnv
from smax_runtime.memory import CompiledPrograms
from qmix_rl.networks import TeamNetworks, TeamParams

QD_OFFSET = 1.0  # QD score = sum over filled cells of (fitness + 1), as the thesis defines it
# Per cell, the envs its elite's stored fitness was averaged over (kept when re-scoring).
SCORED_ENVS = "scored_envs"
METRIC_NAMES = ("coverage", "max_fitness", "qd_score")


class Evolution(NamedTuple):
    team_env: TeamEnv
    nets: TeamNetworks
    mesh: Mesh  # offspring and their scoring are split over it; the state is replicated
    # (population, key) -> (repertoire, emitter_state, metrics)
    init: Callable
    # (repertoire, emitter_state, key, n, iteration) -> (repertoire, emitter_state, key,
    # metrics): iterations iteration+1 .. iteration+n. n and iteration are traced, so one
    # compiled program serves every chunk; metrics have `chunk_iterations` entries of which
    # the first n are filled. Donates its state.
    run_iterations: Callable
    # (genotypes, key) -> (fitness, descriptors, extra_scores)
    score: Callable
    # (repertoire, key) -> (repertoire, key): every elite scored again on cfg.rescore_envs
    # fresh envs, its fitness the env-weighted mean of its scores; what run_iterations does
    # every cfg.rescore_every iterations (needs a repertoire made with rescore_every > 0).
    rescore: Callable
    # (repertoire, fitnesses, descriptors, extra_scores, genotypes, key) -> (fitnesses,
    # descriptors, extra_scores): the offspring whose scores would take a cell scored again
    # on cfg.confirm_envs fresh envs, their fitness and descriptors the env-weighted means
    # of both scores; what each iteration does between scoring and adding when
    # cfg.confirm_envs > 0.
    confirm: Callable


class ConfirmingMAPElites(MAPElites):
    """QDax's MAP-Elites iteration (ask, score, tell) with one step between scoring and
    telling: `confirm` re-judges the offspring that would enter the repertoire."""

    def __init__(self, *, confirm: Callable, **kwargs):
        super().__init__(**kwargs)
        self._confirm = confirm

    def update(self, repertoire, emitter_state, key):
        key, k_ask = jax.random.split(key)
        genotypes, extra_info = self.ask(repertoire, emitter_state, k_ask)
        key, k_score = jax.random.split(key)
        fitnesses, descriptors, extra_scores = self._scoring_function(genotypes, k_score)
        # The key QDax's own update leaves unused: the plain search's keys stay as they are.
        fitnesses, descriptors, extra_scores = self._confirm(
            repertoire, fitnesses, descriptors, extra_scores, genotypes, key)
        return self.tell(genotypes=genotypes, fitnesses=fitnesses, descriptors=descriptors,
                         repertoire=repertoire, emitter_state=emitter_state,
                         extra_scores=extra_scores, extra_info=extra_info)


def pool_scores(fitness, envs, fresh, fresh_envs: int):
    """The env-weighted mean of a fitness averaged over `envs` envs and a fresh one over
    `fresh_envs`, and the envs it now stands for: how re-scoring and confirmation both fold
    a second score into the first."""
    weight = envs / (envs + fresh_envs)
    return weight * fitness + (1 - weight) * fresh, envs + fresh_envs


def stack_genotypes(genotypes: Sequence[TeamParams]) -> TeamParams:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *genotypes)


def make_evolution(cfg: EvolveConfig, mesh: Mesh | None = None) -> Evolution:
    """The compiled pieces for `cfg` on `mesh` (default: every local device, see
    smax_runtime.devices.make_mesh); configs that differ only in settings the compiled code does
    not see (length, seed, checkpointing) share them, so a process compiles once. Raises
    qmix_rl's DeviceError when the offspring do not split evenly over the mesh."""
    mesh = make_mesh() if mesh is None else mesh
    e = cfg.emitter
    check_divides(mesh, batch_size=e.batch_size, pg_offspring=e.pg_offspring)
    return _make_evolution(replace(cfg, total_steps=0, seed=0, checkpoint_every=1, random_init=0),
                           mesh)


def pad_to_multiple(tree, n: int, multiple: int):
    """Append copies of every leaf's first entry until its leading size `n` is a multiple of
    `multiple`."""
    pad = -n % multiple
    if not pad:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]), tree)


def _each_genotype(score_one: Callable, mesh: Mesh) -> Callable:
    """score_one(params, key) as (genotypes, key) -> its results stacked, one key of the
    split per genotype. Each device scores whole genotypes: a genotype's episodes,
    fitness and descriptors are computed as on one device, whatever the device count."""
    split = jax.shard_map(jax.vmap(score_one), mesh=mesh, in_specs=PartitionSpec(AXIS),
                          out_specs=PartitionSpec(AXIS), check_vma=False)

    def score_all(genotypes: TeamParams, key):
        n = jax.tree.leaves(genotypes)[0].shape[0]
        keys = jax.random.split(key, n)
        # An iteration's batch divides the device count (make_evolution checks); the
        # initial population and the grid need not, and are padded with copies whose
        # scores are dropped.
        padded = pad_to_multiple((genotypes, keys), n, mesh.size)
        return jax.tree.map(lambda x: x[:n], split(*padded))
    return score_all


def _make_rescore(cfg: EvolveConfig, score_elites_again: Callable) -> Callable:
    def rescore(repertoire: MapElitesRepertoire, key):
        """Score every elite again on fresh envs; its fitness becomes the env-weighted mean
        of all its scores. Cells, descriptors and genotypes stay. Empty cells are scored
        too (fixed shapes) and stay empty."""
        key, k_rescore = jax.random.split(key)
        fresh = score_elites_again(repertoire.genotypes, k_rescore).reshape(
            repertoire.fitnesses.shape)
        scored = repertoire.extra_scores[SCORED_ENVS].reshape(repertoire.fitnesses.shape)
        filled = jnp.isfinite(repertoire.fitnesses)
        pooled, pooled_envs = pool_scores(repertoire.fitnesses, scored, fresh, cfg.rescore_envs)
        fitnesses = jnp.where(filled, pooled, -jnp.inf)
        scored = jnp.where(filled, pooled_envs, scored)
        extra = {**repertoire.extra_scores,
                 SCORED_ENVS: scored.reshape(repertoire.extra_scores[SCORED_ENVS].shape)}
        return repertoire.replace(fitnesses=fitnesses, extra_scores=extra), key
    return rescore


def _make_confirm(cfg: EvolveConfig, score_entrants_again: Callable) -> Callable:
    def confirm(repertoire: MapElitesRepertoire, fitnesses, descriptors, extra_scores,
                genotypes: TeamParams, key):
        """Score again the offspring whose first score beats their cell's stored fitness
        (an empty cell's is -inf) and give them the env-weighted means of both scores, for
        the fitness and for the descriptors: the cell an entrant is added to is decided on
        all of its battles, so that the few of its first score do not place it by luck (it
        then competes with that cell's elite, as QDax adds it). The batch is scored only if
        one of it would enter (fixed shapes: then all of it), and the others keep their
        first score."""
        first, scored = fitnesses.reshape(-1), extra_scores[SCORED_ENVS]
        cells = get_cells_indices(descriptors, repertoire.centroids)
        entering = first > repertoire.fitnesses.reshape(-1)[cells]

        def judge_again(_):
            again = score_entrants_again(genotypes, key)
            pooled, pooled_envs = pool_scores(first, scored, again.fitness, cfg.confirm_envs)
            placed, _ = pool_scores(descriptors, scored[:, None], again.descriptors,
                                    cfg.confirm_envs)
            return (jnp.where(entering, pooled, first), jnp.where(entering, pooled_envs, scored),
                    jnp.where(entering[:, None], placed, descriptors))

        judged, scored, placed = jax.lax.cond(jnp.any(entering), judge_again,
                                              lambda _: (first, scored, descriptors), None)
        return (judged.reshape(fitnesses.shape), placed.astype(descriptors.dtype),
                {**extra_scores, SCORED_ENVS: scored})
    return confirm


def _make_run_iterations(cfg: EvolveConfig, map_elites, rescore: Callable,
                         everywhere) -> Callable:
    """Up to `cfg.chunk_iterations` MAP-Elites iterations (`n` of them) in one program."""

    @partial(jax.jit, donate_argnums=(0, 1), out_shardings=everywhere)
    def run_iterations(repertoire, emitter_state, key, n, iteration):
        metrics = {m: jnp.full((cfg.chunk_iterations,), jnp.nan) for m in METRIC_NAMES}

        def body(i, carry):
            repertoire, emitter_state, key, metrics = carry
            (repertoire, emitter_state, key), m = map_elites.scan_update(
                (repertoire, emitter_state, key), None
            )
            if cfg.rescore_every:
                # By the run's own iteration count, so that chunking and resuming do not
                # move the re-scorings.
                due = (iteration + i + 1) % cfg.rescore_every == 0
                repertoire, key = jax.lax.cond(due, rescore, lambda r, k: (r, k),
                                               repertoire, key)
                m = default_qd_metrics(repertoire, QD_OFFSET)
            metrics = {k: v.at[i].set(m[k]) for k, v in metrics.items()}
            return repertoire, emitter_state, key, metrics

        return jax.lax.fori_loop(0, n, body, (repertoire, emitter_state, key, metrics))
    return run_iterations


@lru_cache(maxsize=4)
def _make_evolution(cfg: EvolveConfig, mesh: Mesh) -> Evolution:
    team_env = TeamEnv(cfg.scenario)
    nets = TeamNetworks(team_env.spec, cfg.network, cfg.emitter.train_matmul_dtype)

    score_offspring = _each_genotype(
        lambda p, k: score_team(team_env, nets, p, k, cfg.num_envs, cfg.descriptors), mesh)
    score_elites_again = _each_genotype(
        lambda p, k: score_team_fitness(team_env, nets, p, k, cfg.rescore_envs), mesh)
    score_entrants_again = _each_genotype(
        lambda p, k: score_team_again(team_env, nets, p, k, cfg.confirm_envs, cfg.descriptors),
        mesh)

    def scoring_function(genotypes: TeamParams, key):
        n = jax.tree.leaves(genotypes)[0].shape[0]
        scores, episodes = score_offspring(genotypes, key)
        return scores.fitness, scores.descriptors, {
            "episodes": episodes, SCORED_ENVS: jnp.full((n,), cfg.num_envs, jnp.int32)}

    rescore = _make_rescore(cfg, score_elites_again)
    confirm = _make_confirm(cfg, score_entrants_again)

    def init_repertoire(genotypes, fitnesses, descriptors, centroids, extra_scores):
        # QDax's MAPElites passes extra_scores positionally, where MapElitesRepertoire.init
        # takes it by keyword only.
        return MapElitesRepertoire.init(
            genotypes, fitnesses, descriptors, centroids, extra_scores=extra_scores,
            keys_extra_scores=(SCORED_ENVS,) if cfg.rescore_every else ())

    example = episode_segment_example(team_env, nets, cfg.network.hidden_size)
    parts = dict(
        scoring_function=scoring_function,
        emitter=make_emitter(cfg.emitter, nets, cfg.loss, example, mesh,
                             grid_shape(cfg.descriptors)),
        metrics_function=partial(default_qd_metrics, qd_offset=QD_OFFSET),
        repertoire_init=init_repertoire,
    )
    map_elites = (ConfirmingMAPElites(confirm=confirm, **parts) if cfg.confirm_envs
                  else MAPElites(**parts))
    centroids = grid_centroids(grid_shape(cfg.descriptors))
    # Everything a program returns is replicated: every process holds the whole state, so
    # any of them can write it, and the next chunk takes it as it comes.
    everywhere = replicated(mesh)

    @partial(jax.jit, out_shardings=everywhere)
    def init(population: TeamParams, key):
        return map_elites.init(population, centroids, key)

    run_iterations = _make_run_iterations(cfg, map_elites, rescore, everywhere)

    return Evolution(team_env, nets, mesh, init, run_iterations,
                     jax.jit(scoring_function, out_shardings=everywhere),
                     jax.jit(rescore, out_shardings=everywhere),
                     jax.jit(confirm, out_shardings=everywhere))


_COMPILED_CHUNKS = CompiledPrograms()


def compile_chunks(ev: Evolution, repertoire, emitter_state, key) -> Callable:
    """`ev.run_iterations` compiled for states shaped like the arguments (arrays or
    ShapeDtypeStructs). Compile it before the run state exists: the compiler's transient
    gigabyte is then freed before the replay buffer is allocated, instead of adding to it.
    Kept per Evolution and shapes (smax_runtime.memory.CompiledPrograms)."""
    state = (repertoire, emitter_state, key)
    # Laid out as run_iterations returns them (replicated), so that chunk after chunk
    # takes its own outputs without a copy.
    return _COMPILED_CHUNKS.get(ev, state, lambda: ev.run_iterations.lower(
        *replicated_shapes(state, ev.mesh), 1, 0).compile())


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
