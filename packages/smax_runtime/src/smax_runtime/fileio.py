"""Files every package writes: atomic writes, and safetensors files with a checksum.

Every file is written to a temporary file in the target folder and renamed over the target,
so a reader never sees half a file and a crash leaves the old one.

Every safetensors file carries, in its string metadata, a SHA-256 digest (`sha256`) of its
other metadata and of every tensor's name, dtype, shape and bytes. Readers recompute it, so
a flipped bit anywhere in the weights or the metadata is refused instead of used.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from safetensors import SafetensorError, safe_open

DIGEST_KEY = "sha256"


class FileFormatError(ValueError):
    """A file that is missing, unreadable, damaged, or of another kind than expected."""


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


# --- safetensors with a digest ------------------------------------------------------------

_SAFETENSORS_DTYPES = {
    "float64": "F64", "float32": "F32", "float16": "F16", "bfloat16": "BF16", "int64": "I64",
    "int32": "I32", "int16": "I16", "int8": "I8", "uint64": "U64", "uint32": "U32",
    "uint16": "U16", "uint8": "U8", "bool": "BOOL",
}


def _le_contiguous(a: Any) -> np.ndarray:
    a = np.asarray(a)
    if not a.flags.c_contiguous:  # (np.ascontiguousarray would turn scalars into 1-d)
        a = a.copy(order="C")
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return a


def tensor_digest(name: str, a: np.ndarray) -> bytes:
    """SHA-256 of one tensor's name, dtype, shape and little-endian bytes."""
    h = hashlib.sha256(json.dumps([name, a.dtype.name, list(a.shape)]).encode())
    if a.nbytes:
        h.update(memoryview(a.reshape(-1).view(np.uint8)))
    return h.digest()


def file_digest(metadata: dict[str, str], tensor_digests: Iterable[tuple[str, bytes]]) -> str:
    """The file's digest: its metadata (less the digest itself), then each tensor's digest in
    name order. Per-tensor digests let a reader check tensors in any order, one at a time."""
    meta = {k: v for k, v in metadata.items() if k != DIGEST_KEY}
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for _, d in sorted(tensor_digests):
        h.update(d)
    return h.hexdigest()


def write_safetensors(path: str, tensors: dict[str, Any], metadata: dict[str, str]) -> None:
    """Write a safetensors file, with its digest in the metadata, array by array straight
    from each array's memory.

    The safetensors package builds the whole file's bytes first, which doubles a
    gigabyte-sized replay buffer at every checkpoint. The format is simple enough to stream:
    a little-endian u64 header length, a JSON header (dtype, shape and byte range of each
    tensor, plus string metadata) padded to 8 bytes, then the raw little-endian data."""
    arrays = {name: _le_contiguous(tensors[name]) for name in sorted(tensors)}
    metadata = {k: v for k, v in metadata.items() if k != DIGEST_KEY}
    metadata[DIGEST_KEY] = file_digest(
        metadata, ((n, tensor_digest(n, a)) for n, a in arrays.items()))
    header: dict[str, Any] = {"__metadata__": metadata}
    offset = 0
    for name, a in arrays.items():
        header[name] = {"dtype": _SAFETENSORS_DTYPES[a.dtype.name], "shape": list(a.shape),
                        "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for a in arrays.values():
            if a.nbytes:
                f.write(memoryview(a.reshape(-1).view(np.uint8)))


def save_safetensors(path: Path, tensors: dict[str, Any], metadata: dict[str, str]) -> None:
    """`write_safetensors`, atomically."""
    atomic_write(Path(path), lambda tmp: write_safetensors(tmp, tensors, metadata))


def _damaged(path: Path, what: str, e: Exception) -> FileFormatError:
    return FileFormatError(f"{str(path)!r} is not a readable {what} (damaged or another kind "
                           f"of file): {e}")


def read_metadata(path: Path, what: str = "file") -> dict[str, str]:
    """A safetensors file's string metadata, without reading its tensors (unchecked)."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{what} {str(path)!r} does not exist")
    try:
        with safe_open(str(path), framework="numpy") as f:
            return f.metadata() or {}
    except (SafetensorError, OSError, ValueError, UnicodeDecodeError) as e:
        raise _damaged(path, what, e) from None


class SafetensorsReader:
    """Tensors of a safetensors file, read one at a time from the mapped file; `verify()`
    after reading them all checks the file's digest. Use as a context manager."""

    def __init__(self, path: Path, what: str = "file"):
        self.path, self.what = Path(path), what
        self._digests: dict[str, bytes] = {}

    def __enter__(self) -> "SafetensorsReader":
        if not self.path.is_file():
            raise FileFormatError(f"{self.what} {str(self.path)!r} does not exist")
        try:
            self._file = safe_open(str(self.path), framework="numpy").__enter__()
            self.names = list(self._file.keys())
            self.metadata = self._file.metadata() or {}
        except (SafetensorError, OSError, ValueError, UnicodeDecodeError) as e:
            raise _damaged(self.path, self.what, e) from None
        if DIGEST_KEY not in self.metadata:
            self._file.__exit__(None, None, None)
            raise FileFormatError(
                f"{str(self.path)!r} carries no checksum, so its contents cannot be trusted; "
                f"it was written by an older version or by another tool. Re-create it")
        return self

    def __exit__(self, *exc) -> None:
        self._file.__exit__(*exc)

    def get(self, name: str) -> np.ndarray:
        try:
            a = self._file.get_tensor(name)
        except (SafetensorError, OSError, ValueError) as e:
            raise _damaged(self.path, self.what, e) from None
        self._digests[name] = tensor_digest(name, _le_contiguous(a))
        return a

    def verify(self) -> None:
        for name in set(self.names) - set(self._digests):
            self.get(name)
        if file_digest(self.metadata, self._digests.items()) != self.metadata[DIGEST_KEY]:
            raise FileFormatError(
                f"{str(self.path)!r} is damaged: its contents do not match the checksum it was "
                f"written with (a changed or corrupted byte); re-create or re-copy it")


def load_safetensors(path: Path, what: str = "file") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """All tensors and the metadata of a safetensors file, digest checked."""
    with SafetensorsReader(path, what) as r:
        tensors = {name: r.get(name) for name in r.names}
        r.verify()
    return tensors, r.metadata
