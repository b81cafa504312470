"""Policy checkpoints and resumable run states: safetensors files, tensors plus JSON
metadata. No pickle anywhere.

Policy metadata: format name and version, package version, scenario, TeamSpec sizes,
NetworkConfig and the full training config. Loading rebuilds the expected parameter tree from
the metadata and checks every tensor's name, shape and dtype against it.

A run state (`save_state` / `load_state`) is any pytree of arrays stored under its pytree
paths, with a JSON `info` dict in the metadata; loading fills a template of the expected
shapes, so a file from another config is refused rather than half-used.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from qmix_rl import __version__
from qmix_rl.config import NetworkConfig
from qmix_rl.env import TeamEnv, TeamSpec
from qmix_rl.networks import TeamNetworks, TeamParams

FORMAT = "qmix_rl.policy"
FORMAT_VERSION = 1
BUILTIN_PREFIX = "builtin:"
BUILTIN_DIR = Path(__file__).parent / "policies"


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, or does not fit what it is used for."""


def atomic_write(path: Path, write: Callable[[str], None]) -> None:
    """Have `write(tmp_path)` fill a temporary file in the same folder, then rename it over
    `path`: readers never see half a file, and a crash leaves the old one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        # mkstemp creates 0600; give the file the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


_SAFETENSORS_DTYPES = {
    "float64": "F64", "float32": "F32", "float16": "F16", "bfloat16": "BF16", "int64": "I64",
    "int32": "I32", "int16": "I16", "int8": "I8", "uint64": "U64", "uint32": "U32",
    "uint16": "U16", "uint8": "U8", "bool": "BOOL",
}


def write_safetensors(path: str, tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Write a safetensors file array by array, straight from each array's memory.

    The safetensors package builds the whole file's bytes first, which doubles a
    gigabyte-sized replay buffer at every checkpoint. The format is simple enough to stream:
    a little-endian u64 header length, a JSON header (dtype, shape and byte range of each
    tensor, plus string metadata) padded to 8 bytes, then the raw little-endian data."""
    header: dict[str, Any] = {"__metadata__": metadata}
    arrays, offset = [], 0
    for name in sorted(tensors):
        a = np.asarray(tensors[name])
        if not a.flags.c_contiguous:  # (np.ascontiguousarray would turn scalars into 1-d)
            a = a.copy(order="C")
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        header[name] = {"dtype": _SAFETENSORS_DTYPES[a.dtype.name], "shape": list(a.shape),
                        "data_offsets": [offset, offset + a.nbytes]}
        arrays.append(a)
        offset += a.nbytes
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for a in arrays:
            if a.nbytes:
                f.write(memoryview(a.reshape(-1).view(np.uint8)))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_csv(path: Path, columns: Sequence[str], rows: list[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def flatten_tree(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    flat = flatten_dict(jax.device_get(tree), sep="/")
    return {f"{prefix}/{k}": np.asarray(v) for k, v in flat.items()}


def params_to_tensors(params: TeamParams) -> dict[str, np.ndarray]:
    return {**flatten_tree(params.agent, "agent"), **flatten_tree(params.mixer, "mixer")}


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
    atomic_write_bytes(Path(path), st_save(params_to_tensors(params), metadata=metadata))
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


def resolve_policy_path(ref: str | Path) -> Path:
    """A checkpoint path, or `builtin:<name>` for a policy shipped with qmix_rl (a file, or a
    directory of seeds such as `builtin:2s3z_seeds`)."""
    ref = str(ref)
    if ref.startswith(BUILTIN_PREFIX):
        name = ref[len(BUILTIN_PREFIX):]
        path = BUILTIN_DIR / f"{name}.safetensors"
        if not path.exists() and name and (BUILTIN_DIR / name).is_dir():
            return BUILTIN_DIR / name
        if not path.exists():
            have = sorted([p.stem for p in BUILTIN_DIR.glob("*.safetensors")]
                          + [p.name for p in BUILTIN_DIR.iterdir()
                             if p.is_dir() and not p.name.startswith("__")])
            raise CheckpointError(
                f"no bundled policy {ref!r}; bundled policies: "
                f"{', '.join(BUILTIN_PREFIX + h for h in have) or 'none'}"
            )
        return path
    return Path(ref)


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
        raw = path.read_bytes()
        tensors = st_load(raw)
        from safetensors import safe_open  # metadata is only exposed through safe_open

        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"{str(path)!r} is not a readable policy checkpoint (damaged or another kind of "
            f"file): {e}. Re-create it with `qd pretrain` or pass another checkpoint."
        ) from None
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
    team_env = TeamEnv(spec.scenario)
    if team_env.spec != spec:
        raise CheckpointError(
            f"{str(path)!r} expects env sizes {spec.to_dict()} but this SMAX build gives "
            f"{team_env.spec.to_dict()}"
        )
    expected = params_to_tensors(TeamNetworks(spec, net).init(jax.random.PRNGKey(0)))
    expected_shapes = {k: (v.shape, v.dtype) for k, v in expected.items()}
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
    tensors = _flat_with_names(state)
    atomic_write(Path(path), lambda tmp: write_safetensors(tmp, tensors, meta))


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


def _unreadable(path: Path, e: Exception) -> CheckpointError:
    return CheckpointError(f"{str(path)!r} is not a readable run state (damaged?): {e}")


def read_state_info(path: Path, fmt: str, version: int) -> dict:
    """The `info` of a `save_state` file, without reading its arrays."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"run state file {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, UnicodeDecodeError) as e:
        raise _unreadable(path, e) from None
    return _state_info(path, meta, fmt, version)


def load_state(path: Path, template: Any, fmt: str, version: int) -> tuple[Any, dict]:
    """Fill `template` (a pytree of arrays or ShapeDtypeStructs) from a `save_state` file;
    returns (state as device arrays, info). Raises CheckpointError naming what does not fit.

    Leaf by leaf from the mapped file, each copied into a device array that the caller can
    donate, so a gigabyte buffer is in memory once, not as a numpy copy plus a device one."""
    info = read_state_info(path, fmt, version)
    path = Path(path)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    try:
        with safe_open(str(path), framework="numpy") as f:
            names = set(f.keys())
            for p, want in paths:
                name = jax.tree_util.keystr(p)
                got = f.get_tensor(name) if name in names else None
                if got is None or got.shape != tuple(want.shape) or got.dtype != want.dtype:
                    raise CheckpointError(
                        f"{str(path)!r} does not match this run's config at {name} (expected "
                        f"{tuple(want.shape)} {want.dtype}, found "
                        f"{None if got is None else (got.shape, got.dtype)})"
                    )
                leaves.append(jnp.array(got, copy=True))
                del got
    except CheckpointError:
        raise
    except (SafetensorError, OSError, ValueError, UnicodeDecodeError) as e:
        raise _unreadable(path, e) from None
    if len(names) != len(leaves):
        raise CheckpointError(f"{str(path)!r} holds arrays this run does not have")
    return jax.tree_util.tree_unflatten(treedef, leaves), info
