"""A team as one ONNX graph, for game engines (Unity Sentis, Godot, Unreal's NNE, onnxruntime).

The graph is one step of the whole team, greedy as `qmix_rl.Policy.act`:

    inputs   obs     (num_agents, raw_obs_size) float32  each unit's SMAX observation, in unit
                                                         order, zero-padded to the longest
             avail   (num_agents, num_actions)  float32  1 where the action is available
             hidden  (num_agents, hidden_size)  float32  the GRU state (zeros when a battle
                                                         starts)
    outputs  actions (num_agents,)              int32    the chosen actions
             hidden_out (num_agents, hidden_size) float32 the GRU state for the next step
             q_values (num_agents, num_actions) float32  the Q-values the actions maximise,
                                                         -1e10 where unavailable (in the
                                                         team's own frame with team=1)

Inside it appends the one-hot unit id that the shared network reads, runs Dense + ReLU ->
GRU -> Q head, masks unavailable actions and takes the argmax. With `team=1` SMAX's side
adapter (`smax_runtime.sides`) is inside the graph too: the graph reads and returns team 1's
observations and actions as SMAX gives and takes them. The layout of an observation is in
docs/engines.md. The graph's metadata records the scenario, the team and the sizes.

Exported with jax2onnx (the `onnx` extra of qmix-rl).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp

from smax_runtime.fileio import atomic_write_bytes

INPUT_NAMES = ("obs", "avail", "hidden")
OUTPUT_NAMES = ("actions", "hidden_out", "q_values")


class OnnxUnavailable(RuntimeError):
    """jax2onnx is not installed."""


def team_step(policy):
    """(obs, avail, hidden) -> (actions int32, hidden_out, q_values): one greedy step of
    `policy`'s team (a `qmix_rl.Policy`) on arrays, as the ONNX graph computes it."""

    def step(obs, avail, hidden):
        actions, hidden, q = policy.step(hidden, obs, avail > 0.5)
        return actions.astype(jnp.int32), hidden, q

    return step


def onnx_model(policy):
    """The ONNX ModelProto of `policy`'s team step (module docstring); its metadata also
    holds the checkpoint's `extra` entries (for an exported elite: its cell, fitness,
    descriptor and source)."""
    try:
        from jax2onnx import to_onnx
    except ImportError:
        raise OnnxUnavailable("ONNX export needs jax2onnx: install qmix-rl with its onnx extra "
                              "(`pip install 'qmix-rl[onnx]'`; the qd CLI has it)") from None
    spec, net = policy.checkpoint.spec, policy.checkpoint.network
    n, raw = spec.num_agents, policy.team_env.raw_obs_size
    model = to_onnx(team_step(policy), [(n, raw), (n, spec.num_actions), (n, net.hidden_size)],
                    model_name=f"qmix_team_{spec.scenario}_team{policy.team}",
                    input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                    return_mode="proto")
    meta = {**(policy.checkpoint.extra or {}),
            **dict(scenario=spec.scenario, team=policy.team, num_agents=n, raw_obs_size=raw,
                   num_actions=spec.num_actions, hidden_size=net.hidden_size,
                   agents=",".join(policy.agents))}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
    return model


def export_onnx(policy, path: str | Path) -> Path:
    """Write `policy`'s team step as an ONNX file, atomically."""
    atomic_write_bytes(Path(path), onnx_model(policy).SerializeToString())
    return Path(path)
