"""qmix_rl: recurrent QMIX teams on SMAX — networks, loss, replay, pretraining, checkpoints,
and the greedy rollout every other package evaluates with.

The public names below load on first use (PEP 562), so that importing a light module such as
`qmix_rl.config` (as the CLI does for its option defaults) does not import JAX and JaxMARL.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "CheckpointError": "checkpoint", "load_policy_checkpoint": "checkpoint",
    "resolve_policy_path": "checkpoint", "save_policy": "checkpoint",
    "NetworkConfig": "config", "PretrainConfig": "config", "QmixLossConfig": "config",
    "SCENARIOS": "env", "TeamEnv": "env", "TeamSpec": "env", "UnknownScenarioError": "env",
    "TeamNetworks": "networks", "TeamParams": "networks",
    "Policy": "policy", "load_policy": "policy",
    "Record": "rollout", "greedy_rollout": "rollout",
}
__all__ = list(_PUBLIC)


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'qmix_rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"qmix_rl.{_PUBLIC[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
