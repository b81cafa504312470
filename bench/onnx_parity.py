"""The exported ONNX team step against JAX, and onnxruntime's time per team step on CPU.

For `builtin:2s3z` and the three best elites of a run, on both SMAX sides, battles are
played by the ONNX graph (the other side: JaxMARL's heuristic) until `--steps` team steps
are recorded; at every step the same inputs go through the JAX team step
(`qmix_rl.onnx_export.team_step`, jitted), and the script counts the steps whose actions
differ and the largest Q-value and hidden-state gaps (unavailable actions are -1e10 in both).

    uv run python bench/onnx_parity.py runs/demo/evolve [--steps 1000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def heuristic(env, team: int):
    from jaxmarl.environments.smax.heuristic_enemy import (
        create_heuristic_policy, get_heuristic_policy_initial_state,
    )

    names = ([f"ally_{i}" for i in range(env.num_allies)] if team == 0
             else [f"enemy_{i}" for i in range(env.num_enemies)])
    policy = jax.jit(jax.vmap(create_heuristic_policy(env, team)))
    state = jax.tree.map(lambda *x: jnp.stack(x),
                         *[get_heuristic_policy_initial_state()] * len(names))

    def act(key, obs):
        actions, _ = policy(jax.random.split(key, len(names)), state,
                            jnp.stack([obs[a] for a in names]))
        return {a: actions[i] for i, a in enumerate(names)}
    return act


def compare(policy, steps: int, path: Path):
    import onnxruntime as ort

    from qmix_rl.onnx_export import INPUT_NAMES, OUTPUT_NAMES, export_onnx, team_step

    export_onnx(policy, path)
    runtime = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    step_jax = jax.jit(team_step(policy))
    env = policy.make_env()
    step_env = jax.jit(env.step_env)
    other = (lambda key, obs: {}) if policy.team == 0 else heuristic(env, 0)
    recorded, differ, q_gap, h_gap, ort_seconds, battle = 0, 0, 0.0, 0.0, 0.0, 0
    while recorded < steps:
        key = jax.random.PRNGKey(battle)
        obs, state = env.reset(key)
        hidden = np.zeros((len(policy.agents), policy.checkpoint.network.hidden_size),
                          np.float32)
        for t in range(env.max_steps):
            avail = env.get_avail_actions(state)
            rows = np.stack([np.asarray(obs[a]) for a in policy.agents]).astype(np.float32)
            mask = np.stack([np.asarray(avail[a]) for a in policy.agents]).astype(np.float32)
            a_jax, h_jax, q_jax = jax.device_get(step_jax(rows, mask, hidden))
            start = time.perf_counter()
            actions, new_hidden, q = runtime.run(list(OUTPUT_NAMES),
                                                 dict(zip(INPUT_NAMES, (rows, mask, hidden))))
            ort_seconds += time.perf_counter() - start
            differ += int(not np.array_equal(actions, a_jax))
            q_gap = max(q_gap, float(np.max(np.abs(q - q_jax))))
            h_gap = max(h_gap, float(np.max(np.abs(new_hidden - h_jax))))
            recorded += 1
            hidden = new_hidden
            chosen = {a: jnp.int32(x) for a, x in zip(policy.agents, actions)}
            keys = jax.random.split(jax.random.fold_in(key, t), 2)
            chosen.update(other(keys[1], obs))
            obs, state, _, dones, _ = step_env(keys[0], state, chosen)
            if dones["__all__"] or recorded >= steps:
                break
        battle += 1
    return recorded, differ, q_gap, h_gap, 1e6 * ort_seconds / recorded, battle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run whose three best elites are compared")
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    from qd_core.repertoire import elite_checkpoint, load_repertoire
    from qmix_rl import load_policy
    from qmix_rl.policy import Policy

    rep = load_repertoire(args.run_dir)
    teams = [("builtin:2s3z", lambda team: load_policy("builtin:2s3z", team))]
    for cell in rep.cells()[:3]:
        ck = elite_checkpoint(rep, int(cell))
        teams.append((f"cell {int(cell)}", lambda team, ck=ck: Policy(ck, team)))
    print(f"{'team':<14} side  steps battles  action differs  max |dQ|   max |dh|   "
          f"onnxruntime us/step")
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in teams:
            for team in (0, 1):
                n, differ, q_gap, h_gap, us, battles = compare(
                    make(team), args.steps, Path(tmp) / "team.onnx")
                print(f"{name:<14} {team:>4} {n:>6} {battles:>7} {differ:>15} {q_gap:>10.2e} "
                      f"{h_gap:>10.2e} {us:>12.0f}")


if __name__ == "__main__":
    main()
