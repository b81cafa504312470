"""A repertoire as its user judges it: which cells hold teams that really win, how far over
the grid they reach, and how many different playstyles they show.

"Strong" reads the re-evaluated win rate (fresh envs, `qd reevaluate`), never the stored
16-env fitness, which is the luckiest of the many estimates a cell has seen. Playstyles are
compared as sets of tag names, so "Focus fire 92%" and "Focus fire 81%" are one style.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from playstyle_eval.tags import TAG_LABELS, TAG_NAMES
from qd_core.grid import GRID_SHAPE

STRONG_WIN_RATE = 0.8  # a re-evaluated win rate at least this makes a cell strong
NO_TAGS = "(no tag)"
WIN_RATE_HEATMAP_FILE = "winrate_heatmap.png"


@dataclass(frozen=True)
class RepertoireSummary:
    evaluated: int  # re-evaluated cells
    strong_cells: tuple[int, ...]
    columns: tuple[int, ...]  # movement-share columns the strong cells span
    rows: tuple[int, ...]  # ally-spread rows the strong cells span
    tag_sets: tuple[tuple[str, ...], ...]  # distinct tag sets of the strong cells
    strong_win_rate: float = STRONG_WIN_RATE

    def line(self) -> str:
        """One line for the CLI and the report."""
        styles = " | ".join(" + ".join(s) for s in self.tag_sets) or "none"
        return (f"{len(self.strong_cells)} strong cells (win rate >= "
                f"{100 * self.strong_win_rate:.0f}%) of {self.evaluated} re-evaluated, spanning "
                f"{len(self.columns)} movement-share columns and {len(self.rows)} spread rows, "
                f"with {len(self.tag_sets)} distinct tag sets: {styles}")


def tag_set(row: dict, min_episode_share: float) -> tuple[str, ...]:
    """The tag names an elite carries (rules that fired in at least `min_episode_share` of
    its episodes), in the fixed rule order; (NO_TAGS,) when none does."""
    names = tuple(TAG_LABELS[n] for n in TAG_NAMES
                  if float(row.get(f"tag_{n}", 0.0)) >= min_episode_share)
    return names or (NO_TAGS,)


def summarize_repertoire(table: pd.DataFrame, min_episode_share: float = 0.5,
                         strong_win_rate: float = STRONG_WIN_RATE) -> RepertoireSummary:
    """Summarise a re-evaluation table (`reevaluate`'s rows: cell, win_rate, tag_<rule>)."""
    cols = GRID_SHAPE[1]
    records = table.to_dict("records")
    strong = sorted(int(r["cell"]) for r in records if float(r["win_rate"]) >= strong_win_rate)
    sets = {tag_set(r, min_episode_share) for r in records
            if float(r["win_rate"]) >= strong_win_rate}
    return RepertoireSummary(
        evaluated=len(records),
        strong_cells=tuple(strong),
        columns=tuple(sorted({c % cols for c in strong})),
        rows=tuple(sorted({c // cols for c in strong})),
        tag_sets=tuple(sorted(sets)),
        strong_win_rate=strong_win_rate,
    )


def win_rate_heatmap_png(table: pd.DataFrame, title: str) -> bytes:
    """The re-evaluated win rate per cell as a PNG; cells not re-evaluated stay grey."""
    from qd_core.plots import figure_png, grid_figure

    values = np.full(GRID_SHAPE[0] * GRID_SHAPE[1], np.nan)
    for r in table.to_dict("records"):
        values[int(r["cell"])] = 100 * float(r["win_rate"])
    return figure_png(grid_figure(values, title, vmin=0.0, vmax=100.0, value_format="{:.0f}%",
                                  colorbar_label="re-evaluated win rate (%)", dark_below=70.0))
