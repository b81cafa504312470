"""The tag rules against what they name: a hand-steered 2s3z team of each named playstyle
(playstyle_eval.scripted) makes that style's rule fire, and the one-unit and kiting rules do
not fire for the other styles' teams."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from playstyle_eval.scripted import SCRIPTS, scripted_rollout
from playstyle_eval.styles import NAMED_STYLES
from playstyle_eval.tags import TAG_NAMES, TagThresholds, UnitTable, tag_episodes
from smax_runtime.env import TeamEnv

ENVS = 16
TH = TagThresholds()


@pytest.fixture(scope="module")
def rates() -> dict[str, dict[str, float]]:
    """style script -> rule -> share of its ENVS battles in which the rule fired."""
    env = TeamEnv("2s3z")
    table = UnitTable.from_env(env.env)

    @jax.jit
    def all_scripts(key):
        return [tag_episodes(scripted_rollout(env, s, key, ENVS, TH.melee_max_range).units,
                             table, TH, env.spec.num_agents) for s in NAMED_STYLES]

    fired = jax.device_get(all_scripts(jax.random.PRNGKey(0)))
    return {s: dict(zip(TAG_NAMES, np.asarray(f).mean(axis=-1))) for s, f in
            zip(NAMED_STYLES, fired)}


def test_every_named_style_has_a_script():
    assert set(SCRIPTS) == set(NAMED_STYLES)


@pytest.mark.parametrize("style", NAMED_STYLES)
def test_a_styles_script_fires_its_rule(rates, style):
    assert rates[style][style] >= 0.75, rates[style]


@pytest.mark.parametrize("style", NAMED_STYLES)
def test_the_one_unit_and_kiting_rules_do_not_tag_the_other_styles(rates, style):
    # Full aggression is left out as a rule: a team whose other units fight while one
    # flanks or tanks is aggressive too, and the tags are not exclusive.
    for rule in ("mobile_ranged", "flanking_melee", "flanking_ranged", "single_unit_tanking"):
        if rule != style:
            assert rates[style][rule] < TH.min_episode_share, (rule, rates[style])
    if style == "mobile_ranged":  # kiting is not full aggression
        assert rates[style]["full_aggression"] < TH.min_episode_share


def test_a_scripts_gif_episode_is_its_rollout_episode(tmp_path):
    """The world ticks drawn for a script are the battle its rollout plays: the state before
    every env step agrees to the bit, and the GIF is written."""
    from playstyle_eval.render import write_gif
    from playstyle_eval.scripted import scripted_episode

    env, key = TeamEnv("2s3z"), jax.random.PRNGKey(5)
    ticks = scripted_episode(env, "single_unit_tanking", key, TH.melee_max_range)
    units = jax.device_get(jax.jit(lambda k: scripted_rollout(
        env, "single_unit_tanking", k, 1, TH.melee_max_range))(key).units)
    n, w = int(units.active[:, 0].sum()), env.env.world_steps_per_env_step
    assert len(ticks.positions) == 1 + n * w
    np.testing.assert_array_equal(ticks.positions[0:n * w:w], units.positions[:n, 0])
    np.testing.assert_array_equal(ticks.health[0:n * w:w], units.health[:n, 0])
    path = write_gif(tmp_path / "tank.gif", ticks, env, caption="script", size=160)
    assert path.stat().st_size > 0
