"""Learning, not shapes: the loss falls and a briefly trained team beats an untrained one."""

import jax
import numpy as np
import optax

from conftest import tiny_config
from qmix_rl.replay import sample
from qmix_rl.train import gradient_updates, make_pretrainer


def test_gradient_steps_lower_the_loss_on_a_fixed_batch(tiny_trained, tiny_nets):
    cfg = tiny_config()
    # Plain Adam with a large step: RAdam's warm-up would hide the direction of the gradient.
    tx = optax.adam(1e-2)
    batch = sample(tiny_trained.buffer, jax.random.PRNGKey(7), (1, cfg.batch_size))
    repeated = jax.tree.map(lambda x: np.repeat(x, 30, axis=0), batch)
    run = jax.jit(lambda p, t, o, b: gradient_updates(p, t, o, b, tiny_nets, cfg.loss, tx))
    params = tiny_trained.params
    _, _, losses = run(params, params, tx.init(params), repeated)
    losses = np.asarray(losses)
    assert np.isfinite(losses).all()
    assert losses[-5:].mean() < 0.5 * losses[:5].mean()


def test_trained_team_beats_untrained_on_the_same_keys(team_env, tiny_nets):
    cfg = tiny_config(
        num_envs=16, buffer_size=256, batch_size=16, eps_decay=0.3,
        total_steps=16 * 32 * 90, test_envs=64,
    )
    trainer = make_pretrainer(cfg, team_env, tiny_nets)
    state = trainer.init(jax.random.PRNGKey(0))
    eval_key = jax.random.PRNGKey(99)
    before = trainer.test(state.params, eval_key).stats
    state, metrics = trainer.run_updates(state, cfg.num_updates)
    after = trainer.test(state.params, eval_key).stats
    assert int(metrics.trained_updates) == cfg.num_updates
    assert float(np.mean(after.episode_return)) > float(np.mean(before.episode_return)) + 0.1
