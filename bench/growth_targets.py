"""How far each growth seed moved toward its shaping target, and whether it reached its cell.

    uv run python bench/growth_targets.py RUN_DIR

Reads a `qd grow` run's round files only (`targets.csv`, `placement.csv`,
`seed_placement.csv`); it plays nothing. One line per target: the round, seed, target cell
and attempt; where its start team played on the round's placement battles; the shaping
target; where the trained seed played on the same battles, with its cell and win rate;
`moved`, the share of the way from the start to the shaping target the seed went (its
displacement projected on that line: 1 is the target, 0 the start, below 0 backwards);
and the strong cells (win rate at least the run's `strong_win_rate`) of the seed and its
path snapshots. Then, per attempt, how many targets were reached (the seed or a snapshot strong
in the target cell) and the median `moved` (docs/findings.md, "Growth: aiming further").
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from qd_core.config import GrowthConfig
from qd_core.growth import GROW_STATE_FILE


def read(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def descriptor_names(targets: list[dict]) -> list[str]:
    return [k[len("target_"):] for k in targets[0] if k.startswith("target_")
            and k != "target_cell"]


def outcomes(run: Path) -> list[dict]:
    """One dict per target of every finished round of the growth run in `run`."""
    rows, threshold = [], strong_win_rate(run)
    for rdir in sorted((run / "rounds").glob("round_*")):
        if not (rdir / "seed_placement.csv").is_file():
            continue  # a round that did not reach its MAP-Elites stage
        r = int(rdir.name.split("_")[1])
        targets = read(rdir / "targets.csv")
        names = descriptor_names(targets)
        placed = {p["label"]: p for p in read(rdir / "placement.csv")}
        seeds = read(rdir / "seed_placement.csv")
        for t in targets:
            i, cell = int(t["seed"]), int(t["target_cell"])
            start = np.array([float(placed[t["start"]][n]) for n in names])
            goal = np.array([float(t[f"target_{n}"]) for n in names])
            path = [s for s in seeds if s["label"] == f"round {r} seed {i}"
                    or s["label"].startswith(f"round {r} seed {i} at ")]
            end = next(s for s in path if s["label"] == f"round {r} seed {i}")
            where = np.array([float(end[n]) for n in names])
            line = goal - start
            moved = float(np.dot(where - start, line) / np.dot(line, line)) if line.any() \
                else float("nan")
            strong = sorted(strong_cells(path, threshold))
            rows.append(dict(round=r, seed=i, cell=cell, attempt=int(t["attempt"]),
                             start=start, goal=goal, end=where, end_cell=int(end["played_cell"]),
                             end_win_rate=float(end["win_rate"]), moved=moved, strong=strong,
                             reached=cell in strong))
    return rows


def strong_win_rate(run: Path) -> float:
    """The win rate that made a placed team strong in the growth run in `run`."""
    import json

    return GrowthConfig.from_dict(
        json.loads((run / GROW_STATE_FILE).read_text())["config"]).strong_win_rate


def strong_cells(rows: list[dict], line: float) -> set[int]:
    """The played cells where one of the placed teams `rows` wins `line` or more."""
    return {int(p["played_cell"]) for p in rows if float(p["win_rate"]) >= line}


def round_changes(run: Path) -> list[tuple[int, set[int], set[int]]]:
    """Per finished round: (round, strong cells it started MAP-Elites from, strong cells of
    the next placement), the next placement being the next round's or the run's own."""
    rdirs = [d for d in sorted((run / "rounds").glob("round_*"))
             if (d / "seed_placement.csv").is_file()]
    out, threshold = [], strong_win_rate(run)
    for i, rdir in enumerate(rdirs):
        following = rdirs[i + 1] if i + 1 < len(rdirs) else None
        nxt = (following / "placement.csv" if following is not None
               and (following / "placement.csv").is_file() else run / "placement.csv")
        if not nxt.is_file():
            continue
        started = read(rdir / "placement.csv") + read(rdir / "seed_placement.csv")
        out.append((int(rdir.name.split("_")[1]), strong_cells(started, threshold),
                    strong_cells(read(nxt), threshold)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a qd grow run directory")
    run = ap.parse_args().run
    rows = outcomes(run)
    if not rows:
        raise SystemExit("no finished round in that directory (is it a qd grow run?)")

    def pair(x) -> str:
        return "(" + ", ".join(f"{v:.2f}" for v in x) + ")"

    for x in rows:
        print(f"round {x['round']:2d} seed {x['seed']} cell {x['cell']:3d} attempt "
              f"{x['attempt']}: start {pair(x['start'])} target {pair(x['goal'])} end "
              f"{pair(x['end'])} cell {x['end_cell']} {100 * x['end_win_rate']:.0f} %, moved "
              f"{x['moved']:.2f}; strong in {x['strong'] or 'none'}"
              + (" (reached)" if x["reached"] else ""))
    for attempt in sorted({x["attempt"] for x in rows}):
        some = [x for x in rows if x["attempt"] == attempt]
        print(f"attempt {attempt}: {sum(x['reached'] for x in some)} of {len(some)} targets "
              f"reached, median moved {np.nanmedian([x['moved'] for x in some]):.2f}")
    print(f"all: {sum(x['reached'] for x in rows)} of {len(rows)} reached; strong cells "
          f"of the seeds and snapshots: {len({c for x in rows for c in x['strong']})}")
    for r, started, placed in round_changes(run):
        print(f"round {r:2d}: MAP-Elites from {len(started)} strong cells, then "
              f"{len(placed)}: gained {sorted(placed - started) or 'none'}, lost "
              f"{sorted(started - placed) or 'none'}")


if __name__ == "__main__":
    main()
