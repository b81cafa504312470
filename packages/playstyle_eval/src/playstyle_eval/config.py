"""Configs of the evaluation commands: frozen dataclasses, passed into functions. This module
imports no JAX, so the CLI can show the defaults in its help without loading it."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LeagueConfig:
    num_envs: int = 256
    seed: int = 0
    pair_batch: int = 16  # pairs per vmapped batch: bounds the memory of one batch's envs

    def validate(self) -> "LeagueConfig":
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.pair_batch < 1:
            raise ValueError(f"pair_batch must be >= 1, got {self.pair_batch}")
        return self
