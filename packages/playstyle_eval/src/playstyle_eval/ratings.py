"""What a league says a designer needs: a rating with a 95 % interval per team, the Nash
equilibrium of the meta-game, and the rock-paper-scissors cycles that make several styles
worth shipping.

Everything here is a function of a league table (`playstyle_eval.league`), over both sides:
between teams A and B, A's wins are its wins as team 0 against B plus B's losses as team 0
against A, out of all the battles of both orders.

- **Rating**: a Bradley-Terry model, P(A beats B) = 1 / (1 + exp(s_B - s_A)), fitted by
  maximum a posteriori with scipy's optimiser; a draw counts half a win for each side. A weak
  Gaussian prior on the strengths (`PRIOR_SD`) keeps a team that wins every battle at a
  finite rating. The 95 % interval is the Laplace one (the inverse of the posterior's
  Hessian). Ratings are on the Elo scale (400 points: ten to one odds) and relative to the
  mean of the league's teams.
- **Nash equilibrium** of the symmetric zero-sum meta-game whose payoff to A against B is
  A's win share minus B's: the mixture of teams that no single team beats on average
  (Balduzzi et al.'s Nash averaging, AlphaStar's league). Computed by a linear program
  (scipy's HiGHS); where several equilibria exist it returns one of them. Its support is the
  set of teams a designer cannot leave out without a team that exploits the rest.
- **Cycles**: every A > B > C > A in which each team wins at least `CYCLE_SHARE` of the
  battles against the next.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

RATINGS_FILE = "ratings.csv"
RATINGS_COLUMNS = ("team", "rating", "rating_low", "rating_high", "nash_weight",
                   "mean_win_rate")
ELO = 400.0 / math.log(10.0)  # logit -> Elo points
# Prior standard deviation of a strength, in logits: wide enough that a 99 % record is
# rated as such (logit 4.6), so that it only keeps a perfect record finite.
PRIOR_SD = 4.0
CYCLE_SHARE = 0.55
# A team is in the Nash support when its weight is above this.
SUPPORT_WEIGHT = 1e-6


@dataclass(frozen=True)
class PairResults:
    """Over both sides: wins[i, j] battles team i won against team j, games[i, j] battles
    they played (games is symmetric, the diagonal 0)."""

    names: list[str]
    wins: np.ndarray
    games: np.ndarray

    @property
    def draws(self) -> np.ndarray:
        return self.games - self.wins - self.wins.T

    def share(self) -> np.ndarray:
        """wins / games (0 where they never met)."""
        return np.divide(self.wins, self.games, out=np.zeros_like(self.wins),
                         where=self.games > 0)


def pair_results(table: pd.DataFrame) -> PairResults:
    names = list(dict.fromkeys(table["row"]))
    index = {n: i for i, n in enumerate(names)}
    wins = np.zeros((len(names), len(names)))
    games = np.zeros_like(wins)
    for r in table.itertuples():
        i, j = index[r.row], index[r.column]
        if i == j:
            continue  # a team against itself says nothing about ranks
        # r: i as team 0 against j as team 1
        wins[i, j] += r.wins
        wins[j, i] += r.losses
        games[i, j] += r.episodes
        games[j, i] += r.episodes
    return PairResults(names, wins, games)


@dataclass(frozen=True)
class Rating:
    team: str
    rating: float  # Elo points relative to the league's mean
    low: float  # 95 % interval
    high: float


def bradley_terry(results: PairResults) -> list[Rating]:
    """MAP Bradley-Terry ratings with Laplace 95 % intervals, in `results.names` order."""
    from scipy.optimize import minimize

    n = len(results.names)
    # A draw is half a win for each side.
    scored = results.wins + 0.5 * results.draws
    upper = np.triu(np.ones((n, n), bool), 1) & (results.games > 0)
    ii, jj = np.nonzero(upper)
    w_ij, n_ij = scored[ii, jj], results.games[ii, jj]

    def objective(s):
        d = s[ii] - s[jj]
        # -log-likelihood: w log(1 + e^-d) + (n - w) log(1 + e^d), and the prior
        nll = np.sum(w_ij * np.logaddexp(0.0, -d) + (n_ij - w_ij) * np.logaddexp(0.0, d))
        p = 1.0 / (1.0 + np.exp(-d))
        g_pair = n_ij * p - w_ij  # d nll / d d
        grad = np.zeros(n)
        np.add.at(grad, ii, g_pair)
        np.add.at(grad, jj, -g_pair)
        return nll + 0.5 * np.sum(s * s) / PRIOR_SD ** 2, grad + s / PRIOR_SD ** 2

    fit = minimize(objective, np.zeros(n), jac=True, method="L-BFGS-B",
                   options=dict(gtol=1e-10, ftol=1e-14, maxiter=10_000))
    s = fit.x
    p = 1.0 / (1.0 + np.exp(-(s[ii] - s[jj])))
    curvature = n_ij * p * (1.0 - p)
    hessian = np.eye(n) / PRIOR_SD ** 2
    np.add.at(hessian, (ii, ii), curvature)
    np.add.at(hessian, (jj, jj), curvature)
    np.add.at(hessian, (ii, jj), -curvature)
    np.add.at(hessian, (jj, ii), -curvature)
    covariance = np.linalg.inv(hessian)
    # Relative to the mean: rating_i = (e_i - 1/n) . s, with its own variance.
    contrast = np.eye(n) - 1.0 / n
    centred = contrast @ s
    sd = np.sqrt(np.einsum("ij,jk,ik->i", contrast, covariance, contrast))
    return [Rating(name, ELO * c, ELO * (c - 1.96 * e), ELO * (c + 1.96 * e))
            for name, c, e in zip(results.names, centred, sd)]


def nash_equilibrium(results: PairResults) -> np.ndarray:
    """One Nash equilibrium (a mixture over `results.names`) of the symmetric zero-sum game
    with payoff share[i, j] - share[j, i]."""
    from scipy.optimize import linprog

    share = results.share()
    payoff = share - share.T
    n = len(results.names)
    # Variables (x_1..x_n, v): maximise v subject to sum_i x_i payoff[i, j] >= v for every
    # j, sum x = 1, x >= 0.
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    a_ub = np.hstack([-payoff.T, np.ones((n, 1))])
    a_eq = np.hstack([np.ones((1, n)), np.zeros((1, 1))])
    solved = linprog(cost, A_ub=a_ub, b_ub=np.zeros(n), A_eq=a_eq, b_eq=[1.0],
                     bounds=[(0, None)] * n + [(None, None)], method="highs")
    if not solved.success:
        raise RuntimeError(f"the Nash linear program failed: {solved.message}")
    x = np.clip(solved.x[:n], 0.0, None)
    return x / x.sum()


def cycles(results: PairResults, min_share: float = CYCLE_SHARE) -> list[tuple[str, str, str]]:
    """Every A > B > C > A with each edge won in at least `min_share` of the battles, each
    cycle once, starting from its first team in `results.names` order."""
    share = results.share()
    beats = share >= min_share
    found = []
    for a, b, c in itertools.combinations(range(len(results.names)), 3):
        for x, y, z in ((a, b, c), (a, c, b)):
            if beats[x, y] and beats[y, z] and beats[z, x]:
                found.append(tuple(results.names[k] for k in (x, y, z)))
    return found


def ratings_table(table: pd.DataFrame) -> pd.DataFrame:
    """One row per team, best rated first: its rating and interval, its Nash weight and its
    mean win share over the other teams (both sides)."""
    results = pair_results(table)
    weights = nash_equilibrium(results)
    share = results.share()
    others = max(len(results.names) - 1, 1)
    rows = [dict(team=r.team, rating=round(r.rating, 1), rating_low=round(r.low, 1),
                 rating_high=round(r.high, 1), nash_weight=round(float(w), 4),
                 mean_win_rate=round(float(share[i].sum() / others), 4))
            for i, (r, w) in enumerate(zip(bradley_terry(results), weights))]
    rows.sort(key=lambda r: (-r["rating"], r["team"]))
    return pd.DataFrame(rows, columns=list(RATINGS_COLUMNS))


def rating_text(row: dict) -> str:
    """'+278 (+260 to +297)': a ratings row's rating with its interval."""
    return f"{row['rating']:+.0f} ({row['rating_low']:+.0f} to {row['rating_high']:+.0f})"


def cycles_text(found: list[tuple[str, str, str]]) -> str:
    return "; ".join(" > ".join([*c, c[0]]) for c in found) or "none"


def nash_support(ratings: pd.DataFrame) -> list[str]:
    """The teams of a ratings table with Nash weight, heaviest first."""
    kept = ratings[ratings["nash_weight"] > SUPPORT_WEIGHT]
    return list(kept.sort_values(["nash_weight", "team"], ascending=[False, True])["team"])


def write_ratings(ratings: pd.DataFrame, path) -> None:
    from smax_runtime.fileio import atomic_write_csv

    atomic_write_csv(path, list(RATINGS_COLUMNS), ratings.to_dict("records"))
