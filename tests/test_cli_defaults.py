"""Each CLI option shows the default of the config field it sets: one place per default."""

import pytest
import typer

from playstyle_eval.config import LeagueConfig, ReevaluationConfig
from qd_cli.common import parse_count
from qd_cli.main import app
from qd_core.config import EmitterConfig, EvolveConfig, GrowthConfig
from qmix_rl.config import PretrainConfig
from qd_core.config import SeedsConfig, seed_pretrain_defaults

EVOLVE, EMIT, PRE = EvolveConfig(), EmitterConfig(), PretrainConfig()
SEEDS, SEED_TRAIN = SeedsConfig(), seed_pretrain_defaults()

CASES = {
    "pretrain": {
        "scenario": PRE.scenario, "total_steps": PRE.total_steps, "num_envs": PRE.num_envs,
        "hidden_size": PRE.network.hidden_size, "gradient_steps": PRE.gradient_steps,
        "learning_rate": PRE.learning_rate, "buffer_size": PRE.buffer_size,
        "batch_size": PRE.batch_size, "learning_starts": PRE.learning_starts,
        "target_update": PRE.target_update, "matmul_dtype": PRE.train_matmul_dtype,
        "seed": PRE.seed, "test_every": PRE.test_every, "test_envs": PRE.test_envs,
    },
    "evolve": {
        "scenario": EVOLVE.scenario, "total_steps": EVOLVE.total_steps,
        "num_envs": EVOLVE.num_envs, "batch_size": EMIT.batch_size,
        "pg_offspring": EMIT.pg_offspring, "iso_sigma": EMIT.iso_sigma,
        "line_sigma": EMIT.line_sigma, "random_init": EVOLVE.random_init,
        "gradient_steps": EMIT.gradient_steps, "minibatch_episodes": EMIT.minibatch_episodes,
        "buffer_episodes": EMIT.buffer_episodes, "learning_rate": EMIT.learning_rate,
        "packing": bool(EMIT.pack_shares), "matmul_dtype": EMIT.train_matmul_dtype,
        "seed": EVOLVE.seed, "checkpoint_every": EVOLVE.checkpoint_every,
        "chunk_iterations": EVOLVE.chunk_iterations, "pg_parents": EMIT.pg_parents,
        "frontier_fitness": EMIT.frontier_fitness, "pg_aim": EMIT.pg_aim,
        "aim_weight": EMIT.aim_weight, "aim_spread_weight": EMIT.aim_spread_weight,
    },
    "seeds": {
        "init_policy": SEEDS.init_policy, "weight": SEEDS.weight,
        "spread_weight": SEEDS.spread_weight,
        "total_steps": SEED_TRAIN.total_steps, "num_envs": SEED_TRAIN.num_envs,
        "gradient_steps": SEED_TRAIN.gradient_steps, "learning_rate": SEED_TRAIN.learning_rate,
        "buffer_size": SEED_TRAIN.buffer_size, "test_envs": SEED_TRAIN.test_envs,
        "seed": SEED_TRAIN.seed,
    },
    "reevaluate": {"num_envs": ReevaluationConfig().num_envs, "seed": ReevaluationConfig().seed,
                   "elite_batch": ReevaluationConfig().elite_batch},
    "grow": {"seeds_per_round": GrowthConfig().seeds_per_round,
             "iterations": GrowthConfig().evolve_iterations, "reach": GrowthConfig().reach,
             "placement_envs": GrowthConfig().placement_envs,
             "weight": GrowthConfig().seeds.weight,
             "spread_weight": GrowthConfig().seeds.spread_weight,
             "seed_learning_rate": GrowthConfig().seeds.train.learning_rate},
    "league": {"num_envs": LeagueConfig().num_envs, "seed": LeagueConfig().seed,
               "pair_batch": LeagueConfig().pair_batch},
}


@pytest.mark.parametrize("command", sorted(CASES))
def test_cli_defaults_are_the_config_defaults(command):
    params = {p.name: p for p in typer.main.get_command(app).commands[command].params}
    for name, want in CASES[command].items():
        got = params[name].default
        if name == "total_steps":  # a count option takes text such as "1e7"
            got = parse_count(got, name)
        assert got == want, (command, name, got, want)
