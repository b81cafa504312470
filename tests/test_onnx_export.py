"""A team exported as one ONNX graph plays SMAX through onnxruntime exactly as the JAX policy
does, on either side, and `qd export-elite --format onnx` writes it or refuses clearly."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from typer.testing import CliRunner

from qd_cli.main import app
from qmix_rl import load_policy
from qmix_rl.onnx_export import INPUT_NAMES, OUTPUT_NAMES, export_onnx, team_step

runner = CliRunner()


def onnx_battle(runtime, policy, key, opponent):
    """One battle of `policy`'s side played by the ONNX graph, the other side by
    `opponent(keys, obs)`; every step the JAX policy is asked too. Returns the steps taken,
    whether the actions always agreed, the largest gap in the hidden state or the Q-values
    and who is alive."""
    env = policy.make_env()
    step = jax.jit(env.step_env)
    obs, state = env.reset(key)
    hidden_jax = policy.initial_hidden()
    hidden = np.zeros(np.shape(hidden_jax), np.float32)
    agree, gap = True, 0.0
    step_jax = jax.jit(team_step(policy))
    for t in range(env.max_steps):
        avail = env.get_avail_actions(state)
        rows = np.stack([np.asarray(obs[a]) for a in policy.agents]).astype(np.float32)
        mask = np.stack([np.asarray(avail[a]) for a in policy.agents]).astype(np.float32)
        _, _, q_jax = step_jax(rows, mask, hidden)  # the same step, JAX, same inputs
        actions, hidden, q = runtime.run(list(OUTPUT_NAMES),
                                         dict(zip(INPUT_NAMES, (rows, mask, hidden))))
        expected, hidden_jax = policy.act(hidden_jax, obs, avail)
        agree &= [int(expected[a]) for a in policy.agents] == actions.tolist()
        gap = max(gap, float(np.max(np.abs(hidden - np.asarray(hidden_jax)))),
                  float(np.max(np.abs(q - np.asarray(q_jax)))))
        for a, act in zip(policy.agents, actions):
            assert mask[policy.agents.index(a), act] == 1, (t, a, act)  # only available ones
        chosen = {a: jnp.int32(act) for a, act in zip(policy.agents, actions)}
        keys = jax.random.split(jax.random.fold_in(key, t), 2)
        chosen.update(opponent(keys[1], obs, state))
        obs, state, _, dones, _ = step(keys[0], state, chosen)
        if dones["__all__"]:
            break
    # HeuristicEnemySMAX wraps SMAX's state in its own.
    return t + 1, agree, gap, np.asarray(getattr(state, "state", state).unit_alive)


def heuristic_team(env, team: int):
    from jaxmarl.environments.smax.heuristic_enemy import (
        create_heuristic_policy, get_heuristic_policy_initial_state,
    )

    names = [f"ally_{i}" for i in range(env.num_allies)] if team == 0 else \
        [f"enemy_{i}" for i in range(env.num_enemies)]
    policy = jax.jit(jax.vmap(create_heuristic_policy(env, team)))
    h_state = jax.tree.map(lambda *x: jnp.stack(x),
                           *[get_heuristic_policy_initial_state()] * len(names))

    def act(key, obs, state):
        actions, _ = policy(jax.random.split(key, len(names)), h_state,
                            jnp.stack([obs[a] for a in names]))
        return {a: actions[i] for i, a in enumerate(names)}
    return act


@pytest.mark.parametrize("team", [0, 1])
def test_the_onnx_team_plays_a_battle_as_the_jax_policy_does(team, tmp_path):
    policy = load_policy("builtin:2s3z", team=team)
    path = export_onnx(policy, tmp_path / "team.onnx")
    model = onnx.load(path)
    onnx.checker.check_model(model)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["team"] == str(team) and meta["scenario"] == "2s3z"
    assert [i.name for i in model.graph.input] == list(INPUT_NAMES)
    runtime = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    env = policy.make_env()
    # Team 0's enemies are HeuristicEnemySMAX's own; team 1 meets the heuristic as team 0.
    opponent = (lambda key, obs, state: {}) if team == 0 else heuristic_team(env, 0)
    wins = 0
    for seed in range(3):
        steps, agree, gap, alive = onnx_battle(runtime, policy, jax.random.PRNGKey(seed),
                                               opponent)
        assert agree, f"battle {seed}: the ONNX graph chose other actions than the policy"
        assert gap < 1e-4, gap
        ours = alive[:5] if team == 0 else alive[5:]
        theirs = alive[5:] if team == 0 else alive[:5]
        wins += bool(ours.any() and not theirs.any())
    assert wins >= 2  # the bundled team beats the heuristic from either side


def test_export_elite_writes_onnx_and_refuses_bad_options(builtin_run, tmp_path):
    out = tmp_path / "team.onnx"
    result = runner.invoke(app, ["export-elite", str(builtin_run), "--cell", "32",
                                 "--format", "onnx", "--team", "1", "--out", str(out)])
    assert result.exit_code == 0, result.output
    meta = {p.key: p.value for p in onnx.load(out).metadata_props}
    assert meta["cell"] == "32" and meta["team"] == "1"
    again = runner.invoke(app, ["export-elite", str(builtin_run), "--cell", "32",
                                "--format", "onnx", "--out", str(out)])
    assert again.exit_code == 2 and "--overwrite" in again.output
    for args, message in ((["--format", "tflite"], "--format must be"),
                          (["--team", "1"], "--team applies to --format onnx"),
                          (["--format", "onnx", "--team", "2"], "--team must be 0 or 1"),
                          (["--format", "onnx", "--cell", "99"], "cell 99 is empty")):
        bad = runner.invoke(app, ["export-elite", str(builtin_run), "--out",
                                  str(tmp_path / "bad.onnx"), *args])
        assert bad.exit_code == 2 and message in bad.output, (args, bad.output)
        assert "Traceback" not in bad.output
        assert not (tmp_path / "bad.onnx").exists()
