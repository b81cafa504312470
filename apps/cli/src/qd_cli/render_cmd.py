"""`qd render`: one GIF per chosen elite, all on the same PRNG key; `qd report`: the HTML page."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from qd_cli.common import CliError, console
from qd_cli.selection import choose_cells, load_run_repertoire
from playstyle_eval.config import DEFAULT_FITNESS_THRESHOLD


def _tags_by_cell(run_dir: Path) -> dict[int, str]:
    """Tags from an earlier `qd reevaluate`, if there was one."""
    from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation
    from qd_core.repertoire import RepertoireError

    path = Path(run_dir) / REEVALUATION_FILE
    if not path.is_file():
        return {}
    try:
        table = read_reevaluation(path)
    except (RepertoireError, ValueError) as e:
        raise CliError(f"cannot read the tags in {path}: {e}") from None
    return {int(r["cell"]): str(r["tags"]) for r in table.to_dict("records")}


def _reevaluation(run_dir: Path, option: str):
    from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation
    from qd_core.repertoire import RepertoireError

    path = Path(run_dir) / REEVALUATION_FILE
    if not path.is_file():
        raise CliError(f"{option} needs the re-evaluation: run `qd reevaluate {run_dir} "
                       f"--all-cells` first")
    try:
        return read_reevaluation(path)
    except (RepertoireError, ValueError) as e:
        raise CliError(f"cannot read {path}: {e}") from None


def _strong_cells(run_dir: Path) -> list[int]:
    """The stored cells of the teams that play in a strong cell, strongest first."""
    from playstyle_eval.strong import strong_teams

    kept = strong_teams(_reevaluation(run_dir, "--strong")).sort_values(
        ["win_rate", "cell"], ascending=[False, True])
    return [int(c) for c in kept["cell"]]


def _style_cells(run_dir: Path) -> list[int]:
    """The stored cells of each named playstyle's team (qd styles), in style order."""
    from playstyle_eval.styles import style_teams
    from playstyle_eval.tags import TagThresholds

    teams = style_teams(_reevaluation(run_dir, "--styles"), TagThresholds().min_episode_share)
    return list(dict.fromkeys(t.cell for t in teams if t is not None))


def render(
    run_dir: Path = typer.Argument(..., help="An evolve run directory."),
    cells: Optional[str] = typer.Option(None, help="Cells to render, e.g. 22,32."),
    threshold: float = typer.Option(
        DEFAULT_FITNESS_THRESHOLD, help="Else: every elite with fitness above this."),
    top: Optional[int] = typer.Option(None, help="Else: the K best elites."),
    strong: bool = typer.Option(
        False, help="Instead: the team of every strong cell where it plays (re-evaluated win "
                    "rate >= 80 %, from `qd reevaluate`), so that the report can show each "
                    "strong cell's GIF."),
    styles: bool = typer.Option(
        False, help="Also: the team of each named playstyle (as `qd styles` lists them), so "
                    "that the report's playstyles table shows each one's GIF."),
    seed: int = typer.Option(0, help="PRNG seed of the episode (the same for every elite)."),
    out: Optional[Path] = typer.Option(None, help="GIF directory; default RUN_DIR/gifs."),
    fps: int = typer.Option(20, help="GIF frames per second (4 frames per env step)."),
    compact: bool = typer.Option(
        False, help="About 2.4x smaller GIFs (unchanged pixels left transparent), for about "
                    "0.35 s more per GIF."),
    overwrite: bool = typer.Option(False, help="Replace existing GIFs of these cells."),
) -> None:
    """Render one episode per elite as RUN_DIR/gifs/cell_<i>.gif, units by type and team,
    health bars, attacks, and the cell, fitness and tags (from `qd reevaluate`) in the frame.

    Example: qd render runs/evo --cells 22,32 --seed 0
    """
    from playstyle_eval.render import render_elites
    from playstyle_eval.report import GIF_DIR
    from smax_runtime.env import TeamEnv
    from qmix_rl.networks import TeamNetworks

    if fps < 1:
        raise CliError(f"--fps must be >= 1, got {fps}")
    rep = load_run_repertoire(run_dir)
    if strong or styles:
        if top is not None or cells is not None:
            raise CliError("--strong and --styles choose the teams; drop --top / --cells")
        chosen = _strong_cells(run_dir) if strong else []
        if styles:
            chosen += [c for c in _style_cells(run_dir) if c not in chosen]
        if not chosen:
            console.print("no strong cell or named playstyle in the re-evaluation: no GIF "
                          "to render")
            return
    else:
        chosen = choose_cells(rep, threshold, top, cells)
    gif_dir = Path(out) if out is not None else Path(run_dir) / GIF_DIR
    existing = [gif_dir / f"cell_{c}.gif" for c in chosen if (gif_dir / f"cell_{c}.gif").exists()]
    if existing and not overwrite:
        raise CliError(f"{existing[0]} already exists; pass --overwrite to replace it")
    try:
        gif_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"cannot create {gif_dir}: {e.strerror}") from None
    tags = _tags_by_cell(run_dir)
    captions = {c: f"cell {c} | fitness {rep.fitness[c]:.3f}" + (f"\n{tags[c]}" if tags.get(c)
                                                                else "") for c in chosen}
    team_env = TeamEnv(rep.spec.scenario)
    render_elites(gif_dir, team_env, TeamNetworks(team_env.spec, rep.network),
                  [(c, rep.elite(c)) for c in chosen], seed, captions, fps, compact,
                  on_gif=lambda i, path, s: console.print(f"[{i}/{len(chosen)}] {path} ({s:.1f} s)"))


def report(
    run_dir: Path = typer.Argument(..., help="An evolve run directory."),
    out: Optional[Path] = typer.Option(None, help="HTML file; default RUN_DIR/report.html."),
) -> None:
    """Write one self-contained HTML page: heat map, curves, seed learning curves, the
    re-evaluation table with tags and the GIFs. Rewritten on each call (it only summarises).

    Example: qd report runs/evo
    """
    from playstyle_eval.report import write_report
    from qd_core.repertoire import RepertoireError

    load_run_repertoire(run_dir)  # a clean error for a missing or damaged run
    try:
        path = write_report(Path(run_dir), out)
    except RepertoireError as e:
        raise CliError(str(e)) from None
    except OSError as e:
        raise CliError(f"cannot write the report: {e}") from None
    console.print(f"report written to {path}")
