"""What XLA flags do to the test suite's compiles, and whether they change results: for each
flag set, a fresh process compiles and runs the scoring of `builtin:2s3z` (one rollout of
16 envs, with its episodes) and a tiny pretraining run (gradient steps included), and
prints its CPU time and a hash of every output bit, compared with the first set's (by
default XLA's own defaults). The suite (tests/conftest.py) may use a flag set only if its
hashes equal those of the defaults.

    uv run python bench/compile_flags.py [--flags="--xla_... --xla_..."]...

(`--flags=` with the equals sign: a value that starts with "--" is otherwise read as an
option.)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_SETS = (
    "",
    "--xla_backend_optimization_level=1",
    "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true",
)
PRETRAIN = ["pretrain", "--total-steps", "8192", "--num-envs", "8", "--batch-size", "8",
            "--hidden-size", "16", "--gradient-steps", "2", "--buffer-size", "64",
            "--learning-starts", "0", "--test-every", "0.5", "--test-envs", "8"]


def digest(arrays) -> str:
    import numpy as np

    h = hashlib.sha256()
    for x in arrays:
        h.update(np.asarray(x).tobytes())
    return h.hexdigest()[:16]


def child() -> None:
    """One flag set's measurements, in this process (XLA_FLAGS is read when JAX starts)."""
    import jax
    from typer.testing import CliRunner

    from qd_cli.main import app
    from qd_core.scoring import score_team
    from qmix_rl.checkpoint import load_policy_checkpoint
    from qmix_rl.networks import TeamNetworks
    from smax_runtime.env import TeamEnv
    from smax_runtime.fileio import load_safetensors

    policy = load_policy_checkpoint("builtin:2s3z")
    team_env = TeamEnv("2s3z")
    nets = TeamNetworks(team_env.spec, policy.network)
    start = time.perf_counter()
    scored = jax.jit(lambda p, k: score_team(team_env, nets, p, k, 16))(
        policy.params, jax.random.PRNGKey(3))
    rollout_hash = digest(jax.tree.leaves(jax.block_until_ready(scored)))
    rollout_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = CliRunner().invoke(app, [*PRETRAIN, "--out", str(Path(tmp) / "p")])
        pretrain_s = time.perf_counter() - start
        if result.exit_code:
            raise SystemExit(result.output)
        tensors = load_safetensors(Path(tmp) / "p" / "policy.safetensors")
        tensors = tensors[0] if isinstance(tensors, tuple) else tensors
        pretrain_hash = digest(tensors[k] for k in sorted(tensors))
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps(dict(rollout_s=rollout_s, pretrain_s=pretrain_s,
                          cpu_s=usage.ru_utime + usage.ru_stime, rollout=rollout_hash,
                          pretrain=pretrain_hash)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--flags", action="append", help="one flag set; repeatable")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child()
        return
    print(f"{'XLA_FLAGS':<84} {'rollout s':>9} {'pretrain s':>10} {'CPU s':>7}  hashes")
    reference = None
    for flags in a.flags or DEFAULT_SETS:
        env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
        env.pop("JAX_COMPILATION_CACHE_DIR", None)  # every compile is a real one
        done = subprocess.run([sys.executable, __file__, "--child"], env=env,
                              capture_output=True, text=True)
        if done.returncode:
            print(f"{flags or '(defaults)':<84} failed: {done.stderr.strip()[-300:]}")
            continue
        r = json.loads(done.stdout.strip().splitlines()[-1])
        hashes = (r["rollout"], r["pretrain"])
        reference = reference or hashes
        same = "same as the first" if hashes == reference else "DIFFERENT from the first"
        print(f"{flags or '(defaults)':<84} {r['rollout_s']:9.1f} {r['pretrain_s']:10.1f} "
              f"{r['cpu_s']:7.1f}  {hashes[0]} {hashes[1]} {same}")


if __name__ == "__main__":
    main()
