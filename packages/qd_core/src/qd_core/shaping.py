"""Behaviour-shaped seeds: copies of a strong team, each trained a little further toward its
own target movement share, so that MAP-Elites starts from strong teams spread over the grid
instead of from one.

A seed's training reward is the env reward plus a small per-step bonus for acting like its
target, measured per step as the descriptors measure a whole episode:

    bonus = -weight * |movement / (movement + attack) actions of the alive allies - target|
            - spread_weight * |mean pairwise distance of the alive allies / 8 - spread_target|

The spread term is off unless a seed has a spread target. It is measured after the step, so
that the step's moves are what it rewards. These are the terms for the thesis' two
descriptors; a seeds config over others (`SeedsConfig.descriptors`, growth's run
descriptors) pulls the same way toward its two, each step's value read by the descriptor's
own measure and mapped by its range (qd_core.descriptors.step_sums). Short runs of it (2e5
steps, weights 0.05 to 0.25) lowered the win rate without moving the spread; what longer
runs do is in docs/repertoire.md.

That is "step" shaping (what made the bundled seeds). `SeedsConfig.shaping = "episode"`
rewards each step instead by how much it brings the episode's running value of each
descriptor closer to its target (`episode_bonus`): the pull a descriptor that is 0 or 1 on
each step, such as melee_flank, needs to settle between the two. "auto", the default, is
"episode" where one of the run's descriptors asks for it (`Descriptor.shaping`), else
"step".

The QD emitter's aimed offspring (qd_core.aiming) get the same bonus on replayed episodes,
from their stored actions and world states (`stored_behaviour_bonus`).

Shaping changes how a seed is *trained* only: the seeds are ordinary teams, scored and
judged by MAP-Elites with the unshaped fitness like every other genotype. All seeds train in
one compiled program, one after another within each chunk of updates; each has its own envs,
replay buffer and optimiser, and starts from `init_policy` (or its own start team).

A seed's training passes through other cells on its way: `run_seeds(..., snapshots=n)` also
keeps each seed's team at n evenly spaced points of its training (`path/`), so that growth
can take the strong teams it passed as well as the one it ended with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from qmix_rl.checkpoint import load_policy_checkpoint, save_policy
from smax_runtime.devices import make_mesh
from smax_runtime.env import TeamEnv
from smax_runtime.fileio import atomic_write_csv, atomic_write_text
from smax_runtime.memory import CompiledPrograms, release_free_memory
from smax_runtime.runloop import ChunkSchedule, RateMeter, run_chunks
from qmix_rl.networks import TeamNetworks, TeamParams
from qmix_rl.pretrain import TrainingDiverged
from qmix_rl.rollout import (
    FIRST_ATTACK_ACTION, NUM_MOVE_ACTIONS, mean_pairwise_distance,
)
from qmix_rl.train import TrainState, make_optimizer, make_pretrainer

from qd_core.config import DEFAULT_DESCRIPTORS, DescriptorSpec, SeedsConfig
from qd_core.descriptors import SPREAD_SCALE, mapped_ratio, resolve_shaping, step_sums
from qd_core.scoring import descriptors_from_stats, measured_rollout

class ShapedState(NamedTuple):
    smax: Any  # JaxMARL's env state
    # The targets and weights of the run's two descriptors (by default movement share and
    # ally spread, hence the names), each target in the descriptor's [0, 1] units.
    target: jax.Array  # () this env's team's target of the first descriptor
    weight: jax.Array  # () its shaping weight
    spread_target: jax.Array  # () its target of the second descriptor
    spread_weight: jax.Array  # () 0 when the seed has no second target
    start: Any  # SMAX's unit state at the episode's start (the battle axis)
    # (descriptor, (numerator, denominator)) sums of this episode's steps so far: what
    # "episode" shaping measures the distance to its targets on
    sums: jax.Array  # (2, 2)


def bonus_from_terms(share_terms, target, weight, spread_terms=None, spread_target=0.0,
                     spread_weight=0.0) -> jax.Array:
    """The bonus formula (module docstring) from a step's (movement share, defined) and
    (spread, has a pair) terms; no spread term without `spread_terms`."""
    share, defined = share_terms
    bonus = -weight * jnp.where(defined, jnp.abs(share - target), 0.0)
    if spread_terms is None:
        return bonus
    spread, has_pair = spread_terms
    return bonus - spread_weight * jnp.where(has_pair, jnp.abs(spread - spread_target), 0.0)


def episode_bonus(sums: jax.Array, step, specs: Sequence[DescriptorSpec], targets,
                  weights) -> jax.Array:
    """The "episode" shaping bonus of one step: per descriptor, weight x how much the step
    brings the episode's running (numerator, denominator) `sums` (2, 2) closer to the
    target, measured as |numerator - r x denominator| / (high - low), with r the target's
    raw value. Over an episode the bonuses add up to -weight x denominator x |the episode's
    descriptor - target| (a telescoping sum): the pull is toward the episode's value, which
    the grid measures, not toward each step's. A descriptor that is 0 or 1 on each step
    (melee_flank) gets no pull from "step" shaping toward a share between its extremes:
    mapped by a range narrower than [0, 1], each flanking step lies far above any target
    and is penalised more than a step that does not flank."""
    bonus = jnp.zeros(())
    for i, ((num, den), s) in enumerate(zip(step, specs)):
        raw = s.low + targets[i] * (s.high - s.low)
        before = jnp.abs(sums[i, 0] - raw * sums[i, 1])
        after = jnp.abs(sums[i, 0] + num - raw * (sums[i, 1] + den))
        bonus = bonus - weights[i] * (after - before) / (s.high - s.low)
    return bonus


def stored_step_behaviour(actions: jax.Array, world_state: jax.Array, num_allies: int,
                          num_units: int):
    """The per-step terms of `behaviour_bonus`, recovered from stored episodes: actions
    (..., T, allies) and world states (..., T, S) before each step, in SMAX's layout (per
    unit: health share, x, y, cooldown, type one-hot; all zero for a dead unit; then teams
    and types). Returns (movement share, defined, spread / SPREAD_SCALE after the step,
    has a pair), each (..., T).

    A dead ally can only stop, which counts as neither a move nor an attack, so the actions
    alone give the alive allies' share. The state after step t is the one stored before step
    t + 1 (an ended episode keeps its terminal state in the following slots); the last slot
    has none stored and uses its own."""
    moves = jnp.sum(actions < NUM_MOVE_ACTIONS, axis=-1)
    acted = moves + jnp.sum(actions >= FIRST_ATTACK_ACTION, axis=-1)
    share = moves / jnp.maximum(acted, 1)
    after = jnp.concatenate([world_state[..., 1:, :], world_state[..., -1:, :]], axis=-2)
    per_unit = (after.shape[-1] - 2 * num_units) // num_units
    units = after[..., :num_units * per_unit].astype(jnp.float32)
    units = units.reshape(*units.shape[:-1], num_units, per_unit)[..., :num_allies, :]
    alive = units[..., 0] > 0
    flat_pos = units[..., 1:3].reshape(-1, num_allies, 2)
    spread, has_pair = jax.vmap(mean_pairwise_distance)(flat_pos, alive.reshape(-1, num_allies))
    lead = alive.shape[:-1]
    return (share, acted > 0, spread.reshape(lead) / SPREAD_SCALE, has_pair.reshape(lead))


def stored_behaviour_bonus(actions, world_state, valid, target, weight, spread_target,
                           spread_weight, num_allies: int, num_units: int) -> jax.Array:
    """`behaviour_bonus` of every stored step (..., T), 0 on padding; targets and weights
    broadcast against the leading axes (...)."""
    share, defined, spread, has_pair = stored_step_behaviour(actions, world_state, num_allies,
                                                             num_units)
    per_step = lambda x: jnp.asarray(x)[..., None]  # one value per episode, over its steps
    bonus = bonus_from_terms((share, defined), per_step(target), per_step(weight),
                             (spread, has_pair), per_step(spread_target),
                             per_step(spread_weight))
    return jnp.where(valid, bonus, 0.0)


class ShapedTeamEnv(TeamEnv):
    """TeamEnv whose reward carries the behaviour bonus toward targets on `descriptors`
    (the module docstring's formula, with each descriptor's per-step value in place of
    movement share and spread: qd_core.descriptors.step_sums), or with `shaping="episode"`
    the bonus of `episode_bonus`. The targets and weights
    live in the env state (a `ShapedState`), so one compiled program serves every target;
    set them after reset. Observations are the plain ones: a seed is an ordinary team."""

    def __init__(self, scenario: str,
                 descriptors: tuple[DescriptorSpec, ...] = DEFAULT_DESCRIPTORS,
                 shaping: str = "auto"):
        super().__init__(scenario)
        self.descriptors = tuple(descriptors)
        self.shaping = resolve_shaping(shaping, self.descriptors)
        self._sums = step_sums(self.descriptors, self.env, self.num_agents)

    def reset(self, key: jax.Array):
        obs, world, avail, smax = super().reset(key)
        zero = jnp.zeros(())
        return obs, world, avail, ShapedState(smax, zero, zero, zero, zero, smax.state,
                                              jnp.zeros((2, 2)))

    def step(self, key: jax.Array, state: ShapedState, actions: jax.Array, auto_reset: bool):
        if auto_reset:
            raise ValueError("ShapedTeamEnv steps through step_batch_auto_reset")
        obs, world, avail, smax, reward, done = super().step(key, state.smax, actions, False)
        step = self._step_sums(state, actions, smax)
        sums = state.sums + jnp.stack([jnp.stack(pair) for pair in step])
        return (obs, world, avail, state._replace(smax=smax, sums=sums),
                reward + self._bonus(state, step), done)

    def _step_sums(self, state: ShapedState, actions: jax.Array, next_smax):
        return self._sums(state.smax.state, actions, next_smax.state, state.start,
                          state.smax.state.step)

    def bonus(self, state: ShapedState, actions: jax.Array, next_smax) -> jax.Array:
        """The shaping bonus of one step from `state` with the allies' `actions` to SMAX's
        `next_smax`."""
        return self._bonus(state, self._step_sums(state, actions, next_smax))

    def _bonus(self, state: ShapedState, step) -> jax.Array:
        # A "step" term is not clipped: the descriptor clips only its episode value, and a
        # clipped step term would give no pull to a team beyond its range.
        if self.shaping == "episode":
            return episode_bonus(state.sums, step, self.descriptors,
                                 (state.target, state.spread_target),
                                 (state.weight, state.spread_weight))
        first, second = ((mapped_ratio(num, den, s), den > 0)
                         for (num, den), s in zip(step, self.descriptors))
        return bonus_from_terms(first, state.target, state.weight, second,
                                state.spread_target, state.spread_weight)

    def step_batch_auto_reset(self, keys: jax.Array, states: ShapedState, actions: jax.Array):
        obs, world, avail, new, reward, done = super().step_batch_auto_reset(keys, states, actions)
        # A fresh episode keeps its env's targets and weights (reset would zero them); its
        # `start` and its zero `sums` are its own, from the reset.
        new = new._replace(target=states.target, weight=states.weight,
                           spread_target=states.spread_target,
                           spread_weight=states.spread_weight)
        return obs, world, avail, new, reward, done


class SeedTrainer(NamedTuple):
    # (key, init params) -> TrainState with a leading seed axis: one seed per cfg target,
    # all from the same params
    init: Callable
    # (key, stacked params (K, ...), targets (K,), spread targets (K,), spread weight ()) ->
    # TrainState of K seeds, each from its own params toward its own targets (growth picks
    # both per seed); the targets are arguments, so one compiled program serves any of them
    init_each: Callable
    # (states, n updates) -> (states, mean loss per seed)
    run_updates: Callable
    # (stacked params, key) -> (win rate (K,), descriptors (K, 2)) on the plain env
    evaluate: Callable
    num_updates: int


def make_seed_trainer(cfg: SeedsConfig, nets: TeamNetworks) -> SeedTrainer:
    """The compiled pieces of a seeds run; `nets` are the init policy's networks."""
    cfg.validate()
    train = cfg.train
    plain_env = TeamEnv(train.scenario)
    shaped_env = ShapedTeamEnv(train.scenario, cfg.descriptors, cfg.shaping)
    # One device: the seeds are already a batch (vmapped), each with few envs.
    trainer = make_pretrainer(train, shaped_env, nets, make_mesh(1))
    tx = make_optimizer(train)
    targets = jnp.asarray(cfg.targets, jnp.float32)
    k = targets.shape[0]
    spread_targets = jnp.asarray(cfg.spread_targets or (0.0,) * k, jnp.float32)
    spread_weight = jnp.float32(cfg.spread_weight if cfg.spread_targets else 0.0)

    @jax.jit
    def init_each(key, stacked: TeamParams, seed_targets, seed_spread_targets,
                  seed_spread_weight) -> TrainState:
        def one(key, params, target, spread_target):
            ts = trainer.init(key)
            n = train.num_envs
            env_state = ts.envs.env_state._replace(
                target=jnp.full((n,), target), weight=jnp.full((n,), cfg.weight, jnp.float32),
                spread_target=jnp.full((n,), spread_target),
                spread_weight=jnp.full((n,), seed_spread_weight, jnp.float32))
            # Copies, not the same buffers: params and target are updated (donated) apart.
            return ts._replace(params=jax.tree.map(jnp.copy, params),
                               target_params=jax.tree.map(jnp.copy, params),
                               opt_state=tx.init(params),
                               envs=ts.envs._replace(env_state=env_state))
        n_seeds = seed_targets.shape[0]
        return jax.vmap(one)(jax.random.split(key, n_seeds), stacked,
                             jnp.asarray(seed_targets, jnp.float32),
                             jnp.asarray(seed_spread_targets, jnp.float32))

    def init(key, params: TeamParams) -> TrainState:
        stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (k, *jnp.shape(x))), params)
        return init_each(key, stacked, targets, spread_targets, spread_weight)

    @jax.jit
    def run_updates(states: TrainState, n):
        # One seed after another, not vmapped: each seed's loop is already batched over its
        # envs and replay minibatch, and XLA's CPU batched matmuls of a vmapped loop are
        # slower than the plain ones (bench/seed_throughput.py).
        states, metrics = jax.lax.map(lambda ts: trainer.run_updates(ts, n), states)
        loss = metrics.loss_sum / jnp.maximum(metrics.trained_updates, 1)
        return states, loss

    @jax.jit
    def evaluate(stacked: TeamParams, key):
        def one(params):
            stats = measured_rollout(plain_env, nets, params, key, train.test_envs,
                                     cfg.descriptors).stats
            return jnp.mean(stats.won), descriptors_from_stats(stats, cfg.descriptors)
        # One seed after another: every rollout is already batched over test envs.
        return jax.lax.map(one, stacked)

    return SeedTrainer(init, init_each, run_updates, evaluate, train.num_updates)


_COMPILED_SEED_UPDATES = CompiledPrograms(size=2)


def compile_seed_updates(trainer: SeedTrainer, template: TrainState) -> Callable:
    """`run_updates` compiled before the replay buffers exist (see train.compile_updates),
    once per trainer and state shapes."""
    return _COMPILED_SEED_UPDATES.get(trainer, template,
                                      lambda: trainer.run_updates.lower(template, 1).compile())


def _program_config(cfg: SeedsConfig) -> SeedsConfig:
    """`cfg` with what `run_seeds`' programs take as arguments, not constants, set to fixed
    values: the targets (their count stays), the seed and the test schedule; and without the
    start team's file, which the programs never see (its sizes are in `train.network`)."""
    k = len(cfg.targets)
    return replace(cfg, init_policy="", targets=(0.0,) * k,
                   spread_targets=(0.0,) * k if cfg.spread_targets else (),
                   train=replace(cfg.train, seed=0, test_every=1.0))


@lru_cache(maxsize=2)
def _seed_programs(cfg: SeedsConfig) -> tuple[TeamEnv, SeedTrainer]:
    """The env and a seed trainer for `run_seeds`, shared by runs of one program config
    (`_program_config`): a growth run's rounds, which differ in their targets and seed,
    build and compile their shaping once. `run_seeds` uses only the trainer's pieces that
    take the targets as arguments (`init_each`, `run_updates`, `evaluate`)."""
    team_env = TeamEnv(cfg.train.scenario)
    nets = TeamNetworks(team_env.spec, cfg.train.network, cfg.train.train_matmul_dtype)
    return team_env, make_seed_trainer(cfg, nets)


# --- a seeds run on disk --------------------------------------------------------------------

SEEDS_FILE = "seeds.csv"
SEEDS_CONFIG_FILE = "config.json"
def seeds_columns(descriptors: Sequence[DescriptorSpec]) -> tuple[str, ...]:
    """seeds.csv's columns, named after the run's descriptors (by default target_movement_share,
    target_ally_spread, movement_share, ally_spread)."""
    first, second = (d.name for d in descriptors)
    return ("seed", "file", f"target_{first}", f"target_{second}", "test_win_rate", first,
            second)


PATH_DIR = "path"
PATH_FILE = "path.csv"
PATH_COLUMNS = ("seed", "snapshot", "env_steps", "file")


def seed_file(i: int) -> str:
    return f"seed_{i}.safetensors"


def snapshot_file(i: int, j: int) -> str:
    return f"{PATH_DIR}/seed_{i}_snapshot_{j}.safetensors"


def _write_path(out: Path, path: list, k: int, spec, cfg: SeedsConfig) -> None:
    """Every seed's snapshots (`run_seeds`' `snapshots`) and path.csv, which lists them."""
    (out / PATH_DIR).mkdir(exist_ok=True)
    rows = []
    for j, (steps, params) in enumerate(path):
        for i in range(k):
            name = snapshot_file(i, j)
            save_policy(out / name, jax.tree.map(lambda x, i=i: x[i], params), spec,
                        cfg.train.network, cfg.train.to_dict(),
                        extra={"behaviour_target": cfg.targets[i], "env_steps": steps})
            rows.append(dict(seed=i, snapshot=j, env_steps=steps, file=name))
    atomic_write_csv(out / PATH_FILE, PATH_COLUMNS, rows)


@dataclass
class SeedsProgress:
    env_steps: int  # over all seeds
    total_steps: int
    steps_per_second: float
    loss: float  # mean over seeds of the last chunk's loss


def run_seeds(cfg: SeedsConfig, out, on_progress: Callable[[SeedsProgress], None] = lambda p: None,
              progress_chunks: int = 10, starts: Optional[Sequence[TeamParams]] = None,
              start_labels: Optional[Sequence[str]] = None, snapshots: int = 0) -> list[dict]:
    """Train one seed per target from `cfg.init_policy` and write into `out` (which must
    exist) seed_<i>.safetensors, seeds.csv (target, test win rate and descriptors of each
    seed on `train.test_envs` plain envs) and config.json. Nothing but config.json exists
    before training ends; every file is written atomically. Returns the seeds.csv rows.

    `starts` (one team per target, of `cfg.init_policy`'s scenario and sizes) trains each
    seed from its own team instead, and `start_labels` names them in each seed's file.
    `snapshots` > 0 also keeps every seed's team after each 1/(snapshots + 1) of its
    updates, in path/ (`path.csv` lists them; written before seeds.csv). Taking them does not
    change the seeds: the updates are the same, only stopped more often."""
    out = Path(out)
    base = load_policy_checkpoint(cfg.init_policy)
    cfg = replace(cfg, train=replace(cfg.train, scenario=base.spec.scenario,
                                     network=base.network).resolved())
    cfg.validate()
    k = len(cfg.targets)
    if starts is not None and len(starts) != k:
        raise ValueError(f"give one start team per target: {len(starts)} for {k} targets")
    team_env, trainer = _seed_programs(_program_config(cfg))
    if snapshots and trainer.num_updates // (snapshots + 1) < 1:
        raise ValueError(f"{snapshots} snapshots need at least {snapshots + 1} updates per "
                         f"seed; train longer or take fewer")
    key = jax.random.PRNGKey(cfg.train.seed)
    k_init, k_test = jax.random.split(key)
    each = [base.params] * k if starts is None else list(starts)
    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
                           *each)
    spread_targets = jnp.asarray(cfg.spread_targets or (0.0,) * k, jnp.float32)
    spread_weight = jnp.float32(cfg.spread_weight if cfg.spread_targets else 0.0)
    init_args = (k_init, stacked, jnp.asarray(cfg.targets, jnp.float32), spread_targets,
                 spread_weight)
    run_updates = compile_seed_updates(trainer, jax.eval_shape(trainer.init_each, *init_args))
    atomic_write_text(out / SEEDS_CONFIG_FILE, json.dumps(cfg.to_dict(), indent=2) + "\n")
    states = trainer.init_each(*init_args)
    release_free_memory()
    states, path = _train_seeds(trainer, run_updates, states, cfg.train.steps_per_update, k,
                                snapshots, progress_chunks, on_progress)
    if path:
        _write_path(out, path, k, team_env.spec, cfg)
    won, desc = jax.device_get(trainer.evaluate(states.params, k_test))
    return _write_seeds(out, states.params, won, desc, cfg, team_env.spec, start_labels)


def _train_seeds(trainer: SeedTrainer, run_updates, states, steps_per_update: int, k: int,
                 snapshots: int, progress_chunks: int, on_progress) -> tuple[Any, list]:
    """Every update of every seed in chunks, on the shared run loop; the snapshots along the
    way as (env steps per seed, stacked params)."""
    total, per_update = trainer.num_updates, steps_per_update * k
    every = total // (snapshots + 1) if snapshots else total
    schedule = ChunkSchedule(total, every, max(1, total // progress_chunks))
    meter, path = RateMeter(0, per_update), []
    run = {"states": states, "loss": None}

    def advance(n: int) -> None:
        run["states"], loss = run_updates(run["states"], n)
        run["loss"] = loss = np.asarray(loss)
        if not np.all(np.isfinite(loss)):
            raise TrainingDiverged(f"a seed's QMIX loss became {loss.tolist()}; nothing was "
                                   f"kept. Try a lower --learning-rate or --weight.")

    def at_boundary(done: int) -> None:
        if done % every == 0 and len(path) < snapshots:
            path.append((done * steps_per_update, jax.device_get(run["states"].params)))

    def after_chunk(done: int, boundary: bool) -> None:
        on_progress(SeedsProgress(done * per_update, total * per_update, meter.rate(done),
                                  float(np.mean(run["loss"]))))

    run_chunks(schedule, 0, advance, at_boundary, after_chunk)
    return run["states"], path


def _write_seeds(out: Path, params, won, desc, cfg: SeedsConfig, spec,
                 start_labels: Optional[Sequence[str]]) -> list[dict]:
    """seed_<i>.safetensors per seed, then seeds.csv, which marks the run complete."""
    rows = []
    columns = seeds_columns(cfg.descriptors)
    for i, target in enumerate(cfg.targets):
        seed_params = jax.tree.map(lambda x, i=i: x[i], params)
        spread_target = cfg.spread_targets[i] if cfg.spread_targets else None
        extra = {"behaviour_target": target, "behaviour_weight": cfg.weight,
                 "init_policy": cfg.init_policy if start_labels is None else start_labels[i],
                 "test_win_rate": float(won[i])}
        if spread_target is not None:
            extra.update(spread_target=spread_target, spread_weight=cfg.spread_weight)
        save_policy(out / seed_file(i), seed_params, spec, cfg.train.network,
                    cfg.train.to_dict(), extra=extra)
        values = (i, seed_file(i), target, "" if spread_target is None else spread_target,
                  round(float(won[i]), 4), round(float(desc[i, 0]), 4),
                  round(float(desc[i, 1]), 4))
        rows.append(dict(zip(columns, values)))
    atomic_write_csv(out / SEEDS_FILE, columns, rows)  # last: marks the run complete
    return rows
