"""The QD loop at a tiny size: emitters do what the thesis says, seeding, determinism,
kill-and-resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file
from typer.testing import CliRunner

from conftest import TINY_NET
from qd_cli.main import app
from qd_core.config import EmitterConfig, EvolveConfig
from qd_core.emitters import (QmixPGEmitter, episodes_to_segments, ga_variation,
                              head_bias_mutation, make_emitter)
from qd_core.evolve import (SCORED_ENVS, compile_chunks, initial_population, make_evolution,
                            stack_genotypes)
from smax_runtime.devices import make_mesh, to_mesh
from qd_core.grid import GRID_SHAPE, cell_index
from qd_core.repertoire import load_repertoire
from qd_core.run import run_evolution
from qd_core.scoring import (
    descriptors_from_stats, measured_rollout, score_team, score_team_again, score_team_fitness,
)
from qmix_rl.loss import agent_q_values, qmix_loss
from qmix_rl.replay import add, init_buffer, sample

CFG = EvolveConfig(
    num_envs=2, random_init=3, network=TINY_NET, chunk_iterations=2, checkpoint_every=2,
    total_steps=4 * 2 * 100 * 6,  # 6 iterations of batch 4 x 2 envs x 100 steps
    # Re-scored after iterations 3 and 6: one inside a chunk before the kill-and-resume
    # test's kill (after iteration 4), one after it.
    rescore_every=3, rescore_envs=4,
    confirm_envs=4,  # every iteration's entrants scored again, resumed or not
    emitter=EmitterConfig(pg_offspring=2, ga_offspring=2, gradient_steps=3,
                          minibatch_episodes=4, buffer_episodes=64, learning_rate=1e-3,
                          # Tiny teams score about 0-0.2, so 0.1 puts filled cells on both
                          # sides of the frontier: the parents really come from it, and the
                          # offspring are aimed at cells below it.
                          pg_parents="frontier", frontier_fitness=0.1, pg_aim="neighbours"),
)
# The same search through the CLI (the kill-and-resume test runs it in a subprocess).
CLI_ARGS = [
    "--num-envs", "2", "--random-init", "3", "--hidden-size", "32", "--mixer-embed-dim", "8",
    "--mixer-hypernet-hidden", "16", "--chunk-iterations", "2", "--checkpoint-every", "2",
    "--batch-size", "4", "--pg-offspring", "2", "--gradient-steps", "3",
    "--minibatch-episodes", "4", "--buffer-episodes", "64", "--learning-rate", "1e-3",
    "--rescore-every", "3", "--rescore-envs", "4", "--confirm-envs", "4",
    "--pg-parents", "frontier", "--frontier-fitness", "0.1", "--pg-aim", "neighbours",
]


def copy(tree):
    # run_iterations donates its state; tests that reuse a state hand it a copy.
    return jax.tree.map(jnp.copy, tree)


@pytest.fixture(scope="module")
def evolution():
    return make_evolution(CFG)


@pytest.fixture(scope="module")
def started(evolution, tiny_nets):
    seed = tiny_nets.init(jax.random.PRNGKey(42))
    population = initial_population(tiny_nets, CFG.random_init, [seed], jax.random.PRNGKey(1))
    # Laid out as run_evolution lays them out (replicated over the mesh), so that this `init`
    # and the run's are one program, compiled once.
    population, k_init = to_mesh((population, jax.random.PRNGKey(0)), evolution.mesh)
    return seed, population, k_init, evolution.init(population, k_init)


def test_runs_that_differ_in_length_seed_or_checkpoints_share_their_programs(evolution):
    """A resumed run, a growth run's rounds and a pipeline's stages build and compile a
    config's programs once per process; another scoring size is another program."""
    longer = replace(CFG, seed=7, total_steps=2 * CFG.total_steps, checkpoint_every=1)
    assert make_evolution(longer) is evolution
    assert make_evolution(replace(CFG, num_envs=4)) is not evolution


def test_seed_policy_enters_the_initial_repertoire(started, evolution):
    seed, population, k_init, (repertoire, _, _) = started
    # MAPElites.init scores the population with the second half of its key split.
    fit, desc, _ = evolution.score(population, jax.random.split(k_init)[1])
    fit, cells = np.asarray(fit), np.asarray(cell_index(desc))
    seed_cell = cells[-1]  # seeds come after the random genotypes
    assert np.asarray(repertoire.fitnesses)[seed_cell] == pytest.approx(
        fit[cells == seed_cell].max())
    if fit[-1] >= fit[cells == seed_cell].max():  # no random team beat it in its cell
        stored = jax.tree.map(lambda x: np.asarray(x)[seed_cell], repertoire.genotypes)
        for a, b in zip(jax.tree.leaves(stored), jax.tree.leaves(seed)):
            np.testing.assert_array_equal(a, np.asarray(b))
    assert np.isfinite(np.asarray(repertoire.fitnesses)).sum() == len(set(cells.tolist()))


def test_pg_emitter_lowers_the_qmix_loss_against_its_parent(started, tiny_nets, tiny_trained):
    seed = started[0]
    # Tiny random teams score almost no reward, so their TD errors are ~0. The segments of
    # the pretraining buffer (epsilon-greedy play, same layout) that hold some reward give
    # the emitter a real signal.
    data = jax.device_get(tiny_trained.buffer.data)
    rewarded = np.flatnonzero(data.reward.sum(axis=1) > 0)
    assert len(rewarded) >= 2
    segments = jax.tree.map(lambda x: x[rewarded], data)
    buffer = add(init_buffer(jax.tree.map(lambda x: x[0], segments), 16), segments)
    cfg = CFG.emitter
    emitter = QmixPGEmitter(cfg, tiny_nets, CFG.loss, jax.tree.map(lambda x: x[0], buffer.data),
                            make_mesh(1), GRID_SHAPE)
    key = jax.random.PRNGKey(3)
    child = jax.jit(emitter.improve)(seed, buffer, key)
    # The first of the minibatches the emitter drew with this key.
    batch = jax.tree.map(lambda x: x[0], sample(buffer, key, (cfg.gradient_steps,
                                                                 cfg.minibatch_episodes)))
    tq = agent_q_values(tiny_nets, seed.agent, batch)
    before = qmix_loss(seed, seed.mixer, tq, batch, tiny_nets, CFG.loss)
    after = qmix_loss(child, seed.mixer, tq, batch, tiny_nets, CFG.loss)
    assert float(after) < float(before)
    # offspring = tau * trained + (1 - tau) * parent, and Adam moves a weight by about the
    # learning rate per step: so no weight moves more than tau * steps * lr (with slack).
    step = max(float(jnp.max(jnp.abs(a - b)))
               for a, b in zip(jax.tree.leaves(child), jax.tree.leaves(seed)))
    assert 0 < step <= 1.5 * cfg.tau * cfg.gradient_steps * cfg.learning_rate


def test_aimed_pg_training_moves_a_tiny_teams_behaviour_toward_its_target(team_env, tiny_nets):
    """One parent, the same replayed episodes (eight untrained teams' scored games, as the
    emitter's buffer holds) and the same keys, trained toward return plus each of two
    targets: the offspring aimed at movement share 0 nearly stops moving, the one aimed at 1
    keeps moving, and the one aimed at spread 1 spreads wider than the one aimed at 0. At the
    emitter's own size (10 steps, lr 5e-5, tau 0.1) the steps are too small to show in a
    test's budget, so here they are 40 steps at lr 1e-3 with tau 1; the loss is the QMIX
    loss every offspring uses."""
    teams = stack_genotypes([tiny_nets.init(jax.random.PRNGKey(10 + i)) for i in range(8)])
    _, episodes = jax.jit(jax.vmap(
        lambda p: score_team(team_env, tiny_nets, p, jax.random.PRNGKey(1), 8)))(teams)
    segments = episodes_to_segments(episodes, TINY_NET.hidden_size)
    buffer = add(init_buffer(jax.tree.map(lambda x: x[0], segments), 64), segments)
    cfg = EmitterConfig(pg_offspring=1, ga_offspring=0, gradient_steps=40, minibatch_episodes=8,
                        buffer_episodes=64, learning_rate=1e-3, tau=1.0, pack_shares=(),
                        pg_aim="neighbours")
    emitter = QmixPGEmitter(cfg, tiny_nets, CFG.loss, jax.tree.map(lambda x: x[0], buffer.data),
                            make_mesh(1), GRID_SHAPE)
    improve = jax.jit(emitter.improve)
    parent = tiny_nets.init(jax.random.PRNGKey(4))
    behaviour = jax.jit(lambda p: descriptors_from_stats(
        measured_rollout(team_env, tiny_nets, p, jax.random.PRNGKey(9), 32).stats))

    def aimed(movement, spread, weight, spread_weight):
        child = improve(parent, buffer, jax.random.PRNGKey(3),
                        (jnp.array([movement, spread]), jnp.float32(weight),
                         jnp.float32(spread_weight)))
        return np.asarray(behaviour(child))

    before = np.asarray(behaviour(parent))
    still, moving = aimed(0.0, 0.5, 1.0, 0.0), aimed(1.0, 0.5, 1.0, 0.0)
    assert before[0] > 0.9, before  # the untrained parent only moves
    assert still[0] < 0.3 and moving[0] > 0.9, (still, moving)
    tight, wide = aimed(0.5, 0.0, 0.0, 1.0), aimed(0.5, 1.0, 0.0, 1.0)
    assert wide[1] > tight[1] + 0.05, (tight, wide)


def test_iso_line_offspring_differ_by_the_expected_scale():
    cfg = EmitterConfig()
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    x1 = jax.random.normal(k1, (8, 20_000))
    x2 = x1 + jax.random.normal(k2, (8, 20_000))
    child = ga_variation(cfg)(x1, x2, k3)
    diff, d = np.asarray(child - x1), np.asarray(x2 - x1)
    # Split each offspring's change into the part along (x2 - x1) and the rest.
    along = (diff * d).sum(1) / (d * d).sum(1)
    residual = diff - along[:, None] * d
    assert np.allclose(residual.std(1), cfg.iso_sigma, rtol=0.05)
    assert 0.2 * cfg.line_sigma < np.abs(along).mean() < 3 * cfg.line_sigma
    same = ga_variation(cfg)(x1, x1, k3)  # identical parents: iso noise only
    assert np.allclose(np.asarray(same - x1).std(1), cfg.iso_sigma, rtol=0.05)


def test_head_offspring_differ_from_an_elite_only_in_the_q_head_biases(tiny_nets):
    from qdax.core.containers.mapelites_repertoire import MapElitesRepertoire

    from qd_core.grid import grid_centroids
    from qmix_rl.networks import Q_HEAD

    parents = stack_genotypes([tiny_nets.init(jax.random.PRNGKey(i)) for i in range(3)])
    repertoire = MapElitesRepertoire.init(
        genotypes=parents, fitnesses=jnp.arange(3.0)[:, None],
        descriptors=jnp.array([[0.05, 0.05], [0.55, 0.05], [0.05, 0.95]]),
        centroids=grid_centroids(GRID_SHAPE))
    cfg = EmitterConfig(pg_offspring=0, head_offspring=64, ga_offspring=0, head_sigma=0.2)
    emitter = make_emitter(cfg, tiny_nets, None, None, make_mesh(), GRID_SHAPE)
    children, _ = emitter.emit(repertoire, emitter.init(
        jax.random.PRNGKey(0), repertoire, parents, None, None, None), jax.random.PRNGKey(5))
    offsets = []
    for i in range(cfg.head_offspring):
        child = jax.tree.map(lambda x, i=i: x[i], children)
        # The one parent that matches outside the head bias is the one it came from.
        matches = []
        for j in range(3):
            parent = jax.tree.map(lambda x, j=j: x[j], parents)
            same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), child, parent)
            same.agent["params"][Q_HEAD]["bias"] = True
            if all(jax.tree.leaves(same)):
                matches.append(j)
        assert len(matches) == 1, matches
        parent_bias = parents.agent["params"][Q_HEAD]["bias"][matches[0]]
        offsets.append(np.asarray(child.agent["params"][Q_HEAD]["bias"] - parent_bias))
    offsets = np.stack(offsets)
    assert np.all(offsets != 0)
    assert abs(offsets.std() - cfg.head_sigma) < 0.15 * cfg.head_sigma
    assert abs(offsets.mean()) < 0.1 * cfg.head_sigma
    # The same key gives the same offspring; the mutation alone is that reproducible too.
    again = head_bias_mutation(0.2)(parents, jax.random.PRNGKey(1))
    twice = head_bias_mutation(0.2)(parents, jax.random.PRNGKey(1))
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(twice)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_iterations_are_deterministic_and_only_improve_cells(started, evolution):
    _, _, _, (repertoire, emitter_state, _) = started
    # The chunk program as run_evolution compiles it (the run's then reuses it).
    run_chunk = compile_chunks(evolution, repertoire, emitter_state, jax.random.PRNGKey(7))
    # A copy of the state for each run: the chunk donates its inputs.
    state = lambda key: to_mesh((repertoire, emitter_state, jax.random.PRNGKey(key)),
                                evolution.mesh)
    runs = [run_chunk(*state(7), 2, 0) for _ in range(2)]
    (a, _, ka, ma), (b, _, kb, mb) = runs
    for x, y in zip(jax.tree.leaves((a, ka, ma)), jax.tree.leaves((b, kb, mb))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    before, after = np.asarray(repertoire.fitnesses), np.asarray(a.fitnesses)
    assert np.all(after[np.isfinite(before)] >= before[np.isfinite(before)])
    assert np.asarray(ma["coverage"]).shape == (CFG.chunk_iterations,)
    assert float(ma["coverage"][1]) == np.isfinite(after).mean() * 100
    # A different key gives a different search.
    c, *_ = run_chunk(*state(8), 2, 0)
    assert not all(np.array_equal(np.asarray(x), np.asarray(y))
                   for x, y in zip(jax.tree.leaves(a.genotypes), jax.tree.leaves(c.genotypes)))


def test_rescoring_averages_each_elites_scores_and_deflates_a_lucky_one(started, evolution):
    _, _, _, (repertoire, _, _) = started
    fitness = np.array(repertoire.fitnesses).reshape(-1)
    filled = np.flatnonzero(np.isfinite(fitness))
    scored = np.asarray(repertoire.extra_scores[SCORED_ENVS]).reshape(-1)
    assert np.all(scored[filled] == CFG.num_envs)
    # A lucky elite: a stored fitness above eq 3.2's maximum of 3.0.
    lucky = filled[0]
    fitness[lucky] = 10.0
    repertoire = repertoire.replace(
        fitnesses=jnp.asarray(fitness).reshape(repertoire.fitnesses.shape))
    key = jax.random.PRNGKey(3)
    after, key_after = evolution.rescore(copy(repertoire), key)

    new = np.asarray(after.fitnesses).reshape(-1)
    n, m = CFG.num_envs, CFG.rescore_envs
    # Each elite's fresh score: eq 3.2 over m envs from its own key of the split.
    keys = jax.random.split(jax.random.split(key)[1], fitness.size)
    for cell in filled:
        genotype = jax.tree.map(lambda x, c=cell: x[c], repertoire.genotypes)
        fresh = float(score_team_fitness(evolution.team_env, evolution.nets, genotype,
                                         keys[cell], m))
        assert new[cell] == pytest.approx((n * fitness[cell] + m * fresh) / (n + m), abs=1e-5)
    assert new[lucky] <= (n * 10.0 + m * 3.0) / (n + m)
    assert np.all(np.isneginf(new[~np.isfinite(fitness)]))  # empty cells stay empty
    now_scored = np.asarray(after.extra_scores[SCORED_ENVS]).reshape(-1)
    np.testing.assert_array_equal(now_scored[filled], n + m)
    for x, y in zip(jax.tree.leaves((after.genotypes, after.descriptors)),
                    jax.tree.leaves((repertoire.genotypes, repertoire.descriptors))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(key_after), np.asarray(key))  # the key moves on


def test_confirmation_judges_entrants_on_both_scores_and_keeps_a_stronger_elite(
        started, evolution):
    _, population, _, (repertoire, _, _) = started
    stored = np.array(repertoire.fitnesses).reshape(-1)
    held, empty = np.flatnonzero(np.isfinite(stored))[0], np.flatnonzero(~np.isfinite(stored))[0]
    stored[held] = 2.0  # a strong elite
    repertoire = repertoire.replace(
        fitnesses=jnp.asarray(stored).reshape(repertoire.fitnesses.shape))
    offspring = jax.tree.map(lambda x: x[:3], population)
    centroids = np.asarray(repertoire.centroids)
    descriptors = jnp.asarray(centroids[[empty, held, held]])
    # A lucky score (above eq 3.2's maximum of 3.0) for an empty cell, a loser, and a
    # challenger just above the elite.
    first = jnp.array([10.0, -100.0, 2.01])
    n, m = CFG.num_envs, CFG.confirm_envs
    extra = {SCORED_ENVS: jnp.full((3,), n, jnp.int32)}
    key = jax.random.PRNGKey(11)
    fitness, placed, extra_after = evolution.confirm(repertoire, first, descriptors, extra,
                                                     offspring, key)

    keys = jax.random.split(key, 3)  # one per genotype, as the batch is scored
    again = [score_team_again(evolution.team_env, evolution.nets,
                              jax.tree.map(lambda x, i=i: x[i], offspring), keys[i], m)
             for i in range(3)]
    fresh = [float(a.fitness) for a in again]
    assert fresh == pytest.approx(
        [float(score_team_fitness(evolution.team_env, evolution.nets,
                                  jax.tree.map(lambda x, i=i: x[i], offspring), keys[i], m))
         for i in range(3)], abs=1e-6)
    # An entrant's descriptors pool both looks, so its cell is decided on all its battles;
    # a non-entrant keeps its first descriptors.
    placed = np.asarray(placed)
    for i in (0, 2):
        np.testing.assert_allclose(
            placed[i], (n * np.asarray(descriptors[i]) + m * np.asarray(again[i].descriptors))
            / (n + m), atol=1e-6)
    np.testing.assert_array_equal(placed[1], np.asarray(descriptors[1]))
    assert fresh[2] < 1.9  # a tiny random team: far weaker than the elite it challenges
    fitness = np.asarray(fitness)
    assert fitness[0] == pytest.approx((n * 10.0 + m * fresh[0]) / (n + m), abs=1e-5)
    assert fitness[1] == -100.0  # not entering: it keeps its first score
    assert fitness[2] == pytest.approx((n * 2.01 + m * fresh[2]) / (n + m), abs=1e-5)
    np.testing.assert_array_equal(np.asarray(extra_after[SCORED_ENVS]), [n + m, n, n + m])
    added = repertoire.add(offspring, jnp.asarray(placed), jnp.asarray(fitness), extra_after)
    after = np.asarray(added.fitnesses).reshape(-1)
    assert after[held] == 2.0  # the lucky challenger did not displace it
    entered = int(cell_index(jnp.asarray(placed[0])))
    assert after[entered] == pytest.approx(fitness[0])
    # With no entrant (all below a filled cell's elite), every score stays the first.
    none, _, _ = evolution.confirm(repertoire, jnp.full((3,), -100.0, jnp.float32),
                                   jnp.asarray(centroids[[held] * 3]), extra, offspring, key)
    np.testing.assert_array_equal(np.asarray(none), -100.0)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    summary = run_evolution(CFG, out)
    return out, summary


def test_a_run_writes_its_files(uninterrupted):
    out, summary = uninterrupted
    lines = (out / "metrics.csv").read_text().splitlines()
    assert lines[0] == "iteration,env_steps,coverage,max_fitness,qd_score,wall_time"
    assert len(lines) == 1 + 1 + 6  # header, the initial repertoire, 6 iterations
    assert lines[-1].startswith("6,4800,")
    for name in ("heatmap.png", "curves.png", "config.json", "run_state.safetensors"):
        assert (out / name).stat().st_size > 0
    rep = load_repertoire(out)
    assert rep.filled.sum() == round(summary["final"]["coverage"])
    best = rep.cells()[0]
    assert rep.fitness[best] == pytest.approx(summary["final"]["max_fitness"])
    assert int(cell_index(jnp.asarray(rep.descriptor[best]))) == best
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary files


def _cli(*args):
    return [sys.executable, "-m", "qd_cli.main", "evolve", *CLI_ARGS, *args]


def test_a_killed_and_resumed_run_ends_like_an_uninterrupted_one(uninterrupted, tmp_path):
    reference, _ = uninterrupted
    out = tmp_path / "killed"
    steps = str(CFG.total_steps)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(_cli("--total-steps", steps, "--out", str(out)), env=env,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    killed_at = None
    for line in proc.stderr:
        # Kill right after the second checkpoint, mid-run, without any chance to clean up.
        if "(checkpoint saved)" in line and line.startswith("iteration 4/"):
            proc.send_signal(signal.SIGKILL)
            killed_at = line
            break
    proc.wait(timeout=60)
    assert killed_at is not None and proc.returncode == -signal.SIGKILL
    # Resumed as a user resumes, by the CLI, in this process: its programs are the ones the
    # uninterrupted run compiled, so they are not traced again.
    resumed = CliRunner().invoke(app, ["evolve", "--resume", str(out)])
    assert resumed.exit_code == 0, resumed.output
    assert "iteration 6/6" in resumed.output
    want, got = (load_file(str(d / "repertoire.safetensors")) for d in (reference, out))
    assert want.keys() == got.keys()
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    strip = lambda d: [line.rsplit(",", 1)[0] for line in (d / "metrics.csv").read_text().splitlines()]
    assert strip(out) == strip(reference)


def test_resuming_a_complete_run_changes_nothing(uninterrupted, tmp_path):
    out, summary = uninterrupted
    before = (out / "repertoire.safetensors").read_bytes()
    again = run_evolution(CFG, out, resume=True)
    assert again["iteration"] == summary["iteration"]
    assert (out / "repertoire.safetensors").read_bytes() == before


def test_a_damaged_run_state_or_repertoire_is_refused(uninterrupted, tmp_path):
    import shutil

    from qd_core.repertoire import RepertoireError

    out, _ = uninterrupted
    for name in ("run_state.safetensors", "repertoire.safetensors"):
        copy = tmp_path / name.split(".")[0]
        shutil.copytree(out, copy)
        raw = bytearray((copy / name).read_bytes())
        raw[len(raw) * 3 // 4] ^= 0x01
        (copy / name).write_bytes(bytes(raw))
        if name.startswith("run_state"):  # and the intact repertoire is named as what is left
            with pytest.raises(RepertoireError, match="do not match the checksum.*repertoire "
                                                      "of the last checkpoint.*is intact"):
                run_evolution(CFG, copy, resume=True)
        else:
            with pytest.raises(RepertoireError, match="do not match the checksum"):
                load_repertoire(copy)


def test_another_seed_gives_another_repertoire(uninterrupted, tmp_path):
    reference, _ = uninterrupted
    other = tmp_path / "seed1"
    other.mkdir()
    run_evolution(replace(CFG, seed=1), other)
    a, b = (load_file(str(d / "repertoire.safetensors")) for d in (reference, other))
    assert not np.array_equal(a["fitness"], b["fitness"])


def test_export_elite_gives_a_policy_the_loader_accepts(uninterrupted, tmp_path):
    from qmix_rl import load_policy

    run, _ = uninterrupted
    rep = load_repertoire(run)
    best = int(rep.cells()[0])
    out = tmp_path / "elite.safetensors"
    result = CliRunner().invoke(app, ["export-elite", str(run), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert f"cell {best}" in result.output
    policy = load_policy(out)
    for a, b in zip(jax.tree.leaves(policy.params), jax.tree.leaves(rep.elite(best))):
        np.testing.assert_array_equal(np.asarray(a), b)
    again = CliRunner().invoke(app, ["export-elite", str(run), "--out", str(out)])
    assert again.exit_code == 2 and "already exists" in again.output
    empty = int(np.flatnonzero(~rep.filled)[0])
    result = CliRunner().invoke(app, ["export-elite", str(run), "--cell", str(empty),
                                      "--out", str(tmp_path / "e2.safetensors")])
    assert result.exit_code == 2 and f"cell {empty} is empty" in result.output


def test_a_damaged_repertoire_is_a_clear_error(tmp_path):
    from qd_core.repertoire import RepertoireError

    bad = tmp_path / "repertoire.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(RepertoireError, match="not a readable repertoire"):
        load_repertoire(tmp_path)
