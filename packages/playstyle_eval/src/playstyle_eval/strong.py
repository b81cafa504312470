"""A run's strong teams as one directory of policies: the team of every cell where a
re-evaluated team plays and wins at least `min_win_rate` of its battles (the count
`qd reevaluate` prints), one per cell, the stronger kept.

The directory reads as a `qd seeds` one (`seed_<i>.safetensors`, in played-cell order), so
`qd evolve --seed-policy DIR` and `qd grow --init-policy DIR` start from it, and each file is
an ordinary policy checkpoint for `qmix_rl.load_policy`. `teams.csv` says which team each
file is: its stored and played cell, re-evaluated win rate with its 95 % interval,
descriptors and tags.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from qd_core.config import STRONG_WIN_RATE
from qd_core.repertoire import RepertoireError, elite_checkpoint, load_repertoire
from qmix_rl.checkpoint import save_policy
from smax_runtime.fileio import atomic_write_csv

from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation, table_descriptors
from playstyle_eval.summary import played_repertoire

TEAMS_FILE = "teams.csv"
# With the run's two descriptor columns after win_rate_high (`team_columns`).
TEAM_COLUMNS = ("seed", "file", "cell", "played_cell", "win_rate", "win_rate_low",
                "win_rate_high", "episodes", "tags")


def team_columns(descriptor_names) -> tuple[str, ...]:
    return (*TEAM_COLUMNS[:7], *descriptor_names, *TEAM_COLUMNS[7:])


def strong_teams(table: pd.DataFrame, min_win_rate: float = STRONG_WIN_RATE) -> pd.DataFrame:
    """The rows of a re-evaluation table that count as strong cells: one per played cell
    (the highest win rate), at `min_win_rate` or more, in played-cell order."""
    played = played_repertoire(table)
    return played[played["win_rate"] >= min_win_rate].sort_index()


def export_strong_teams(run_dir: Path, out: Path,
                        min_win_rate: float = STRONG_WIN_RATE) -> pd.DataFrame:
    """Write the strong teams of the run in `run_dir` (its repertoire and reevaluation.csv)
    into the new directory `out`; returns their rows. The directory appears whole or not
    at all (written beside it, then renamed); an existing `out` is replaced only once the
    new one is complete."""
    run_dir, out = Path(run_dir), Path(out)
    rep = load_repertoire(run_dir)
    path = run_dir / REEVALUATION_FILE
    if not path.is_file():
        raise RepertoireError(f"{run_dir} has no {REEVALUATION_FILE}; run `qd reevaluate "
                              f"{run_dir} --all-cells` first")
    table = read_reevaluation(path)
    columns = team_columns(table_descriptors(table))
    missing = {*columns[2:], "stored_fitness"} - set(table.columns)
    if missing:
        raise RepertoireError(f"{path} lacks {', '.join(sorted(missing))}; re-create it with "
                              f"`qd reevaluate {run_dir} --all-cells --overwrite`")
    teams = strong_teams(table, min_win_rate)
    if teams.empty:
        raise RepertoireError(f"no re-evaluated team of {run_dir} wins {100 * min_win_rate:g} % "
                              f"of its battles or more; lower --min-win-rate")
    cells = teams["cell"].to_numpy(int)
    # The table must describe this repertoire: an elite replaced since its re-evaluation
    # would be exported under another team's figures.
    if not np.allclose(teams["stored_fitness"].to_numpy(float), rep.fitness[cells], atol=1e-5):
        raise RepertoireError(f"{path} is older than the repertoire beside it; re-create it "
                              f"with `qd reevaluate {run_dir} --all-cells --overwrite`")
    partial = out.parent / f".{out.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    rows = []
    for i, r in enumerate(teams.to_dict("records")):
        ck = elite_checkpoint(rep, int(r["cell"]))
        name = f"seed_{i}.safetensors"
        extra = {**ck.extra, "played_cell": int(r["played_cell"]),
                 "win_rate": float(r["win_rate"]), "episodes": int(r["episodes"])}
        save_policy(partial / name, ck.params, ck.spec, ck.network, ck.config, extra)
        rows.append(dict(seed=i, file=name, **{c: r[c] for c in columns[2:]}))
    atomic_write_csv(partial / TEAMS_FILE, columns, rows)
    if out.exists():
        shutil.rmtree(out) if out.is_dir() else out.unlink()
    os.replace(partial, out)
    return pd.DataFrame(rows, columns=list(columns))
