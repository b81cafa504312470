"""The league: elites play each other on both sides of SMAX, and JaxMARL's heuristic can join.

Every ordered pair (A, B) plays `num_envs` battles, A as team 0 and B as team 1 of JaxMARL's
base SMAX (both teams acting, with the project's env settings). Team 1's elites act through
`smax_runtime.sides.SideAdapter`, so they see the battle as they were trained to. Every pair plays
the same keys (the same spawns and the same randomness), so differences between pairs are
the policies'. All pairs run in one compiled call: `lax.map` over batches of pairs, each
batch vmapped.

An outcome is a win for A (all of B's units dead, one of A's alive), a loss (the reverse) or
a draw (the step limit, or both teams dying on the same step).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jaxmarl.environments.smax.heuristic_enemy import (
    create_heuristic_policy, get_heuristic_policy_initial_state,
)

from playstyle_eval.config import LeagueConfig
from playstyle_eval.reevaluate import wilson_interval
from qd_core.repertoire import RepertoireError
from qmix_rl.config import NetworkConfig
from smax_runtime.env import ENV_KWARGS, TeamEnv, TeamSpec, make_two_sided_smax
from smax_runtime.fileio import atomic_write_csv
from qmix_rl.networks import TeamNetworks, TeamParams
from smax_runtime.sides import SideAdapter

LEAGUE_FILE = "league.csv"
LEAGUE_PNG = "league.png"
HEURISTIC = "heuristic"
# League keys are folded away from the evolve and re-evaluation streams.
LEAGUE_STREAM = 0x1EA6
WIN, DRAW, LOSS = 1, 0, -1
LEAGUE_COLUMNS = ("row", "column", "wins", "losses", "draws", "episodes", "win_rate",
                  "win_rate_low", "win_rate_high")


def league_key(seed: int) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), LEAGUE_STREAM)


@lru_cache(maxsize=4)
def make_league(spec: TeamSpec, network: NetworkConfig, num_envs: int, pair_batch: int):
    """A jitted fn(stacked params (P, ...), is_heuristic (P,), rows (K,), columns (K,), key)
    -> outcomes (K, num_envs) int8, WIN / DRAW / LOSS for the row participant (team 0).
    Cached on the (hashable) sizes, so a process compiles once per league size."""
    team_env = TeamEnv(spec.scenario)
    nets = TeamNetworks(team_env.spec, network)
    smax = make_two_sided_smax(spec.scenario)
    adapter = SideAdapter(smax)
    n = smax.num_allies
    allies = [f"ally_{i}" for i in range(n)]
    enemies = [f"enemy_{i}" for i in range(n)]
    attack_mode = ENV_KWARGS["attack_mode"]
    heuristic = [create_heuristic_policy(smax, team, attack_mode=attack_mode) for team in (0, 1)]
    fresh_heuristic = jax.tree.map(lambda *xs: jnp.stack(xs),
                                   *[get_heuristic_policy_initial_state()] * n)

    def qmix_actions(params: TeamParams, hidden, rows, avail):
        hidden, q = nets.act_step(params.agent, hidden[None], team_env.policy_obs(rows)[None],
                                  team_env.policy_avail(avail)[None])
        return jnp.argmax(q[0], axis=-1), hidden[0]

    def battle(p0: TeamParams, heur0, p1: TeamParams, heur1, key):
        """One env's first episode: WIN / DRAW / LOSS for team 0."""
        reset_key, step_key = jax.random.split(key)
        obs, state = smax.reset(reset_key)
        hidden = nets.initial_hidden(())

        def step(carry, k):
            obs, state, h0, h1, hs0, hs1, active, outcome = carry
            avail = smax.get_avail_actions(state)
            raw0, raw1 = (jnp.stack([obs[a] for a in team]) for team in (allies, enemies))
            av0, av1 = (jnp.stack([avail[a] for a in team]) for team in (allies, enemies))
            k0, k1, k_env = jax.random.split(k, 3)
            q0, h0 = qmix_actions(p0, h0, raw0, av0)
            q1, h1 = qmix_actions(p1, h1, adapter.observation(raw1), adapter.avail(av1))
            q1 = adapter.actions(q1)
            # The heuristic reads the raw view of its own side, like JaxMARL's enemy does.
            g0, hs0 = jax.vmap(heuristic[0])(jax.random.split(k0, n), hs0, raw0)
            g1, hs1 = jax.vmap(heuristic[1])(jax.random.split(k1, n), hs1, raw1)
            a0, a1 = jnp.where(heur0, g0, q0), jnp.where(heur1, g1, q1)
            actions = {**{a: a0[i] for i, a in enumerate(allies)},
                       **{a: a1[i] for i, a in enumerate(enemies)}}
            n_obs, n_state, _, dones, _ = smax.step_env(k_env, state, actions)
            done = dones["__all__"]
            alive0 = jnp.any(n_state.unit_alive[:n])
            alive1 = jnp.any(n_state.unit_alive[n:])
            result = jnp.where(alive0 & ~alive1, WIN,
                               jnp.where(alive1 & ~alive0, LOSS, DRAW)).astype(jnp.int8)
            outcome = jnp.where(active & done, result, outcome)
            # A finished env keeps its terminal state: nothing of a next episode leaks in.
            keep = lambda new, old: jnp.where(active, new, old)
            carry = (jax.tree.map(keep, n_obs, obs), jax.tree.map(keep, n_state, state),
                     h0, h1, hs0, hs1, active & ~done, outcome)
            return carry, None

        carry = (obs, state, hidden, hidden, fresh_heuristic, fresh_heuristic, jnp.bool_(True),
                 jnp.int8(DRAW))
        carry, _ = jax.lax.scan(step, carry, jax.random.split(step_key, smax.max_steps))
        return carry[-1].astype(jnp.int8)

    def pair(p0, heur0, p1, heur1, key):
        keys = jax.random.split(key, num_envs)  # the same for every pair
        return jax.vmap(battle, in_axes=(None, None, None, None, 0))(p0, heur0, p1, heur1, keys)

    @jax.jit
    def play(stacked: TeamParams, is_heuristic, rows, columns, key):
        take = lambda i: jax.tree.map(lambda x: x[i], stacked)
        return jax.lax.map(
            lambda rc: pair(take(rc[0]), is_heuristic[rc[0]], take(rc[1]), is_heuristic[rc[1]],
                            key),
            (rows, columns), batch_size=pair_batch)

    return play


@dataclass(frozen=True)
class Participant:
    name: str  # "cell 32", a policy file, or "heuristic"
    tags: str = ""  # for the matrix's labels


def league_entrants(rep, cells: Sequence[int], policies: Sequence[str], include_heuristic: bool,
                    tags: dict[int, str]) -> tuple[list[Participant], list[Optional[TeamParams]]]:
    """The league's teams: the elites of `cells` (labelled with `tags`), the checkpoints
    `policies` (which must fit the repertoire's scenario and network), and JaxMARL's heuristic
    if asked; with their parameters (None for the heuristic). Raises CheckpointError for a
    checkpoint that does not fit, SideError where the two sides are not alike, ValueError for
    a team named twice."""
    from qmix_rl.checkpoint import load_policy_checkpoint
    from smax_runtime.sides import check_mirrored

    participants = [Participant(f"cell {c}", tags.get(c, "")) for c in cells]
    params: list[Optional[TeamParams]] = [rep.elite(c) for c in cells]
    for ref in policies:
        ckpt = load_policy_checkpoint(ref, scenario=rep.spec.scenario, network=rep.network)
        participants.append(Participant(str(ref)))
        params.append(ckpt.params)
    check_mirrored(make_two_sided_smax(rep.spec.scenario))  # both teams alike?
    if len({p.name for p in participants}) < len(participants):
        raise ValueError("a team is named twice; give each --policy once")
    if include_heuristic:
        participants.append(Participant(HEURISTIC))
        params.append(None)
    return participants, params


def league_table(outcomes: np.ndarray, participants: Sequence[Participant],
                 rows: Sequence[int], columns: Sequence[int]) -> pd.DataFrame:
    """One row per ordered pair: the row participant's wins, losses and draws as team 0
    against the column participant as team 1, and its win rate with a 95 % interval."""
    records = []
    for k, (r, c) in enumerate(zip(rows, columns)):
        o = np.asarray(outcomes[k])
        wins, losses = int(np.sum(o == WIN)), int(np.sum(o == LOSS))
        low, high = wilson_interval(wins, len(o))
        records.append({"row": participants[r].name, "column": participants[c].name,
                        "wins": wins, "losses": losses, "draws": len(o) - wins - losses,
                        "episodes": len(o), "win_rate": wins / len(o),
                        "win_rate_low": low, "win_rate_high": high})
    return pd.DataFrame(records, columns=list(LEAGUE_COLUMNS))


def play_league(params: Sequence[Optional[TeamParams]], participants: Sequence[Participant],
                spec: TeamSpec, network: NetworkConfig,
                cfg: LeagueConfig = LeagueConfig()) -> pd.DataFrame:
    """Every ordered pair of `participants` (params None: the heuristic) plays; the table."""
    cfg.validate()
    real = next((p for p in params if p is not None), None)
    if real is None or len(params) != len(participants):
        raise ValueError("a league needs one params entry per participant, at least one of "
                         "them a policy (None stands for the heuristic)")
    filled = [p if p is not None else jax.tree.map(jnp.zeros_like, real) for p in params]
    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
                           *filled)
    is_heuristic = jnp.array([p is None for p in params])
    count = len(participants)
    rows, columns = (np.asarray(a).reshape(-1) for a in np.meshgrid(
        np.arange(count), np.arange(count), indexing="ij"))
    play = make_league(spec, network, cfg.num_envs, cfg.pair_batch)
    outcomes = jax.device_get(play(stacked, is_heuristic, jnp.asarray(rows),
                                   jnp.asarray(columns), league_key(cfg.seed)))
    return league_table(outcomes, participants, rows, columns)


def write_league(table: pd.DataFrame, path: Path) -> Path:
    atomic_write_csv(Path(path), list(table.columns), table.to_dict("records"))
    return Path(path)


def read_league(path: Path) -> pd.DataFrame:
    try:
        table = pd.read_csv(path, keep_default_na=False)
    except (OSError, ValueError) as e:
        raise RepertoireError(f"{str(path)!r} is not a readable league table: {e}; "
                              f"re-create it with `qd league --overwrite`") from None
    if set(LEAGUE_COLUMNS) - set(table.columns):
        raise RepertoireError(f"{str(path)!r} is not a league table")
    return table


def win_matrix(table: pd.DataFrame) -> tuple[list[str], np.ndarray]:
    """Participants in table order and the (row, column) win-rate matrix."""
    names = list(dict.fromkeys(table["row"]))
    index = {n: i for i, n in enumerate(names)}
    m = np.full((len(names), len(names)), np.nan)
    for r in table.itertuples():
        m[index[r.row], index[r.column]] = r.win_rate
    return names, m


@dataclass(frozen=True)
class Standing:
    name: str
    mean_win_rate: float  # against every other participant, over both sides
    # The opponent it does worst against, "none" when it beats every opponent (its closest
    # contest is then no counter); counter_win_rate is its win share there either way.
    hardest_counter: str
    counter_win_rate: float
    beats: tuple[str, ...]  # opponents it beats more often than they beat it


def counter_text(s: Standing) -> str:
    """'cell 34 (51%)', or 'none' for a team that beats every opponent."""
    if s.hardest_counter == "none":
        return "none"
    return f"{s.hardest_counter} ({100 * s.counter_win_rate:.0f}%)"


def standings(table: pd.DataFrame) -> list[Standing]:
    """Per participant, best first, over both sides: against each opponent, its wins and
    losses as team 0 plus those as team 1 (the opponent's losses and wins as team 0). Its
    hardest counter is the opponent with the worst wins - losses ("none" if it beats them
    all); it beats those where wins > losses. `mean_win_rate` averages its win share over
    opponents."""
    names, _ = win_matrix(table)
    by_pair = {(r.row, r.column): r for r in table.itertuples()}
    out = []
    for a in names:
        scores = {}
        for b in names:
            if a == b:
                continue
            ab, ba = by_pair[(a, b)], by_pair[(b, a)]
            wins, losses = ab.wins + ba.losses, ab.losses + ba.wins
            scores[b] = (wins, losses, wins / max(ab.episodes + ba.episodes, 1))
        if not scores:
            continue
        counter = min(scores, key=lambda b: (scores[b][0] - scores[b][1], b))
        beats = tuple(b for b, s in scores.items() if s[0] > s[1])
        out.append(Standing(
            name=a, mean_win_rate=float(np.mean([s[2] for s in scores.values()])),
            hardest_counter="none" if len(beats) == len(scores) else counter,
            counter_win_rate=scores[counter][2], beats=beats))
    return sorted(out, key=lambda s: -s.mean_win_rate)


def league_png(table: pd.DataFrame, labels: dict[str, str], title: str) -> bytes:
    """The matchup matrix as a PNG: row participant's win rate as team 0 against the column
    participant as team 1; `labels` adds a line (the tags) under a participant's name."""
    from qd_core.plots import pyplot, figure_png

    plt = pyplot()
    names, m = win_matrix(table)
    size = max(5.0, 0.75 * len(names) + 3.0)
    fig, ax = plt.subplots(figsize=(size + 1.5, size))
    image = ax.imshow(m, cmap="RdYlGn", vmin=0.0, vmax=1.0)
    for i in range(len(names)):
        for j in range(len(names)):
            if np.isfinite(m[i, j]):
                ax.text(j, i, f"{100 * m[i, j]:.0f}", ha="center", va="center", fontsize=8)
    ticks = [n + (f"\n{labels[n]}" if labels.get(n) else "") for n in names]
    ax.set_xticks(range(len(names)), ticks, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(names)), ticks, fontsize=7)
    ax.set_xlabel("team 1 (column)")
    ax.set_ylabel("team 0 (row)")
    ax.set_title(title, fontsize=10)
    fig.colorbar(image, ax=ax, label="row's win rate (the numbers: in %)", fraction=0.046)
    fig.tight_layout()
    return figure_png(fig)


@dataclass(frozen=True)
class SideCheck:
    """How alike the two sides play, from a league table: where the side adapter is right,
    a team against itself wins about half its decided games, and a team wins as often as
    team 1 as it does as team 0 against the same opponent."""

    self_play: dict[str, tuple[float, float, float]]  # team: (decided win share, 95 % low, high)
    side_gap: dict[tuple[str, str], float]  # (A, B): A's win rate as team 0 - as team 1 vs B


def side_check(table: pd.DataFrame) -> SideCheck:
    by_pair = {(r.row, r.column): r for r in table.itertuples()}
    names, _ = win_matrix(table)
    self_play = {}
    for a in names:
        r = by_pair[(a, a)]
        decided = r.wins + r.losses
        low, high = wilson_interval(r.wins, decided)
        self_play[a] = (r.wins / max(decided, 1), low, high)
    gap = {(a, b): by_pair[(a, b)].wins / by_pair[(a, b)].episodes
           - by_pair[(b, a)].losses / by_pair[(b, a)].episodes
           for a in names for b in names if a != b}
    return SideCheck(self_play, gap)
