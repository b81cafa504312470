"""qmix_rl: recurrent QMIX teams on SMAX — networks, loss, replay, pretraining, checkpoints,
and the greedy rollout every other package evaluates with. The SMAX team view it plays
through is smax_runtime's (re-exported here).

The public names below load on first use (PEP 562), so that importing a light module such as
`qmix_rl.config` (as the CLI does for its option defaults) does not import JAX and JaxMARL.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "CheckpointError": "qmix_rl.checkpoint", "load_policy_checkpoint": "qmix_rl.checkpoint",
    "resolve_policy_path": "qmix_rl.checkpoint", "save_policy": "qmix_rl.checkpoint",
    "NetworkConfig": "qmix_rl.config", "PretrainConfig": "qmix_rl.config",
    "QmixLossConfig": "qmix_rl.config",
    "SCENARIOS": "smax_runtime.env", "TeamEnv": "smax_runtime.env", "TeamSpec": "smax_runtime.env",
    "UnknownScenarioError": "smax_runtime.env",
    "TeamNetworks": "qmix_rl.networks", "TeamParams": "qmix_rl.networks",
    "Policy": "qmix_rl.policy", "load_policy": "qmix_rl.policy",
    "Record": "qmix_rl.rollout", "greedy_rollout": "qmix_rl.rollout",
}
__all__ = list(_PUBLIC)


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'qmix_rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(_PUBLIC[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_PUBLIC])
