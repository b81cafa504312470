"""The repertoire file and the run-state checkpoint, both safetensors plus JSON metadata.

`repertoire.safetensors` (format "qd_core.repertoire", version 2), one row per grid cell:
  genotype/agent/...  genotype/mixer/...   each team's parameters, leading axis = cell
  fitness (C,)        eq 3.2 of the stored elite (with re-scoring, the env-weighted mean
                      of its scores); -inf for an empty cell
  descriptor (C, 2)   the stored elite's two descriptors (config's evolve.descriptors;
                      movement share and ally spread unless the run chose others)
  centroid (C, 2)     the cell's centre; cell index = col + columns * row (qd_core.grid)
metadata: format, format_version, package_version, scenario, spec, network, config (JSON),
sha256 (the checksum, see smax_runtime.fileio).

`run_state.safetensors` holds every array of the loop state (repertoire, emitter state with
its replay buffer, PRNG key) under its pytree path, and in its metadata the iteration and the
metrics rows so far. Loading checks every name, shape and dtype against a freshly built
template, so a file from another config is refused rather than half-used.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import jax
import numpy as np

from qd_core import __version__
from qd_core.config import DescriptorSpec, descriptor_specs
from qmix_rl.checkpoint import (
    CheckpointError, PolicyCheckpoint, check_format, load_state, params_to_tensors,
    read_state_info, save_policy, save_state, tensors_to_params,
)
from smax_runtime.fileio import FileFormatError, load_safetensors, save_safetensors
from qmix_rl.config import NetworkConfig
from smax_runtime.env import TeamSpec
from qmix_rl.networks import TeamParams

REPERTOIRE_FILE = "repertoire.safetensors"
RUN_STATE_FILE = "run_state.safetensors"
REPERTOIRE_FORMAT = "qd_core.repertoire"
RUN_STATE_FORMAT = "qd_core.run_state"
FORMAT_VERSION = 2  # 2: with a checksum (smax_runtime.fileio)


class RepertoireError(FileFormatError):
    """A repertoire or run-state file that is missing, damaged or from another setup."""


def _read(path: Path, kind: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    try:
        return load_safetensors(path, f"{kind} file")
    except FileFormatError as e:
        raise RepertoireError(str(e)) from None


def _check_format(path: Path, meta: dict, fmt: str) -> None:
    try:
        check_format(path, meta, fmt, FORMAT_VERSION)
    except CheckpointError as e:
        raise RepertoireError(str(e)) from None


@dataclass
class Repertoire:
    """A loaded repertoire: numpy arrays indexed by cell, plus what made them."""

    genotypes: TeamParams  # leaves (C, ...)
    fitness: np.ndarray
    descriptor: np.ndarray
    centroid: np.ndarray
    spec: TeamSpec
    network: NetworkConfig
    config: dict
    package_version: str
    path: Optional[Path] = None

    @property
    def descriptor_specs(self) -> tuple[DescriptorSpec, ...]:
        """The grid's two descriptors, as the run that made this repertoire chose them."""
        return descriptor_specs((self.config.get("evolve") or {}).get("descriptors"))

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(columns, rows): the bins of the grid's two descriptors (qd_core.grid)."""
        from qd_core.grid import grid_shape

        return grid_shape(self.descriptor_specs)

    @property
    def filled(self) -> np.ndarray:
        return np.isfinite(self.fitness)

    def cells(self) -> np.ndarray:
        """Indices of the filled cells, best first."""
        idx = np.flatnonzero(self.filled)
        return idx[np.argsort(-self.fitness[idx], kind="stable")]

    def elite(self, cell: int) -> TeamParams:
        if not 0 <= cell < len(self.fitness):
            raise RepertoireError(f"cell {cell} is outside the grid (0..{len(self.fitness) - 1})")
        if not self.filled[cell]:
            filled = ", ".join(str(c) for c in sorted(self.cells()))
            raise RepertoireError(f"cell {cell} is empty; filled cells: {filled or 'none'}")
        return jax.tree.map(lambda x: np.asarray(x[cell]), self.genotypes)


def save_repertoire(path: Path, repertoire, spec: TeamSpec, network: NetworkConfig,
                    config: dict) -> Path:
    """Write a QDax MapElitesRepertoire (or anything with the same fields) atomically."""
    genotypes = jax.device_get(repertoire.genotypes)
    tensors = {f"genotype/{k}": v for k, v in params_to_tensors(genotypes).items()}
    tensors["fitness"] = np.asarray(repertoire.fitnesses, np.float32).reshape(-1)
    tensors["descriptor"] = np.asarray(repertoire.descriptors, np.float32)
    tensors["centroid"] = np.asarray(repertoire.centroids, np.float32)
    meta = {
        "format": REPERTOIRE_FORMAT, "format_version": str(FORMAT_VERSION),
        "package_version": __version__, "scenario": spec.scenario,
        "spec": json.dumps(spec.to_dict()), "network": json.dumps(network.__dict__),
        "config": json.dumps(config),
    }
    save_safetensors(Path(path), tensors, meta)
    return Path(path)


def load_repertoire(path: str | Path) -> Repertoire:
    """Load `repertoire.safetensors`, given the file or the run directory holding it."""
    path = Path(path)
    if path.is_dir():
        path = path / REPERTOIRE_FILE
    tensors, meta = _read(path, "repertoire")
    _check_format(path, meta, REPERTOIRE_FORMAT)
    try:
        spec = TeamSpec(**json.loads(meta["spec"]))
        network = NetworkConfig(**json.loads(meta["network"]))
        config = json.loads(meta["config"])
        genotypes = tensors_to_params(
            {k[len("genotype/"):]: v for k, v in tensors.items() if k.startswith("genotype/")}
        )
        fitness, descriptor, centroid = (tensors[k] for k in ("fitness", "descriptor", "centroid"))
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise RepertoireError(f"{str(path)!r} is damaged: missing or bad entry {e}") from None
    cells = fitness.shape[0]
    if descriptor.shape != (cells, 2) or centroid.shape != (cells, 2) or any(
        x.shape[0] != cells for x in jax.tree.leaves(genotypes)
    ):
        raise RepertoireError(f"{str(path)!r} is damaged: arrays disagree on the number of cells")
    rep = Repertoire(genotypes, fitness, descriptor, centroid, spec, network, config,
                     meta.get("package_version", "?"), path)
    cols, rows = rep.grid_shape
    if cells != cols * rows:
        raise RepertoireError(f"{str(path)!r} is damaged: {cells} cells for a grid of {cols} x "
                              f"{rows} bins (its config's descriptors)")
    return rep


def elite_checkpoint(repertoire: Repertoire, cell: int) -> PolicyCheckpoint:
    """One elite as an in-memory policy checkpoint (what `export_elite` writes), for
    `qmix_rl.Policy(checkpoint, team)`; `extra` names its source, cell, fitness and
    descriptor."""
    extra = {
        "source": str(repertoire.path), "cell": int(cell),
        "fitness": float(repertoire.fitness[cell]),
        "descriptor": [float(x) for x in repertoire.descriptor[cell]],
    }
    return PolicyCheckpoint(repertoire.elite(cell), repertoire.spec, repertoire.network,
                            repertoire.config, extra, __version__, None)


def export_elite(repertoire: Repertoire, cell: int, out: Path) -> Path:
    """Write one elite as a standalone policy checkpoint that `qmix_rl.load_policy` reads."""
    ck = elite_checkpoint(repertoire, cell)
    return save_policy(Path(out), ck.params, ck.spec, ck.network, ck.config, ck.extra)


# --- run state --------------------------------------------------------------------------

def save_run_state(path: Path, state: Any, info: dict) -> None:
    """Write atomically, streamed (see qmix_rl.checkpoint.save_state)."""
    save_state(Path(path), state, RUN_STATE_FORMAT, FORMAT_VERSION, info)


def read_run_state_info(path: Path) -> dict:
    """The iteration, metrics and seeds of a run state, without reading its arrays."""
    try:
        return read_state_info(Path(path), RUN_STATE_FORMAT, FORMAT_VERSION)
    except CheckpointError as e:
        raise RepertoireError(str(e)) from None


def load_run_state(path: Path, template: Any) -> tuple[Any, dict]:
    """Fill `template` (a pytree of arrays or ShapeDtypeStructs) from the file."""
    try:
        return load_state(Path(path), template, RUN_STATE_FORMAT, FORMAT_VERSION)
    except CheckpointError as e:
        raise RepertoireError(str(e)) from None
