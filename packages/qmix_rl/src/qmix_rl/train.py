"""Pretraining a QMIX team against the heuristic enemy, PureJaxRL style.

`make_pretrainer` returns pure functions; `run_updates` advances training by a traced number
of updates, so it compiles once and the caller can show progress and test between chunks.
One update = one epsilon-greedy rollout of `rollout_steps` in every env (auto-resetting, the
envs carry on across updates), its segments into the replay buffer, then `gradient_steps`
gradient steps on uniform minibatches, then the target network update.

On a mesh of several devices (smax_runtime.devices) the envs and each minibatch are split over
the devices, data-parallel: XLA sums the loss, and so the gradients, across them. The replay
buffer and the parameters are replicated, so every device samples the same minibatches it
would alone and the result is the one-device result up to the order of float additions.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from qmix_rl.config import PretrainConfig
from smax_runtime.devices import check_divides, make_mesh, replicated, replicated_shapes, split_along
from smax_runtime.env import TeamEnv
from qmix_rl.loss import agent_q_values, qmix_loss
from smax_runtime.memory import CompiledPrograms
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.packing import PackLevel, fits, pack_episodes
from qmix_rl.replay import ReplayBuffer, Segment, add, init_buffer, sample
from qmix_rl.rollout import RolloutResult, greedy_rollout


# Above this size of GRU gate activations, gradient_updates runs the target pass per step.
BATCHED_TARGET_MAX_BYTES = 256 * 2**20


class EnvCarry(NamedTuple):
    """The training envs between rollouts, batched over envs."""

    obs: jax.Array
    world: jax.Array
    avail: jax.Array
    env_state: object
    hidden: jax.Array
    first: jax.Array  # the next step starts a new episode


class TrainState(NamedTuple):
    params: TeamParams
    target_params: TeamParams
    opt_state: optax.OptState
    buffer: ReplayBuffer
    envs: EnvCarry
    key: jax.Array
    update: jax.Array  # updates done
    env_steps: jax.Array


class ChunkMetrics(NamedTuple):
    loss_sum: jax.Array
    trained_updates: jax.Array  # updates that took gradient steps (after learning_starts)


class Pretrainer(NamedTuple):
    init: Callable[[jax.Array], TrainState]
    # (params, EnvCarry, key, epsilon) -> (EnvCarry, Segment batch); exposed for benchmarks
    collect: Callable
    run_updates: Callable[[TrainState, jax.Array], tuple[TrainState, ChunkMetrics]]
    test: Callable[[TeamParams, jax.Array], RolloutResult]
    mesh: Mesh


def make_optimizer(cfg: PretrainConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.radam(cfg.learning_rate))


def epsilon(cfg: PretrainConfig, update: jax.Array) -> jax.Array:
    decay_updates = jnp.maximum(cfg.eps_decay * cfg.num_updates, 1.0)
    frac = jnp.clip(update / decay_updates, 0.0, 1.0)
    return cfg.eps_start + frac * (cfg.eps_finish - cfg.eps_start)


def explore_actions(key, q, avail, eps):
    """Epsilon-greedy over available actions, one draw per agent."""
    k_coin, k_rand = jax.random.split(key)
    greedy = jnp.argmax(q, axis=-1)
    random = jax.random.categorical(k_rand, jnp.where(avail, 0.0, -1e10), axis=-1)
    return jnp.where(jax.random.uniform(k_coin, greedy.shape) < eps, random, greedy)


def gradient_step(params: TeamParams, target_params: TeamParams, opt_state, batch: Segment,
                  target_q: jax.Array, nets: TeamNetworks, cfg_loss, tx):
    """One optimiser step on the QMIX loss of `batch`; returns (params, opt_state, loss)."""
    loss, grads = jax.value_and_grad(qmix_loss)(
        params, target_params.mixer, target_q, batch, nets, cfg_loss)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def gradient_updates(
    params: TeamParams,
    target_params: TeamParams,
    opt_state,
    minibatches: Segment,
    nets: TeamNetworks,
    cfg_loss,
    tx: optax.GradientTransformation,
):
    """Gradient steps on G minibatches (G, B, ...) against one fixed target network.
    Returns (params, opt_state, losses (G,))."""
    g, b, t = minibatches.reward.shape[:3]
    n = minibatches.obs.shape[3]
    # The target network is fixed across the G steps, so its passes can run as one batch of
    # G*B segments, or one per step. Batched is 7 % faster at hidden 64 with 2 steps; at
    # the thesis size (hidden 256, 8 steps) its 1.1 GB of activations make it 4 % slower
    # than per step. Either way the results are bit-identical; choose by the size of the
    # batched pass's GRU gate activations.
    gate_bytes = g * b * t * n * 4 * nets.net.hidden_size * 4
    if gate_bytes <= BATCHED_TARGET_MAX_BYTES:
        flat = jax.tree.map(lambda x: x.reshape(g * b, *x.shape[2:]), minibatches)
        q = agent_q_values(nets, target_params.agent, flat)  # (T, G*B, N, A)
        target_q = jnp.moveaxis(q.reshape(t, g, b, *q.shape[2:]), 1, 0)
    else:
        target_q = None

    def step(carry, inputs):
        (params, opt_state), (batch, tq) = carry, inputs
        if tq is None:
            tq = agent_q_values(nets, target_params.agent, batch)
        params, opt_state, loss = gradient_step(params, target_params, opt_state, batch, tq,
                                                nets, cfg_loss, tx)
        return (params, opt_state), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state),
                                               (minibatches, target_q))
    return params, opt_state, losses


def episode_gradient_updates(
    params: TeamParams,
    target_params: TeamParams,
    opt_state,
    minibatches: Segment,
    nets: TeamNetworks,
    cfg_loss,
    tx: optax.GradientTransformation,
    levels: tuple[PackLevel, ...],
):
    """`gradient_updates` for minibatches of complete episodes (the QD emitter's): each step
    packs its minibatch into the smallest of `levels` it fits (see packing.py), the same
    TD terms on less GRU work. Returns (params, opt_state, losses (G,), level index (G,)),
    index len(levels) meaning unpacked."""
    if not levels:
        params, opt_state, losses = gradient_updates(
            params, target_params, opt_state, minibatches, nets, cfg_loss, tx)
        return params, opt_state, losses, jnp.zeros_like(losses, jnp.int32)

    def on(level: PackLevel | None):
        def run(params, opt_state, batch):
            if level is not None:
                batch = pack_episodes(batch, level)
            # Per step rather than batched over G: the packing differs per minibatch.
            target_q = agent_q_values(nets, target_params.agent, batch)
            return gradient_step(params, target_params, opt_state, batch, target_q, nets,
                                 cfg_loss, tx)
        return run

    branches = [on(level) for level in levels] + [on(None)]

    def step(carry, batch):
        fit = jnp.stack([fits(batch, level) for level in levels] + [jnp.bool_(True)])
        index = jnp.argmax(fit)  # the first (smallest) that fits; unpacked always does
        params, opt_state, loss = jax.lax.switch(index, branches, *carry, batch)
        return (params, opt_state), (loss, index)

    (params, opt_state), (losses, index) = jax.lax.scan(step, (params, opt_state), minibatches)
    return params, opt_state, losses, index


def _make_collect(team_env: TeamEnv, nets: TeamNetworks, mesh: Mesh, n_envs: int,
                  n_steps: int) -> Callable:
    """collect(params, envs, key, eps): `n_steps` epsilon-greedy steps of every env, as a
    replay segment (batch-major), and the envs where they stopped."""
    step_envs = team_env.step_batch_auto_reset

    def collect(params: TeamParams, envs: EnvCarry, key, eps) -> tuple[EnvCarry, Segment]:
        start_hidden = jnp.where(envs.first[:, None, None], 0.0, envs.hidden)

        def step(envs: EnvCarry, key):
            k_act, k_env = jax.random.split(key)
            hidden = jnp.where(envs.first[:, None, None], 0.0, envs.hidden)
            hidden, q = nets.act_step(params.agent, hidden, envs.obs, envs.avail)
            actions = explore_actions(k_act, q, envs.avail, eps)
            obs, world, avail, env_state, reward, done = step_envs(
                jax.random.split(k_env, n_envs), envs.env_state, actions
            )
            fields = dict(
                obs=envs.obs, state=envs.world, avail=envs.avail, actions=actions,
                reward=reward, done=done, first=envs.first, valid=jnp.ones_like(done),
            )
            return EnvCarry(obs, world, avail, env_state, hidden, done), fields

        envs, fields = jax.lax.scan(step, split_along(envs, mesh), jax.random.split(key, n_steps))
        batch_major = {k: jnp.swapaxes(v, 0, 1) for k, v in fields.items()}
        return split_along(envs, mesh), Segment(**batch_major, hidden=start_hidden)
    return collect


def _make_one_update(cfg: PretrainConfig, nets: TeamNetworks, tx, mesh: Mesh,
                     collect: Callable) -> Callable:
    """one_update(ts, metrics): collect a segment, store it, and (once the buffer
    allows) the gradient steps and the target update."""
    n_envs, n_steps = cfg.num_envs, cfg.rollout_steps

    def one_update(ts: TrainState, metrics: ChunkMetrics):
        key, k_collect, k_sample = jax.random.split(ts.key, 3)
        envs, segments = collect(ts.params, ts.envs, k_collect, epsilon(cfg, ts.update))
        buffer = add(ts.buffer, segments)
        env_steps = ts.env_steps + n_envs * n_steps
        can_learn = (env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)

        # Sampled outside the cond: a buffer passed into a cond branch gets copied whole by
        # XLA on every update, which cost more than the gradient steps themselves.
        minibatches = sample(buffer, k_sample, (cfg.gradient_steps, cfg.batch_size))
        minibatches = split_along(minibatches, mesh, axis=1)  # (G, B, ...): B over devices

        def learn(minibatches):
            params, opt_state, losses = gradient_updates(
                ts.params, ts.target_params, ts.opt_state, minibatches, nets, cfg.loss, tx
            )
            return params, opt_state, jnp.mean(losses)

        def wait(minibatches):
            return ts.params, ts.opt_state, jnp.float32(0.0)

        params, opt_state, loss = jax.lax.cond(can_learn, learn, wait, minibatches)
        update = ts.update + 1
        due = (update % cfg.target_update_interval == 0) & can_learn
        rate = cfg.tau if cfg.target_update == "soft" else 1.0
        new_target = optax.incremental_update(params, ts.target_params, rate)
        target = jax.tree.map(lambda n, o: jnp.where(due, n, o), new_target, ts.target_params)
        ts = TrainState(params, target, opt_state, buffer, envs, key, update, env_steps)
        metrics = ChunkMetrics(
            loss_sum=metrics.loss_sum + jnp.where(can_learn, loss, 0.0),
            trained_updates=metrics.trained_updates + can_learn,
        )
        return ts, metrics
    return one_update


def make_pretrainer(cfg: PretrainConfig, team_env: TeamEnv, nets: TeamNetworks,
                    mesh: Mesh | None = None) -> Pretrainer:
    """The compiled pieces of a pretraining run on `mesh` (default: every local device).
    Raises qmix_rl's DeviceError when the envs or minibatches do not split over it."""
    cfg.validate()
    mesh = make_mesh() if mesh is None else mesh
    check_divides(mesh, num_envs=cfg.num_envs, batch_size=cfg.batch_size)
    # One device needs no placement: its programs stay the ones they were without a mesh.
    everywhere = replicated(mesh) if mesh.size > 1 else None
    tx = make_optimizer(cfg)
    n_envs, n_steps = cfg.num_envs, cfg.rollout_steps

    def reset_envs(key) -> EnvCarry:
        obs, world, avail, env_state = jax.vmap(team_env.reset)(jax.random.split(key, n_envs))
        # SMAX's reset yields some weakly typed leaves that a step makes strong; without
        # this the second chunk of training would recompile.
        env_state = jax.tree.map(lambda x: jnp.asarray(x, x.dtype), env_state)
        return split_along(EnvCarry(obs, world, avail, env_state, nets.initial_hidden((n_envs,)),
                                    jnp.ones((n_envs,), bool)), mesh)

    collect = _make_collect(team_env, nets, mesh, n_envs, n_steps)

    def init(key) -> TrainState:
        k_params, k_env, k_seg, key = jax.random.split(key, 4)
        params = nets.init(k_params)
        envs = reset_envs(k_env)
        _, example = collect(params, envs, k_seg, 1.0)
        buffer = init_buffer(jax.tree.map(lambda x: x[0], example), cfg.buffer_size)
        return TrainState(
            params=params, target_params=params, opt_state=tx.init(params), buffer=buffer,
            envs=envs, key=key, update=jnp.int32(0), env_steps=jnp.int32(0),
        )

    one_update = _make_one_update(cfg, nets, tx, mesh, collect)

    # The state is donated: the replay buffer (GBs at the thesis size) is updated in place
    # instead of copied on every call. Callers must use the returned state only.
    # Returned replicated, as every program here returns its state: any process can write it.
    @partial(jax.jit, donate_argnums=0, out_shardings=everywhere)
    def run_updates(ts: TrainState, num_updates) -> tuple[TrainState, ChunkMetrics]:
        metrics = ChunkMetrics(jnp.float32(0.0), jnp.int32(0))
        return jax.lax.fori_loop(
            0, num_updates, lambda _, c: one_update(*c), (ts, metrics)
        )

    @partial(jax.jit, out_shardings=everywhere)
    def test(params: TeamParams, key) -> RolloutResult:
        return greedy_rollout(team_env, nets, params, key, cfg.test_envs)

    return Pretrainer(
        init=jax.jit(init, out_shardings=everywhere), collect=jax.jit(collect),
        run_updates=run_updates, test=test, mesh=mesh,
    )


def compile_updates(trainer: Pretrainer, template: TrainState) -> Callable:
    """`trainer.run_updates` compiled ahead of time for states shaped like `template` (arrays
    or ShapeDtypeStructs, e.g. `jax.eval_shape(trainer.init, key)`). Call it before the state
    exists: the compiler's transient heap is then handed back to the OS before the replay
    buffer is allocated, instead of staying resident on top of it."""
    placed = template if trainer.mesh.size == 1 else replicated_shapes(template, trainer.mesh)
    return _COMPILED_UPDATES.get(trainer, template,
                                 lambda: trainer.run_updates.lower(placed, 1).compile())


_COMPILED_UPDATES = CompiledPrograms()


def compile_test(trainer: Pretrainer, params_template: TeamParams, key: jax.Array) -> Callable:
    """`trainer.test` compiled ahead of time for params shaped like `params_template`. On one
    device a state fresh from `init` carries the mesh in its arrays' types and one returned
    by `compile_updates`' program does not, so jit would compile the test once for each of
    them; this one program takes both."""
    template = (params_template, key)
    placed = template if trainer.mesh.size == 1 else replicated_shapes(template, trainer.mesh)
    return _COMPILED_TESTS.get(trainer, template, lambda: trainer.test.lower(*placed).compile())


_COMPILED_TESTS = CompiledPrograms()
