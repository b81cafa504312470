"""The report's interactive part: the grid where every filled cell can be clicked, a card
for the chosen cell (its GIF, tags, win rate, descriptors, lineage, league results and the
export commands), filters by tag and by minimum win rate, and a compact sortable elites
table. Plain HTML, CSS and a little JavaScript inside the page: it works from file:// with
no server and no network. The data is one JSON block in the page; GIFs are files next to it,
loaded only when their card is shown, so the page opens fast however many there are.

The grid shows the cells where the teams play (`summary.played_repertoire`): one team per
cell, the higher re-evaluated win rate kept.
"""

from __future__ import annotations

import csv
import html
import json
import os
from pathlib import Path
from typing import Optional

import pandas as pd

from playstyle_eval.reevaluate import table_descriptors, win_rate_text
from playstyle_eval.summary import played_repertoire
from playstyle_eval.tags import TAG_LABELS, TAG_NAMES
from qd_core.descriptors import descriptor_label
from qd_core.grid import GRID_SHAPE, GridShape

EXPLORER_STYLE = """
.explorer { display: flex; gap: 1.5em; align-items: flex-start; flex-wrap: wrap; }
.explorer > div:first-child { flex: 0 0 auto; max-width: 470px; }
.qdgrid { display: grid; gap: 2px; }
.qdgrid button { width: 100%; height: 100%; border: 1px solid #bbb; font-size: 10px;
  padding: 0; cursor: pointer; line-height: 1.2; color: #111; }
.qdgrid button.empty { background: #f4f4f4; color: #bbb; cursor: default; }
.qdgrid button.dim { opacity: 0.2; }
.qdgrid button.chosen { outline: 3px solid #1565c0; }
#card { min-width: 360px; max-width: 560px; border: 1px solid #ccc; padding: 0.8em; }
#card h3 { margin-top: 0; } #card img { max-width: 100%; }
#card code { font-size: 0.8em; word-break: break-all; }
.filters { margin: 0.5em 0 1em 0; }
table.elites { font-size: 0.85em; } table.elites th { cursor: pointer; }
table.elites td.tags { max-width: 420px; white-space: nowrap; overflow: hidden;
  text-overflow: ellipsis; }
"""

_SCRIPT = """
(function () {
  const data = JSON.parse(document.getElementById('qd-data').textContent);
  const byCell = {};
  data.cells.forEach(c => { byCell[c.played_cell] = c; });
  const card = document.getElementById('card');
  const tagFilter = document.getElementById('tag-filter');
  const minWin = document.getElementById('min-win');
  const minWinText = document.getElementById('min-win-text');
  const esc = s => String(s).replace(/[&<>"]/g, ch => ({'&': '&amp;', '<': '&lt;',
    '>': '&gt;', '"': '&quot;'}[ch]));
  function show(cellId) {
    const c = byCell[cellId];
    if (!c) return;
    document.querySelectorAll('.qdgrid button').forEach(b =>
      b.classList.toggle('chosen', Number(b.dataset.cell) === cellId));
    const tags = c.tag_shares.map(t => `<li>${esc(t.label)}: ${t.share}%` +
      (t.tagged ? ' (tagged)' : '') + '</li>').join('');
    const list = xs => xs.length ? xs.map(esc).join(', ') : 'none';
    let html = `<h3 id="card-title">cell ${c.played_cell}</h3>` +
      `<p>The team stored in cell ${c.cell} plays here.</p>` +
      (c.gif ? `<img id="card-gif" src="${esc(c.gif)}" alt="cell ${c.cell} episode">`
             : '<p id="card-gif-missing">No GIF of this team: <code>' +
               esc(c.render_command) + '</code></p>') +
      `<p id="card-win">win rate <b>${esc(c.win_rate_text)}</b> of ${c.episodes} ` +
      `fresh battles; fitness ${c.fitness} (stored ${c.stored_fitness})</p>` +
      `<p id="card-descriptors">` + c.descriptors.map(d =>
        `${esc(d.label)} ${d.value} (stored ${d.stored})`).join(', ') + '</p>' +
      `<p>tags (share of battles in which the rule fired):</p><ul>${tags}</ul>`;
    if (c.lineage) html += `<p id="card-lineage">grew from ${esc(c.lineage)}</p>`;
    if (c.league) html += `<p id="card-league">in the league: beats ` +
      `${list(c.league.beats)}; loses to ${list(c.league.loses_to)}` +
      (c.league.rating ? `; rating ${esc(c.league.rating)}` : '') + '</p>';
    html += `<p>export: <code>${esc(c.export_command)}</code><br>` +
      `<code>${esc(c.export_onnx_command)}</code></p>`;
    card.innerHTML = html;
  }
  function passes(c) {
    const tag = tagFilter.value;
    return c.win_rate * 100 >= Number(minWin.value) &&
      (!tag || c.tagged.indexOf(tag) >= 0);
  }
  function filter() {
    minWinText.textContent = minWin.value + '%';
    document.querySelectorAll('.qdgrid button[data-cell]').forEach(b => {
      const c = byCell[Number(b.dataset.cell)];
      const ok = c && passes(c);
      b.classList.toggle('dim', !!c && !ok);
      b.disabled = !c || !ok;
    });
    document.querySelectorAll('table.elites tbody tr').forEach(tr => {
      const tag = tagFilter.value;
      const ok = Number(tr.dataset.win) * 100 >= Number(minWin.value) &&
        (!tag || tr.dataset.tags.split(' ').indexOf(tag) >= 0);
      tr.style.display = ok ? '' : 'none';
    });
  }
  document.querySelectorAll('.qdgrid button[data-cell]').forEach(b =>
    b.addEventListener('click', () => show(Number(b.dataset.cell))));
  tagFilter.addEventListener('change', filter);
  minWin.addEventListener('input', filter);
  document.querySelectorAll('table.elites th').forEach((th, col) => {
    th.addEventListener('click', () => {
      const body = th.closest('table').querySelector('tbody');
      const rows = Array.from(body.rows);
      const down = th.dataset.dir !== 'down';
      th.dataset.dir = down ? 'down' : 'up';
      rows.sort((a, b) => {
        const x = a.cells[col].dataset.sort, y = b.cells[col].dataset.sort;
        const d = isNaN(x) || isNaN(y) ? String(x).localeCompare(y) : Number(x) - Number(y);
        return down ? -d : d;
      });
      rows.forEach(r => body.appendChild(r));
    });
  });
  filter();
  const best = data.cells.slice().sort((a, b) => b.win_rate - a.win_rate)[0];
  if (best) show(best.played_cell);
})();
"""


def _colour(win_rate: float) -> str:
    """Red (0 %) through yellow to green (100 %)."""
    w = min(max(win_rate, 0.0), 1.0)
    red, green = (255, int(510 * w)) if w < 0.5 else (int(510 * (1 - w)), 200)
    return f"rgb({red},{green},90)"


def _lineage_by_cell(run_dir: Path) -> dict[int, str]:
    from qd_core.growth import LINEAGE_FILE

    path = run_dir / LINEAGE_FILE
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for r in rows:
        text = r["origin"]
        if r.get("start"):
            text += f", trained from {r['start']} toward cell {r['target_cell']}"
        out[int(r["cell"])] = text
    return out


def _league_by_name(run_dir: Path) -> dict[str, dict]:
    """Per league participant: whom it beats and loses to over both sides (more wins than
    losses, or fewer), and its rating."""
    from playstyle_eval.league import LEAGUE_FILE, read_league
    from playstyle_eval.ratings import pair_results, rating_text, ratings_table

    path = run_dir / LEAGUE_FILE
    if not path.is_file():
        return {}
    table = read_league(path)
    results = pair_results(table)
    ratings = {r["team"]: r for r in ratings_table(table).to_dict("records")}
    out = {}
    for i, name in enumerate(results.names):
        others = [j for j in range(len(results.names)) if j != i]
        out[name] = dict(
            beats=[results.names[j] for j in others if results.wins[i, j] > results.wins[j, i]],
            loses_to=[results.names[j] for j in others
                      if results.wins[i, j] < results.wins[j, i]],
            rating=rating_text(ratings[name]))
    return out


def gif_src(gif: Path, page_dir: Optional[Path]) -> str:
    """A GIF's address from the page: relative to it, so that the run directory and the page
    can move together."""
    return Path(os.path.relpath(gif, page_dir) if page_dir is not None else gif).as_posix()


def explorer_data(run_dir: Path, table: pd.DataFrame, gif_dir: Path,
                  page_dir: Optional[Path], min_episode_share: float) -> dict:
    """The page's JSON: one entry per cell where a team plays."""
    lineage = _lineage_by_cell(run_dir)
    league = _league_by_name(run_dir)
    cells, names = [], table_descriptors(table)
    for r in played_repertoire(table).to_dict("records"):
        cell = int(r["cell"])
        gif = gif_dir / f"cell_{cell}.gif"
        src = gif_src(gif, page_dir) if gif.is_file() else None
        shares = [dict(name=n, label=TAG_LABELS[n], share=round(100 * float(r[f"tag_{n}"])),
                       tagged=float(r[f"tag_{n}"]) >= min_episode_share)
                  for n in TAG_NAMES if f"tag_{n}" in r]
        cells.append(dict(
            cell=cell, played_cell=int(r["played_cell"]), win_rate=float(r["win_rate"]),
            win_rate_text=win_rate_text(r), episodes=int(r.get("episodes", 0) or 0),
            fitness=f"{r['fitness']:.3f}", stored_fitness=f"{r['stored_fitness']:.3f}",
            descriptors=[dict(label=descriptor_label(n), value=f"{r[n]:.2f}",
                              stored=f"{r['stored_' + n]:.2f}") for n in names],
            tag_shares=shares, tagged=[s["name"] for s in shares if s["tagged"]],
            gif=src, lineage=lineage.get(cell), league=league.get(f"cell {cell}"),
            render_command=f"qd render {run_dir} --cells {cell} --overwrite",
            export_command=f"qd export-elite {run_dir} --cell {cell} "
                           f"--out cell_{cell}.safetensors",
            export_onnx_command=f"qd export-elite {run_dir} --cell {cell} --format onnx "
                                f"--team 1 --out cell_{cell}.onnx"))
    return dict(cells=cells)


def explorer_html(run_dir: Path, table: pd.DataFrame, gif_dir: Path,
                  page_dir: Optional[Path], min_episode_share: float,
                  shape: GridShape = GRID_SHAPE) -> str:
    """The grid of `shape` (qd_core.grid), its filters and the card; `shape` is the run's."""
    data = explorer_data(run_dir, table, gif_dir, page_dir, min_episode_share)
    by_cell = {c["played_cell"]: c for c in data["cells"]}
    cols, rows = shape
    size = max(24, min(44, 440 // cols))  # a finer grid: smaller buttons, the same width
    buttons = []
    for row in reversed(range(rows)):  # row 0 (least spread) at the bottom
        for col in range(cols):
            cell = col + cols * row
            c = by_cell.get(cell)
            if c is None:
                buttons.append(f'<button class="empty" disabled title="cell {cell}: no team '
                               f'plays here">{cell}</button>')
            else:
                buttons.append(
                    f'<button data-cell="{cell}" style="background:{_colour(c["win_rate"])}" '
                    f'title="cell {cell}: {html.escape(c["win_rate_text"])}">{cell}<br>'
                    f'{round(100 * c["win_rate"])}%</button>')
    options = "".join(f'<option value="{n}">{html.escape(TAG_LABELS[n])}</option>'
                      for n in TAG_NAMES)
    # "</" cannot appear inside the script element; JSON escapes "/" harmlessly.
    blob = json.dumps(data).replace("</", "<\\/")
    x_label, y_label = (descriptor_label(n) for n in table_descriptors(table))
    return (
        '<div class="filters">tag: <select id="tag-filter"><option value="">any</option>'
        f'{options}</select> minimum win rate: <input id="min-win" type="range" min="0" '
        'max="100" step="5" value="0"> <span id="min-win-text">0%</span></div>'
        f'<div class="explorer"><div><div class="qdgrid" style="grid-template-columns: '
        f'repeat({cols}, {size}px); grid-auto-rows: {size}px">' + "".join(buttons) + "</div>"
        f"<p>x: {html.escape(x_label)} (columns), y: {html.escape(y_label)} (rows, least at "
        "the bottom); each filled cell shows the re-evaluated win rate of the team that plays there. Click a "
        "cell.</p></div>"
        '<div id="card"><p>Click a cell.</p></div></div>'
        f'<script type="application/json" id="qd-data">{blob}</script>'
    )


def explorer_script() -> str:
    return f"<script>{_SCRIPT}</script>"


def elites_table_html(table: pd.DataFrame, min_episode_share: float) -> str:
    """Every re-evaluated elite in one compact row, sortable by clicking a header; the
    filters above the grid apply to it too."""
    names = table_descriptors(table)
    head = ("cell", "plays in", "win rate (95% CI)", "fitness (stored)",
            *(f"{descriptor_label(n)} (stored)" for n in names), "episodes", "tags")
    out = ['<table class="elites"><thead><tr>',
           *(f'<th{" class=tags" if h == "tags" else ""}>{h}</th>' for h in head),
           "</tr></thead><tbody>"]
    for r in table.to_dict("records"):
        cells = (
            (r["cell"], r["cell"]), (r["played_cell"], r["played_cell"]),
            (win_rate_text(r), r["win_rate"]),
            (f"{r['fitness']:.3f} ({r['stored_fitness']:.3f})", r["fitness"]),
            *((f"{r[n]:.2f} ({r['stored_' + n]:.2f})", r[n]) for n in names),
            (r.get("episodes", ""), r.get("episodes", 0)),
        )
        tags = str(r["tags"]) or "-"
        tagged = " ".join(n for n in TAG_NAMES
                          if float(r.get(f"tag_{n}", 0.0)) >= min_episode_share)
        out.append(f'<tr data-cell="{r["cell"]}" data-played="{r["played_cell"]}" '
                   f'data-win="{r["win_rate"]}" data-tags="{tagged}">'
                   + "".join(f'<td data-sort="{html.escape(str(key))}">'
                             f"{html.escape(str(text))}</td>" for text, key in cells)
                   + f'<td class="tags" data-sort="{html.escape(tags)}" '
                     f'title="{html.escape(tags)}">{html.escape(tags)}</td></tr>')
    out.append("</tbody></table><p>Values in brackets: as stored by the search; the others "
               "from the re-evaluation's fresh battles. Click a header to sort. The tag "
               "shares of each team are on its card above.</p>")
    return "".join(out)
