"""The named playstyles table: the strongest team that shows each style, the nearest where
none does, in the CLI (`qd styles`) and the report."""

from __future__ import annotations

import pandas as pd
from typer.testing import CliRunner

from playstyle_eval.reevaluate import REEVALUATION_FILE, write_reevaluation
from playstyle_eval.report import build_report
from playstyle_eval.styles import NAMED_STYLES, style_teams
from playstyle_eval.tags import TAG_NAMES
from qd_cli.main import app


def _row(cell, win_rate, played_cell=None, fitness=None, tags="", **shares):
    row = {"cell": cell, "played_cell": cell if played_cell is None else played_cell,
           "stored_movement_share": 0.3, "stored_ally_spread": 0.4, "movement_share": 0.3,
           "ally_spread": 0.4, "stored_fitness": 2.0,
           "fitness": win_rate if fitness is None else fitness, "win_rate": win_rate,
           "win_rate_low": win_rate - 0.03, "win_rate_high": min(1.0, win_rate + 0.03),
           "episodes": 512, "tags": tags}
    row.update({f"tag_{n}": shares.get(n, 0.0) for n in TAG_NAMES})
    return row


TABLE = pd.DataFrame([
    # Full aggression: shown by cells 3 and 7; 7 is stronger, 3 fires more often.
    _row(3, 0.70, full_aggression=0.95, tags="Full aggression 95%"),
    _row(7, 0.90, played_cell=17, full_aggression=0.60, mobile_ranged=0.55,
         tags="Full aggression 60%, Mobile ranged units 55%"),
    # Mobile ranged units: 7 (0.90) and 9 (0.90, higher fitness) tie on win rate.
    _row(9, 0.90, fitness=2.5, mobile_ranged=0.80, tags="Mobile ranged units 80%"),
    # Flanking melee unit: shown by none; it fired most often in cell 5's battles.
    _row(5, 0.40, flanking_melee=0.30, single_unit_tanking=0.01),
    _row(6, 0.99, flanking_melee=0.10),
    # Flanking ranged unit and Single unit tanking: 5 is the only one with any tanking.
])


def test_each_style_gets_its_strongest_showing_team_or_the_nearest():
    teams = dict(zip(NAMED_STYLES, style_teams(TABLE, min_episode_share=0.5)))
    aggression = teams["full_aggression"]
    assert (aggression.cell, aggression.played_cell, aggression.shown) == (7, 17, True)
    assert aggression.share == 0.60 and aggression.win_rate_text() == "90.0% (87.0-93.0)"
    assert teams["mobile_ranged"].cell == 9  # the win-rate tie goes to the higher fitness
    melee = teams["flanking_melee"]
    assert (melee.cell, melee.shown, melee.share) == (5, False, 0.30)  # fired most, not strongest
    assert teams["flanking_ranged"] is None  # no battle of any team fired it
    tanking = teams["single_unit_tanking"]
    assert (tanking.cell, tanking.shown) == (5, False)
    # A lower share needed: cell 5 shows flanking, and cell 3 still loses to 7.
    looser = dict(zip(NAMED_STYLES, style_teams(TABLE, min_episode_share=0.25)))
    assert looser["flanking_melee"].shown and looser["flanking_melee"].cell == 5
    assert looser["full_aggression"].cell == 7


def test_qd_styles_prints_the_table_and_needs_a_reevaluation(tmp_path):
    missing = CliRunner().invoke(app, ["styles", str(tmp_path)])
    assert missing.exit_code == 2
    assert "qd reevaluate" in missing.output and "Traceback" not in missing.output
    write_reevaluation(TABLE, tmp_path / REEVALUATION_FILE)
    result = CliRunner().invoke(app, ["styles", str(tmp_path)])
    assert result.exit_code == 0, result.output
    lines = {line.split("│")[1].strip(): line for line in result.output.splitlines()
             if line.count("│") > 2}
    assert "90.0% (87.0-93.0)" in lines["Full aggression"] and " 17 " in lines["Full aggression"]
    assert "30% (not shown)" in lines["Flanking melee unit"]
    assert "never" in lines["Flanking ranged unit"]


def test_the_report_shows_each_styles_team_and_its_gif_or_how_to_render_it(tmp_path):
    write_reevaluation(TABLE, tmp_path / REEVALUATION_FILE)
    (tmp_path / "gifs").mkdir()
    (tmp_path / "gifs" / "cell_7.gif").write_bytes(b"GIF89a")
    page = build_report(tmp_path, page_dir=tmp_path)
    section = page[page.index("Named playstyles"):page.index("Explore:")]
    assert '<img src="gifs/cell_7.gif" alt="cell 7"' in section
    assert f"qd render {tmp_path} --cells 9" in section  # no GIF of cell 9 yet
    assert "the rule fired in no re-evaluated battle" in section  # flanking ranged
    assert section.count("shown by no team") == 2  # flanking melee and tanking
