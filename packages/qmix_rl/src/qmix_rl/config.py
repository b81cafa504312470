"""Frozen configs for the networks and for pretraining; passed into functions, never global."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any


# "auto": bfloat16 where the machine running it multiplies it natively and the network is
# large enough for it to pay, float32 elsewhere (precision.resolve_matmul_dtype).
MATMUL_DTYPES = ("auto", "float32", "bfloat16")


def check_matmul_dtype(name: str) -> None:
    if name not in MATMUL_DTYPES:
        raise ValueError(f"train_matmul_dtype must be one of {', '.join(MATMUL_DTYPES)}, "
                         f"got {name!r}")


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the shared agent GRU network and the QMIX mixer (the thesis' agent and mixer, docs/thesis.md)."""

    hidden_size: int = 256
    mixer_embed_dim: int = 16
    mixer_hypernet_hidden: int = 64
    mixer_init_scale: float = 0.001

    def validate(self) -> None:
        for name in ("hidden_size", "mixer_embed_dim", "mixer_hypernet_hidden"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.mixer_init_scale <= 0:
            raise ValueError(f"mixer_init_scale must be positive, got {self.mixer_init_scale}")


@dataclass(frozen=True)
class QmixLossConfig:
    gamma: float = 0.99
    # Rewards are multiplied by this in the TD target only; returns and fitness stay unscaled.
    reward_scale: float = 10.0


@dataclass(frozen=True)
class PretrainConfig:
    """Pretraining against the heuristic enemy; defaults are the thesis configuration."""

    scenario: str = "2s3z"
    total_steps: int = 10_000_000
    num_envs: int = 16
    rollout_steps: int = 128
    buffer_size: int = 5000  # stored rollout segments (one env x rollout_steps each)
    batch_size: int = 32
    gradient_steps: int = 8  # per update (JaxMARL's NUM_EPOCHS)
    learning_rate: float = 5e-5
    max_grad_norm: float = 10.0
    learning_starts: int = 10_000  # env steps before the first gradient step
    eps_start: float = 1.0
    eps_finish: float = 0.05
    eps_decay: float = 0.1  # share of updates over which epsilon falls linearly
    target_update: str = "soft"  # "soft" (tau each interval) or "hard" (copy each interval)
    tau: float = 0.1
    target_update_interval: int = 1  # in updates
    test_every: float = 0.05  # share of training between tests
    test_envs: int = 512
    seed: int = 0
    # Input precision of the gradient steps' matmuls: "bfloat16" runs the thesis-size loop
    # about 1.3x faster on CPUs with AVX512-BF16 and learns as well per env step (float32
    # accumulation; acting and tests stay float32). "auto" resolves per machine, see
    # `resolved`; a run's config.json records what it resolved to.
    train_matmul_dtype: str = "auto"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    loss: QmixLossConfig = field(default_factory=QmixLossConfig)

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.rollout_steps

    @property
    def num_updates(self) -> int:
        return max(1, self.total_steps // self.steps_per_update)

    @property
    def updates_per_test(self) -> int:
        return max(1, round(self.num_updates * self.test_every))

    def validate(self) -> None:
        """Raise ValueError saying which setting is wrong and what would be valid."""
        from smax_runtime.env import check_scenario

        check_scenario(self.scenario)
        positive = (
            "total_steps", "num_envs", "rollout_steps", "buffer_size", "batch_size",
            "gradient_steps", "test_envs", "target_update_interval",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.rollout_steps < 2:
            raise ValueError("rollout_steps must be at least 2 (TD targets need a next step)")
        if not 0 < self.test_every <= 1:
            raise ValueError(f"test_every is a share of training in (0, 1], got {self.test_every}")
        if self.learning_rate <= 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        check_matmul_dtype(self.train_matmul_dtype)
        if self.target_update not in ("soft", "hard"):
            raise ValueError(f"target_update must be 'soft' or 'hard', got {self.target_update!r}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.total_steps < self.steps_per_update:
            raise ValueError(
                f"total_steps ({self.total_steps}) is less than one rollout "
                f"(num_envs x rollout_steps = {self.steps_per_update})"
            )
        self.network.validate()

    def resolved(self) -> "PretrainConfig":
        """This config with "auto" settings replaced by what they mean on the machine running it."""
        from smax_runtime.precision import resolve_matmul_dtype

        return replace(self, train_matmul_dtype=resolve_matmul_dtype(
            self.train_matmul_dtype, self.network.hidden_size))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PretrainConfig":
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown pretraining settings: {sorted(unknown)}")
        if "network" in d:
            d["network"] = NetworkConfig(**d["network"])
        if "loss" in d:
            d["loss"] = QmixLossConfig(**d["loss"])
        return cls(**d)
