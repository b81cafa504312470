"""Policy checkpoints and resumable run states: safetensors files, tensors plus JSON
metadata and a checksum (written and checked by `smax_runtime.fileio`). No pickle anywhere.

Policy metadata: format name and version, package version, scenario, TeamSpec sizes,
NetworkConfig and the full training config. Loading rebuilds the expected parameter tree from
the metadata and checks every tensor's name, shape and dtype against it.

A run state (`save_state` / `load_state`) is any pytree of arrays stored under its pytree
paths, with a JSON `info` dict in the metadata; loading fills a template of the expected
shapes, so a file from another config is refused rather than half-used.
"""

from __future__ import annotations

import functools
import importlib.metadata
import importlib.util
import json
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from qmix_rl import __version__
from qmix_rl.config import NetworkConfig
from smax_runtime.env import TeamSpec, scenario_spec
from smax_runtime.fileio import (
    FileFormatError, SafetensorsReader, load_safetensors, read_metadata, save_safetensors,
)
from qmix_rl.networks import TeamNetworks, TeamParams

FORMAT = "qmix_rl.policy"
FORMAT_VERSION = 2  # 2: with a checksum (smax_runtime.fileio)
BUILTIN_PREFIX = "builtin:"
BUILTIN_DIR = Path(__file__).parent / "policies"  # the pretrained teams qmix_rl ships
# Other installed packages ship bundles too (qd_core ships shaped seed sets) and declare the
# package that holds them under this entry-point group, so that `builtin:` finds them without
# qmix_rl importing any package above it.
BUNDLE_ENTRY_POINTS = "playstyle_qd.bundles"


class CheckpointError(FileFormatError):
    """A checkpoint that is missing, damaged, or does not fit what it is used for."""


def _named_leaves(params: TeamParams) -> dict[str, Any]:
    """A policy's parameter leaves under their tensor names ("agent/...", "mixer/...")."""
    return {f"{part}/{k}": v for part in ("agent", "mixer")
            for k, v in flatten_dict(getattr(params, part), sep="/").items()}


def params_to_tensors(params: TeamParams) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in _named_leaves(jax.device_get(params)).items()}


@functools.lru_cache(maxsize=None)
def parameter_shapes(spec: TeamSpec, net: NetworkConfig) -> dict[str, tuple]:
    """Tensor name -> (shape, dtype) of a policy's parameters, as `params_to_tensors` names
    them. Traced once per sizes: initialising eagerly costs about half a second per
    checkpoint, and a run loads dozens of seeds."""
    tree = jax.eval_shape(TeamNetworks(spec, net).init, jax.random.PRNGKey(0))
    return {k: (tuple(v.shape), np.dtype(v.dtype)) for k, v in _named_leaves(tree).items()}


def tensors_to_params(tensors: dict[str, np.ndarray]) -> TeamParams:
    parts: dict[str, dict] = {"agent": {}, "mixer": {}}
    for name, value in tensors.items():
        head, rest = name.split("/", 1)
        parts[head][rest] = value
    return TeamParams(
        agent=unflatten_dict(parts["agent"], sep="/"),
        mixer=unflatten_dict(parts["mixer"], sep="/"),
    )


def save_policy(
    path: Path,
    params: TeamParams,
    spec: TeamSpec,
    network: NetworkConfig,
    config: Optional[dict[str, Any]] = None,
    extra: Optional[dict[str, Any]] = None,
) -> Path:
    """Write a policy checkpoint atomically; returns the path."""
    metadata = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "package_version": __version__,
        "scenario": spec.scenario,
        "spec": json.dumps(spec.to_dict()),
        "network": json.dumps(network.__dict__),
        "config": json.dumps(config or {}),
        "extra": json.dumps(extra or {}),
    }
    save_safetensors(Path(path), params_to_tensors(params), metadata)
    return Path(path)


class PolicyCheckpoint:
    """What a checkpoint file holds, checked."""

    def __init__(self, params, spec, network, config, extra, package_version, path):
        self.params: TeamParams = params
        self.spec: TeamSpec = spec
        self.network: NetworkConfig = network
        self.config: dict = config
        self.extra: dict = extra
        self.package_version: str = package_version
        self.path: Path = path


@functools.lru_cache(maxsize=1)
def bundle_dirs() -> tuple[Path, ...]:
    """The directories `builtin:<name>` looks in: qmix_rl's own, then each package declared
    under the `playstyle_qd.bundles` entry-point group, in name order."""
    dirs = [BUILTIN_DIR]
    for entry in sorted(importlib.metadata.entry_points(group=BUNDLE_ENTRY_POINTS),
                        key=lambda e: e.name):
        spec = importlib.util.find_spec(entry.value)
        if spec is not None and spec.submodule_search_locations:
            dirs.extend(Path(d) for d in spec.submodule_search_locations)
    return tuple(dirs)


def bundled_names() -> list[str]:
    """Every `builtin:` reference there is: the bundles' policy files and seed directories."""
    names = set()
    for d in bundle_dirs():
        names.update(p.stem for p in d.glob("*.safetensors"))
        names.update(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith("__"))
    return sorted(BUILTIN_PREFIX + n for n in names)


def resolve_policy_path(ref: str | Path) -> Path:
    """A checkpoint path, or `builtin:<name>` for a bundled policy (a file, or a directory of
    seeds such as `builtin:2s3z_seeds`), the first bundle directory that has it."""
    ref = str(ref)
    if not ref.startswith(BUILTIN_PREFIX):
        return Path(ref)
    name = ref[len(BUILTIN_PREFIX):]
    for d in bundle_dirs() if name else ():
        if (d / f"{name}.safetensors").exists():
            return d / f"{name}.safetensors"
        if (d / name).is_dir():
            return d / name
    raise CheckpointError(f"no bundled policy {ref!r}; bundled policies: "
                          f"{', '.join(bundled_names()) or 'none'}")


def policy_files(ref: str | Path) -> list[Path]:
    """The checkpoints a reference names: `builtin:<name>` or a file is one; a directory is
    its `policy.safetensors` (a `qd pretrain` run) or else its `seed_<i>.safetensors` in
    index order (a `qd seeds` run)."""
    path = resolve_policy_path(ref)
    if not path.is_dir():
        return [path]
    if (path / "policy.safetensors").is_file():
        return [path / "policy.safetensors"]
    seeds = sorted(path.glob("seed_*.safetensors"),
                   key=lambda p: (len(p.stem), p.stem))  # seed_2 before seed_10
    if not seeds:
        raise CheckpointError(
            f"directory {str(path)!r} holds no policy: expected policy.safetensors (a `qd "
            f"pretrain` run) or seed_<i>.safetensors (a `qd seeds` run)")
    return seeds


def load_policy_checkpoint(
    ref: str | Path,
    scenario: Optional[str] = None,
    network: Optional[NetworkConfig] = None,
) -> PolicyCheckpoint:
    """Load and check a checkpoint. `scenario`/`network`, when given, must match it."""
    path = resolve_policy_path(ref)
    if not path.is_file():
        raise CheckpointError(f"policy checkpoint {str(path)!r} does not exist")
    try:
        tensors, meta = load_safetensors(path, "policy checkpoint")
    except FileFormatError as e:
        raise CheckpointError(
            f"{e}. Make it again (`qd pretrain`, `qd export-elite`) or pass another "
            f"checkpoint") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"{str(path)!r} is not a qmix_rl policy checkpoint (format {meta.get('format')!r})"
        )
    if int(meta.get("format_version", -1)) != FORMAT_VERSION:
        raise CheckpointError(
            f"{str(path)!r} has checkpoint format version {meta.get('format_version')}; "
            f"this qmix_rl reads version {FORMAT_VERSION}"
        )
    try:
        spec = TeamSpec(**json.loads(meta["spec"]))
        net = NetworkConfig(**json.loads(meta["network"]))
        config = json.loads(meta.get("config", "{}"))
        extra = json.loads(meta.get("extra", "{}"))
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{str(path)!r} has damaged metadata: {e}") from None
    if scenario is not None and spec.scenario != scenario:
        raise CheckpointError(
            f"{str(path)!r} was trained on scenario {spec.scenario!r}, not {scenario!r}; "
            f"use a checkpoint of {scenario!r} or run on --scenario {spec.scenario}"
        )
    if network is not None and net != network:
        raise CheckpointError(
            f"{str(path)!r} has network sizes {net.__dict__}, which differ from the "
            f"requested {network.__dict__}"
        )
    built = scenario_spec(spec.scenario)
    if built != spec:
        raise CheckpointError(
            f"{str(path)!r} expects env sizes {spec.to_dict()} but this SMAX build gives "
            f"{built.to_dict()}"
        )
    expected_shapes = parameter_shapes(spec, net)
    got_shapes = {k: (v.shape, v.dtype) for k, v in tensors.items()}
    if expected_shapes != got_shapes:
        missing = sorted(set(expected_shapes) - set(got_shapes))
        wrong = sorted(k for k in got_shapes if expected_shapes.get(k) != got_shapes[k])
        raise CheckpointError(
            f"{str(path)!r} does not hold the parameters its metadata describes "
            f"(missing: {missing[:5]}, unexpected or mis-shaped: {wrong[:5]})"
        )
    return PolicyCheckpoint(
        tensors_to_params(tensors), spec, net, config, extra, meta.get("package_version"), path
    )


# --- run states ---------------------------------------------------------------------------

def _flat_with_names(tree: Any) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def save_state(path: Path, state: Any, fmt: str, version: int, info: dict) -> None:
    """Write the pytree `state` and the JSON-able `info` atomically, streaming the arrays to
    the temporary file: replay buffers are gigabytes at the thesis sizes, and building the
    file in memory first would double them."""
    meta = {"format": fmt, "format_version": str(version), "package_version": __version__,
            "info": json.dumps(info)}
    save_safetensors(Path(path), _flat_with_names(state), meta)


def check_format(path: Path, meta: dict, fmt: str, version: int) -> None:
    """Raise CheckpointError unless a file's metadata names format `fmt`, version `version`."""
    if meta.get("format") != fmt:
        raise CheckpointError(f"{str(path)!r} is not a {fmt} file (format {meta.get('format')!r})")
    if meta.get("format_version") != str(version):
        raise CheckpointError(
            f"{str(path)!r} has format version {meta.get('format_version')}; this version "
            f"reads version {version}"
        )


def _state_info(path: Path, meta: dict, fmt: str, version: int) -> dict:
    check_format(path, meta, fmt, version)
    try:
        return json.loads(meta["info"])
    except (KeyError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{str(path)!r} has damaged metadata: {e}") from None


def read_state_info(path: Path, fmt: str, version: int) -> dict:
    """The `info` of a `save_state` file, without reading its arrays (nor checking them)."""
    try:
        meta = read_metadata(Path(path), "run state")
    except FileFormatError as e:
        raise CheckpointError(str(e)) from None
    return _state_info(Path(path), meta, fmt, version)


def load_state(path: Path, template: Any, fmt: str, version: int) -> tuple[Any, dict]:
    """Fill `template` (a pytree of arrays or ShapeDtypeStructs) from a `save_state` file;
    returns (state as device arrays, info). Raises CheckpointError naming what does not fit,
    or that the file does not match its checksum.

    Leaf by leaf from the mapped file, each copied into a device array that the caller can
    donate, so a gigabyte buffer is in memory once, not as a numpy copy plus a device one."""
    info = read_state_info(path, fmt, version)
    path = Path(path)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    try:
        with SafetensorsReader(path, "run state") as f:
            names = set(f.names)
            for p, want in paths:
                name = jax.tree_util.keystr(p)
                got = f.get(name) if name in names else None
                if got is None or got.shape != tuple(want.shape) or got.dtype != want.dtype:
                    raise CheckpointError(
                        f"{str(path)!r} does not match this run's config at {name} (expected "
                        f"{tuple(want.shape)} {want.dtype}, found "
                        f"{None if got is None else (got.shape, got.dtype)})"
                    )
                leaves.append(jnp.array(got, copy=True))
                del got
            if len(names) != len(leaves):
                raise CheckpointError(f"{str(path)!r} holds arrays this run does not have")
            f.verify()
    except CheckpointError:
        raise
    except FileFormatError as e:
        raise CheckpointError(str(e)) from None
    return jax.tree_util.tree_unflatten(treedef, leaves), info
