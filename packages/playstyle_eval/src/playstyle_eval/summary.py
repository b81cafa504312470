"""A repertoire as its user judges it: which cells hold teams that really win, how far over
the grid they reach, and how many different playstyles they show.

"Strong" reads the re-evaluated win rate (fresh envs, `qd reevaluate`), never the stored
16-env fitness, which is the luckiest of the many estimates a cell has seen. A cell is
counted where its team *plays*: the cell of the descriptors measured on the re-evaluation's
own episodes (`played_cell`), not the stored cell, which the same luck chose. Two elites
that play in one cell are one team of that cell, the one with the higher win rate. The
stored-cell count stays beside it, as the figure a reader of QDax's own metrics knows.
Playstyles are compared as sets of tag names, so "Focus fire 92%" and "Focus fire 81%" are
one style.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from playstyle_eval.reevaluate import table_descriptors
from playstyle_eval.tags import TAG_LABELS, TAG_NAMES
from qd_core.config import STRONG_WIN_RATE
from qd_core.descriptors import descriptor_label
from qd_core.grid import GRID_SHAPE, GridShape

NO_TAGS = "(no tag)"
WIN_RATE_HEATMAP_FILE = "winrate_heatmap.png"


@dataclass(frozen=True)
class RepertoireSummary:
    evaluated: int  # re-evaluated elites
    strong_cells: tuple[int, ...]  # cells where a strong team plays
    columns: tuple[int, ...]  # first-descriptor columns the strong cells span
    rows: tuple[int, ...]  # second-descriptor rows the strong cells span
    tag_sets: tuple[tuple[str, ...], ...]  # distinct tag sets of the strong cells' teams
    stored_strong_cells: tuple[int, ...] = ()  # strong elites by their stored cell
    strong_win_rate: float = STRONG_WIN_RATE
    axes: tuple[str, str] = ("movement-share", "spread")  # what columns and rows measure

    def line(self) -> str:
        """One line for the CLI and the report."""
        styles = " | ".join(" + ".join(s) for s in self.tag_sets) or "none"
        return (f"{len(self.strong_cells)} strong cells (win rate >= "
                f"{100 * self.strong_win_rate:.0f}%, each team in the cell where it plays; "
                f"{len(self.stored_strong_cells)} by stored cell) of {self.evaluated} "
                f"re-evaluated, spanning {len(self.columns)} {self.axes[0]} columns and "
                f"{len(self.rows)} {self.axes[1]} rows, with {len(self.tag_sets)} distinct tag sets: "
                f"{styles}")


def tag_set(row: dict, min_episode_share: float) -> tuple[str, ...]:
    """The tag names an elite carries (rules that fired in at least `min_episode_share` of
    its episodes), in the fixed rule order; (NO_TAGS,) when none does."""
    names = tuple(TAG_LABELS[n] for n in TAG_NAMES
                  if float(row.get(f"tag_{n}", 0.0)) >= min_episode_share)
    return names or (NO_TAGS,)


def played_repertoire(table: pd.DataFrame) -> pd.DataFrame:
    """The repertoire as its teams play: one row per `played_cell`, the elite with the
    highest re-evaluated win rate there (ties: the higher re-evaluated fitness, then the
    lower stored cell), indexed by played cell."""
    ranked = table.sort_values(["played_cell", "win_rate", "fitness", "cell"],
                               ascending=[True, False, False, True], kind="stable")
    return ranked.drop_duplicates("played_cell").set_index("played_cell", drop=False)


def summarize_repertoire(table: pd.DataFrame, min_episode_share: float = 0.5,
                         strong_win_rate: float = STRONG_WIN_RATE,
                         shape: GridShape = GRID_SHAPE) -> RepertoireSummary:
    """Summarise a re-evaluation table (`reevaluate`'s rows: cell, played_cell, win_rate,
    fitness, tag_<rule>) of a grid of `shape`, counting each team in the cell where it
    plays."""
    cols = shape[0]
    played = played_repertoire(table).to_dict("records")
    strong_rows = [r for r in played if float(r["win_rate"]) >= strong_win_rate]
    strong = sorted(int(r["played_cell"]) for r in strong_rows)
    stored = sorted(int(r["cell"]) for r in table.to_dict("records")
                    if float(r["win_rate"]) >= strong_win_rate)
    return RepertoireSummary(
        evaluated=len(table),
        strong_cells=tuple(strong),
        columns=tuple(sorted({c % cols for c in strong})),
        rows=tuple(sorted({c // cols for c in strong})),
        tag_sets=tuple(sorted({tag_set(r, min_episode_share) for r in strong_rows})),
        stored_strong_cells=tuple(stored),
        strong_win_rate=strong_win_rate,
        axes=summary_axes(table_descriptors(table)),
    )


def summary_axes(names) -> tuple[str, str]:
    """How the summary line names the grid's columns and rows (the thesis' two for a table
    that names no descriptors)."""
    if len(names) != 2:
        names = ["movement_share", "ally_spread"]
    short = {"movement_share": "movement-share", "ally_spread": "spread"}
    x, y = (short.get(n, descriptor_label(n).replace(" ", "-")) for n in names)
    return x, y


def win_rate_heatmap_png(table: pd.DataFrame, title: str,
                         shape: GridShape = GRID_SHAPE) -> bytes:
    """The re-evaluated win rate per cell where the teams play (`played_repertoire`) on a
    grid of `shape`, as a PNG; cells where no re-evaluated team plays stay grey."""
    from qd_core.plots import figure_png, grid_figure, named_axes

    values = np.full(shape[0] * shape[1], np.nan)
    for r in played_repertoire(table).to_dict("records"):
        values[int(r["played_cell"])] = 100 * float(r["win_rate"])
    return figure_png(grid_figure(values, title, vmin=0.0, vmax=100.0, value_format="{:.0f}%",
                                  colorbar_label="re-evaluated win rate (%)", dark_below=70.0,
                                  axes=named_axes(table_descriptors(table)), shape=shape))
