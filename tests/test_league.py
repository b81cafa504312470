"""The league: counts, standings, the real battles on both sides, the CLI and its errors."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import TINY_NET, tiny_config
from playstyle_eval.league import (
    DRAW, LOSS, WIN, Participant, league_table, side_check, standings, win_matrix,
)
from qd_cli.main import app

runner = CliRunner()
LEAGUE = ["--num-envs", "32", "--pair-batch", "9"]


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def test_a_hand_built_matchup_is_counted_right():
    teams = [Participant("a"), Participant("b")]
    outcomes = np.array([[WIN, WIN, LOSS, DRAW], [LOSS, LOSS, LOSS, LOSS],
                         [WIN, DRAW, DRAW, DRAW], [WIN, LOSS, WIN, LOSS]], np.int8)
    table = league_table(outcomes, teams, [0, 0, 1, 1], [0, 1, 0, 1])
    assert table[["row", "column", "wins", "losses", "draws"]].values.tolist() == [
        ["a", "a", 2, 1, 1], ["a", "b", 0, 4, 0], ["b", "a", 1, 0, 3], ["b", "b", 2, 2, 0]]
    assert table["win_rate"].tolist() == [0.5, 0.0, 0.25, 0.5]
    low, high = table.loc[1, ["win_rate_low", "win_rate_high"]]
    assert low == 0.0 and 0.4 < high < 0.6  # Wilson at 0 of 4
    names, m = win_matrix(table)
    assert names == ["a", "b"] and m[1, 0] == 0.25
    check = side_check(table)
    assert check.self_play["a"][0] == pytest.approx(2 / 3)  # 2 wins, 1 loss, the draw left out
    assert check.side_gap[("a", "b")] == pytest.approx(0.0 - 0.0)  # 0/4 as team 0, b lost 0/4
    assert check.side_gap[("b", "a")] == pytest.approx(0.25 - 1.0)  # a lost all 4 to b


def test_standings_find_the_counter_of_each_style():
    """Rock beats scissors, scissors beat paper, paper beats rock, from either side."""
    beats = {("rock", "scissors"), ("scissors", "paper"), ("paper", "rock")}
    names = ["rock", "paper", "scissors"]
    rows = []
    for a in names:
        for b in names:
            wins = 8 if (a, b) in beats else 2 if (b, a) in beats else 5
            rows.append({"row": a, "column": b, "wins": wins, "losses": 10 - wins, "draws": 0,
                         "episodes": 10, "win_rate": wins / 10})
    by_name = {s.name: s for s in standings(pd.DataFrame(rows))}
    assert by_name["rock"].hardest_counter == "paper" and by_name["rock"].beats == ("scissors",)
    assert by_name["paper"].hardest_counter == "scissors" and by_name["paper"].beats == ("rock",)
    assert by_name["rock"].counter_win_rate == pytest.approx(0.2)


@pytest.fixture(scope="module")
def league_run(builtin_run, tmp_path_factory):
    """Cells 32 (the bundled strong team) and 77 (a random team) plus the heuristic."""
    out = tmp_path_factory.mktemp("league") / "run"
    shutil.copytree(builtin_run, out)
    result = invoke("league", out, "--cells", "32,77", "--include-heuristic", *LEAGUE)
    assert result.exit_code == 0, result.output
    return out, result.output


def test_a_strong_team_wins_on_both_sides(league_run):
    """Through the side adapter, the bundled team wins as team 1 about as often as it does as
    team 0, the side it was trained on: a wrong mirror would make it lose."""
    out, output = league_run
    table = pd.read_csv(out / "league.csv").set_index(["row", "column"])
    assert len(table) == 9 and (table["episodes"] == 32).all()
    as_team_0 = table.loc[("cell 32", "heuristic"), "wins"] / 32
    as_team_1 = table.loc[("heuristic", "cell 32"), "losses"] / 32
    assert as_team_0 >= 0.7 and as_team_1 >= 0.7, (as_team_0, as_team_1)
    assert table.loc[("cell 32", "cell 77"), "wins"] >= 28  # a random team loses
    assert table.loc[("cell 77", "cell 32"), "losses"] >= 28
    assert "cell 32: " in output and "hardest counter" in output
    assert (out / "league.png").read_bytes()[:4] == b"\x89PNG"
    # The bundled team beats both others on both sides: it rates highest, has no counter,
    # and is the whole Nash mixture.
    ratings = pd.read_csv(out / "ratings.csv")
    assert set(ratings["team"]) == {"cell 32", "cell 77", "heuristic"}
    assert ratings["team"].iloc[0] == "cell 32" and ratings["rating_low"].iloc[0] > 0
    assert (ratings["rating_low"] < ratings["rating"]).all()
    assert ratings["nash_weight"].sum() == pytest.approx(1.0, abs=1e-3)
    assert "Nash support (the teams a designer needs, heaviest first): cell 32" in output
    assert "hardest counter none" in output


def test_the_report_shows_the_league(league_run):
    out, _ = league_run
    assert invoke("report", out).exit_code == 0
    page = (out / "report.html").read_text()
    assert "League: the elites against each other" in page and "hardest counter" in page
    assert "Nash support" in page and "Bradley-Terry" in page
    assert 'alt="league matrix"' in page


def test_league_refuses_to_overwrite_and_bad_selections(league_run, tmp_path):
    out, _ = league_run
    again = invoke("league", out, "--cells", "32,77", *LEAGUE)
    assert again.exit_code == 2 and "--overwrite" in again.output
    (out / "league.csv").rename(tmp_path / "league.csv")  # a ratings.csv left alone
    try:
        again = invoke("league", out, "--cells", "32,77", *LEAGUE)
        assert again.exit_code == 2 and "ratings.csv already exists" in again.output
    finally:
        (tmp_path / "league.csv").rename(out / "league.csv")
    one = invoke("league", out, "--cells", "32", "--overwrite", *LEAGUE)
    assert one.exit_code == 2 and "at least 2 elites" in one.output
    missing = invoke("league", tmp_path / "nope")
    assert missing.exit_code == 2 and "does not exist" in missing.output
    (tmp_path / "empty").mkdir()
    empty = invoke("league", tmp_path / "empty")
    assert empty.exit_code == 2 and "does not exist" in empty.output  # no repertoire file


def test_league_refuses_a_policy_of_other_sizes(league_run, tmp_path, tiny_trained, team_env):
    from qmix_rl.checkpoint import save_policy

    out, _ = league_run
    tiny = save_policy(tmp_path / "tiny.safetensors", tiny_trained.params, team_env.spec,
                       TINY_NET, tiny_config().to_dict())
    result = invoke("league", out, "--cells", "32,77", "--policy", tiny, "--overwrite", *LEAGUE)
    assert result.exit_code == 2 and "network sizes" in result.output


def test_a_policy_plays_team_1_in_a_raw_smax_loop():
    """The README's game loop with an exported team on the enemy side: every action it
    takes is available, and it beats the heuristic playing team 0."""
    from jaxmarl.environments.smax.heuristic_enemy import (
        create_heuristic_policy, get_heuristic_policy_initial_state,
    )

    from qmix_rl import load_policy

    enemy = load_policy("builtin:2s3z", team=1)
    env = enemy.make_env()
    heuristic = jax.jit(jax.vmap(create_heuristic_policy(env, 0)))
    allies = [f"ally_{i}" for i in range(env.num_allies)]
    step = jax.jit(env.step_env)
    key = jax.random.PRNGKey(7)
    obs, state = env.reset(key)
    hidden = enemy.initial_hidden()
    h_state = jax.tree.map(lambda *x: jnp.stack(x),
                           *[get_heuristic_policy_initial_state()] * env.num_allies)
    for t in range(env.max_steps):
        avail = env.get_avail_actions(state)
        actions, hidden = enemy.act(hidden, obs, avail)
        assert sorted(actions) == [f"enemy_{i}" for i in range(env.num_enemies)]
        for agent, a in actions.items():
            assert avail[agent][int(a)] == 1, (t, agent, int(a))
        keys = jax.random.split(jax.random.fold_in(key, t), env.num_allies + 1)
        ally_actions, h_state = heuristic(keys[1:], h_state,
                                          jnp.stack([obs[a] for a in allies]))
        actions.update({a: ally_actions[i] for i, a in enumerate(allies)})
        obs, state, _, dones, _ = step(keys[0], state, actions)
        if dones["__all__"]:
            break
    assert not state.unit_alive[:env.num_allies].any() and state.unit_alive[env.num_allies:].any()
