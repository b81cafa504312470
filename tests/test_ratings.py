"""League ratings on hand-built leagues: Bradley-Terry against known strengths, the Nash
mixture of games whose equilibria are known, the cycles, and "none" for an unbeaten team."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from playstyle_eval.league import standings
from playstyle_eval.ratings import (
    ELO, bradley_terry, cycles, nash_equilibrium, nash_support, pair_results, ratings_table,
)


def league(names, share, episodes=100, draws=None):
    """A league table where `share[a][b]` is a's win share as team 0 against b (the rest
    losses, or draws where `draws[a][b]` says so)."""
    rows = []
    for a in names:
        for b in names:
            s = 0.5 if a == b else share[a][b]
            wins = round(s * episodes)
            drawn = round((draws or {}).get(a, {}).get(b, 0.0) * episodes)
            rows.append({"row": a, "column": b, "wins": wins,
                         "losses": episodes - wins - drawn, "draws": drawn,
                         "episodes": episodes, "win_rate": wins / episodes})
    return pd.DataFrame(rows)


def bt_shares(strength):
    """Win shares a Bradley-Terry model with these strengths (logits) predicts."""
    return {a: {b: 1 / (1 + math.exp(strength[b] - strength[a])) for b in strength}
            for a in strength}


def test_ratings_recover_known_strengths_and_narrow_with_more_battles():
    strength = {"a": 1.0, "b": 0.0, "c": -1.0}
    few = {r.team: r for r in bradley_terry(pair_results(
        league(list(strength), bt_shares(strength), episodes=100)))}
    many = {r.team: r for r in bradley_terry(pair_results(
        league(list(strength), bt_shares(strength), episodes=10_000)))}
    for team, s in strength.items():
        # Relative to the mean (0 here), in Elo points; rounding to whole battles and the
        # weak prior move it by a few points.
        assert many[team].rating == pytest.approx(ELO * s, abs=3)
        assert few[team].low < ELO * s < few[team].high
        assert many[team].low < ELO * s < many[team].high
        assert (many[team].high - many[team].low) < 0.2 * (few[team].high - few[team].low)
    assert few["a"].rating > few["b"].rating > few["c"].rating


def test_a_draw_counts_half_a_win_for_each_side():
    names = ["a", "b"]
    drawn = league(names, {"a": {"b": 0.0}, "b": {"a": 0.0}},
                   draws={"a": {"b": 1.0}, "b": {"a": 1.0}})
    ratings = {r.team: r for r in bradley_terry(pair_results(drawn))}
    assert ratings["a"].rating == pytest.approx(0.0, abs=1e-6)
    assert ratings["b"].rating == pytest.approx(0.0, abs=1e-6)


def test_an_unbeaten_team_gets_a_finite_top_rating_and_no_counter():
    names = ["best", "mid", "low"]
    share = {"best": {"mid": 1.0, "low": 1.0}, "mid": {"best": 0.0, "low": 0.7},
             "low": {"best": 0.0, "mid": 0.3}}
    table = league(names, share)
    ratings = ratings_table(table)
    assert list(ratings["team"]) == names
    assert np.isfinite(ratings[["rating", "rating_low", "rating_high"]].values).all()
    by_name = {s.name: s for s in standings(table)}
    assert by_name["best"].hardest_counter == "none"
    assert by_name["mid"].hardest_counter == "best"
    # A dominant team is the whole Nash mixture.
    assert nash_support(ratings) == ["best"]
    assert cycles(pair_results(table)) == []


def test_rock_paper_scissors_has_a_uniform_nash_mixture_and_one_cycle():
    names = ["rock", "paper", "scissors", "weak"]
    beats = {("rock", "scissors"), ("scissors", "paper"), ("paper", "rock")}
    share = {a: {b: (0.8 if (a, b) in beats else 0.2 if (b, a) in beats
                     else 0.9 if b == "weak" else 0.1) for b in names if b != a}
             for a in names}
    results = pair_results(league(names, share))
    weights = nash_equilibrium(results)
    assert weights[:3] == pytest.approx([1 / 3] * 3, abs=1e-6)
    assert weights[3] == pytest.approx(0.0, abs=1e-9)  # beaten by all: never worth playing
    assert cycles(results) == [("rock", "scissors", "paper")]
    # At 52 % an edge is no cycle.
    close = {a: {b: 0.52 if v == 0.8 else 0.48 if v == 0.2 else v for b, v in row.items()}
             for a, row in share.items()}
    assert cycles(pair_results(league(names, close))) == []
    # Every rating is equal among the three, above the weak team's.
    ratings = {r.team: r.rating for r in bradley_terry(results)}
    assert ratings["rock"] == pytest.approx(ratings["paper"], abs=1e-3)
    assert ratings["paper"] == pytest.approx(ratings["scissors"], abs=1e-3)
    assert ratings["weak"] < ratings["rock"] - 200


def test_results_pool_both_sides():
    """a wins 60 of 100 as team 0 against b, and b loses 30 of 100 as team 0 against a: over
    both sides a won 90 of 200."""
    rows = [dict(row="a", column="b", wins=60, losses=40, draws=0, episodes=100),
            dict(row="b", column="a", wins=70, losses=30, draws=0, episodes=100),
            dict(row="a", column="a", wins=50, losses=50, draws=0, episodes=100),
            dict(row="b", column="b", wins=50, losses=50, draws=0, episodes=100)]
    results = pair_results(pd.DataFrame(rows))
    assert results.wins[0, 1] == 90 and results.wins[1, 0] == 110
    assert results.games[0, 1] == 200 and results.draws[0, 1] == 0
