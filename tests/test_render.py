"""The jitted renderer: the same episode as the greedy rollout, frames that follow the units,
and GIFs written atomically."""

import itertools
from typing import NamedTuple

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from playstyle_eval.render import EpisodeTicks, draw_frames, render_gif, simulate_episode
from qmix_rl.rollout import Record, RolloutResult, greedy_rollout

SIZE = 160  # small frames: drawing cost grows with the pixel count
PER_FRAME = ("positions", "health", "alive", "attack_target", "env_step", "tick")


class Episode(NamedTuple):
    params: object
    key: jax.Array
    ticks: EpisodeTicks
    rollout: RolloutResult
    length: int


@pytest.fixture(scope="module")
def episode(team_env, tiny_nets) -> Episode:
    params = tiny_nets.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(11)
    ticks = simulate_episode(team_env, tiny_nets, params, key)
    rollout = jax.jit(lambda p, k: greedy_rollout(team_env, tiny_nets, p, k, 1,
                                                  Record(units=True)))(params, key)
    length = int(rollout.stats.length[0])
    # Both teams attack and units die in this episode (41 steps), which the checks need.
    assert length > 10
    return Episode(params, key, ticks, jax.device_get(rollout), length)


def test_ticks_replay_the_greedy_rollout_episode(episode, team_env):
    ticks, units, n = episode.ticks, episode.rollout.units, episode.length
    w = team_env.env.world_steps_per_env_step
    assert len(ticks.positions) == 1 + n * w and ticks.env_step[-1] == n
    np.testing.assert_array_equal(ticks.env_step[::w], np.arange(n + 1))
    # Frame w*t is the state before env step t, which the rollout records.
    boundaries = slice(0, n * w, w)
    np.testing.assert_array_equal(ticks.positions[boundaries], units.positions[:n, 0])
    np.testing.assert_array_equal(ticks.health[boundaries], units.health[:n, 0])
    np.testing.assert_array_equal(ticks.alive[boundaries], units.alive[:n, 0])
    survivors = ticks.alive[-1, : team_env.spec.num_agents].sum()
    assert survivors == episode.rollout.stats.allies_alive[0]
    np.testing.assert_array_equal(ticks.unit_types, units.unit_types[0])


def test_attack_targets_decode_both_teams(episode, team_env):
    ticks, units, n = episode.ticks, episode.rollout.units, episode.length
    w, allies = team_env.env.world_steps_per_env_step, team_env.spec.num_agents
    first_ticks = ticks.attack_target[1::w][:n]  # first world tick of every env step
    ally_target = units.attack_target[:n, 0]  # enemy index, -1 for none
    shown = first_ticks[:, :allies]
    assert (shown >= 0).any()
    assert ((shown == -1) | (shown == ally_target + allies)).all()
    assert (shown[ally_target == -1] == -1).all()
    # Enemies number allies backwards; decoded right, every target is an ally in range.
    enemy = first_ticks[:, allies:]
    t, e = np.nonzero(enemy >= 0)
    assert len(t) > 0, "the heuristic enemy should attack at some point"
    target = enemy[t, e]
    assert (target < allies).all()
    start = ticks.positions[::w][:n]
    dist = np.linalg.norm(start[t, allies + e] - start[t, target], axis=-1)
    ranges = np.asarray(team_env.env.unit_type_attack_ranges)[ticks.unit_types[allies + e]]
    assert (dist < ranges).all()


def test_frame_count_and_shape(episode, team_env):
    w = team_env.env.world_steps_per_env_step
    for k in (1, 2, w):
        frames = draw_frames(episode.ticks, team_env, "caption", size=SIZE, ticks_per_frame=k)
        assert len(frames) == 1 + episode.length * w // k
        assert frames[0].shape == (SIZE, SIZE, 3) and frames[0].dtype == np.uint8
    with pytest.raises(ValueError):
        draw_frames(episode.ticks, team_env, "", ticks_per_frame=3)


def test_frames_change_exactly_when_the_units_do(episode, team_env):
    # Three frames of one unchanged state, then variants with one unit moved or hurt.
    still = episode.ticks._replace(
        **{f: np.repeat(getattr(episode.ticks, f)[:1], 3, axis=0) for f in PER_FRAME})
    draw = lambda t: draw_frames(t, team_env, "caption", size=SIZE, ticks_per_frame=1)
    frames = draw(still)
    assert all((f == frames[0]).all() for f in frames[1:])

    moved_positions = still.positions.copy()
    moved_positions[1, 0] += 2.0
    frames = draw(still._replace(positions=moved_positions))
    assert (frames[1] != frames[0]).any() and (frames[2] == frames[0]).all()

    hurt = still.health.copy()
    hurt[1, 0] *= 0.3
    frames = draw(still._replace(health=hurt))
    assert (frames[1] != frames[0]).any() and (frames[2] == frames[0]).all()

    # In the real episode (clock held still) frames change when, and only when, units do;
    # half an env step apart, moving units have moved several pixels.
    t = episode.ticks
    k = team_env.env.world_steps_per_env_step // 2
    frames = draw_frames(t._replace(env_step=np.zeros_like(t.env_step),
                                    tick=np.zeros_like(t.tick)),
                         team_env, "caption", size=SIZE, ticks_per_frame=k)
    shown = {f: getattr(t, f)[::k] for f in PER_FRAME[:4]}
    moved = np.abs(np.diff(shown["positions"], axis=0)).max(axis=(1, 2)) > 0.5
    same = np.ones(len(moved), bool)
    for v in shown.values():
        same &= ~np.diff(v, axis=0).reshape(len(moved), -1).any(axis=1)
    differs = np.array([(a != b).any() for a, b in itertools.pairwise(frames)])
    assert moved.any() and differs[moved].all() and not differs[same].any()


@pytest.mark.parametrize("compact", [False, True])
def test_render_gif_writes_atomically_a_readable_gif(episode, team_env, tiny_nets, tmp_path,
                                                     compact):
    path = tmp_path / "episode.gif"
    path.write_bytes(b"old")  # replaced, not appended to or refused
    k = 2
    out = render_gif(path, team_env, tiny_nets, episode.params, episode.key, caption="test",
                     size=SIZE, ticks_per_frame=k, compact=compact)
    assert out == path
    read = iio.imread(path, index=None)
    w = team_env.env.world_steps_per_env_step
    assert read.shape[:3] == (1 + episode.length * w // k, SIZE, SIZE)
    drawn = draw_frames(episode.ticks, team_env, "test", size=SIZE, ticks_per_frame=k)
    np.testing.assert_array_equal(read[..., :3], np.stack(drawn))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif"]
