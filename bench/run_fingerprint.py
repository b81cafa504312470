"""Print a fingerprint of every file a run directory holds, wall times and figures left out,
so that two runs of the same seed and config (before and after a change of the code) can be
compared file by file:

    python bench/run_fingerprint.py runs/a > a.txt
    python bench/run_fingerprint.py runs/b > b.txt
    diff a.txt b.txt      # no output: the same repertoire, metrics, tables and states

Safetensors files count by their tensors and their metadata, CSV files by their columns,
JSON files by their content; keys and columns that hold wall times, the run's own path and
figures (.png, .gif) are left out, as are growth's `grow_state.json` (wall times) and the
files' checksums (they cover the wall times too).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd
from safetensors import safe_open
from safetensors.numpy import load_file

# Keys and columns that hold wall times, or checksums over them.
TIMING_WORDS = ("wall", "time", "elapsed", "checksum", "sha256", "per_s")


def _timed(key: str) -> bool:
    return any(w in key for w in TIMING_WORDS)


def _without_times(value, root: str):
    if isinstance(value, dict):
        return {k: _without_times(v, root) for k, v in value.items() if not _timed(k)}
    if isinstance(value, list):
        return [_without_times(v, root) for v in value]
    if isinstance(value, str):
        try:
            inner = json.loads(value)
        except ValueError:
            return value.replace(root, "RUN")
        if isinstance(inner, (dict, list)):
            return _without_times(inner, root)
        return value.replace(root, "RUN")
    return value


def fingerprint(path: Path, root: str) -> str:
    h = hashlib.sha256()
    if path.suffix == ".csv":
        table = pd.read_csv(path)
        table = table[[c for c in table.columns if not _timed(c)]]
        h.update(table.to_csv(index=False).replace(root, "RUN").encode())
    elif path.suffix == ".json":
        h.update(json.dumps(_without_times(json.loads(path.read_text()), root),
                            sort_keys=True).encode())
    elif path.suffix == ".safetensors":
        tensors = load_file(str(path))
        for name in sorted(tensors):
            h.update(name.encode())
            h.update(np.ascontiguousarray(tensors[name]).tobytes())
        with safe_open(str(path), "np") as f:
            h.update(json.dumps(_without_times(f.metadata() or {}, root),
                                sort_keys=True).encode())
    else:
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    args = ap.parse_args()
    # Paths inside a run name the directory it was written to (and its neighbours, such as
    # a pipeline's pretrain/): the parent is what differs between two runs.
    root = str(args.run_dir.resolve().parent)
    for path in sorted(args.run_dir.rglob("*")):
        if (path.is_file() and path.suffix not in (".png", ".gif")
                and path.name != "grow_state.json"):
            print(fingerprint(path, root), path.relative_to(args.run_dir).as_posix())


if __name__ == "__main__":
    main()
