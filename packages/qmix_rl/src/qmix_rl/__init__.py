"""qmix_rl: recurrent QMIX teams on SMAX — networks, loss, replay, pretraining, checkpoints,
and the greedy rollout every other package evaluates with."""

__version__ = "0.1.0"

from qmix_rl.checkpoint import (  # noqa: E402
    CheckpointError,
    load_policy_checkpoint,
    resolve_policy_path,
    save_policy,
)
from qmix_rl.config import NetworkConfig, PretrainConfig, QmixLossConfig  # noqa: E402
from qmix_rl.env import SCENARIOS, TeamEnv, TeamSpec, UnknownScenarioError  # noqa: E402
from qmix_rl.networks import TeamNetworks, TeamParams  # noqa: E402
from qmix_rl.policy import Policy, load_policy  # noqa: E402
from qmix_rl.rollout import Record, greedy_rollout  # noqa: E402

__all__ = [
    "CheckpointError", "load_policy_checkpoint", "resolve_policy_path", "save_policy",
    "NetworkConfig", "PretrainConfig", "QmixLossConfig", "SCENARIOS", "TeamEnv", "TeamSpec",
    "UnknownScenarioError", "TeamNetworks", "TeamParams", "Policy", "load_policy", "Record",
    "greedy_rollout",
]
