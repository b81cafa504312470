"""The run report: one HTML page that works from file:// with no server and no network;
figures are inlined, GIFs are the run's files, linked relative to the page. It is what a
designer opens first.

Sections: the run's final metrics, the strong cells (summary line and re-evaluated win-rate
heat map), the explorer (the grid where every filled cell can be clicked for its card, with
filters: playstyle_eval.explorer), the fitness heat map, the metric curves, the learning
curve of each seed policy that has one, the lineage of a growth run, the sortable elites
table, the league with its ratings, the GIFs, and the config. A missing part says which
command makes it instead of failing the page.
"""

from __future__ import annotations

import base64
import csv
import html
import json
from pathlib import Path
from typing import Optional

from playstyle_eval.explorer import (
    EXPLORER_STYLE, elites_table_html, explorer_html, explorer_script, gif_src,
)
from playstyle_eval.reevaluate import REEVALUATION_FILE, read_reevaluation
from playstyle_eval.render import GIFS_META_FILE
from playstyle_eval.styles import NAMED_STYLES, style_teams
from playstyle_eval.summary import summarize_repertoire, win_rate_heatmap_png
from playstyle_eval.tags import TAG_LABELS, TagThresholds
from qd_core.config import descriptor_specs
from qd_core.grid import grid_shape
from qd_core.descriptors import descriptor_label
from qmix_rl.checkpoint import BUILTIN_PREFIX, resolve_policy_path
from smax_runtime.fileio import atomic_write_text

REPORT_FILE = "report.html"
GIF_DIR = "gifs"

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.3em 0.6em; text-align: right; }
td.tags, th.tags { text-align: left; }
.note { color: #a60; } .grid { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0; } figcaption { font-size: 0.85em; max-width: 480px; }
img { max-width: 100%; }
""" + EXPLORER_STYLE


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def _image(path: Path, alt: str, mime: str = "image/png") -> str:
    return f'<img src="{_data_uri(path, mime)}" alt="{html.escape(alt)}">'


def _missing(what: str, command: str) -> str:
    return f'<p class="note">No {html.escape(what)} yet: run <code>{html.escape(command)}</code>.</p>'


def seed_learning_curves(run_dir: Path, seed_refs: list[str]) -> list[tuple[str, Path]]:
    """(seed ref, learning-curve PNG) for each seed policy that has one: a bundled policy's
    ships next to it; a pretrain run's lies in its run directory."""
    found = []
    for ref in seed_refs:
        try:
            path = resolve_policy_path(ref)
        except ValueError:
            continue
        if ref.startswith(BUILTIN_PREFIX):
            candidates = [path.with_name(f"{path.stem}_learning_curve.png")]
        elif path.is_dir():  # a `qd pretrain` run directory
            candidates = [path / "learning_curve.png"]
        else:
            # Seed paths are recorded as given, relative to where `qd evolve` ran.
            candidates = [path.parent / "learning_curve.png",
                          run_dir.parent / path.parent.name / "learning_curve.png"]
        for c in candidates:
            if c.is_file():
                found.append((ref, c))
                break
    return found


def _metrics_summary(run_dir: Path) -> str:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        return _missing("metrics", f"qd evolve --out {run_dir}")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return _missing("metrics", f"qd evolve --resume {run_dir}")
    last = rows[-1]
    return (
        f"<p>{int(float(last['iteration'])):,} iterations, {int(float(last['env_steps'])):,} env "
        f"steps in {float(last['wall_time']):,.0f} s: coverage <b>{float(last['coverage']):.0f}%</b>, "
        f"max fitness <b>{float(last['max_fitness']):.3f}</b>, QD score "
        f"<b>{float(last['qd_score']):.2f}</b>.</p>"
    )


def _reevaluation_table(run_dir: Path) -> str:
    path = run_dir / REEVALUATION_FILE
    if not path.is_file():
        return _missing("re-evaluation", f"qd reevaluate {run_dir}")
    return elites_table_html(read_reevaluation(path), TagThresholds().min_episode_share)


def _explorer(run_dir: Path, gif_dir: Path, page_dir: Optional[Path], shape) -> str:
    path = run_dir / REEVALUATION_FILE
    if not path.is_file():
        return _missing("re-evaluation", f"qd reevaluate {run_dir} --all-cells")
    return explorer_html(run_dir, read_reevaluation(path), gif_dir, page_dir,
                         TagThresholds().min_episode_share, shape)


def _repertoire_quality(run_dir: Path, shape) -> str:
    """The summary line and the win-rate heat map, from the re-evaluation table."""
    path = run_dir / REEVALUATION_FILE
    if not path.is_file():
        return _missing("re-evaluation", f"qd reevaluate {run_dir} --all-cells")
    table = read_reevaluation(path)
    summary = summarize_repertoire(table, TagThresholds().min_episode_share, shape=shape)
    png = win_rate_heatmap_png(table, "Re-evaluated win rate, each team where it plays", shape)
    note = (f" ({int(table['episodes'].iloc[0])} fresh envs per elite)"
            if "episodes" in table.columns and len(table) else "")
    return (f"<p><b>{html.escape(summary.line())}</b>{html.escape(note)}.</p>"
            f'<img src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}" '
            f'alt="win-rate heat map">'
            "<p>Each elite is drawn in the cell of the descriptors it showed on the "
            "re-evaluation's episodes (<i>plays in</i> below), the stronger of two in one "
            "cell; grey cells hold no re-evaluated team; "
            f"<code>qd reevaluate {html.escape(str(run_dir))} --all-cells</code> covers every "
            "filled cell.</p>")


def _styles(run_dir: Path, gif_dir: Path, page_dir: Optional[Path]) -> str:
    """The thesis' named playstyles, each with the strongest team that shows it and its GIF."""
    path = run_dir / REEVALUATION_FILE
    if not path.is_file():
        return _missing("re-evaluation", f"qd reevaluate {run_dir} --all-cells")
    share = TagThresholds().min_episode_share
    out = ["<table><tr><th>playstyle</th><th>team (plays in)</th><th>win rate (95% CI)</th>"
           "<th>rule fired in</th><th>tags</th><th>episode</th></tr>"]
    for style, team in zip(NAMED_STYLES, style_teams(read_reevaluation(path), share)):
        if team is None:
            out.append(f"<tr><td>{html.escape(TAG_LABELS[style])}</td><td colspan=5>the rule "
                       "fired in no re-evaluated battle</td></tr>")
            continue
        gif = gif_dir / f"cell_{team.cell}.gif"
        episode = (f'<img src="{html.escape(gif_src(gif, page_dir))}" alt="cell {team.cell}" '
                   f'loading="lazy" width="160">' if gif.is_file() else
                   f"<code>qd render {html.escape(str(run_dir))} --cells {team.cell}</code>")
        fired = f"{100 * team.share:.0f}%" + ("" if team.shown else " (shown by no team: "
                                                                      "the nearest)")
        out.append(f"<tr><td>{html.escape(team.label)}</td><td>{team.cell} "
                   f"({team.played_cell})</td><td>{team.win_rate_text()}</td><td>{fired}</td>"
                   f"<td>{html.escape(team.tags or '-')}</td><td>{episode}</td></tr>")
    out.append(f"</table><p>A team shows a playstyle when its rule fired in at least "
               f"{100 * share:.0f}% of its re-evaluation battles; each row is the strongest "
               f"such team (<code>qd styles {html.escape(str(run_dir))}</code> prints the "
               f"same table).</p>")
    return "".join(out)


def _league(run_dir: Path) -> str:
    """The matchup matrix and, per participant, its rating, Nash weight, hardest counter and
    what it beats; the Nash support and the cycles."""
    from playstyle_eval.league import (
        LEAGUE_FILE, LEAGUE_PNG, counter_text, read_league, standings,
    )
    from playstyle_eval.ratings import (
        CYCLE_SHARE, cycles, cycles_text, nash_support, pair_results, rating_text,
        ratings_table,
    )

    path = run_dir / LEAGUE_FILE
    if not path.is_file():
        return _missing("league", f"qd league {run_dir} --top 10 --include-heuristic")
    table = read_league(path)
    out = []
    if (run_dir / LEAGUE_PNG).is_file():
        out.append(_image(run_dir / LEAGUE_PNG, "league matrix"))
    episodes = int(table["episodes"].iloc[0]) if len(table) else 0
    rated = ratings_table(table)
    ratings = {r["team"]: r for r in rated.to_dict("records")}
    out.append(f"<p>Each pair played {episodes} battles per side on the same keys; a cell is "
               "the row's win rate as team 0 against the column as team 1. Over both sides, "
               "best rated first: the Bradley-Terry rating (Elo scale, relative to the "
               "league's mean, with its 95 % interval) and the team's weight in the Nash "
               "mixture of the meta-game:</p><table><tr><th>team</th><th>rating</th>"
               "<th>Nash weight</th><th>mean win rate</th><th>hardest counter "
               "(its win rate there)</th><th>beats</th></tr>")
    for s in sorted(standings(table), key=lambda s: -ratings[s.name]["rating"]):
        r = ratings[s.name]
        out.append(f"<tr><td>{html.escape(s.name)}</td><td>{rating_text(r)}</td>"
                   f"<td>{r['nash_weight']:.2f}</td><td>{100 * s.mean_win_rate:.0f}%</td>"
                   f"<td>{html.escape(counter_text(s))}</td>"
                   f"<td>{html.escape(', '.join(s.beats) or '-')}</td></tr>")
    out.append("</table>")
    out.append(f"<p>Nash support (the teams no single team exploits on average, heaviest "
               f"first): {html.escape(', '.join(nash_support(rated)))}.</p>"
               f"<p>Cycles A &gt; B &gt; C &gt; A, each edge at least "
               f"{100 * CYCLE_SHARE:.0f} % over both sides: "
               f"{html.escape(cycles_text(cycles(pair_results(table))))}.</p>")
    return "".join(out)


def _lineage(run_dir: Path) -> str:
    """Where each elite of a `qd grow` run came from (its lineage.csv), with its re-evaluated
    win rate and the cell where it plays when the re-evaluation has them."""
    from qd_core.growth import LINEAGE_FILE

    with open(run_dir / LINEAGE_FILE, newline="") as f:
        rows = list(csv.DictReader(f))
    played = {}
    if (run_dir / REEVALUATION_FILE).is_file():
        table = read_reevaluation(run_dir / REEVALUATION_FILE)
        played = {int(r["cell"]): r for r in table.to_dict("records")}
    out = ["<p>Each elite's nearest origin in parameter space: a starting team, or a seed "
           "that growth trained from <i>start</i> toward <i>aimed at</i>; Iso+LineDD "
           "offspring stay within a small distance of their origin.</p><table><tr>"
           "<th>cell</th><th>plays in</th><th>win rate</th><th>origin</th><th>start</th>"
           "<th>aimed at</th><th>parameter distance</th></tr>"]
    for r in rows:
        seen = played.get(int(r["cell"]))
        where = "" if seen is None else str(seen["played_cell"])
        rate = "" if seen is None else f"{100 * float(seen['win_rate']):.0f}%"
        out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in (
            r["cell"], where, rate, r["origin"], r["start"] or "-", r["target_cell"] or "-",
            r["parameter_distance"])) + "</tr>")
    out.append("</table>")
    return "".join(out)


def _gifs(run_dir: Path, gif_dir: Path, page_dir: Optional[Path]) -> str:
    gifs = sorted(gif_dir.glob("cell_*.gif"), key=lambda p: int(p.stem.split("_")[1])) \
        if gif_dir.is_dir() else []
    if not gifs:
        return _missing("GIFs", f"qd render {run_dir}")
    captions = {}
    meta = gif_dir / GIFS_META_FILE
    if meta.is_file():
        captions = {e["file"]: e["caption"] for e in json.loads(meta.read_text())}
    figs = [
        f'<figure><img src="{html.escape(gif_src(g, page_dir))}" alt="{g.stem}" '
        f'loading="lazy"><figcaption>'
        f"{html.escape(captions.get(g.name, g.stem))}</figcaption></figure>"
        for g in gifs
    ]
    return '<div class="grid">' + "".join(figs) + "</div>"


def build_report(run_dir: Path, gif_dir: Optional[Path] = None,
                 page_dir: Optional[Path] = None) -> str:
    """The page's HTML; `page_dir` is where it will be written (GIF links are relative to
    it; None: the GIFs' own paths)."""
    run_dir = Path(run_dir)
    gif_dir = Path(gif_dir) if gif_dir is not None else run_dir / GIF_DIR
    config = {}
    if (run_dir / "config.json").is_file():
        config = json.loads((run_dir / "config.json").read_text())
    evolve = config.get("evolve", {})
    seeds = config.get("seed_policies", [])
    specs = descriptor_specs(evolve.get("descriptors"))
    axes = [descriptor_label(s.name) for s in specs]
    shape = grid_shape(specs)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>QD run {html.escape(run_dir.name)}"
        f"</title><style>{_STYLE}</style></head><body>",
        f"<h1>Playstyle repertoire: {html.escape(str(run_dir))}</h1>",
        f"<p>Scenario <b>{html.escape(str(evolve.get('scenario', '?')))}</b>; seed policies: "
        f"{html.escape(', '.join(seeds) or 'none')}.</p>",
        _metrics_summary(run_dir),
        "<h2>Strong cells: the re-evaluated win rate where each team plays</h2>",
        _repertoire_quality(run_dir, shape),
        "<h2>Named playstyles: the strongest team that shows each</h2>",
        _styles(run_dir, gif_dir, page_dir),
        "<h2>Explore: click a cell to see its team</h2>",
        _explorer(run_dir, gif_dir, page_dir, shape),
        "<h2>Fitness over the grid</h2>",
        f"<p>x: {html.escape(axes[0])}, y: {html.escape(axes[1])}; cell index = column + "
        f"{shape[0]} x row.</p>",
        _image(run_dir / "heatmap.png", "heat map") if (run_dir / "heatmap.png").is_file()
        else _missing("heat map", f"qd evolve --out {run_dir}"),
        "<h2>Coverage, max fitness and QD score</h2>",
        _image(run_dir / "curves.png", "curves") if (run_dir / "curves.png").is_file()
        else _missing("metric curves", f"qd evolve --out {run_dir}"),
        "<h2>Seed policies</h2>",
    ]
    curves = seed_learning_curves(run_dir, seeds)
    parts += [f"<h3>{html.escape(ref)}</h3>{_image(p, ref)}" for ref, p in curves] or [
        "<p>No seed policy with a learning curve.</p>"]
    from qd_core.growth import LINEAGE_FILE

    if (run_dir / LINEAGE_FILE).is_file():
        parts += ["<h2>Lineage: what growth made each elite from</h2>", _lineage(run_dir)]
    parts += ["<h2>Re-evaluated elites</h2>", _reevaluation_table(run_dir),
              "<h2>League: the elites against each other</h2>", _league(run_dir),
              "<h2>One episode per elite (same PRNG key for all)</h2>",
              _gifs(run_dir, gif_dir, page_dir),
              "<h2>Config</h2>", f"<pre>{html.escape(json.dumps(config, indent=2))}</pre>",
              explorer_script() if (run_dir / REEVALUATION_FILE).is_file() else "",
              "</body></html>"]
    return "\n".join(parts)


def write_report(run_dir: Path, out: Optional[Path] = None) -> Path:
    out = Path(out) if out is not None else Path(run_dir) / REPORT_FILE
    atomic_write_text(out, build_report(run_dir, page_dir=out.resolve().parent))
    return out
