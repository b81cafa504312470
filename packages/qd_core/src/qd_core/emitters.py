"""Emitters on QDax's API: the QMIX policy-gradient emitter and the thesis' Iso+LineDD.

The PG emitter keeps the shared replay buffer of scored episodes in its state. For each
offspring it picks a parent from the repertoire (uniformly, or from the frontier of the strong
region: qd_core.selection), takes `gradient_steps` QMIX gradient steps
on fresh minibatches with the parent itself as the (fixed) target network, and returns
tau * trained + (1 - tau) * parent. With `pg_aim = "neighbours"` the replayed rewards also
carry a bonus for acting like a weaker neighbouring cell of the parent's (qd_core.aiming).
Its keys come from MAP-Elites' key of the iteration, so every iteration draws new
minibatches (the thesis' emitter reused one key forever). The offspring are split over the
devices of the mesh, each device with a copy of the buffer.
"""

from __future__ import annotations

from functools import partial
from typing import Optional

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, PartitionSpec
from qdax.core.emitters.emitter import Emitter, EmitterState
from qdax.core.emitters.multi_emitter import MultiEmitter
from qdax.core.emitters.mutation_operators import isoline_variation
from qdax.core.emitters.standard_emitters import MixingEmitter

from qd_core.aiming import aim_targets
from qd_core.config import EmitterConfig
from qd_core.selection import FrontierSelector
from qmix_rl.config import QmixLossConfig
from smax_runtime.devices import AXIS
from smax_runtime.env import TeamEnv
from qmix_rl.networks import Q_HEAD, TeamNetworks, TeamParams
from qmix_rl.packing import packed_levels
from qmix_rl.replay import ReplayBuffer, Segment, add, half_precision, init_buffer, sample
from qmix_rl.rollout import Record, Transitions, greedy_rollout
from qd_core.shaping import stored_behaviour_bonus
from qmix_rl.train import episode_gradient_updates


def episodes_to_segments(episodes: Transitions, hidden_size: int) -> Segment:
    """Scored episodes (P, T, E, ...) time-major per genotype -> segments (P*E, T, ...).
    Each starts an episode at t=0 with a zero GRU state."""

    def flat(x):
        x = jnp.swapaxes(x, 1, 2)  # (P, E, T, ...)
        return x.reshape(-1, *x.shape[2:])

    obs = flat(episodes.obs)
    n, t, agents = obs.shape[:3]
    first = jnp.zeros((n, t), bool).at[:, 0].set(True)
    return Segment(
        obs=obs, state=flat(episodes.state), avail=flat(episodes.avail),
        actions=flat(episodes.actions).astype(jnp.int32), reward=flat(episodes.reward),
        done=flat(episodes.done), first=first, valid=flat(episodes.valid),
        hidden=jnp.zeros((n, agents, hidden_size)),
    )


def episode_segment_example(team_env: TeamEnv, nets: TeamNetworks, hidden_size: int) -> Segment:
    """Zeros shaped as one scored episode in the replay buffer's layout (no leading axis): what
    sizes the PG emitter's buffer. Only shapes are traced, so nothing is rolled out."""

    def one_segment(key):
        episode = greedy_rollout(team_env, nets, nets.init(key), key, 1,
                                 Record(transitions=True)).transitions
        # episodes_to_segments takes a batch of genotypes: add that axis, take the one segment.
        segments = episodes_to_segments(jax.tree.map(lambda x: x[None], episode), hidden_size)
        return jax.tree.map(lambda x: x[0], segments)

    shapes = jax.eval_shape(one_segment, jax.random.PRNGKey(0))
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


class QmixEmitterState(EmitterState):
    buffer: ReplayBuffer


class QmixPGEmitter(Emitter):
    """QMIX policy-gradient offspring from repertoire parents (see module docstring)."""

    def __init__(self, cfg: EmitterConfig, nets: TeamNetworks, loss: QmixLossConfig,
                 example_segment: Segment, mesh: Mesh, grid_shape: tuple[int, int]):
        self._cfg = cfg
        # None: QDax's uniform selector, so the thesis' parents and keys stay as they were.
        self._selector = (FrontierSelector(grid_shape, cfg.frontier_fitness)
                          if cfg.pg_parents == "frontier" else None)
        self._grid_shape = tuple(grid_shape)
        self._mesh = mesh
        self._nets = nets
        self._loss = loss
        self._example = example_segment
        self._levels = packed_levels(cfg.minibatch_episodes, example_segment.valid.shape[0],
                                     cfg.pack_shares)
        self._tx = optax.chain(
            optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate)
        )

    @property
    def batch_size(self) -> int:
        return self._cfg.pg_offspring

    @property
    def use_all_data(self) -> bool:
        return True  # every scored episode enters the replay buffer

    def init(self, key, repertoire, genotypes, fitnesses, descriptors, extra_scores):
        buffer = init_buffer(half_precision(self._example), self._cfg.buffer_episodes)
        state = QmixEmitterState(buffer=buffer)
        return self.state_update(state, repertoire, genotypes, fitnesses, descriptors,
                                 extra_scores)

    def improve(self, parent: TeamParams, buffer: ReplayBuffer, key,
                aim: Optional[tuple] = None) -> TeamParams:
        """One PG offspring of `parent`; the parent is the fixed target network. `aim`:
        (target descriptors (2,), movement weight, spread weight) of the shaping bonus
        added to the replayed rewards, or None for return only."""
        cfg = self._cfg
        minibatches = sample(buffer, key, (cfg.gradient_steps, cfg.minibatch_episodes))
        if aim is not None:
            target, weight, spread_weight = aim
            spec = self._nets.spec
            bonus = stored_behaviour_bonus(
                minibatches.actions, minibatches.state, minibatches.valid, target[0], weight,
                target[1], spread_weight, spec.num_agents, spec.num_agents + spec.num_enemies)
            minibatches = minibatches._replace(reward=minibatches.reward + bonus)
        trained, _, _, _ = episode_gradient_updates(
            parent, parent, self._tx.init(parent), minibatches, self._nets, self._loss, self._tx,
            self._levels,
        )
        return optax.incremental_update(trained, parent, cfg.tau)

    def emit(self, repertoire, emitter_state: QmixEmitterState, key):
        cfg = self._cfg
        k_select, k_train = jax.random.split(key)
        selected = repertoire.select(k_select, cfg.pg_offspring, selector=self._selector)
        parents = selected.genotypes
        keys = jax.random.split(k_train, cfg.pg_offspring)
        if cfg.pg_aim == "neighbours":
            # Its own key, so that parents and minibatches are those of an unaimed run.
            targets, aimed = aim_targets(
                jax.random.fold_in(k_select, 1), selected.descriptors,
                selected.fitnesses.reshape(-1), repertoire.fitnesses.reshape(-1),
                self._grid_shape, cfg.frontier_fitness)
            aims = (targets, jnp.where(aimed, cfg.aim_weight, 0.0),
                    jnp.where(aimed, cfg.aim_spread_weight, 0.0))
        else:
            aims = None
        # One offspring after another (lax.map), not vmap. Under vmap the packing's
        # lax.switch becomes a select that runs every level's branch, and every matmul of
        # the GRU backward pass becomes a batched one, which XLA's CPU backend runs ~25 %
        # slower (measured before packing: 24.6 s vs 18.9 s for 3 offspring x 10 steps at
        # hidden 256).
        def train_local(parents, keys, aims, buffer):
            return jax.lax.map(lambda x: self.improve(x[0], buffer, x[1], x[2]),
                               (parents, keys, aims))

        # Each device trains its share of the offspring against its own copy of the buffer,
        # on the keys it would have had on one device: the same offspring on any mesh.
        offspring = jax.shard_map(
            train_local, mesh=self._mesh,
            in_specs=(PartitionSpec(AXIS), PartitionSpec(AXIS), PartitionSpec(AXIS),
                      PartitionSpec()),
            out_specs=PartitionSpec(AXIS), check_vma=False,
        )(parents, keys, aims, emitter_state.buffer)
        return offspring, {}

    def state_update(self, emitter_state, repertoire=None, genotypes=None, fitnesses=None,
                     descriptors=None, extra_scores: Optional[dict] = None):
        segments = episodes_to_segments(extra_scores["episodes"], self._nets.net.hidden_size)
        return emitter_state.replace(buffer=add(emitter_state.buffer, segments))


def ga_variation(cfg: EmitterConfig):
    """Iso+LineDD (eq 3.6): x1 + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (x2 - x1)."""
    return partial(isoline_variation, iso_sigma=cfg.iso_sigma, line_sigma=cfg.line_sigma)


def head_bias_mutation(sigma: float):
    """Offspring = parent with head_sigma * N(0, I) added to the agent network's Q-head
    biases (one per action) and nothing else: the action preferences move, the learnt
    features stay (EmitterConfig.head_offspring)."""

    def mutate(genotypes: TeamParams, key) -> TeamParams:
        params = genotypes.agent["params"]
        head = params[Q_HEAD]
        bias = head["bias"] + sigma * jax.random.normal(key, head["bias"].shape,
                                                        head["bias"].dtype)
        agent = {**genotypes.agent, "params": {**params, Q_HEAD: {**head, "bias": bias}}}
        return genotypes._replace(agent=agent)

    return mutate


def make_emitter(cfg: EmitterConfig, nets: TeamNetworks, loss: QmixLossConfig,
                 example_segment: Segment, mesh: Mesh,
                 grid_shape: tuple[int, int]) -> Emitter:
    """PG, Q-head-bias and Iso+LineDD offspring side by side through QDax's MultiEmitter
    (each kind only if it has offspring, so configs without head offspring run as before)."""
    ga = MixingEmitter(
        mutation_fn=lambda x, k: x,  # unused: every GA offspring is a variation (eq 3.6)
        variation_fn=ga_variation(cfg),
        variation_percentage=1.0,
        batch_size=cfg.ga_offspring,
    )
    emitters = ([QmixPGEmitter(cfg, nets, loss, example_segment, mesh, grid_shape)]
                if cfg.pg_offspring else [])
    if cfg.head_offspring:
        emitters.append(MixingEmitter(
            mutation_fn=head_bias_mutation(cfg.head_sigma),
            variation_fn=lambda x1, x2, k: x1,  # unused: variation_percentage 0
            variation_percentage=0.0,
            batch_size=cfg.head_offspring,
        ))
    if cfg.ga_offspring:
        emitters.append(ga)
    return MultiEmitter(tuple(emitters))
