"""The repertoire summary a designer reads: strong cells, their reach and their styles."""

from __future__ import annotations

import pandas as pd

from playstyle_eval.summary import (
    NO_TAGS, played_repertoire, summarize_repertoire, tag_set, win_rate_heatmap_png,
)
from playstyle_eval.tags import TAG_LABELS, TAG_NAMES


def _row(cell, win_rate, played_cell=None, fitness=None, **tags):
    row = {"cell": cell, "played_cell": cell if played_cell is None else played_cell,
           "win_rate": win_rate, "fitness": win_rate if fitness is None else fitness,
           "tags": ""}
    row.update({f"tag_{n}": tags.get(n, 0.0) for n in TAG_NAMES})
    return row


FOCUS, AGGRESSION = "focus_fire", "full_aggression"


def test_counts_strong_cells_columns_rows_and_tag_sets_on_a_hand_built_table():
    assert {FOCUS, AGGRESSION} <= set(TAG_NAMES)
    table = pd.DataFrame([
        _row(32, 0.92, focus_fire=0.9),                       # col 2, row 3
        _row(33, 0.80, focus_fire=0.6),                       # col 3, row 3: the same style
        _row(57, 0.85, focus_fire=0.7, full_aggression=0.55),  # col 7, row 5
        _row(90, 0.99),                                       # col 0, row 9: no tag at all
        _row(41, 0.79, full_aggression=1.0),                  # just below: not strong
        _row(5, 0.10, focus_fire=1.0),
    ])
    s = summarize_repertoire(table)
    assert s.evaluated == 6
    assert s.strong_cells == (32, 33, 57, 90)
    assert s.columns == (0, 2, 3, 7)
    assert s.rows == (3, 5, 9)
    focus, aggression = TAG_LABELS[FOCUS], TAG_LABELS[AGGRESSION]
    both = tuple(TAG_LABELS[n] for n in TAG_NAMES if n in (FOCUS, AGGRESSION))
    assert set(s.tag_sets) == {(focus,), both, (NO_TAGS,)}
    assert aggression in both
    line = s.line()
    assert line.startswith("4 strong cells (win rate >= 80%, each team in the cell where it "
                           "plays; 4 by stored cell) of 6 re-evaluated")
    assert "4 movement-share columns and 3 spread rows, with 3 distinct tag sets" in line


def test_tag_sets_follow_the_episode_share_threshold():
    row = _row(0, 1.0, focus_fire=0.6)
    assert tag_set(row, 0.5) == (TAG_LABELS[FOCUS],)
    assert tag_set(row, 0.7) == (NO_TAGS,)
    strict = summarize_repertoire(pd.DataFrame([row]), min_episode_share=0.7)
    assert strict.tag_sets == ((NO_TAGS,),)


def test_no_strong_cell_and_the_heat_map_still_draw():
    table = pd.DataFrame([_row(12, 0.3), _row(13, 0.5)])
    s = summarize_repertoire(table)
    assert s.strong_cells == () and s.columns == () and s.tag_sets == ()
    assert "0 strong cells" in s.line() and "tag sets: none" in s.line()
    assert win_rate_heatmap_png(table, "t")[:8] == b"\x89PNG\r\n\x1a\n"


def test_each_elite_counts_in_the_cell_where_it_plays_and_one_team_per_cell():
    table = pd.DataFrame([
        _row(37, 0.85, played_cell=26, focus_fire=0.9),  # stored in 37, plays in 26
        _row(26, 0.82, played_cell=26),                  # 26's own elite, weaker: not counted
        _row(45, 0.90, played_cell=45, full_aggression=0.8),
        _row(46, 0.95, played_cell=56),                  # crosses a row boundary
        _row(12, 0.60, played_cell=55),                  # plays in 55, but weak
        _row(55, 0.40, played_cell=55),
    ])
    s = summarize_repertoire(table)
    assert s.strong_cells == (26, 45, 56)
    assert s.stored_strong_cells == (26, 37, 45, 46)
    assert s.columns == (5, 6) and s.rows == (2, 4, 5)
    # The kept team of cell 26 is the stronger one, so its tags are the ones counted.
    assert set(s.tag_sets) == {(TAG_LABELS[FOCUS],), (TAG_LABELS[AGGRESSION],), (NO_TAGS,)}
    assert "3 strong cells" in s.line() and "4 by stored cell" in s.line()
    kept = played_repertoire(table)
    assert kept.loc[26, "cell"] == 37 and kept.loc[55, "cell"] == 12
    assert sorted(kept.index) == [26, 45, 55, 56]


def test_a_win_rate_tie_in_one_cell_keeps_the_higher_fitness():
    table = pd.DataFrame([_row(3, 0.9, played_cell=4, fitness=2.1),
                          _row(4, 0.9, played_cell=4, fitness=2.4)])
    assert played_repertoire(table).loc[4, "cell"] == 4
