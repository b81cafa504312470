"""The repertoire summary a designer reads: strong cells, their reach and their styles."""

from __future__ import annotations

import pandas as pd

from playstyle_eval.summary import NO_TAGS, summarize_repertoire, tag_set, win_rate_heatmap_png
from playstyle_eval.tags import TAG_LABELS, TAG_NAMES


def _row(cell, win_rate, **tags):
    row = {"cell": cell, "win_rate": win_rate, "tags": ""}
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
    assert line.startswith("4 strong cells (win rate >= 80%) of 6 re-evaluated")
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
