"""Fast GIFs of one greedy SMAX episode.

The whole episode, world ticks between env steps included, is simulated in one jitted call
that plays exactly the episode `qmix_rl.rollout.greedy_rollout(..., num_envs=1)` plays for
its env 0; frames are then drawn on the host with PIL and written as a GIF by Pillow.

    render_gif("elite.gif", team_env, nets, params, key, caption="cell 32 | fitness 2.41")
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from smax_runtime.fileio import atomic_write, atomic_write_text
from smax_runtime.env import TeamEnv
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.rollout import FIRST_ATTACK_ACTION

DEFAULT_TICKS_PER_FRAME = 2  # 4 frames per env step: smooth enough, half the drawing
DEFAULT_FPS = 20  # GIF delays are whole centiseconds; 50 ms is exact (2.5x game speed)
VIEW_MARGIN = 2.0  # map units around the units' extent
MIN_VIEW = 12.0  # never zoom closer than this many map units
END_HOLD_MS = 1500  # the last frame lingers so a looping GIF shows how the fight ended

TEAM_COLOURS = ((40, 100, 220), (210, 50, 40))  # allies, enemies
LINE_COLOURS = ((120, 170, 255), (255, 140, 110))
DEAD_COLOUR = (185, 185, 185)
BACKGROUND = (245, 245, 240)
HEADER_BG = (255, 255, 255)
INK = (20, 20, 20)
WHITE = (255, 255, 255)
HEALTH_LEFT, HEALTH_LOST = (40, 200, 60), (90, 20, 20)


class EpisodeTicks(NamedTuple):
    """World-tick frames of one episode, cut at its end, units in SMAX order (allies first).

    Frame 0 is the reset state; frame 1 + w*t + j is world tick j of env step t (w ticks per
    env step), so frame w*t is the state before env step t and the last frame the terminal
    state. `env_step` is 0 for the reset frame and t + 1 for the ticks of env step t.
    """

    positions: np.ndarray  # (F, U, 2) map coordinates, y up
    health: np.ndarray  # (F, U)
    alive: np.ndarray  # (F, U) bool
    attack_target: np.ndarray  # (F, U) unit index attacked, -1 for none
    env_step: np.ndarray  # (F,)
    tick: np.ndarray  # (F,) world ticks since the reset; shown as game time
    unit_types: np.ndarray  # (U,)
    unit_teams: np.ndarray  # (U,) 0 allies, 1 enemies


def _attack_targets(smax, state) -> jax.Array:
    """Unit index each unit attacks, from SMAX's decoded attack actions (0 means none);
    enemies number their targets from the last ally backwards, as SMAX observes them.
    Works on any leading (tick) axes."""
    a = state.prev_attack_actions
    n_allies = smax.num_allies
    idx = jnp.arange(a.shape[-1])
    target = jnp.where(idx < n_allies, a - FIRST_ATTACK_ACTION + n_allies,
                       n_allies - 1 - (a - FIRST_ATTACK_ACTION))
    target = jnp.clip(target, 0, a.shape[-1] - 1)
    target_alive = jnp.take_along_axis(state.unit_alive, target, axis=-1)
    shooting = (a >= FIRST_ATTACK_ACTION) & state.unit_alive & target_alive
    return jnp.where(shooting, target, -1)


def episode_program(team_env: TeamEnv, act, initial_hidden):
    """The jitted (params, key) -> whole padded episode of one env, every world tick of it,
    for an actor `act(params, hidden, obs, avail, units, t)` -> (hidden, actions) with the
    batch-of-one initial state `initial_hidden` (qmix_rl.rollout.play_rollout's actor with
    `params` first); `simulate_ticks` cuts it at the episode's end."""
    smax = team_env.env

    def unit_fields(state):
        return (state.unit_positions, state.unit_health, state.unit_alive,
                _attack_targets(smax, state))

    def world_ticks(k, s, a):
        # TeamEnv.step hands its key to step_env unsplit, so the same key makes the same
        # enemy decisions and world ticks as the real step.
        return smax.step_env(k, s, team_env.actions_dict(a), get_state_sequence=True)

    def run(params, key: jax.Array):
        # A batch of one with play_rollout's key handling, so that both play one episode
        # to the last bit.
        reset_keys, step_key = jax.random.split(key)
        obs, _, avail, env_state = jax.vmap(team_env.reset)(jax.random.split(reset_keys, 1))
        step_env = jax.vmap(lambda k, s, a: team_env.step(k, s, a, auto_reset=False))

        def step(carry, xs):
            step_key_t, t = xs
            obs, avail, env_state, hidden, active = carry
            hidden, actions = act(params, hidden, obs, avail, env_state.state, t)
            keys = jax.random.split(step_key_t, 1)
            n_obs, _, n_avail, n_state, _, done = step_env(keys, env_state, actions)
            ticks = jax.vmap(world_ticks)(keys, env_state, actions)
            keep = lambda new, old: jnp.where(
                active.reshape(-1, *([1] * (new.ndim - 1))), new, old)
            n_state = jax.tree.map(keep, n_state, env_state)
            carry = (n_obs, n_avail, n_state, hidden, active & ~done)
            return carry, (unit_fields(jax.tree.map(lambda x: x[0], ticks)), active[0])

        carry = (obs, avail, env_state, initial_hidden, jnp.ones((1,), bool))
        steps = team_env.spec.max_steps
        _, (ticks, active) = jax.lax.scan(
            step, carry, (jax.random.split(step_key, steps), jnp.arange(steps)))
        reset = jax.tree.map(lambda x: x[0], env_state.state)
        return unit_fields(reset), ticks, active, reset.unit_types, reset.unit_teams

    # Compiling is most of a render. Backend optimisation level 1 compiles ~25% faster than
    # the default and still agrees with greedy_rollout to the bit (level 0 does not;
    # tests/test_render.py checks it); the run itself stays a few milliseconds.
    return jax.jit(run, compiler_options={"xla_backend_optimization_level": 1})


@functools.lru_cache(maxsize=8)
def _episode_fn(team_env: TeamEnv, nets: TeamNetworks):
    """The greedy policy's episode program for one (team_env, nets), cached so that
    rendering many teams of the same shape compiles once."""

    def greedy(params: TeamParams, hidden, obs, avail, units, t):
        hidden, q = nets.act_step(params.agent, hidden, obs, avail)
        return hidden, jnp.argmax(q, axis=-1)

    return episode_program(team_env, greedy, nets.initial_hidden((1,)))


def simulate_ticks(program, params, key: jax.Array) -> EpisodeTicks:
    """Run an `episode_program` and cut its padded output at the episode's end."""
    out = jax.device_get(program(params, key))
    reset, ticks, active, types, teams = out
    length = int(np.sum(active))  # active steps form a prefix
    w = ticks[0].shape[1]
    fields = [np.concatenate([r[None], t[:length].reshape(length * w, *r.shape)])
              for r, t in zip(reset, ticks)]
    env_step = np.concatenate([[0], np.repeat(np.arange(1, length + 1), w)])
    return EpisodeTicks(*fields, env_step=env_step, tick=np.arange(len(env_step)),
                        unit_types=types, unit_teams=teams.astype(np.int32))


def simulate_episode(team_env: TeamEnv, nets: TeamNetworks, params: TeamParams,
                     key: jax.Array) -> EpisodeTicks:
    """Every world tick of the greedy episode that `greedy_rollout(team_env, nets, params,
    key, 1)` plays for its env 0, cut at the episode's end (see EpisodeTicks)."""
    return simulate_ticks(_episode_fn(team_env, nets), params, key)


def _font(px: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=px)
    except (TypeError, OSError):  # Pillow without FreeType: fixed-size bitmap font
        return ImageFont.load_default()


def _wrap(text: str, font, width: float) -> list[str]:
    """Caption lines: breaks at newlines, then between words where a line would overflow
    (a frame is only `size` wide and tag lists are long)."""
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength
    lines = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split(" "):
            candidate = f"{line} {word}" if line else word
            if line and measure(candidate, font=font) > width:
                lines.append(line)
                line = word
            else:
                line = candidate
        lines.append(line)
    return lines


def _palette() -> list[tuple[int, int, int]]:
    """Every colour the frames use, plus the blends of the antialiased header text."""
    colours = [BACKGROUND, HEADER_BG, INK, DEAD_COLOUR, HEALTH_LOST, HEALTH_LEFT, WHITE,
               *TEAM_COLOURS, *LINE_COLOURS]
    for c in (INK, *TEAM_COLOURS):
        colours += [tuple(round(x + (y - x) * i / 15) for x, y in zip(c, HEADER_BG))
                    for i in range(1, 15)]
    return colours + [BACKGROUND] * (256 - len(colours))  # padding attracts no pixel


def _check_ticks_per_frame(team_env: TeamEnv, ticks_per_frame: int) -> None:
    w = team_env.env.world_steps_per_env_step
    if ticks_per_frame < 1 or w % ticks_per_frame:
        raise ValueError(f"ticks_per_frame must divide {w} (world ticks per env step)")


class _UnitInk(NamedTuple):
    """How an episode's units are drawn: sizes, teams, letters and the palette's inks."""

    radius: np.ndarray
    teams: np.ndarray
    letters: list
    font: Any
    ink: dict
    team_ink: list
    line_ink: list


def _draw_units(d, xy, alive, target, health_share, units: _UnitInk) -> None:
    """One frame's units: the dead as rings, attack lines, the alive with letters, then the
    health bars."""
    radius, ink = units.radius, units.ink
    for u in np.flatnonzero(~alive):
        r = radius[u] * 0.7
        d.ellipse([xy[u, 0] - r, xy[u, 1] - r, xy[u, 0] + r, xy[u, 1] + r],
                  outline=ink[DEAD_COLOUR], width=1)
    for u in np.flatnonzero(target >= 0):  # lines under the units they join
        d.line([tuple(xy[u]), tuple(xy[target[u]])], fill=units.line_ink[units.teams[u]],
               width=2)
    for u in np.flatnonzero(alive):
        x, y, r = xy[u, 0], xy[u, 1], radius[u]
        d.ellipse([x - r, y - r, x + r, y + r], fill=units.team_ink[units.teams[u]])
        d.text((x, y), units.letters[u], fill=ink[WHITE], font=units.font, anchor="mm")
    for u in np.flatnonzero(alive):  # after all units, so that none hides a bar
        x, top, r = xy[u, 0] - radius[u], xy[u, 1] - radius[u] - 5, radius[u]
        frac = float(np.clip(health_share[u], 0.0, 1.0))
        d.rectangle([x, top, x + 2 * r, top + 2], fill=ink[HEALTH_LOST])
        d.rectangle([x, top, x + 2 * r * frac, top + 2], fill=ink[HEALTH_LEFT])


def _draw(ticks: EpisodeTicks, team_env: TeamEnv, caption: str, size: int,
          ticks_per_frame: int) -> list[Image.Image]:
    """The frames as paletted images: drawing straight into one fixed palette spares GIF
    writing a per-frame colour quantisation, its slowest part by far."""
    smax = team_env.env
    _check_ticks_per_frame(team_env, ticks_per_frame)
    pad = max(4, size // 80)
    line_h = max(14, size // 20)
    caption_font = _font(max(10, line_h * 2 // 3))
    lines = _wrap(caption, caption_font, size - 2 * pad)
    header = line_h * (len(lines) + 1)  # the caption's lines, then the status line
    status_y = header - line_h // 2
    side = size - header - 2 * pad
    ox, oy = (size - side) // 2, header + pad
    # Zoom to the square the episode's units ever occupy (plus a margin), inside the map:
    # battles use a small part of the 32 x 32 map, and at full-map scale units are specks.
    seen = ticks.positions.reshape(-1, 2)
    extent = float(min(max(np.ptp(seen, axis=0).max() + 2 * VIEW_MARGIN, MIN_VIEW),
                       smax.map_width, smax.map_height))
    centre = (seen.min(axis=0) + seen.max(axis=0)) / 2
    view_lo = np.clip(centre - extent / 2, 0.0, [smax.map_width - extent,
                                                smax.map_height - extent])
    sx = sy = side / extent
    to_px = lambda p: np.stack([ox + (p[..., 0] - view_lo[0]) * sx,
                                oy + side - (p[..., 1] - view_lo[1]) * sy], axis=-1)

    types = ticks.unit_types.astype(int)
    teams = ticks.unit_teams.astype(int)
    radius = np.maximum(np.asarray(smax.unit_type_radiuses)[types] * sx, 3.0)  # visible
    max_health = np.asarray(smax.unit_type_health)[types]
    letters = [smax.unit_type_shorthands[t] for t in types]
    unit_font = _font(max(8, int(radius.max() * 1.3)))
    max_steps, dt = team_env.spec.max_steps, float(smax.time_per_step)
    colours = _palette()
    ink = {c: colours.index(c) for c in set(colours)}
    team_ink = [ink[c] for c in TEAM_COLOURS]
    line_ink = [ink[c] for c in LINE_COLOURS]
    units = _UnitInk(radius, teams, letters, unit_font, ink, team_ink, line_ink)

    # What never changes is drawn once, antialiased in RGB, then mapped onto the palette.
    bg_rgb = Image.new("RGB", (size, size), BACKGROUND)
    bg = ImageDraw.Draw(bg_rgb)
    bg.rectangle([0, 0, size, header], fill=HEADER_BG)
    for i, line in enumerate(lines):
        bg.text((pad, line_h * i + line_h // 2), line, fill=INK, font=caption_font, anchor="lm")
    bg.rectangle([ox, oy, ox + side, oy + side], outline=INK, width=2)
    bg.text((ox + side - 4, oy + side - 4), f"view {extent:.0f} x {extent:.0f} of the "
            f"{smax.map_width} x {smax.map_height} map", fill=INK, font=caption_font,
            anchor="rd")
    x = size - pad  # legend, right-aligned: team colours, then the unit letters
    for text, colour in reversed([("allies", TEAM_COLOURS[0]), ("enemies", TEAM_COLOURS[1]),
                                  *[(f"{smax.unit_type_shorthands[t]}={smax.unit_type_names[t]}",
                                     INK) for t in sorted(set(types.tolist()))]]):
        bg.text((x, status_y), text, fill=colour, font=caption_font, anchor="rm")
        x -= bg.textlength(text + "  ", font=caption_font)
    palette_img = Image.new("P", (1, 1))
    palette_img.putpalette([v for c in colours for v in c])
    background = bg_rgb.quantize(palette=palette_img, dither=Image.Dither.NONE)

    frames = []
    for f in range(0, len(ticks.env_step), ticks_per_frame):
        img = background.copy()
        d = ImageDraw.Draw(img)
        # The game time differs on every frame, so the GIF writer never merges frames and
        # the GIF has exactly the frames drawn here.
        status = f"step {ticks.env_step[f]}/{max_steps}   t {ticks.tick[f] * dt:5.2f} s"
        d.text((pad, status_y), status, fill=ink[INK], font=caption_font, anchor="lm")
        _draw_units(d, to_px(ticks.positions[f]), ticks.alive[f], ticks.attack_target[f],
                    ticks.health[f] / max_health, units)
        frames.append(img)
    return frames


def draw_frames(ticks: EpisodeTicks, team_env: TeamEnv, caption: str, size: int = 480,
                ticks_per_frame: int = DEFAULT_TICKS_PER_FRAME) -> list[np.ndarray]:
    """One (size, size, 3) uint8 frame per `ticks_per_frame` world ticks (which must divide
    the ticks per env step), so every env-step boundary is drawn:
    1 + steps * ticks_per_step / ticks_per_frame frames. Frames show each unit as a circle
    in its team's colour with its type's letter and a health bar, dead units as grey rings,
    a line from every attacker to its target, the border of the view (zoomed to the square
    the units ever occupy), `caption`, the env step and
    the game time."""
    return [np.asarray(im.convert("RGB"))
            for im in _draw(ticks, team_env, caption, size, ticks_per_frame)]


def render_gif(path: str | Path, team_env: TeamEnv, nets: TeamNetworks, params: TeamParams,
               key: jax.Array, caption: str = "", fps: int = DEFAULT_FPS, size: int = 480,
               ticks_per_frame: int = DEFAULT_TICKS_PER_FRAME, compact: bool = False) -> Path:
    """Simulate, draw and atomically write the looping GIF of the episode
    `greedy_rollout(team_env, nets, params, key, 1)` plays; returns `path`. The frames are
    those of `draw_frames`, `fps` of them a second, the last held longer; an existing file
    at `path` is replaced. `compact` makes the file ~2.4x smaller (unchanged pixels become
    transparent) for ~1 ms more a frame, ~0.35 s for a 100-step episode."""
    _check_ticks_per_frame(team_env, ticks_per_frame)  # before the costly part
    return write_gif(path, simulate_episode(team_env, nets, params, key), team_env, caption,
                     fps, size, ticks_per_frame, compact)


def write_gif(path: str | Path, ticks: EpisodeTicks, team_env: TeamEnv, caption: str = "",
              fps: int = DEFAULT_FPS, size: int = 480,
              ticks_per_frame: int = DEFAULT_TICKS_PER_FRAME, compact: bool = False) -> Path:
    """Draw and atomically write a simulated episode as a looping GIF (see `render_gif`)."""
    _check_ticks_per_frame(team_env, ticks_per_frame)
    frames = _draw(ticks, team_env, caption, size, ticks_per_frame)
    delay = round(1000 / fps)
    durations = [delay] * (len(frames) - 1) + [max(delay, END_HOLD_MS)]

    # Pillow directly: imageio takes arrays only, and its route for paletted arrays remaps
    # the palette in Python per frame (~25 ms each), several times a whole render.
    def write(tmp: str) -> None:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                       duration=durations, loop=0, optimize=compact)

    path = Path(path)
    atomic_write(path, write)
    return path


GIFS_META_FILE = "gifs.json"  # what the report reads: file, cell, seed and caption per GIF


def render_elites(gif_dir: Path, team_env: TeamEnv, nets: TeamNetworks, elites, seed: int,
                  captions: dict[int, str], fps: int = DEFAULT_FPS, compact: bool = False,
                  on_gif=lambda i, path, seconds: None) -> list[Path]:
    """One GIF per (cell, params) of `elites`, as `gif_dir/cell_<i>.gif`, all on the episode
    of PRNG seed `seed`; `gifs.json` keeps the entries of GIFs rendered before and records
    these (written once, after the last GIF). `on_gif(i, path, seconds)` after each."""
    key = jax.random.PRNGKey(seed)
    meta_path = Path(gif_dir) / GIFS_META_FILE
    entries = {e["file"]: e for e in (json.loads(meta_path.read_text())
                                      if meta_path.is_file() else [])}
    paths = []
    for i, (cell, params) in enumerate(elites, 1):
        start = time.perf_counter()
        path = render_gif(Path(gif_dir) / f"cell_{cell}.gif", team_env, nets, params, key,
                          caption=captions[cell], fps=fps, compact=compact)
        entries[path.name] = {"file": path.name, "cell": int(cell), "seed": seed,
                              "caption": captions[cell]}
        paths.append(path)
        on_gif(i, path, time.perf_counter() - start)
    atomic_write_text(meta_path, json.dumps(sorted(entries.values(), key=lambda e: e["cell"]),
                                            indent=2) + "\n")
    return paths
