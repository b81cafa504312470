"""Env steps/s of JaxMARL's own QMIX training loop and of ours, timed in one process.

Speed is compared with JaxMARL's `baselines/QLearning/qmix_rnn.py`. A shared 2-core
machine's speed drifts by up to 25 % within an hour, so figures from separate runs
(or from another hour) cannot settle a 1.3x question: here the two loops alternate, round by
round, in the same process and on the same jax. The script is not in the jaxmarl wheel; pass
a checkout's copy (this script was written against its version at commit 014b4f0). It is
imported, not copied, and run with its own `make_train`:

    git clone https://github.com/FLAIROx/JaxMARL /tmp/JaxMARL
    uv run --group jaxmarl-reference python bench/jaxmarl_reference.py \\
        --qmix-script /tmp/JaxMARL/baselines/QLearning/qmix_rnn.py \\
        [--hidden-size 64 --gradient-steps 2] [--matmul-dtype float32] [--rounds 4]

The `jaxmarl-reference` dependency group adds flashbax, the reference's replay buffer. The
script also imports wandb, hydra and omegaconf for logging and its command line, which
`make_train` does not use with wandb disabled; where they are not installed, empty stand-in
modules take their place.

Protocol: both use the thesis configuration (or the options given), epsilon-greedy
collection of 16 envs x 128 steps, then the gradient steps, no tests. JaxMARL's `train` is
one jitted call over all its updates, and its buffer needs `batch` rollouts before it
samples, so its steady-state cost per update is the difference of two compiled runs of
`fill` and `fill + K` updates. Ours is `K` updates of the `qd pretrain` loop, which samples
from the first update on (learning_starts 0), as `bench/pretrain_throughput.py` times it.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import types
from pathlib import Path

import jax
import numpy as np

from qmix_rl.config import MATMUL_DTYPES, NetworkConfig, PretrainConfig
from smax_runtime.env import ENV_KWARGS
from timing import warm_pretraining_loop


_P = PretrainConfig()  # the defaults are the config's own

def add_config_args(ap: argparse.ArgumentParser) -> None:
    """The script's path and the configuration options, shared with jaxmarl_curve.py; the
    defaults are the thesis configuration."""
    ap.add_argument("--qmix-script", type=Path, required=True,
                    help="JaxMARL's baselines/QLearning/qmix_rnn.py")
    ap.add_argument("--scenario", default=_P.scenario)
    ap.add_argument("--hidden-size", type=int, default=_P.network.hidden_size)
    ap.add_argument("--num-envs", type=int, default=_P.num_envs)
    ap.add_argument("--rollout-steps", type=int, default=_P.rollout_steps)
    ap.add_argument("--gradient-steps", type=int, default=_P.gradient_steps)
    ap.add_argument("--batch-size", type=int, default=_P.batch_size)
    ap.add_argument("--buffer-size", type=int, default=_P.buffer_size)
    ap.add_argument("--learning-rate", type=float, default=_P.learning_rate)


def load_reference(path: Path):
    """Import JaxMARL's qmix_rnn.py, with stand-ins for its logging/CLI-only imports."""
    if not path.is_file():
        sys.exit(f"--qmix-script {path}: no such file")
    for name in ("wandb", "hydra", "omegaconf"):
        if importlib.util.find_spec(name) is None:
            stub = types.ModuleType(name)
            stub.main = lambda **kwargs: (lambda fn: fn)  # hydra.main as a decorator
            stub.OmegaConf = None
            sys.modules[name] = stub
    spec = importlib.util.spec_from_file_location("jaxmarl_qmix_rnn", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ModuleNotFoundError as err:
        sys.exit(f"{path} needs {err.name!r}: run this script with "
                 "`uv run --group jaxmarl-reference python bench/jaxmarl_reference.py ...`")
    for attr in ("make_train", "env_from_config"):
        if not hasattr(module, attr):
            sys.exit(f"{path} has no `{attr}`: this script expects JaxMARL's baselines/"
                     "QLearning/qmix_rnn.py (written against its version at commit 014b4f0)")
    return module


def reference_config(a, updates: int) -> dict:
    net = NetworkConfig()  # the mixer sizes ours uses
    return {
        "ENV_NAME": "HeuristicEnemySMAX", "MAP_NAME": a.scenario, "ENV_KWARGS": dict(ENV_KWARGS),
        "TOTAL_TIMESTEPS": updates * a.num_envs * a.rollout_steps, "NUM_ENVS": a.num_envs,
        "NUM_STEPS": a.rollout_steps, "BUFFER_SIZE": a.buffer_size,
        "BUFFER_BATCH_SIZE": a.batch_size, "HIDDEN_SIZE": a.hidden_size,
        "MIXER_EMBEDDING_DIM": net.mixer_embed_dim,
        "MIXER_HYPERNET_HIDDEN_DIM": net.mixer_hypernet_hidden,
        "MIXER_INIT_SCALE": net.mixer_init_scale,
        "EPS_START": 1.0, "EPS_FINISH": 0.05, "EPS_DECAY": 0.1, "MAX_GRAD_NORM": 10,
        "TARGET_UPDATE_INTERVAL": 1, "TAU": 0.1, "NUM_EPOCHS": a.gradient_steps,
        "LR": a.learning_rate, "LR_LINEAR_DECAY": False, "LEARNING_STARTS": 0, "GAMMA": 0.99,
        "REW_SCALE": 10.0, "TEST_DURING_TRAINING": False, "TEST_NUM_ENVS": 8,
        "TEST_INTERVAL": 0.05, "TEST_NUM_STEPS": 128, "WANDB_MODE": "disabled",
        "NUM_SEEDS": 1,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap)
    ap.add_argument("--matmul-dtype", default="auto", choices=MATMUL_DTYPES,
                    help="ours only, default `qd pretrain`'s; the reference multiplies in "
                         "float32")
    ap.add_argument("--updates", type=int, default=3, help="timed updates per round (K)")
    ap.add_argument("--rounds", type=int, default=4)
    a = ap.parse_args()
    steps = a.num_envs * a.rollout_steps * a.updates

    ref = load_reference(a.qmix_script)
    env, _ = ref.env_from_config(reference_config(a, 1))
    # Its buffer samples once it holds `batch` rollouts (one is added per update).
    fill = a.batch_size
    key = jax.random.PRNGKey(0)
    start = time.perf_counter()
    ref_runs = [jax.jit(ref.make_train(reference_config(a, n), env)).lower(key).compile()
                for n in (fill, fill + a.updates)]
    print(f"JaxMARL: compiled two runs ({fill} and {fill + a.updates} updates) in "
          f"{time.perf_counter() - start:.0f} s", flush=True)

    cfg = PretrainConfig(
        scenario=a.scenario, num_envs=a.num_envs, rollout_steps=a.rollout_steps,
        gradient_steps=a.gradient_steps, batch_size=a.batch_size, buffer_size=a.buffer_size,
        learning_rate=a.learning_rate, learning_starts=0,
        network=NetworkConfig(hidden_size=a.hidden_size), train_matmul_dtype=a.matmul_dtype,
    ).resolved()
    start = time.perf_counter()
    _, _, run_updates, state = warm_pretraining_loop(cfg, key)
    print(f"ours: compiled and warmed up in {time.perf_counter() - start:.0f} s", flush=True)

    ref_rates, our_rates = [], []
    for r in range(a.rounds):
        times = []
        for run in ref_runs:
            start = time.perf_counter()
            jax.block_until_ready(run(key))
            times.append(time.perf_counter() - start)
        ref_rates.append(steps / (times[1] - times[0]))
        start = time.perf_counter()
        state, _ = run_updates(state, a.updates)
        jax.block_until_ready(state)
        our_rates.append(steps / (time.perf_counter() - start))
        print(f"round {r + 1}/{a.rounds}: JaxMARL {ref_rates[-1]:,.0f}, ours "
              f"{our_rates[-1]:,.0f} env steps/s (ratio {our_rates[-1] / ref_rates[-1]:.2f})",
              flush=True)
    print(f"config: {a.scenario}, hidden {a.hidden_size}, {a.num_envs} envs x "
          f"{a.rollout_steps} steps, {a.gradient_steps} gradient steps of batch "
          f"{a.batch_size}; ours in {cfg.train_matmul_dtype}")
    print(f"median env steps/s: JaxMARL {np.median(ref_rates):,.0f}, ours "
          f"{np.median(our_rates):,.0f}; median ratio "
          f"{np.median(np.array(our_rates) / np.array(ref_rates)):.2f}")


if __name__ == "__main__":
    main()
