"""Timing, and the pretraining loop's warm-up, shared by the bench scripts (imported as
`timing`: a script's own folder is on `sys.path` when it runs as `python bench/<script>.py`)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from qmix_rl.config import PretrainConfig
from smax_runtime.env import TeamEnv
from smax_runtime.memory import release_free_memory
from qmix_rl.networks import TeamNetworks
from qmix_rl.train import compile_updates, make_pretrainer


def timed_in_one_call(fn, args, key, repeat: int = 3) -> float:
    """Seconds per `fn(*args, key)`, run `repeat` times (keys folded from `key`) inside one
    compiled call.

    XLA allocates a call's temporary buffers afresh, and first touches of fresh pages are
    expensive on the 2-core machine (a few microseconds each): as calls of their own, the
    hundreds of MB of gradient-step activations would be charged to every call, which the
    training loops, with many steps per call, pay once. Every output leaf feeds the result,
    so that nothing the loops need is left out; the key varies, so nothing is hoisted."""
    def run(args, key):
        def body(i, acc):
            out = fn(*args, jax.random.fold_in(key, i))
            return acc + 1e-30 * sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(out))
        return jax.lax.fori_loop(0, repeat, body, jnp.float32(0.0))

    run = jax.jit(run)
    jax.block_until_ready(run(args, key))
    start = time.perf_counter()
    jax.block_until_ready(run(args, key))
    return (time.perf_counter() - start) / repeat


def warm_pretraining_loop(cfg: PretrainConfig, key: jax.Array):
    """The `qd pretrain` update loop for `cfg`, compiled and warmed up as `qd pretrain` sets it
    up (compiled before the replay buffer exists, the compiler's freed memory handed back), so
    the next call is a steady-state one. Returns (trainer, nets, run_updates, state)."""
    team_env = TeamEnv(cfg.scenario)
    nets = TeamNetworks(team_env.spec, cfg.network, cfg.train_matmul_dtype)
    trainer = make_pretrainer(cfg, team_env, nets)
    run_updates = compile_updates(trainer, jax.eval_shape(trainer.init, key))
    state = trainer.init(key)
    release_free_memory()
    for n in (2, 1):  # the second call runs on the state the first one donated back
        state, _ = run_updates(state, n)
    jax.block_until_ready(state)
    return trainer, nets, run_updates, state
