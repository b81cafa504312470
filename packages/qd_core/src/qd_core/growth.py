"""Growth: a repertoire that spreads over the grid by itself, from one strong team.

A growth run alternates, round after round, what was done by hand with `qd seeds` and
`qd evolve`:

1. **place**: every team of the repertoire plays `placement_envs` fresh battles; its win
   rate, eq 3.2 fitness and descriptors on those battles put it in the cell where it
   plays, the stronger of two in one cell kept (`placement.csv`);
2. **target**: every cell next to a strong one (8-neighbourhood) that holds no strong team
   is a candidate, its start team the strong neighbour that plays nearest to it; the round
   takes up to `seeds_per_round` of them, nearest first (`cell_gap`, each earlier attempt
   counting as one cell further), then the stronger start team (`targets.csv`). A cell is
   tried at most `max_attempts` times. While no team is strong, the strongest teams are
   trained in their own cells instead;
3. **shape**: one seed per target is trained from its start team toward the target cell's
   centre, with qd_core.shaping's bonus on both descriptors. Winning pulls a team back
   toward how it played, so the shaping target overshoots the cell: start + `reach` x
   k x (centre - start) on the cell's k-th attempt (k = 1 for a team trained in its own
   cell), clipped to [0, 1]. All seeds train in
   one program (`seeds/`), and each is also kept at `path_snapshots` evenly spaced points
   of its training (`seeds/path/`): on its way a seed passes through other cells, strong
   in some;
4. **evolve**: the seeds and their snapshots play the placement's battles too
   (`seed_placement.csv`), and
   MAP-Elites (Iso+LineDD by default) starts from one team per cell where they play, the
   repertoire's and the seeds' together, the stronger kept: a seed then meets only the
   strongest team of its own cell, not every elite whose few scoring battles happen to
   land there. Every starting team is scored afresh with the unshaped fitness and
   descriptors (`evolve/`).

The next round starts from this round's repertoire and from the teams its MAP-Elites
started from (`population.safetensors`): a search keeps a cell's team by its stored scores,
and a luckier, weaker offspring can take the stored cell of the strongest team of a played
cell, which would otherwise be lost. The run's repertoire is the last round's elites and
start teams placed once more (`placement.csv`), each in the cell where it plays, the
stronger of two kept; with the last round's metrics and curves it makes the run directory
read as an evolve run for `qd reevaluate`, `qd league`, `qd render` and `qd report`.
`lineage.csv` names for every elite the seed, snapshot or starting team it is nearest to in
parameter space (Iso+LineDD offspring differ from their parent by about 0.005 per weight,
seeds by whole training runs), and what that seed was trained from and toward.

Every stage writes its files atomically and the run records each finished stage in
`grow_state.json`, so a run killed at any point continues with `resume` and ends with the
same files: an unfinished shaping stage is trained again from its start (it is
deterministic), an unfinished evolve stage continues from its own run state.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import numpy as np

from qd_core.config import GrowthConfig
from qd_core.grid import GRID_SHAPE, GridShape, grid_centroids, grid_shape
from qd_core.repertoire import (
    REPERTOIRE_FILE, RUN_STATE_FILE, Repertoire, RepertoireError, load_repertoire,
    read_run_state_info,
)
from qd_core.placement import (
    PLACEMENT_FILE, PlacedTeam, place_teams, placed_repertoire, placement_columns,
    placement_key, played_view, write_placed_repertoire,
)
from qd_core.run import CONFIG_FILE, load_seed_policies, run_evolution, seed_labels
from qmix_rl.config import NetworkConfig
from smax_runtime.env import TeamEnv
from qmix_rl.checkpoint import params_to_tensors, tensors_to_params
from smax_runtime.fileio import (
    FileFormatError, atomic_write_bytes, atomic_write_csv, atomic_write_text, load_safetensors,
    save_safetensors,
)
from qmix_rl.networks import TeamParams

GROW_STATE_FILE = "grow_state.json"
LINEAGE_FILE = "lineage.csv"
POPULATION_FILE = "population.safetensors"
SEED_PLACEMENT_FILE = "seed_placement.csv"
TARGETS_FILE = "targets.csv"


# --- placement and targets (pure, on numpy) -------------------------------------------------

# A target is reached either from a strong neighbour, which the shaping moves a cell, or,
# where a weaker team already plays there, by that team trained toward its own cell: it
# need not move, only win more.
AIM_NEIGHBOUR = "neighbour"
AIM_OWN_CELL = "own cell"


@dataclass(frozen=True)
class Target:
    cell: int
    start: PlacedTeam
    goal: tuple[float, float]  # the shaping targets, one per descriptor
    attempt: int  # 1 for a cell's first try
    aim: str = AIM_NEIGHBOUR  # or AIM_OWN_CELL


def neighbours(cell: int, grid_shape: GridShape = GRID_SHAPE) -> list[tuple[int, bool]]:
    """The 8-neighbourhood of a cell as (cell, diagonal), inside the grid."""
    cols, rows = grid_shape
    r, c = divmod(cell, cols)
    out = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if (dr or dc) and 0 <= r + dr < rows and 0 <= c + dc < cols:
                out.append(((r + dr) * cols + c + dc, bool(dr and dc)))
    return out


def cell_gap(descriptor: Sequence[float], cell: int,
             grid_shape: GridShape = GRID_SHAPE) -> float:
    """How far a team that plays at `descriptor` is from `cell`: the distance to the nearest
    point of the cell's box in descriptor space (0 inside it)."""
    cols, rows = grid_shape
    r, c = divmod(cell, cols)
    lows, highs = np.array([c / cols, r / rows]), np.array([(c + 1) / cols, (r + 1) / rows])
    point = np.asarray(descriptor, dtype=float)
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lows - point, point - highs))))


def _strength(team: PlacedTeam) -> tuple:
    """Sorts the stronger team first: the higher win rate, then fitness."""
    return (-team.win_rate, -team.fitness)


def _rank(team: PlacedTeam) -> tuple:
    """`_strength`, ties to the lower team index."""
    return (*_strength(team), team.team)


def choose_targets(placed: Sequence[PlacedTeam], attempts: dict[int, int], count: int,
                   strong_win_rate: float, max_attempts: int, reach: float,
                   grid_shape: GridShape = GRID_SHAPE,
                   consolidate_from: float = 0.0, aim_high: Optional[int] = None
                   ) -> list[Target]:
    """The round's targets (module docstring, step 2), at most `count`.

    With `consolidate_from` > 0, a cell whose own team wins at least that often (and less
    than `strong_win_rate`) is aimed at from that team (AIM_OWN_CELL) rather than from a
    neighbour; such cells are ranked by attempts, then the stronger team, and the round
    takes them and the neighbour targets alternately, an own-cell target first.

    Where no team is strong, the `count` strongest teams are aimed at their own cells.

    With `aim_high` (0: the first descriptor, the grid's columns; 1: the second, its rows),
    cells further along that descriptor come first, and the nearest first within one bin."""
    view = played_view(placed)
    strong = {c: t for c, t in view.items() if t.win_rate >= strong_win_rate}
    open_cells = {c for c in range(grid_shape[0] * grid_shape[1])
                  if c not in strong and attempts.get(c, 0) < max_attempts}
    own = {c: t for c, t in view.items()
           if c in open_cells and consolidate_from > 0 and t.win_rate >= consolidate_from}
    if not strong:
        # Nothing strong to grow from (a pretrained team just under the line): the
        # strongest teams are trained in their own cells until one wins often enough.
        weak = sorted(((c, t) for c, t in view.items() if c in open_cells),
                      key=lambda kv: _rank(kv[1]))
        for cell, team in weak[:count]:
            own.setdefault(cell, team)
    # cell -> (gap, start): the best start is the strong neighbour that plays nearest to
    # the cell, the stronger of two as near. Gaps are rounded, so that cells as near but for
    # float rounding go by strength.
    options: dict[int, tuple[float, PlacedTeam]] = {}
    for cell, team in strong.items():
        for n, _ in neighbours(cell, grid_shape):
            if n in open_cells and n not in own:
                option = (round(cell_gap(team.descriptor, n, grid_shape), 6), team)
                options[n] = min(options.get(n, option), option,
                                 key=lambda o: (o[0], *_rank(o[1])))
    cols, rows = grid_shape
    # 0 for every cell without aim_high, else minus the cell's bin on that descriptor.
    height = (lambda c: 0) if aim_high is None else (
        lambda c: -(c % cols if aim_high == 0 else c // cols))
    # Nearest first: a seed moves a cell or two, so the cells its start team nearly plays in
    # are the likeliest to be reached; each earlier attempt counts as one cell further, so
    # that a cell missed waits for the untried ones about as near.
    step = min(1.0 / cols, 1.0 / rows)
    by_neighbour = [(cell, start, AIM_NEIGHBOUR) for cell, (_, start) in sorted(
        options.items(), key=lambda kv: (
            height(kv[0]), round(kv[1][0] + step * attempts.get(kv[0], 0), 6),
            *_strength(kv[1][1]), kv[0]))]
    by_own = [(cell, start, AIM_OWN_CELL) for cell, start in sorted(
        own.items(), key=lambda kv: (attempts.get(kv[0], 0), height(kv[0]),
                                     *_strength(kv[1]), kv[0]))]
    chosen = [x for pair in zip(by_own, by_neighbour) for x in pair]
    shorter = min(len(by_own), len(by_neighbour))
    chosen += by_own[shorter:] + by_neighbour[shorter:]
    centroids = np.asarray(grid_centroids(grid_shape))
    targets = []
    for cell, start, aim_kind in chosen[:count]:
        attempt = attempts.get(cell, 0) + 1
        # Seeds fall short of their shaping targets (docs/findings.md, "Growth: aiming
        # further"), so a neighbour's attempt k aims k times as far; a team trained in its
        # own cell need not move, only win more, so its aim does not grow.
        far = reach * (attempt if aim_kind == AIM_NEIGHBOUR else 1)
        aim = np.array(start.descriptor)
        aim = np.clip(aim + far * (centroids[cell] - aim), 0.0, 1.0)
        targets.append(Target(cell, start, (float(aim[0]), float(aim[1])), attempt, aim_kind))
    return targets


@dataclass
class GrowthProgress:
    round: int  # 0-based
    rounds: int
    stage: str  # "place", "shape", "evolve", "done"
    message: str
    elapsed_s: float


def round_dir(out: Path, r: int) -> Path:
    return Path(out) / "rounds" / f"round_{r:02d}"


def _read_state(out: Path) -> dict:
    path = Path(out) / GROW_STATE_FILE
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise RepertoireError(f"{str(path)!r} is missing or damaged ({e}); start the growth "
                              f"run again with --overwrite") from None


def _write_state(out: Path, state: dict) -> None:
    atomic_write_text(Path(out) / GROW_STATE_FILE, json.dumps(state, indent=2) + "\n")


def _round_teams(out: Path, r: int, initial: list[TeamParams], initial_labels: list[str]):
    """The teams a round starts from: the starting teams in round 0, else the previous
    round's repertoire (labels "round r-1 cell N") and the teams its MAP-Elites started
    from (their own labels). MAP-Elites keeps a cell's team by its stored scores, so a
    luckier, weaker offspring can take the stored cell of the strongest team of a played
    cell; carried over, that team is placed again and keeps its played cell."""
    if r == 0:
        return initial, list(initial_labels), [-1] * len(initial)
    rep = load_repertoire(round_dir(out, r - 1) / "evolve")
    cells = sorted(int(c) for c in rep.cells())
    carried, carried_labels = _read_population(round_dir(out, r - 1))
    return ([rep.elite(c) for c in cells] + carried,
            [f"round {r - 1} cell {c}" for c in cells] + carried_labels,
            cells + [-1] * len(carried))


def _write_population(rdir: Path, teams: list[TeamParams], labels: list[str]) -> None:
    """The teams a round's MAP-Elites starts from (`population.safetensors`), in order."""
    stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x, np.float32) for x in xs]),
                           *teams)
    tensors = {f"team/{k}": v for k, v in params_to_tensors(stacked).items()}
    save_safetensors(rdir / POPULATION_FILE, tensors, {"labels": json.dumps(labels)})


def _read_population(rdir: Path) -> tuple[list[TeamParams], list[str]]:
    path = rdir / POPULATION_FILE
    try:
        tensors, meta = load_safetensors(path, "growth population file")
        labels = json.loads(meta["labels"])
    except (FileFormatError, KeyError, ValueError) as e:
        raise RepertoireError(f"{str(path)!r} is missing or damaged ({e}); start the growth "
                              f"run again with --overwrite") from None
    stacked = tensors_to_params({k[len("team/"):]: v for k, v in tensors.items()
                                 if k.startswith("team/")})
    return [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(len(labels))], labels


def target_columns(names: Sequence[str]) -> tuple[str, ...]:
    return ("seed", "target_cell", "attempt", "start", "start_played_cell", "start_win_rate",
            *(f"target_{n}" for n in names), "aim")


def _attempts(out: Path, r: int) -> dict[int, int]:
    """How often each cell was a target in rounds before `r`."""
    counts: dict[int, int] = {}
    for past in range(r):
        for row in _read_csv(round_dir(out, past) / TARGETS_FILE):
            cell = int(row["target_cell"])
            counts[cell] = counts.get(cell, 0) + 1
    return counts


def _round_population(rdir: Path, teams: list[TeamParams], labels: list[str],
                      names: Sequence[str]):
    """The teams a round's MAP-Elites starts from: of the round's teams and seeds (in that
    order in `teams`), one per cell where they play on the placement's battles, the
    stronger kept (`played_view`)."""
    placed = _read_placements([rdir / PLACEMENT_FILE, rdir / SEED_PLACEMENT_FILE], labels,
                              names)
    keep = sorted(t.team for t in played_view(placed).values())
    return [teams[i] for i in keep], [labels[i] for i in keep]


def _read_placements(paths: Sequence[Path], labels: Sequence[str],
                     names: Sequence[str]) -> list[PlacedTeam]:
    """The placements in the CSV files `paths`, in order, checked to be those of the teams
    named `labels`; `names` are the run's descriptors."""
    rows = [row for path in paths for row in _read_csv(path)]
    placed = [PlacedTeam(i, row["label"], int(row["stored_cell"]), int(row["played_cell"]),
                         float(row["win_rate"]), float(row["fitness"]),
                         tuple(float(row[n]) for n in names))
              for i, row in enumerate(rows)]
    if [p.label for p in placed] != list(labels):
        raise RepertoireError(f"{paths[0].parent} holds placements of other teams than its "
                              f"round's; start the growth run again with --overwrite")
    return placed


def round_seeds(seeds_dir: Path, r: int, scenario: str, network: NetworkConfig):
    """Round `r`'s seeds, then the snapshots along their training (path.csv, if any): the
    teams, their labels and, per team, the index of the seed it is (or is a snapshot of)."""
    from qd_core.shaping import PATH_FILE

    teams, _ = load_seed_policies([str(seeds_dir)], scenario, network)
    labels = [f"round {r} seed {i}" for i in range(len(teams))]
    seed_of = list(range(len(teams)))
    if (seeds_dir / PATH_FILE).is_file():
        for row in _read_csv(seeds_dir / PATH_FILE):
            team, _ = load_seed_policies([str(seeds_dir / row["file"])], scenario, network)
            teams += team
            labels.append(f"round {r} seed {row['seed']} at {int(row['env_steps']):,} steps")
            seed_of.append(int(row["seed"]))
    return teams, labels, seed_of


def _read_csv(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _longest_round(state: dict) -> float:
    """The run time of the longest finished round: a round starts only if one that long
    still fits in the budget, so that a run ends near its budget rather than a round past
    it."""
    ends = sorted(state.get("round_ended_s", {}).values())
    return max((b - a for a, b in zip([0.0, *ends], ends)), default=0.0)


def first_policy(ref: str) -> str:
    """`ref` if it names one checkpoint, else the first checkpoint of the directory it names:
    a round's seeds take their sizes from it (each starts from its own team), and a seeds run
    loads one file."""
    from qmix_rl.checkpoint import policy_files, resolve_policy_path

    return str(ref) if not resolve_policy_path(ref).is_dir() else str(policy_files(ref)[0])


def starting_teams(refs: Sequence[str]):
    """The starting teams of `refs` (files, builtin:<name>, run directories), their network
    sizes, labels and scenario (the first team's; every other must share it). Raises
    qmix_rl's CheckpointError with the reason."""
    from qmix_rl.checkpoint import load_policy_checkpoint, policy_files

    first = load_policy_checkpoint(policy_files(refs[0])[0])
    teams, network = load_seed_policies(refs, first.spec.scenario, first.network)
    return teams, network, seed_labels(refs), first.spec.scenario


class _Growth:
    """One growth process: its config, the stages of a round, and `grow_state.json`, which
    records each finished stage so that a killed run continues where it was."""

    def __init__(self, cfg: GrowthConfig, out: Path, resume: bool,
                 on_progress: Callable[[GrowthProgress], None],
                 seed_progress: Optional[Callable], evolve_progress: Optional[Callable]):
        self.out = out
        if resume:
            self.state = _read_state(out)
            cfg = GrowthConfig.from_dict(self.state["config"])
        cfg.validate()
        self.initial, self.network, self.labels, self.scenario = starting_teams(
            cfg.init_policies)
        self.cfg = replace(cfg, evolve=replace(cfg.evolve, scenario=self.scenario,
                                               network=self.network))
        if not resume:
            self.state = {"config": self.cfg.to_dict(), "finished": [], "elapsed_s": 0.0,
                          "stopped": None}
            _write_state(out, self.state)
        self.finished = {tuple(x) for x in self.state["finished"]}
        self.descriptors = self.cfg.evolve.descriptors
        self.names = [d.name for d in self.descriptors]
        self.start, self.base_elapsed = time.perf_counter(), float(self.state["elapsed_s"])
        self.on_progress = on_progress
        self.seed_progress = seed_progress or (lambda p: None)
        self.evolve_progress = evolve_progress or (lambda p: None)

    def elapsed(self) -> float:
        return self.base_elapsed + time.perf_counter() - self.start

    def done(self, r: int, stage: str) -> None:
        self.finished.add((r, stage))
        self.state["finished"] = sorted([list(x) for x in self.finished])
        self.state["elapsed_s"] = round(self.elapsed(), 3)
        _write_state(self.out, self.state)

    def report(self, r: int, stage: str, message: str) -> None:
        self.on_progress(GrowthProgress(r, self.cfg.rounds, stage, message, self.elapsed()))

    def out_of_budget(self, r: int) -> bool:
        minutes = self.cfg.budget_minutes
        return ((r, "place") not in self.finished and bool(minutes)
                and self.elapsed() + _longest_round(self.state) > 60 * minutes)

    def place(self, r: int, rdir: Path, teams, team_labels, stored) -> None:
        cfg = self.cfg
        self.report(r, "place", f"placing {len(teams)} teams on {cfg.placement_envs} fresh envs")
        placed = place_teams(teams, team_labels, stored, self.scenario, self.network,
                             cfg.placement_envs, placement_key(cfg.seed, r), self.descriptors)
        targets = choose_targets(placed, _attempts(self.out, r), cfg.seeds_per_round,
                                 cfg.strong_win_rate, cfg.max_attempts, cfg.reach,
                                 grid_shape(self.descriptors),
                                 consolidate_from=cfg.consolidate_from,
                                 aim_high=self.names.index(cfg.aim_high) if cfg.aim_high
                                 else None)
        atomic_write_csv(rdir / PLACEMENT_FILE, placement_columns(self.names),
                         [p.row(self.names) for p in placed])
        atomic_write_csv(rdir / TARGETS_FILE, target_columns(self.names), [dict(
            seed=i, target_cell=t.cell, attempt=t.attempt, start=t.start.label,
            start_played_cell=t.start.played_cell, start_win_rate=t.start.win_rate,
            **{f"target_{n}": round(g, 4) for n, g in zip(self.names, t.goal)}, aim=t.aim)
            for i, t in enumerate(targets)])
        strong = sum(t.win_rate >= cfg.strong_win_rate for t in played_view(placed).values())
        self.done(r, "place")
        self.report(r, "place", f"{strong} strong cells where the teams play; "
                                f"{len(targets)} targets: "
                                + (", ".join(f"cell {t.cell} from {t.start.label}"
                                             for t in targets) or "none"))

    def shape(self, r: int, seeds_dir: Path, rows: list[dict], teams, team_labels) -> None:
        from qd_core.shaping import SEEDS_FILE, run_seeds

        cfg = self.cfg
        if seeds_dir.exists():
            shutil.rmtree(seeds_dir)  # an unfinished stage: trained again from its start
        seeds_dir.mkdir()
        by_label = dict(zip(team_labels, teams))
        self.report(r, "shape", f"training {len(rows)} seeds, "
                                f"{cfg.seeds.train.total_steps:,} env steps each")
        seeds_cfg = replace(
            cfg.seeds, init_policy=first_policy(cfg.init_policies[0]),
            targets=tuple(float(x[f"target_{self.names[0]}"]) for x in rows),
            spread_targets=tuple(float(x[f"target_{self.names[1]}"]) for x in rows),
            descriptors=self.descriptors,
            train=replace(cfg.seeds.train, seed=cfg.seed * 1000 + r))
        run_seeds(seeds_cfg, seeds_dir, self.seed_progress,
                  starts=[by_label[x["start"]] for x in rows],
                  start_labels=[x["start"] for x in rows], snapshots=cfg.path_snapshots)
        self.done(r, "shape")
        seeds = _read_csv(seeds_dir / SEEDS_FILE)
        self.report(r, "shape", "; ".join(
            f"seed {x['seed']} -> ({float(x[self.names[0]]):.2f}, "
            f"{float(x[self.names[1]]):.2f}) {100 * float(x['test_win_rate']):.0f}%"
            for x in seeds))

    def evolve(self, r: int, rdir: Path, seeds_dir: Path, teams, team_labels) -> None:
        cfg, scenario, network = self.cfg, self.scenario, self.network
        seed_teams, seed_labels, _ = round_seeds(seeds_dir, r, scenario, network)
        if not (rdir / SEED_PLACEMENT_FILE).is_file():
            # The round's placement key: the seeds play the teams' battles.
            placed_seeds = place_teams(seed_teams, seed_labels, [-1] * len(seed_teams),
                                       scenario, network, cfg.placement_envs,
                                       placement_key(cfg.seed, r), self.descriptors)
            atomic_write_csv(rdir / SEED_PLACEMENT_FILE, placement_columns(self.names),
                             [p.row(self.names) for p in placed_seeds])
        population, population_labels = _round_population(
            rdir, list(teams) + seed_teams, team_labels + seed_labels, self.names)
        _write_population(rdir, population, population_labels)
        evolve_dir = rdir / "evolve"
        continuing = _evolve_stage_can_continue(evolve_dir)
        if not continuing and evolve_dir.exists():
            shutil.rmtree(evolve_dir)
        evolve_dir.mkdir(exist_ok=True)
        kept_seeds = sum(label in seed_labels for label in population_labels)
        self.report(r, "evolve", f"MAP-Elites from {len(population)} teams, one per cell "
                                 f"where they play ({kept_seeds} of the {len(seed_teams)} "
                                 f"seeds and their snapshots), "
                                 f"{cfg.evolve_iterations:,} iterations")
        summary = run_evolution(cfg.evolve_config(r, TeamEnv(scenario).spec.max_steps),
                                evolve_dir, seeds=population, seed_refs=population_labels,
                                on_progress=self.evolve_progress, resume=continuing)
        self.state.setdefault("round_ended_s", {})[str(r)] = round(self.elapsed(), 3)
        self.done(r, "evolve")
        (evolve_dir / RUN_STATE_FILE).unlink(missing_ok=True)  # the round is complete
        final = summary["final"]
        self.report(r, "evolve", f"coverage {final['coverage']:.0f}%, max fitness "
                                 f"{final['max_fitness']:.3f}")

    def round(self, r: int) -> Optional[str]:
        """Run what is left of round `r`; why the run stops here, or None to go on."""
        from qd_core.shaping import SEEDS_FILE

        if (r, "evolve") in self.finished:
            return None
        if self.out_of_budget(r):
            return "budget"
        rdir = round_dir(self.out, r)
        rdir.mkdir(parents=True, exist_ok=True)
        teams, team_labels, stored = _round_teams(self.out, r, self.initial, self.labels)
        if (r, "place") not in self.finished:
            self.place(r, rdir, teams, team_labels, stored)
        rows = _read_csv(rdir / TARGETS_FILE)
        if not rows:
            return "no target left"
        seeds_dir = rdir / "seeds"
        if (r, "shape") not in self.finished and (seeds_dir / SEEDS_FILE).is_file():
            self.done(r, "shape")  # killed after its last file, before the state said so
        if (r, "shape") not in self.finished:
            self.shape(r, seeds_dir, rows, teams, team_labels)
        self.evolve(r, rdir, seeds_dir, teams, team_labels)
        return None


def _evolve_stage_can_continue(evolve_dir: Path) -> bool:
    """Whether a round's MAP-Elites left a run state that can be read (else it starts again)."""
    if not (evolve_dir / RUN_STATE_FILE).is_file():
        return False
    try:
        read_run_state_info(evolve_dir / RUN_STATE_FILE)
    except RepertoireError:
        return False
    return True


def run_growth(cfg: GrowthConfig, out: Path, resume: bool = False,
               on_progress: Callable[[GrowthProgress], None] = lambda p: None,
               seed_progress: Optional[Callable] = None,
               evolve_progress: Optional[Callable] = None) -> dict:
    """Run (or with `resume`, continue) growth into `out`, which must exist. Returns a
    summary: rounds run, why it stopped, the run's repertoire path."""
    out = Path(out)
    run = _Growth(cfg, out, resume, on_progress, seed_progress, evolve_progress)
    stopped = "rounds"
    for r in range(run.cfg.rounds):
        if (why := run.round(r)) is not None:
            stopped = why
            break
    last = max((x for x, stage in run.finished if stage == "evolve"), default=None)
    if last is None and stopped == "no target left":
        raise RepertoireError("no starting team plays in a cell that can be aimed at; give "
                              "another --init-policy")
    if last is None:
        raise RepertoireError("the budget ended before the first round finished; raise "
                              "--budget-minutes")
    _finish(out, run.cfg, last, run.network, run.labels, run.initial)
    run.state["stopped"] = stopped
    run.state["elapsed_s"] = round(run.elapsed(), 3)
    _write_state(out, run.state)
    run.report(last, "done", f"{last + 1} rounds ({stopped}); repertoire in "
                             f"{out / REPERTOIRE_FILE}")
    return dict(rounds=last + 1, stopped=stopped, repertoire=str(out / REPERTOIRE_FILE),
                elapsed_s=run.state["elapsed_s"])


def _finish(out: Path, cfg: GrowthConfig, last: int, network: NetworkConfig,
            labels: list[str], initial: list[TeamParams]) -> None:
    """The run's repertoire (`_write_played_repertoire`), the last round's search figures,
    its config, and the lineage of every elite."""
    evolve_dir = round_dir(out, last) / "evolve"
    for name in ("metrics.csv", "curves.png"):
        if (evolve_dir / name).is_file():
            atomic_write_bytes(out / name, (evolve_dir / name).read_bytes())
    _write_played_repertoire(out, cfg, last, labels, initial)
    run_config = json.loads((evolve_dir / CONFIG_FILE).read_text())
    run_config["seed_policies"] = list(cfg.init_policies)
    run_config["grow"] = {"rounds": last + 1, **cfg.to_dict()}
    atomic_write_text(out / CONFIG_FILE, json.dumps(run_config, indent=2) + "\n")
    write_lineage(out, last, network, labels, initial, cfg.evolve.scenario)


def _write_played_repertoire(out: Path, cfg: GrowthConfig, last: int, labels: list[str],
                             initial: list[TeamParams]) -> None:
    """The run's repertoire: the last round's elites and the teams its MAP-Elites started
    from, placed once more on fresh battles (`placement.csv`; the battles a next round
    would place them on), each in the cell where it plays with the fitness and descriptors
    of those battles, the stronger of two kept, so that no team the last round's search
    displaced from its stored cell is lost."""
    teams, team_labels, stored = _round_teams(out, last + 1, initial, labels)
    write_placed_repertoire(out, teams, team_labels, stored,
                            load_repertoire(round_dir(out, last) / "evolve"),
                            cfg.placement_envs, placement_key(cfg.seed, last + 1),
                            f"growth, {last + 1} rounds: each team in the cell where it plays")


def round_repertoire(out: Path, r: int) -> Repertoire:
    """The repertoire a growth run in `out` would leave had it stopped after round `r`:
    that round's elites and start teams, each where it plays on the next placement's
    battles (the next round's `placement.csv`, or after the last round the run's own)."""
    out = Path(out)
    cfg = GrowthConfig.from_dict(_read_state(out)["config"])
    initial, _, labels, _ = starting_teams(cfg.init_policies)
    teams, team_labels, _ = _round_teams(out, r + 1, initial, labels)
    following = round_dir(out, r + 1) / PLACEMENT_FILE
    placed = _read_placements([following if following.is_file() else out / PLACEMENT_FILE],
                              team_labels, [d.name for d in cfg.evolve.descriptors])
    return placed_repertoire(teams, placed, load_repertoire(round_dir(out, r) / "evolve"))


def write_lineage(out: Path, last: int, network: NetworkConfig, labels: list[str],
                  initial: list[TeamParams], scenario: str) -> None:
    """lineage.csv: per elite of the run's repertoire, its nearest origin (a starting team or
    a seed of any round or a snapshot along its training) by the Euclidean distance between
    all parameters, and for a seed the team it was trained from and the cell it was aimed
    at."""
    origins, info = [], []
    for team, label in zip(initial, labels):
        origins.append(team)
        info.append(dict(origin=label, origin_round="", start="", target_cell=""))
    for r in range(last + 1):
        targets = _read_csv(round_dir(out, r) / TARGETS_FILE)
        teams, seed_labels, seed_of = round_seeds(round_dir(out, r) / "seeds", r, scenario,
                                                  network)
        for team, label, i in zip(teams, seed_labels, seed_of):
            origins.append(team)
            info.append(dict(origin=label, origin_round=r, start=targets[i]["start"],
                             target_cell=targets[i]["target_cell"]))
    flat = np.stack([np.concatenate([np.ravel(x) for x in jax.tree.leaves(o)]) for o in origins])
    rep = load_repertoire(out)
    rows = []
    for cell in sorted(int(c) for c in rep.cells()):
        elite = np.concatenate([np.ravel(x) for x in jax.tree.leaves(rep.elite(cell))])
        dist = np.linalg.norm(flat - elite[None], axis=1)
        j = int(np.argmin(dist))
        rows.append(dict(cell=cell, **info[j], parameter_distance=round(float(dist[j]), 4)))
    atomic_write_csv(out / LINEAGE_FILE, ("cell", "origin", "origin_round", "start",
                                          "target_cell", "parameter_distance"), rows)


__all__ = ["GrowthConfig", "GrowthProgress", "PlacedTeam", "Target", "choose_targets",
           "place_teams", "placed_repertoire", "played_view", "round_repertoire", "run_growth",
           "round_dir",
           "GROW_STATE_FILE", "LINEAGE_FILE"]
