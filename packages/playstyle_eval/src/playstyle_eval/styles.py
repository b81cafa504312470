"""The named playstyles of the thesis (its Table 4.4) and the strongest team that shows each.

A team *shows* a style when the style's tag rule fired in at least `min_episode_share` of its
re-evaluation battles (the share a tag needs, `TagThresholds.min_episode_share`). For each
named style the table gives the team with the highest re-evaluated win rate among those that
show it, with its 95 % interval and cell. Where no team shows it, the row names the team in
whose battles the rule fired most often instead, marked as not shown, so that a designer
sees how far the repertoire is from the style and not only that it is missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import pandas as pd

from playstyle_eval.tags import TAG_LABELS

# Thesis Table 4.4, in its order. Focus fire and Retreat and re-engage are tags too, but not
# named playstyles there.
NAMED_STYLES = ("full_aggression", "mobile_ranged", "flanking_melee", "flanking_ranged",
                "single_unit_tanking")


@dataclass(frozen=True)
class StyleTeam:
    style: str  # the tag rule's name
    label: str
    shown: bool  # the rule fired in at least the tag's share of the team's battles
    cell: int  # the team's stored cell (its elite and GIF are named by it)
    played_cell: int
    share: float  # share of its battles in which the rule fired
    win_rate: float
    win_rate_low: float
    win_rate_high: float
    tags: str

    def win_rate_text(self) -> str:
        return (f"{100 * self.win_rate:.1f}% ({100 * self.win_rate_low:.1f}-"
                f"{100 * self.win_rate_high:.1f})")


def _share(row: dict, style: str) -> float:
    return float(row.get(f"tag_{style}", 0.0))


def style_teams(table: pd.DataFrame, min_episode_share: float) -> list[Optional[StyleTeam]]:
    """One entry per named style (NAMED_STYLES order) from a re-evaluation table; None for
    a style no re-evaluated team fired even once."""
    rows = table.to_dict("records")
    out: list[Optional[StyleTeam]] = []
    for style in NAMED_STYLES:
        showing = [r for r in rows if _share(r, style) >= min_episode_share]
        if showing:  # the strongest team that shows it; ties: higher fitness, lower cell
            best = min(showing, key=lambda r: (-r["win_rate"], -r["fitness"], r["cell"]))
        else:  # the nearest to showing it: the rule fired most often; ties as above
            fired = [r for r in rows if _share(r, style) > 0]
            if not fired:
                out.append(None)
                continue
            best = min(fired, key=lambda r: (-_share(r, style), -r["win_rate"], -r["fitness"],
                                             r["cell"]))
        out.append(StyleTeam(
            style=style, label=TAG_LABELS[style], shown=bool(showing), cell=int(best["cell"]),
            played_cell=int(best["played_cell"]), share=_share(best, style),
            win_rate=float(best["win_rate"]), win_rate_low=float(best["win_rate_low"]),
            win_rate_high=float(best["win_rate_high"]), tags=str(best["tags"])))
    return out
