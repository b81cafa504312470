"""Configs of the evaluation commands: frozen dataclasses, passed into functions. This module
imports no JAX, so the CLI can show the defaults in its help without loading it."""

from __future__ import annotations

from dataclasses import dataclass


def _check_counts(cfg, *names: str):
    """Raise ValueError naming the first of `names` that is not a positive count."""
    for name in names:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    return cfg


# The stored fitness above which `qd reevaluate`, `qd league` and `qd render` choose an elite
# when no other selection is given (teams that win 80-85 % of 512 battles store about 2.2).
DEFAULT_FITNESS_THRESHOLD = 2.0


@dataclass(frozen=True)
class ReevaluationConfig:
    num_envs: int = 512
    seed: int = 0
    elite_batch: int = 8  # elites per vmapped batch: bounds the memory of the unit traces

    def validate(self) -> "ReevaluationConfig":
        return _check_counts(self, "num_envs", "elite_batch")


@dataclass(frozen=True)
class LeagueConfig:
    num_envs: int = 256
    seed: int = 0
    pair_batch: int = 16  # pairs per vmapped batch: bounds the memory of one batch's envs

    def validate(self) -> "LeagueConfig":
        return _check_counts(self, "num_envs", "pair_batch")
