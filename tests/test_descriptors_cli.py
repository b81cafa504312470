"""A run over descriptors the user chose, with their ranges and bins (a grid of 4 x 3
cells), as a user runs it: evolve, resume (exactly: its search has Iso+LineDD offspring
only, so it also checks a run state without a replay buffer), re-evaluate, report."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from qd_cli.main import app
from qd_core.grid import cell_index

runner = CliRunner()
TINY = ["--hidden-size", "8", "--mixer-embed-dim", "8", "--mixer-hypernet-hidden", "8",
        "--num-envs", "4", "--batch-size", "2", "--pg-offspring", "0", "--random-init", "4",
        "--chunk-iterations", "2", "--checkpoint-every", "2"]
CHOSEN = "movement_share:4,melee_depth:-6:3:3"
SHAPE = (4, 3)


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


@pytest.fixture(scope="module")
def chosen_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("chosen") / "run"
    result = invoke("evolve", *TINY, "--descriptors", CHOSEN, "--total-steps", 2 * 2 * 4 * 100,
                    "--out", out)
    assert result.exit_code == 0, result.output
    assert ("grid over movement_share over [0, 1] in 4 bins, melee_depth over [-6, 3] in 3 "
            "bins") in " ".join(result.output.split())
    return out


@pytest.fixture(scope="module")
def resumed_run(chosen_run):
    """The chosen run extended from 2 to 4 iterations by `--resume`, its teams placed where
    they play at the end (placing them changes no iteration)."""
    changed = invoke("evolve", "--resume", chosen_run, "--descriptors",
                     "movement_share,ally_spread")
    assert changed.exit_code == 2
    assert "--descriptors cannot be changed on --resume" in " ".join(changed.output.split())
    more = invoke("evolve", "--resume", chosen_run, "--total-steps", 4 * 2 * 4 * 100,
                  "--placement-envs", 8)
    assert more.exit_code == 0, more.output
    return chosen_run, more


def test_the_run_records_its_descriptors_and_keeps_them_on_resume(resumed_run):
    from qd_core.repertoire import load_repertoire

    chosen_run, more = resumed_run
    rep = load_repertoire(chosen_run / "repertoire.safetensors")
    assert rep.grid_shape == SHAPE and rep.fitness.shape == (12,)
    assert "Placed where they play:" in more.output
    placed = pd.read_csv(chosen_run / "placement.csv")
    assert set(placed.columns) >= {"played_cell", "movement_share", "melee_depth"}
    assert placed["played_cell"].between(0, 11).all()  # the run's own 4 x 3 grid
    assert json.loads((chosen_run / "config.json").read_text())["evolve"]["descriptors"] == [
        {"name": "movement_share", "low": 0.0, "high": 1.0, "bins": 4},
        {"name": "melee_depth", "low": -6.0, "high": 3.0, "bins": 3}]


def test_a_search_without_pg_offspring_resumes_exactly(resumed_run, tmp_path):
    """Iso+LineDD offspring only (the `hour` preset's mix): no replay buffer in the run
    state, and the run stopped after 2 iterations and extended to 4 ends like one of 4."""
    from safetensors.numpy import load_file

    resumed, _ = resumed_run
    straight = tmp_path / "straight"
    result = invoke("evolve", *TINY, "--descriptors", CHOSEN, "--total-steps", 4 * 2 * 4 * 100,
                    "--placement-envs", 8, "--out", straight)
    assert result.exit_code == 0, result.output
    want, got = (load_file(str(d / "repertoire.safetensors")) for d in (straight, resumed))
    assert want.keys() == got.keys()
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    strip = lambda d: [line.rsplit(",", 1)[0] for line in (d / "metrics.csv").read_text().splitlines()]
    assert len(strip(resumed)) == 1 + 1 + 4 and strip(resumed) == strip(straight)
    assert (resumed / "placement.csv").read_text() == (straight / "placement.csv").read_text()
    state = load_file(str(resumed / "run_state.safetensors"))
    assert state and not [k for k in state if "buffer" in k]


def test_reevaluation_and_report_speak_of_the_chosen_descriptors(resumed_run):
    chosen_run, _ = resumed_run
    result = invoke("reevaluate", chosen_run, "--all-cells", "--num-envs", "16")
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "movement share, melee depth (stored)" in text
    assert "movement-share columns and" in text and "melee-depth rows" in text
    table = pd.read_csv(chosen_run / "reevaluation.csv", keep_default_na=False)
    assert {"melee_depth", "stored_melee_depth", "movement_share"} <= set(table.columns)
    assert "ally_spread" not in table.columns
    for r in table.to_dict("records"):  # each team where its re-evaluated descriptors put it
        played = jnp.array([r["movement_share"], r["melee_depth"]])
        assert r["played_cell"] == int(cell_index(played, SHAPE))
        # The grid's own bins: column = floor(4 x movement share), row = floor(3 x depth).
        col, row = (min(int(v * n), n - 1) for v, n in zip(played.tolist(), SHAPE))
        if all(abs(v * n - round(v * n)) > 1e-3 for v, n in zip(played.tolist(), SHAPE)):
            assert r["played_cell"] == col + 4 * row
        assert 0.0 <= r["melee_depth"] <= 1.0
    strong = [r for r in table.to_dict("records") if r["win_rate"] >= 0.8]
    summary = " ".join(result.output.split())
    cols = {int(r["played_cell"]) % 4 for r in strong}
    assert f"spanning {len(cols)} movement-share columns" in summary
    assert invoke("report", chosen_run).exit_code == 0
    page = (chosen_run / "report.html").read_text()
    assert "x: movement share (columns), y: melee depth (rows" in page
    assert "melee depth (stored)" in page
    assert "repeat(4, " in page and page.count('title="cell ') == 12  # the explorer's 4 x 3
    assert "cell index = column + 4 x row" in page


@pytest.mark.parametrize("args, message", [
    (["--descriptors", "movement_share,bogus"], "unknown descriptor 'bogus'"),
    (["--descriptors", "movement_share"], "exactly two descriptors"),
    (["--descriptors", "movement_share,melee_depth", "--pg-offspring", "1", "--pg-aim",
      "neighbours"], "default descriptors"),
])
def test_bad_descriptors_fail_cleanly_before_compiling(args, message, tmp_path):
    result = invoke("evolve", *args, "--out", tmp_path / "o")
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not (tmp_path / "o").exists()


def test_grow_takes_the_descriptors_too_and_refuses_unknown_ones(tmp_path):
    result = invoke("grow", "--descriptors", "melee_flank,bogus", "--out", tmp_path / "g")
    assert result.exit_code == 2, result.output
    assert "unknown descriptor 'bogus'" in " ".join(result.output.split())
    assert not (tmp_path / "g").exists()
    result = invoke("grow", "--aim-high", "melee_flank", "--out", tmp_path / "g")
    assert result.exit_code == 2 and "must be one of the run's descriptors" in result.output
    assert not (tmp_path / "g").exists()
