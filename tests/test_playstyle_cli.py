"""qd reevaluate / render / report / run as a user runs them: files, messages, exit codes."""

from __future__ import annotations

import json
import re
import shutil

import imageio.v3 as iio
import jax
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from qd_cli.main import app
from qd_cli.run_cmd import bundled_presets

runner = CliRunner()
# The same sizes as tests/test_reevaluate.py, so the compiled re-evaluation is shared.
REEVAL = ["--num-envs", "32", "--elite-batch", "2"]


@pytest.fixture()
def run_dir(builtin_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(builtin_run, out)
    return out


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def test_reevaluate_writes_the_table_and_refuses_to_overwrite(run_dir):
    result = invoke("reevaluate", run_dir, *REEVAL, "--cells", "32,5,77")
    assert result.exit_code == 0, result.output
    table = pd.read_csv(run_dir / "reevaluation.csv", keep_default_na=False)
    assert table["cell"].tolist() == [32, 5, 77]
    assert (table["episodes"] == 32).all()
    assert "Re-evaluated elites" in result.output and "95% CI" in result.output
    again = invoke("reevaluate", run_dir, *REEVAL)
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert invoke("reevaluate", run_dir, *REEVAL, "--overwrite").exit_code == 0
    # The default threshold 2.0 keeps the two elites stored above it.
    assert pd.read_csv(run_dir / "reevaluation.csv")["cell"].tolist() == [32, 5]


def test_reevaluate_all_covers_every_filled_cell_and_summarises(run_dir):
    result = invoke("reevaluate", run_dir, *REEVAL, "--all-cells")
    assert result.exit_code == 0, result.output
    table = pd.read_csv(run_dir / "reevaluation.csv", keep_default_na=False)
    assert sorted(table["cell"]) == [5, 32, 77]  # every filled cell, whatever its fitness
    assert (run_dir / "winrate_heatmap.png").read_bytes()[:4] == b"\x89PNG"
    stored = int((table["win_rate"] >= 0.8).sum())
    played = table[table["win_rate"] >= 0.8]["played_cell"].nunique()
    assert (f"{played} strong cells (win rate >= 80%, each team in the cell where it plays; "
            f"{stored} by stored cell) of 3 re-evaluated") in " ".join(result.output.split())
    both = invoke("reevaluate", run_dir, *REEVAL, "--all-cells", "--top", "2", "--overwrite")
    assert both.exit_code == 2 and "drop --top / --cells" in both.output


def test_export_strong_writes_one_team_per_played_cell_that_seeds_read(run_dir, tmp_path):
    """Every strong team, one per cell where the re-evaluated teams play, as a directory
    that --seed-policy reads; each file is its cell's elite, and teams.csv says which."""
    from qd_core.repertoire import load_repertoire
    from qd_core.run import load_seed_policies

    out = tmp_path / "strong"
    missing = invoke("export-elite", run_dir, "--strong", "--out", out)
    assert missing.exit_code == 2 and "qd reevaluate" in missing.output and not out.exists()
    assert invoke("reevaluate", run_dir, *REEVAL, "--all-cells").exit_code == 0
    table = pd.read_csv(run_dir / "reevaluation.csv", keep_default_na=False)
    result = invoke("export-elite", run_dir, "--strong", "--min-win-rate", "0", "--out", out)
    assert result.exit_code == 0, result.output
    teams = pd.read_csv(out / "teams.csv", keep_default_na=False)
    assert teams["played_cell"].tolist() == sorted(set(table["played_cell"]))
    for r in teams.to_dict("records"):  # the strongest team of its played cell
        rows = table[table["played_cell"] == r["played_cell"]]
        assert r["win_rate"] == rows["win_rate"].max()
    rep = load_repertoire(run_dir)
    teams_loaded, _ = load_seed_policies([str(out)], "2s3z")
    assert len(teams_loaded) == len(teams)
    for params, cell in zip(teams_loaded, teams["cell"]):
        for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(rep.elite(int(cell)))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not list(tmp_path.glob(".strong*"))  # nothing left beside it
    again = invoke("export-elite", run_dir, "--strong", "--out", out)
    assert again.exit_code == 2 and "--overwrite" in again.output
    mixed = invoke("export-elite", run_dir, "--strong", "--cell", "32", "--out", tmp_path / "m")
    assert mixed.exit_code == 2 and "drop --cell" in mixed.output
    none = invoke("export-elite", run_dir, "--strong", "--min-win-rate", "1.0",
                  "--out", tmp_path / "n")
    assert none.exit_code == 2 and "lower --min-win-rate" in none.output
    table.loc[0, "stored_fitness"] += 0.5  # the table of another repertoire
    table.to_csv(run_dir / "reevaluation.csv", index=False)
    stale = invoke("export-elite", run_dir, "--strong", "--min-win-rate", "0", "--overwrite",
                   "--out", out)
    assert stale.exit_code == 2 and "older than the repertoire" in stale.output
    assert teams_loaded and (out / "teams.csv").is_file()  # the earlier export is untouched


@pytest.mark.parametrize("args, message", [
    (["--threshold", "2.9"], "no elite has fitness above 2.9"),
    (["--cells", "40"], "cell 40 is empty"),
    (["--cells", "a,b"], "--cells must be comma-separated"),
    (["--num-envs", "0"], "num_envs must be >= 1"),
])
def test_reevaluate_bad_input_is_a_clean_error(run_dir, args, message):
    result = invoke("reevaluate", run_dir, *args)
    assert result.exit_code == 2 and message in result.output
    assert not (run_dir / "reevaluation.csv").exists()


def test_missing_and_damaged_runs_are_clean_errors(tmp_path):
    for command in ("reevaluate", "render", "report"):
        result = invoke(command, tmp_path / "nope")
        assert result.exit_code == 2 and "does not exist" in result.output
    (tmp_path / "repertoire.safetensors").write_bytes(b"\x00" * 64)
    for command in ("reevaluate", "render", "report"):
        result = invoke(command, tmp_path)
        assert result.exit_code == 2 and "not a readable repertoire" in result.output


def test_render_report_with_tags_in_the_frames(run_dir):
    assert invoke("reevaluate", run_dir, *REEVAL, "--cells", "32,5").exit_code == 0
    result = invoke("render", run_dir, "--cells", "32,77", "--seed", "3")
    assert result.exit_code == 0, result.output
    frames = iio.imread(run_dir / "gifs" / "cell_32.gif", index=None)
    assert frames.ndim == 4 and len(frames) > 1
    meta = {e["cell"]: e for e in json.loads((run_dir / "gifs" / "gifs.json").read_text())}
    tags = pd.read_csv(run_dir / "reevaluation.csv", keep_default_na=False).set_index("cell")
    assert meta[32]["caption"].startswith("cell 32 | fitness 2.600")  # then a line of tags
    if tags.loc[32, "tags"]:
        assert tags.loc[32, "tags"] in meta[32]["caption"]
    assert meta[77]["caption"] == "cell 77 | fitness 1.000"  # not re-evaluated: no tags
    again = invoke("render", run_dir, "--cells", "32")
    assert again.exit_code == 2 and "--overwrite" in again.output
    small = run_dir / "compact"
    assert invoke("render", run_dir, "--cells", "32", "--seed", "3", "--compact",
                  "--out", str(small)).exit_code == 0
    plain = run_dir / "gifs" / "cell_32.gif"
    assert (small / "cell_32.gif").stat().st_size < plain.stat().st_size
    np.testing.assert_array_equal(iio.imread(small / "cell_32.gif", index=None)[..., :3],
                                  iio.imread(plain, index=None)[..., :3])

    # --styles: the team of each named playstyle; here cell 5 is made the only one that any
    # style's rule fired for (Full aggression, in 90 % of its battles).
    table = pd.read_csv(run_dir / "reevaluation.csv", keep_default_na=False)
    table[[c for c in table.columns if c.startswith("tag_")]] = 0.0
    table.loc[table["cell"] == 5, "tag_full_aggression"] = 0.9
    styled = run_dir / "styled"
    table.to_csv(styled.with_suffix(".csv"), index=False)
    original = (run_dir / "reevaluation.csv").read_bytes()
    (run_dir / "reevaluation.csv").write_bytes(styled.with_suffix(".csv").read_bytes())
    result = invoke("render", run_dir, "--styles", "--out", str(styled))
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in styled.glob("*.gif")) == ["cell_5.gif"]
    (run_dir / "reevaluation.csv").write_bytes(original)

    result = invoke("report", run_dir)
    assert result.exit_code == 0, result.output
    page = (run_dir / "report.html").read_text()
    # GIFs are the run's files, linked relative to the page.
    gifs = re.findall(r'<figure><img src="([^"]+)"', page)
    assert gifs == ["gifs/cell_32.gif", "gifs/cell_77.gif"]
    assert '<td data-sort="32">32</td>' in page and "No heat map yet" in page  # a synthetic run has none

    (run_dir / "reevaluation.csv").write_bytes(b"\xff\xfe\x00garbage")
    result = invoke("report", run_dir)
    assert result.exit_code == 2 and "re-evaluation table" in result.output


# [pretrain] is the run of tests/test_cli.py and tests/test_pretrain_failures.py: one program
# for the three, compiled once through the run's persistent cache.
TINY_PRESET = """
[pretrain]
total_steps = 4096
hidden_size = 32
num_envs = 8
test_envs = 16
test_every = 0.5
gradient_steps = 1
buffer_size = 64

[seeds]
init_policy = "pretrain"
target = [0.1, 0.9]
total_steps = 512
num_envs = 4
buffer_size = 16
test_envs = 8

[evolve]
seed_policy = ["pretrain", "seeds"]
total_steps = 3200
num_envs = 2
batch_size = 4
pg_offspring = 2
random_init = 3
gradient_steps = 3
minibatch_episodes = 4
buffer_episodes = 64
checkpoint_every = 2
chunk_iterations = 2
placement_envs = 8

[reevaluate]
all_cells = true
num_envs = 16

[league]
top = 2
include_heuristic = true
num_envs = 4

[render]
top = 1

[tags]
focus_min_share = 0.6
"""


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """A tiny preset (evolve: 4 iterations in 2 chunks) through every stage, uninterrupted."""
    tmp = tmp_path_factory.mktemp("pipeline")
    preset = tmp / "tiny.toml"
    preset.write_text(TINY_PRESET)
    out = tmp / "demo"
    result = invoke("run", "--preset", preset, "--out", out)
    return preset, out, result


def test_run_pipeline_end_to_end(pipeline):
    """pretrain -> seeds from it -> evolve seeded with both -> reevaluate every cell ->
    league -> render -> report."""
    preset, out, result = pipeline
    assert result.exit_code == 0, result.output
    assert (out / "pretrain" / "policy.safetensors").is_file()
    assert len(list((out / "seeds").glob("seed_*.safetensors"))) == 2
    seeds_config = json.loads((out / "seeds" / "config.json").read_text())
    assert seeds_config["init_policy"] == str(out / "pretrain" / "policy.safetensors")
    config = json.loads((out / "evolve" / "config.json").read_text())
    assert config["seed_policies"] == [str(out / "pretrain" / "policy.safetensors"),
                                       str(out / "seeds")]
    table = pd.read_csv(out / "evolve" / "reevaluation.csv", keep_default_na=False)
    from qd_core.repertoire import load_repertoire

    rep = load_repertoire(out / "evolve")
    assert sorted(table["cell"]) == sorted(rep.cells())
    assert (table["episodes"] == 16).all()
    # The repertoire is where the elites and the seed policies play on the placement's
    # battles: one team per played cell, the one that won most (then the higher fitness);
    # an elite that lost where it plays stays in its stored cell if no team plays there.
    placement = pd.read_csv(out / "evolve" / "placement.csv", keep_default_na=False)
    seeds_dir = str(out / "seeds")
    assert list(placement[placement["stored_cell"] == -1]["label"]) == [
        str(out / "pretrain" / "policy.safetensors"), f"{seeds_dir} #0", f"{seeds_dir} #1"]
    assert (placement["stored_cell"] >= 0).sum() >= 1  # MAP-Elites' elites are there too
    best = placement.sort_values(["win_rate", "fitness", "team"],
                                 ascending=[False, False, True]).drop_duplicates("played_cell")
    assert set(best["played_cell"]) <= set(rep.cells())
    for r in best.to_dict("records"):
        np.testing.assert_allclose(rep.fitness[r["played_cell"]], r["fitness"], rtol=1e-5)
    losers = placement[~placement["team"].isin(best["team"])]
    assert set(rep.cells()) - set(best["played_cell"]) <= set(losers["stored_cell"])
    assert "strong cells (win rate >= 80%, each team in the cell where it plays;" in " ".join(
        result.output.split())
    assert len(list((out / "evolve" / "gifs").glob("cell_*.gif"))) == 1
    league = pd.read_csv(out / "evolve" / "league.csv")
    assert len(league) == 9 and (league["episodes"] == 4).all()  # 2 elites + the heuristic
    page = (out / "report.html").read_text()
    assert "hardest counter" in page
    # fitness and win-rate heat maps, curves, the seed's learning curve
    assert page.count("data:image/png;base64") >= 4
    # The GIF is linked relative to the page (out/report.html -> out/evolve/gifs/).
    gif = next((out / "evolve" / "gifs").glob("cell_*.gif"))
    assert f'src="evolve/gifs/{gif.name}"' in page
    assert "focus_min_share = 0.6" in (out / "tags.toml").read_text()
    again = invoke("run", "--preset", preset, "--out", out)
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_an_interrupted_pipeline_resumes_to_the_uninterrupted_result(
        pipeline, monkeypatch, tmp_path):
    import qd_core.run as run_module
    from safetensors.numpy import load_file

    preset, reference, _ = pipeline
    real = run_module.compile_chunks

    def compile_chunks(*args):
        chunk, calls = real(*args), []

        def run_chunk(*a):
            calls.append(1)
            if len(calls) == 2:  # Ctrl-C in evolve's second chunk, after its first checkpoint
                raise KeyboardInterrupt
            return chunk(*a)
        return run_chunk

    monkeypatch.setattr(run_module, "compile_chunks", compile_chunks)
    out = tmp_path / "demo"
    stopped = invoke("run", "--preset", preset, "--out", out)
    assert stopped.exit_code == 130, stopped.output
    assert f"qd run --resume {out}" in stopped.output
    assert not (out / "evolve" / "reevaluation.csv").exists()
    monkeypatch.undo()

    refused = invoke("run", "--resume", out, "--preset", "demo")
    assert refused.exit_code == 2 and "--preset cannot be given with --resume" in refused.output
    lost = invoke("run", "--resume", tmp_path / "nowhere")
    assert lost.exit_code == 2 and "not a `qd run` directory" in lost.output

    resumed = invoke("run", "--resume", out)
    assert resumed.exit_code == 0, resumed.output
    assert resumed.output.count("this stage complete, kept") == 2  # pretrain, seeds
    assert "this stage resumes from its last checkpoint" in resumed.output  # evolve
    want, got = (load_file(str(d / "evolve" / "repertoire.safetensors")) for d in (reference, out))
    assert want.keys() == got.keys()
    assert all((want[k] == got[k]).all() for k in want)
    csv = lambda d: (d / "evolve" / "reevaluation.csv").read_text()
    assert csv(out) == csv(reference)
    assert len(list((out / "evolve" / "gifs").glob("cell_*.gif"))) == 1
    # Once complete, resuming again redoes only the seconds-long stages.
    again = invoke("run", "--resume", out)
    assert again.exit_code == 0, again.output
    assert "resuming" in again.output and csv(out) == csv(reference)


def test_run_refuses_a_bad_preset_before_starting(tmp_path):
    preset = tmp_path / "bad.toml"
    preset.write_text("[pretrain]\ntotal_steps = 2048\n[evolve]\nnum_envs = 'lots'\n")
    result = invoke("run", "--preset", preset, "--out", tmp_path / "o")
    assert result.exit_code == 2 and "[evolve]" in result.output and "--num-envs" in result.output
    assert not (tmp_path / "o").exists()
    preset.write_text("[evolve]\nseed_policy = ['pretrain']\n")
    result = invoke("run", "--preset", preset, "--out", tmp_path / "o")
    assert result.exit_code == 2 and "no [pretrain] table" in result.output
    preset.write_text("[evolve]\nnum_envs = 2\n[tags]\nfocus_share = 0.9\n")
    result = invoke("run", "--preset", preset, "--out", tmp_path / "o")
    assert result.exit_code == 2 and "unknown tag threshold" in result.output
    assert not (tmp_path / "o").exists()
    assert invoke("run", "--preset", "nope").exit_code == 2
    shown = invoke("run", "--show-preset", "demo")
    assert shown.exit_code == 0 and "[evolve]" in shown.output


@pytest.mark.parametrize("name", bundled_presets())
def test_every_bundled_preset_parses(name, tmp_path):
    """Every stage's options are parsed before the run directory is touched: a preset that
    parses gets as far as refusing the existing --out."""
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "file").write_text("")
    result = invoke("run", "--preset", name, "--out", taken)
    assert result.exit_code == 2 and "already exists" in result.output, result.output
