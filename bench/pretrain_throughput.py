"""Env steps/s and peak memory of the pretraining loop (collection + replay + updates).

Default: the thesis configuration (2s3z, hidden 256, 16 envs x 128 steps, 8 gradient steps of
batch 32, replay of 5000 segments). Compilation is excluded: two warm-up chunks first. Also
times one save of the resumable train state (`qd pretrain` writes it at every test).

    uv run python bench/pretrain_throughput.py [--hidden-size 64 --gradient-steps 2] [--updates 5]
        [--matmul-dtype float32|bfloat16]

`--matmul-dtype` defaults to `qd pretrain`'s "auto" (bfloat16 on a CPU with native bfloat16
products from hidden 128 up, float32 elsewhere); the figures name what it resolved to.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import jax

from qmix_rl.checkpoint import save_state
from qmix_rl.config import MATMUL_DTYPES, NetworkConfig, PretrainConfig
from qmix_rl.pretrain import TRAIN_STATE_FILE, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION
from qmix_rl.replay import sample
from qmix_rl.train import gradient_updates, make_optimizer
from timing import timed_in_one_call, warm_pretraining_loop


_P = PretrainConfig()  # the defaults are the config's own

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=_P.scenario)
    ap.add_argument("--hidden-size", type=int, default=_P.network.hidden_size)
    ap.add_argument("--num-envs", type=int, default=_P.num_envs)
    ap.add_argument("--gradient-steps", type=int, default=_P.gradient_steps)
    ap.add_argument("--batch-size", type=int, default=_P.batch_size)
    ap.add_argument("--buffer-size", type=int, default=_P.buffer_size)
    ap.add_argument("--updates", type=int, default=5)
    ap.add_argument("--matmul-dtype", default="auto", choices=MATMUL_DTYPES)
    a = ap.parse_args()
    cfg = PretrainConfig(
        scenario=a.scenario, num_envs=a.num_envs, gradient_steps=a.gradient_steps,
        batch_size=a.batch_size, buffer_size=a.buffer_size, learning_starts=0,
        network=NetworkConfig(hidden_size=a.hidden_size), train_matmul_dtype=a.matmul_dtype,
    ).resolved()
    trainer, nets, run_updates, state = warm_pretraining_loop(cfg, jax.random.PRNGKey(0))
    start = time.perf_counter()
    state, _ = run_updates(state, a.updates)
    jax.block_until_ready(state)
    per_update = (time.perf_counter() - start) / a.updates
    # The loop's own peak, before the separately compiled timing functions below add theirs.
    loop_peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20

    collect_s = timed_in_one_call(lambda p, e, k: trainer.collect(p, e, k, 0.1),
                                  (state.params, state.envs), jax.random.PRNGKey(1))
    tx = make_optimizer(cfg)

    def gradient_steps(params, target_params, opt_state, buffer, key):
        # One update's gradient steps, their minibatches sampled as the loop does.
        minibatches = sample(buffer, key, (cfg.gradient_steps, cfg.batch_size))
        return gradient_updates(params, target_params, opt_state, minibatches, nets, cfg.loss, tx)

    grad_s = timed_in_one_call(
        gradient_steps, (state.params, state.target_params, state.opt_state, state.buffer),
        jax.random.PRNGKey(2))
    t, b, n = cfg.rollout_steps, cfg.batch_size, nets.spec.num_agents
    h, d, act = cfg.network.hidden_size, nets.spec.obs_size, nets.spec.num_actions
    # Agent-network matmul FLOPs of one forward pass over a minibatch; a gradient step is
    # about 3x (forward + backward) for the online net plus 1x for the target net.
    fwd = 2 * t * b * n * (d * h + 2 * h * 3 * h + h * act)
    gflops = cfg.gradient_steps * 4 * fwd / grad_s / 1e9
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"config: {a.scenario}, hidden {h}, {cfg.num_envs} envs x {t} steps, "
          f"{cfg.gradient_steps} gradient steps of batch {b}, buffer {cfg.buffer_size}, "
          f"{cfg.train_matmul_dtype} matmuls")
    print(f"env steps/s (training loop): {cfg.steps_per_update / per_update:,.0f}")
    print(f"seconds per update: {per_update:.3f} (collect {collect_s:.3f}, "
          f"gradient steps with their sampling {grad_s:.3f}, "
          f"rest {per_update - collect_s - grad_s:.3f})")
    print(f"gradient-step agent-net GFLOP/s: {gflops:.1f}")
    print(f"peak resident memory: {loop_peak_gib:.2f} GiB for the training loop as `qd "
          f"pretrain` runs it, {peak_gib:.2f} GiB with this script's timing functions")

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / TRAIN_STATE_FILE
        start = time.perf_counter()
        save_state(path, state, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION, {})
        save_s = time.perf_counter() - start
        size_gib = path.stat().st_size / 2**30
    peak_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"train state save: {save_s:.2f} s for {size_gib:.2f} GiB "
          f"(peak resident after it: {peak_after:.2f} GiB)")


if __name__ == "__main__":
    main()
