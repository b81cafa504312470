"""Growth: targets and start teams picked from where the teams play, a tiny run that is
interrupted in two stages and resumed to the same files, and unshaped placement."""

from __future__ import annotations

from dataclasses import replace

import jax
import numpy as np
import pandas as pd
import pytest

from conftest import TINY_NET, tiny_config
from qd_core.config import EmitterConfig, EvolveConfig, GrowthConfig
from qd_core.growth import (
    GROW_STATE_FILE, LINEAGE_FILE, PLACEMENT_FILE, SEED_PLACEMENT_FILE,
    TARGETS_FILE, PlacedTeam, _round_population, choose_targets, neighbours, placement_columns,
    played_view,
    round_dir,
    run_growth,
)
from qd_core.grid import grid_centroids
from qd_core.scoring import fitness_from_stats
from qmix_rl.checkpoint import load_policy_checkpoint, save_policy
from qd_core.config import SeedsConfig
from qmix_rl.networks import TeamNetworks
from qmix_rl.rollout import greedy_rollout


def team(i, played, win, fitness=None, stored=-1, share=None, spread=None):
    centre = np.asarray(grid_centroids())[played]
    return PlacedTeam(i, f"t{i}", stored, played, win, win if fitness is None else fitness,
                      (float(centre[0] if share is None else share),
                       float(centre[1] if spread is None else spread)))


def test_a_directory_of_starting_teams_gives_its_first_file_to_the_seeds_run():
    """`qd grow --init-policy DIR` (a `qd seeds` or `qd export-elite --strong` directory):
    each round's seeds run loads one checkpoint for its sizes, the directory's first."""
    from qd_core.growth import first_policy

    assert first_policy("builtin:2s3z") == "builtin:2s3z"
    first = first_policy("builtin:2s3z_seeds")
    assert first.endswith("seed_0.safetensors")
    assert load_policy_checkpoint(first).network == load_policy_checkpoint(
        "builtin:2s3z").network


def test_neighbours_stay_inside_the_grid_and_mark_diagonals():
    assert sorted(neighbours(0)) == [(1, False), (10, False), (11, True)]
    assert len(neighbours(55)) == 8 and sum(d for _, d in neighbours(55)) == 4


def test_a_cells_gap_is_the_distance_to_its_nearest_point():
    from qd_core.growth import cell_gap

    assert cell_gap((0.25, 0.45), 42) == 0.0  # inside
    assert cell_gap((0.25, 0.45), 52) == pytest.approx(0.05)  # one row up
    assert cell_gap((0.28, 0.40), 31) == pytest.approx(0.08)  # on the row's edge
    assert cell_gap((0.28, 0.40), 51) == pytest.approx(np.hypot(0.08, 0.1))  # diagonal
    assert cell_gap((0.5, 0.5), 3, grid_shape=(4, 2)) == pytest.approx(0.25)  # 4 x 2 grid


def test_targets_are_cells_next_to_strong_ones_with_the_nearest_start():
    placed = [
        team(0, 42, 0.95),                 # strong
        team(1, 43, 0.85),                 # strong, next to 42
        team(2, 44, 0.50),                 # weak: a target, from 43
        team(3, 42, 0.70, stored=52),      # plays in 42 too, weaker: not the start of anything
        team(4, 99, 0.60),                 # weak and next to nothing strong
    ]
    assert played_view(placed)[42].team == 0
    targets = choose_targets(placed, attempts={}, count=20, strong_win_rate=0.8,
                             max_attempts=2, reach=1.0)
    cells = [t.cell for t in targets]
    # Every non-strong cell of the 8-neighbourhoods of 42 and 43, each once.
    expected = {n for c in (42, 43) for n, _ in neighbours(c)} - {42, 43}
    assert set(cells) == expected and len(cells) == len(expected)
    by_cell = {t.cell: t for t in targets}
    assert by_cell[44].start.team == 1  # its only strong neighbour
    # Next to both: the start that plays nearer (along an axis, not diagonally).
    assert by_cell[32].start.team == 0
    assert by_cell[33].start.team == 1
    # Nearest first (every team plays at its cell's centre, so the cells along an axis
    # before the diagonal ones), then the stronger start, then the cell index.
    axis = [c for c in cells if not dict(neighbours(by_cell[c].start.played_cell))[c]]
    assert cells[:len(axis)] == axis
    assert cells == [32, 41, 52, 33, 44, 53, 31, 51, 34, 54]
    # reach 1 aims at the cell centre itself.
    assert list(by_cell[44].goal) == pytest.approx(
        np.asarray(grid_centroids())[44].tolist())


def test_targets_overshoot_with_reach_and_skip_cells_tried_enough():
    placed = [team(0, 42, 0.9, share=0.28, spread=0.40)]
    attempts = {32: 2, 41: 1}
    targets = choose_targets(placed, attempts, count=8, strong_win_rate=0.8, max_attempts=2,
                             reach=3.0)
    # 32 was tried twice already; nearest first (the team plays at the edge of rows 3 and
    # 4, near columns 2 and 3): 33 and 43 are 0.02 away, 31 0.08, 52 0.1, 53 0.102, 51
    # 0.128; 41 is 0.08 away, but tried once, it counts one cell (0.1) further.
    assert [t.cell for t in targets] == [33, 43, 31, 52, 53, 51, 41]
    by_cell = {t.cell: t for t in targets}
    assert by_cell[41].attempt == 2 and by_cell[43].attempt == 1
    centre = np.asarray(grid_centroids())[43]
    assert by_cell[43].goal == pytest.approx((0.28 + 3 * (centre[0] - 0.28),
                                              0.40 + 3 * (centre[1] - 0.40)))
    # A cell's second attempt aims twice as far.
    centre = np.asarray(grid_centroids())[41]
    assert by_cell[41].goal == pytest.approx((max(0.0, 0.28 + 6 * (centre[0] - 0.28)),
                                              0.40 + 6 * (centre[1] - 0.40)))
    # Clipped to the descriptor range.
    edge = choose_targets([team(0, 99, 0.9)], {}, 8, 0.8, 2, reach=3.0)
    assert all(0 <= g <= 1 for t in edge for g in t.goal)
    # Nothing strong: the team is trained where it plays, until its cell is tried enough.
    assert [(t.cell, t.aim) for t in choose_targets([team(0, 42, 0.5)], {}, 8, 0.8, 2, 3.0)
            ] == [(42, "own cell")]
    assert choose_targets([team(0, 42, 0.5)], {42: 2}, 8, 0.8, 2, 3.0) == []


def test_aiming_high_on_a_descriptor_takes_the_cells_furthest_along_it_first():
    placed = [team(0, 42, 0.95), team(1, 43, 0.9)]
    plain = [t.cell for t in choose_targets(placed, {}, 20, 0.8, 2, reach=1.0)]
    rows = [t.cell for t in choose_targets(placed, {}, 20, 0.8, 2, reach=1.0, aim_high=1)]
    cols = [t.cell for t in choose_targets(placed, {}, 20, 0.8, 2, reach=1.0, aim_high=0)]
    assert sorted(rows) == sorted(cols) == sorted(plain)  # the same cells, in another order
    # Row 5 first: 52 and 53 along an axis from their nearest starts (42 the stronger),
    # then 51 and 54, diagonal.
    assert rows[:4] == [52, 53, 51, 54]
    assert [c // 10 for c in rows] == sorted((c // 10 for c in rows), reverse=True)
    assert cols[:3] == [44, 34, 54] and [c % 10 for c in cols] == sorted(
        (c % 10 for c in cols), reverse=True)
    # Within a row, a cell tried once counts one cell further: it waits for the untried
    # ones as near.
    retried = [t.cell for t in choose_targets(placed, {52: 1, 53: 1}, 20, 0.8, 2, 1.0,
                                              aim_high=1)]
    assert retried[:4] == [51, 54, 52, 53]


def test_a_weaker_team_is_aimed_at_its_own_cell_alternately_with_the_neighbour_targets():
    placed = [
        team(0, 42, 0.95),  # strong
        team(1, 43, 0.70),  # next to 42 and good enough: trained in its own cell
        team(2, 77, 0.75, share=0.72),  # far from anything strong: trained in its own cell
        team(3, 78, 0.40),  # too weak to start from
        team(4, 77, 0.60),  # plays in 77 too, weaker: not the start of anything
    ]
    off = choose_targets(placed, {}, 20, 0.8, 2, reach=1.0)
    assert {t.aim for t in off} == {"neighbour"} and 77 not in {t.cell for t in off}
    targets = choose_targets(placed, {77: 1}, 20, 0.8, 2, reach=1.5, consolidate_from=0.65)
    cells = [t.cell for t in targets]
    by_cell = {t.cell: t for t in targets}
    # Own-cell targets first by attempts (77 was tried once), then the stronger team;
    # alternating with the neighbour targets, whose order is unchanged without 43.
    neighbour_order = [t.cell for t in off if t.cell != 43]
    assert cells[:4] == [43, neighbour_order[0], 77, neighbour_order[1]]
    assert cells[4:] == neighbour_order[2:]
    assert by_cell[43].aim == by_cell[77].aim == "own cell"
    assert by_cell[43].start.team == 1 and by_cell[77].start.team == 2
    assert by_cell[77].attempt == 2
    # The shaping target overshoots the cell's centre from where the team plays.
    centre = np.asarray(grid_centroids())[43]
    assert by_cell[43].goal[0] == pytest.approx(centre[0])  # it plays at the centre
    # An own-cell target does not aim further on a later attempt (77's is its second).
    assert by_cell[77].goal[0] == pytest.approx(0.72 + 1.5 * (0.75 - 0.72))
    assert 78 not in cells  # no strong neighbour, and its own team is too weak
    # With nothing strong at all, the strongest teams are trained in their own cells,
    # consolidating or not; a cell tried enough is left.
    alone = choose_targets(placed[1:], {}, 1, 0.8, 2, 1.5, consolidate_from=0.65)
    assert [(t.cell, t.aim) for t in alone] == [(77, "own cell")]
    weak = choose_targets(placed[1:], {77: 2}, 2, 0.8, 2, 1.5)
    assert [(t.cell, t.start.team, t.aim) for t in weak] == [(43, 1, "own cell"),
                                                             (78, 3, "own cell")]
    with pytest.raises(ValueError, match="consolidate_from"):
        GrowthConfig(consolidate_from=1.5).validate()


def test_a_round_starts_from_one_team_per_played_cell_seeds_included(tmp_path):
    """A seed that plays better than the repertoire's team of its cell replaces it, a weaker
    seed is dropped, and a seed in a cell of its own is kept: the population is the played
    view of the teams and seeds placed on the same battles."""
    from dataclasses import replace

    from smax_runtime.fileio import atomic_write_csv

    teams = [team(0, 42, 0.9, stored=42), team(1, 42, 0.6, stored=43), team(2, 32, 0.7)]
    seeds = [team(0, 32, 0.95), team(1, 42, 0.5), team(2, 55, 0.3)]
    labels = [f"t{i}" for i in range(3)] + [f"s{i}" for i in range(3)]
    seeds = [replace(s, label=f"s{i}") for i, s in enumerate(seeds)]
    names = ["movement_share", "ally_spread"]
    atomic_write_csv(tmp_path / PLACEMENT_FILE, placement_columns(names),
                     [t.row(names) for t in teams])
    atomic_write_csv(tmp_path / SEED_PLACEMENT_FILE, placement_columns(names),
                     [t.row(names) for t in seeds])
    params = [f"params of {x}" for x in labels]
    population, kept = _round_population(tmp_path, params, labels, names)
    assert kept == ["t0", "s0", "s2"]
    assert population == ["params of t0", "params of s0", "params of s2"]
    with pytest.raises(Exception, match="other teams"):
        _round_population(tmp_path, params[:5], labels[:5], names)


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory, team_env):
    path = tmp_path_factory.mktemp("growth_policy") / "tiny.safetensors"
    nets = TeamNetworks(team_env.spec, TINY_NET)
    save_policy(path, nets.init(jax.random.PRNGKey(0)), team_env.spec, TINY_NET, {})
    return path


def tiny_growth(policy) -> GrowthConfig:
    # strong_win_rate 0: an untrained team counts as strong, so that targets exist.
    return GrowthConfig(
        init_policies=(str(policy),), rounds=2, seeds_per_round=2, placement_envs=8,
        strong_win_rate=0.0, evolve_iterations=2, path_snapshots=1,
        seeds=SeedsConfig(train=tiny_config(num_envs=4, total_steps=4 * 32 * 2, batch_size=4,
                                            buffer_size=16, test_envs=8)),
        evolve=EvolveConfig(num_envs=4, confirm_envs=4, random_init=0, checkpoint_every=1,
                            chunk_iterations=1, network=TINY_NET,
                            emitter=EmitterConfig(pg_offspring=0, ga_offspring=2)))


@pytest.fixture(scope="module")
def grown(tmp_path_factory, tiny_policy):
    out = tmp_path_factory.mktemp("grown")
    summary = run_growth(tiny_growth(tiny_policy), out)
    return out, summary


def _files(out):
    """Every file a run leaves, but its state (which holds wall times) and the figures."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in (GROW_STATE_FILE, "curves.png", "metrics.csv")}


def _assert_same_files(expected_dir, got_dir):
    expected, got = _files(expected_dir), _files(got_dir)
    assert sorted(got) == sorted(expected)
    for name in expected:
        assert got[name] == expected[name], name


def test_a_growth_run_reads_like_an_evolve_run_and_records_lineage(grown):
    import json

    out, summary = grown
    assert summary["rounds"] == 2 and summary["stopped"] == "rounds"
    for name in ("repertoire.safetensors", "config.json", LINEAGE_FILE, "heatmap.png"):
        assert (out / name).is_file(), name
    from qd_core.repertoire import load_repertoire

    rep = load_repertoire(out)
    lineage = pd.read_csv(out / LINEAGE_FILE, keep_default_na=False)
    assert sorted(lineage["cell"]) == sorted(int(c) for c in rep.cells())
    origins = set(lineage["origin"])
    seeds_and_snapshots = {f"round {r} seed {i}{at}" for r in (0, 1) for i in (0, 1)
                           for at in ("", " at 128 steps")}
    assert origins <= seeds_and_snapshots \
        | {str(p) for p in pd.read_csv(round_dir(out, 0) / "placement.csv")["label"]}
    targets = pd.read_csv(round_dir(out, 1) / "targets.csv")
    assert targets["start"].str.startswith("round 0 cell ").all()
    seeds = pd.read_csv(round_dir(out, 1) / "seeds" / "seeds.csv")
    ck = load_policy_checkpoint(round_dir(out, 1) / "seeds" / "seed_0.safetensors")
    assert ck.extra["init_policy"] == targets["start"][0]  # trained from its start team
    assert seeds["target_movement_share"].tolist() == pytest.approx(
        targets["target_movement_share"].tolist())
    # Round 1 places every elite of round 0's repertoire, then every team round 0's
    # MAP-Elites started from (a team displaced from its stored cell is not lost).
    placed = pd.read_csv(round_dir(out, 1) / "placement.csv")
    rep0 = load_repertoire(round_dir(out, 0) / "evolve")
    started0 = json.loads((round_dir(out, 0) / "evolve" / "config.json").read_text())
    elites = placed[placed["stored_cell"] >= 0]
    assert sorted(elites["stored_cell"]) == sorted(int(c) for c in rep0.cells())
    assert placed[placed["stored_cell"] < 0]["label"].tolist() == started0["seed_policies"]
    # The run's repertoire: round 1's elites and start teams placed once more, each in the
    # cell where it played there, with that placement's fitness.
    final = pd.read_csv(out / "placement.csv")
    best = final.sort_values(["win_rate", "fitness", "team"], ascending=[False, False, True])
    best = best.drop_duplicates("played_cell")
    assert sorted(int(c) for c in rep.cells()) == sorted(best["played_cell"])
    for r in best.to_dict("records"):
        assert rep.fitness[r["played_cell"]] == pytest.approx(r["fitness"], abs=1e-6)
    # Its MAP-Elites starts from one team per cell where the teams and seeds play.
    both = pd.concat([placed, pd.read_csv(round_dir(out, 1) / SEED_PLACEMENT_FILE)])
    started = json.loads((round_dir(out, 1) / "evolve" / "config.json").read_text())
    assert len(set(both["played_cell"])) == len(started["seed_policies"])
    assert set(started["seed_policies"]) <= set(both["label"])
    # The report shows every elite's lineage.
    from playstyle_eval.report import build_report

    page = build_report(out)
    assert "Lineage" in page
    for r in lineage.to_dict("records"):
        assert f"<td>{r['origin']}</td>" in page


def test_snapshots_along_a_seeds_training_are_placed_and_leave_the_seeds_unchanged(
        grown, tiny_policy, tmp_path):
    """Round 0 kept each seed halfway through its training (path_snapshots=1): the snapshots
    are other teams than the seeds and their start, play the placement's battles beside the
    seeds, and training the same seeds without snapshots gives the same seeds, bit for bit."""
    from dataclasses import replace

    from qd_core.shaping import PATH_FILE, run_seeds

    out, _ = grown
    seeds_dir = round_dir(out, 0) / "seeds"
    path = pd.read_csv(seeds_dir / PATH_FILE)
    assert path[["seed", "snapshot", "env_steps"]].values.tolist() == [[0, 0, 128], [1, 0, 128]]
    placed = pd.read_csv(round_dir(out, 0) / SEED_PLACEMENT_FILE)
    assert placed["label"].tolist() == ["round 0 seed 0", "round 0 seed 1",
                                        "round 0 seed 0 at 128 steps",
                                        "round 0 seed 1 at 128 steps"]
    start = load_policy_checkpoint(tiny_policy).params
    flat = lambda p: np.concatenate([np.ravel(x) for x in jax.tree.leaves(p)])  # noqa: E731
    halfway = load_policy_checkpoint(seeds_dir / path["file"][0]).params
    end = load_policy_checkpoint(seeds_dir / "seed_0.safetensors").params
    assert not np.array_equal(flat(halfway), flat(start))
    assert not np.array_equal(flat(halfway), flat(end))

    cfg = tiny_growth(tiny_policy)
    targets = pd.read_csv(round_dir(out, 0) / TARGETS_FILE)
    plain = tmp_path / "plain"
    plain.mkdir()
    run_seeds(replace(cfg.seeds, init_policy=str(tiny_policy),
                      targets=tuple(targets["target_movement_share"]),
                      spread_targets=tuple(targets["target_ally_spread"]),
                      train=replace(cfg.seeds.train, seed=0)),
              plain, starts=[start] * len(targets), start_labels=list(targets["start"]))
    assert not (plain / PATH_FILE).exists()
    for i in range(len(targets)):
        a, b = (load_policy_checkpoint(d / f"seed_{i}.safetensors").params
                for d in (seeds_dir, plain))
        assert flat(a).tobytes() == flat(b).tobytes()


def test_a_rounds_repertoire_is_what_a_run_stopped_there_would_leave(grown):
    """After the last round it is the run's own; after round 0 it holds round 0's teams
    in the cells where they played on round 1's placement battles."""
    from qd_core.growth import round_repertoire
    from qd_core.repertoire import load_repertoire

    out, _ = grown
    last, run = round_repertoire(out, 1), load_repertoire(out)
    np.testing.assert_array_equal(last.fitness, run.fitness)
    for a, b in zip(jax.tree.leaves(last.genotypes), jax.tree.leaves(run.genotypes)):
        np.testing.assert_array_equal(a, b)
    first = round_repertoire(out, 0)
    placed = pd.read_csv(round_dir(out, 1) / PLACEMENT_FILE)
    best = placed.sort_values(["win_rate", "fitness", "team"], ascending=[False, False, True])
    best = best.drop_duplicates("played_cell")
    assert sorted(int(c) for c in first.cells()) == sorted(best["played_cell"])
    for r in best.to_dict("records"):
        assert first.fitness[r["played_cell"]] == pytest.approx(r["fitness"], abs=1e-6)


def test_placement_scores_a_shaped_seed_unshaped(grown, team_env):
    """The fitness placement gives a round-0 seed is eq 3.2 on the plain env, as an
    independent rollout of the plain TeamEnv computes it on the same key."""
    from qd_core.growth import place_teams, placement_key

    out, _ = grown
    ck = load_policy_checkpoint(round_dir(out, 0) / "seeds" / "seed_0.safetensors")
    key = placement_key(0, 1)
    (placed,) = place_teams([ck.params], ["s"], [-1], "2s3z", TINY_NET, 8, key)
    nets = TeamNetworks(team_env.spec, TINY_NET)
    stats = greedy_rollout(team_env, nets, ck.params, key, 8).stats
    assert placed.fitness == pytest.approx(float(fitness_from_stats(stats, 5)), abs=1e-5)
    assert placed.win_rate == pytest.approx(float(np.mean(stats.won)))


def test_an_interrupted_growth_run_resumes_to_the_same_files(grown, tmp_path, tiny_policy):
    """Stopped inside round 0's MAP-Elites (after a checkpoint) and again between round 1's
    placement and shaping, each time resumed: every file as in the uninterrupted run."""
    out, _ = grown
    again = tmp_path / "again"
    again.mkdir()

    def stop_in_evolve(p):
        if p.iteration == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_growth(tiny_growth(tiny_policy), again, evolve_progress=stop_in_evolve)
    assert (round_dir(again, 0) / "evolve" / "run_state.safetensors").is_file()

    def stop_before_shaping(p):
        if p.round == 1 and p.stage == "shape":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_growth(None, again, resume=True, on_progress=stop_before_shaping)
    assert not (round_dir(again, 1) / "seeds" / "seeds.csv").exists()
    summary = run_growth(None, again, resume=True)
    assert summary["rounds"] == 2
    _assert_same_files(out, again)


def test_a_growth_run_killed_with_sigkill_resumes_to_the_same_files(grown, tmp_path,
                                                                    tiny_policy):
    """A real kill -9 of a growth process once round 0 has shaped its seeds (so inside its
    MAP-Elites, or later), then `resume`: every file as in the uninterrupted run."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    out, _ = grown
    again = tmp_path / "killed"
    again.mkdir()
    script = ("import json, sys\n"
              "from qd_core.config import GrowthConfig\n"
              "from qd_core.growth import run_growth\n"
              "run_growth(GrowthConfig.from_dict(json.loads(sys.argv[1])), sys.argv[2])\n")
    child = subprocess.Popen(
        [sys.executable, "-c", script, json.dumps(tiny_growth(tiny_policy).to_dict()),
         str(again)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    state_file = again / GROW_STATE_FILE
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline and child.poll() is None:
            try:
                finished = json.loads(state_file.read_text())["finished"]
            except (OSError, ValueError):
                finished = []
            if [0, "shape"] in finished:
                os.kill(child.pid, signal.SIGKILL)
                break
            time.sleep(0.02)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGKILL, child.stderr.read().decode()[-2000:]
    assert json.loads(state_file.read_text())["stopped"] is None  # it did not finish
    summary = run_growth(None, again, resume=True)
    assert summary["rounds"] == 2
    _assert_same_files(out, again)


def test_grow_refuses_bad_input_before_it_writes(tmp_path):
    from typer.testing import CliRunner

    from qd_cli.main import app

    out = tmp_path / "g"
    for args, message in (
        (["--rounds", "0"], "rounds must be >= 1"),
        (["--reach", "0.5"], "reach must be >= 1"),
        (["--seed-steps", "lots"], "--seed-steps must be a number"),
        (["--spread-weight", "0"], "the shaping weights must be positive"),
        (["--init-policy", str(tmp_path / "nope.safetensors")], "does not exist"),
    ):
        result = CliRunner().invoke(app, ["grow", *args, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert message in result.output and "Traceback" not in result.output
        assert not out.exists()
    result = CliRunner().invoke(app, ["grow", "--resume", str(tmp_path)])
    assert result.exit_code == 2 and "not a growth run directory" in result.output


def test_grows_shaping_options_reach_its_seeds():
    import typer

    from qd_cli.grow_cmd import _new_config
    from qd_cli.main import app

    # The command's own defaults, but the two weights and the seeds' learning rate.
    params = {p.name: p.default for p in typer.main.get_command(app).commands["grow"].params}
    params.update(init_policy=["builtin:2s3z"], weight=0.2, spread_weight=0.4,
                  seed_learning_rate=1e-3, seed_steps="2e5")
    cfg = _new_config(params)
    assert (cfg.seeds.weight, cfg.seeds.spread_weight) == (0.2, 0.4)
    assert (cfg.seeds.train.learning_rate, cfg.seeds.train.total_steps) == (1e-3, 200_000)
    # The rest of the seeds' recipe stays growth's.
    assert replace(cfg.seeds.train, learning_rate=GrowthConfig().seeds.train.learning_rate,
                   total_steps=GrowthConfig().seeds.train.total_steps
                   ) == GrowthConfig().seeds.train
    assert GrowthConfig.from_dict(cfg.to_dict()) == cfg  # recorded for --resume


def test_the_budget_counts_the_longest_round_so_far():
    from qd_core.growth import _longest_round

    assert _longest_round({}) == 0.0  # the first round always starts
    assert _longest_round({"round_ended_s": {"0": 600.0, "1": 1500.0, "2": 2000.0}}) == 900.0



def test_placement_keeps_the_strongest_team_per_played_cell_and_with_keep_stored_the_rest():
    """Cells 0..3 of an archive holding A, B, C in cells 0, 1, 2. All three play in cell 1,
    where B, stored there, wins most; a seed plays in 3. Growth's placement keeps B and the
    seed. Evolve's (`keep_stored`) also keeps A and C in their stored cells, where no placed
    team plays: on other battles they may well play there."""
    from qd_core.placement import placed_repertoire
    from qd_core.repertoire import Repertoire

    archive = Repertoire({"w": np.array([[0.0], [1.0], [2.0], [9.0]], np.float32)},
                         np.array([2.0, 2.1, 1.9, -np.inf], np.float32),
                         np.full((4, 2), 0.5, np.float32), np.zeros((4, 2), np.float32),
                         None, None, {}, "")
    a, b, c, seed = ({"w": np.array([v], np.float32)} for v in (0.0, 1.0, 2.0, 7.0))
    placed = [team(0, 1, 0.85, stored=0), team(1, 1, 0.9, stored=1),
              team(2, 1, 0.7, stored=2), team(3, 3, 0.95)]
    plain = placed_repertoire([a, b, c, seed], placed, archive)
    assert np.flatnonzero(np.isfinite(plain.fitness)).tolist() == [1, 3]
    assert plain.genotypes["w"][[1, 3], 0].tolist() == [1.0, 7.0]
    np.testing.assert_allclose(plain.fitness[1], 0.9)  # the placement's fitness
    kept = placed_repertoire([a, b, c, seed], placed, archive, keep_stored=True)
    assert np.flatnonzero(np.isfinite(kept.fitness)).tolist() == [0, 1, 2, 3]
    assert kept.genotypes["w"][:, 0].tolist() == [0.0, 1.0, 2.0, 7.0]
    np.testing.assert_allclose(kept.fitness[[0, 2]], [2.0, 1.9])  # the archive's own
    # A team that wins a cell away from its stored one leaves the stored one: A wins cell 1,
    # its cell 0 empties, and B, which lost cell 1, has no cell of its own left.
    placed = [team(0, 1, 0.95, stored=0), team(1, 1, 0.9, stored=1),
              team(2, 2, 0.7, stored=2), team(3, 3, 0.5)]
    kept = placed_repertoire([a, b, c, seed], placed, archive, keep_stored=True)
    assert np.flatnonzero(np.isfinite(kept.fitness)).tolist() == [1, 2, 3]
    assert kept.genotypes["w"][1:, 0].tolist() == [0.0, 2.0, 7.0]
