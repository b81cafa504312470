"""JaxMARL's own QMIX learning curve on the `qd pretrain` test protocol, next to one of ours.

Our learning curve is compared with JaxMARL's at the same steps and test protocol. This
runs JaxMARL's `baselines/QLearning/qmix_rnn.py` (imported, not copied; see
jaxmarl_reference.py) at the thesis configuration, or the options given, with its greedy
tests every `--test-every` of training over `--test-envs` envs, and writes the tests as a CSV
with the columns of our `learning_curve.csv`. With `--compare`, it prints both curves at the
env steps where both tested (our test grid is the same: one test every 5 % of the updates).

    uv run --group jaxmarl-reference python bench/jaxmarl_curve.py \\
        --qmix-script /tmp/JaxMARL/baselines/QLearning/qmix_rnn.py --total-steps 5e5 \\
        --out runs/jaxmarl_5e5.csv --compare runs/thesis_5e5/learning_curve.csv

The two test protocols differ in one way: JaxMARL plays each test env for 128 steps with
auto-reset and averages over every episode that ended in them (a quick episode can count
twice), ours plays exactly one episode per env. Its metrics leave the compiled run only
through its wandb logging callback, so a stand-in `wandb.log` collects them.
"""

from __future__ import annotations

import argparse
import csv
import os
import time
import types
from pathlib import Path

import jax
import numpy as np

from jaxmarl_reference import add_config_args, load_reference, reference_config

COLUMNS = ("env_steps", "test_return", "test_win_rate", "loss")


def run_reference(a) -> list[dict]:
    """JaxMARL's training run; returns its tests as rows with COLUMNS."""
    ref = load_reference(a.qmix_script)
    updates = int(a.total_steps) // (a.num_envs * a.rollout_steps)
    cfg = reference_config(a, updates)
    cfg.update(TEST_DURING_TRAINING=True, TEST_NUM_ENVS=a.test_envs,
               TEST_INTERVAL=a.test_every, LEARNING_STARTS=a.learning_starts,
               WANDB_MODE="online")  # anything but "disabled" turns the callback on
    logged = []
    ref.wandb = types.SimpleNamespace(
        log=lambda metrics: logged.append({k: float(np.asarray(v)) for k, v in metrics.items()}))
    env, _ = ref.env_from_config(cfg)
    key = jax.random.PRNGKey(a.seed)
    start = time.perf_counter()
    train = jax.jit(ref.make_train(cfg, env)).lower(key).compile()
    compiled = time.perf_counter()
    print(f"JaxMARL: compiled {updates} updates in {compiled - start:.0f} s; training...",
          flush=True)
    jax.block_until_ready(train(key))
    seconds = time.perf_counter() - compiled
    print(f"JaxMARL: {updates * a.num_envs * a.rollout_steps:,} env steps in {seconds:.0f} s, "
          f"{updates * a.num_envs * a.rollout_steps / seconds:,.0f} env steps/s with its tests",
          flush=True)
    # The callback logs every update with the latest test's metrics; a test runs after
    # each `interval` updates (its test_state is carried unchanged in between).
    interval = int(updates * a.test_every)
    rows = []
    for m in sorted(logged, key=lambda m: m["update_steps"]):
        if int(m["update_steps"]) % interval == 0:
            rows.append({"env_steps": int(m["env_step"]),
                         "test_return": m["test_returned_episode_returns"],
                         "test_win_rate": m["test_returned_won_episode"], "loss": m["loss"]})
    return rows


def write_csv(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def compare(reference: list[dict], ours_csv: Path) -> None:
    with open(ours_csv, newline="") as f:
        ours = {int(r["env_steps"]): r for r in csv.DictReader(f)}
    shared = [r for r in reference if r["env_steps"] in ours]
    if not shared:
        print(f"{ours_csv}: no test at the reference's env steps")
        return
    print(f"{'env steps':>10} | {'JaxMARL return':>14} {'win %':>6} | {'ours return':>11} "
          f"{'win %':>6}")
    for r in shared:
        o = ours[r["env_steps"]]
        print(f"{r['env_steps']:>10,} | {r['test_return']:>14.3f} "
              f"{100 * r['test_win_rate']:>6.1f} | {float(o['test_return']):>11.3f} "
              f"{100 * float(o['test_win_rate']):>6.1f}")

    def summary(returns, wins):
        return (f"mean return {np.mean(returns):.3f}, mean win {100 * np.mean(wins):.1f} %, "
                f"best win {100 * np.max(wins):.1f} %, last three {100 * np.mean(wins[-3:]):.1f} %")

    print(f"over the {len(shared)} shared tests:")
    print("  JaxMARL: " + summary([r["test_return"] for r in shared],
                                  [r["test_win_rate"] for r in shared]))
    print("  ours:    " + summary([float(ours[r["env_steps"]]["test_return"]) for r in shared],
                                  [float(ours[r["env_steps"]]["test_win_rate"]) for r in shared]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_args(ap)
    ap.add_argument("--total-steps", type=float, default=5e5)
    ap.add_argument("--learning-starts", type=int, default=10_000,
                    help="env steps before the first gradient step (ours' default)")
    ap.add_argument("--test-envs", type=int, default=512)
    ap.add_argument("--test-every", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="CSV of JaxMARL's tests to write")
    ap.add_argument("--compare", type=Path, help="one of our runs' learning_curve.csv")
    a = ap.parse_args()
    if a.out.exists():
        raise SystemExit(f"--out {a.out} exists; choose another path or remove it")
    if a.compare is not None and not a.compare.is_file():
        raise SystemExit(f"--compare {a.compare}: no such file")
    updates = int(a.total_steps) // (a.num_envs * a.rollout_steps)
    if int(updates * a.test_every) < 1:
        raise SystemExit(f"--total-steps {a.total_steps:g} is {updates} updates: too few for a "
                         f"test every {a.test_every:g} of them (JaxMARL tests every "
                         f"int(updates x share) updates)")
    rows = run_reference(a)
    write_csv(rows, a.out)
    print(f"wrote {len(rows)} tests to {a.out}")
    if a.compare is not None:
        compare(rows, a.compare)


if __name__ == "__main__":
    main()
