"""Episodes/s of the batched re-evaluation (rollout with unit traces + every tag rule), and
peak memory, for K elites x E envs at the bundled policy's size (hidden 64).

The elites are the bundled `builtin:2s3z` policy and slightly perturbed copies of it, so the
episodes are real battles of full length. The first call includes compilation.

    uv run python bench/reevaluate_throughput.py [--elites 8] [--num-envs 512] [--elite-batch 8]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import numpy as np

from playstyle_eval.reevaluate import make_reevaluator, reevaluation_key
from playstyle_eval.tags import TagThresholds
from qmix_rl.checkpoint import load_policy_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--elites", type=int, default=8)
    ap.add_argument("--num-envs", type=int, default=512)
    ap.add_argument("--elite-batch", type=int, default=8)
    a = ap.parse_args()
    ck = load_policy_checkpoint("builtin:2s3z")
    rng = np.random.default_rng(0)
    stacked = jax.tree.map(
        lambda x: np.stack([x + (0.001 * i) * rng.standard_normal(x.shape).astype(x.dtype)
                            for i in range(a.elites)]), ck.params)
    evaluate = make_reevaluator(ck.spec, ck.network, a.num_envs, a.elite_batch, TagThresholds())
    episodes = a.elites * a.num_envs
    print(f"{a.elites} elites x {a.num_envs} envs = {episodes:,} episodes, elite batch "
          f"{a.elite_batch}, hidden {ck.network.hidden_size}, {jax.devices()[0].platform}")
    for label, seed in (("first call (compile + run)", 0), ("second call (other keys)", 1)):
        start = time.perf_counter()
        stats, fired = evaluate(stacked, reevaluation_key(seed))
        jax.block_until_ready(fired)
        seconds = time.perf_counter() - start
        steps = float(np.sum(stats.length))
        print(f"{label}: {seconds:.1f} s, {episodes / seconds:,.0f} episodes/s, "
              f"{steps / seconds:,.0f} env steps/s; win rate per elite "
              f"{', '.join(f'{w:.3f}' for w in np.mean(stats.won, axis=1))}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak resident set: {peak:.2f} GiB")


if __name__ == "__main__":
    main()
