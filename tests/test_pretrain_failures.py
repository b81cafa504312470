"""A NaN loss or Ctrl-C mid-run must leave the last good policy, and say where it is."""

import jax.numpy as jnp
import pytest
from typer.testing import CliRunner

import qmix_rl.pretrain as pretrain_module
from conftest import tiny_config
from qd_cli.main import app
from qmix_rl.checkpoint import load_policy_checkpoint
from qmix_rl.pretrain import POLICY_FILE, TrainingDiverged, run_pretraining


def sabotage(monkeypatch, on_second_call):
    """Wrap the real trainer so that its second chunk misbehaves."""
    real = pretrain_module.make_pretrainer

    def make(*args, **kwargs):
        trainer = real(*args, **kwargs)
        calls = []

        def run_updates(state, n):
            calls.append(n)
            state, metrics = trainer.run_updates(state, n)
            if len(calls) == 2:
                return on_second_call(state, metrics)
            return state, metrics

        return trainer._replace(run_updates=run_updates)

    monkeypatch.setattr(pretrain_module, "make_pretrainer", make)


def test_nan_loss_stops_with_a_clear_error_and_keeps_the_policy(monkeypatch, tmp_path):
    sabotage(monkeypatch, lambda s, m: (s, m._replace(loss_sum=jnp.float32(jnp.nan))))
    with pytest.raises(TrainingDiverged, match="last good policy is kept in") as info:
        run_pretraining(tiny_config(), tmp_path)
    assert str(tmp_path / POLICY_FILE) in str(info.value)
    kept = load_policy_checkpoint(tmp_path / POLICY_FILE)
    assert kept.extra["env_steps"] > 0  # the first chunk's policy, not the untrained one


def test_ctrl_c_keeps_the_policy_and_says_where(monkeypatch, tmp_path):
    def interrupt(state, metrics):
        raise KeyboardInterrupt

    sabotage(monkeypatch, interrupt)
    out = tmp_path / "run"
    result = CliRunner().invoke(app, [
        "pretrain", "--hidden-size", "32", "--num-envs", "8", "--test-envs", "16",
        "--gradient-steps", "1", "--total-steps", "4096", "--out", str(out),
    ])
    assert result.exit_code == 130
    assert "interrupted" in result.output and POLICY_FILE in result.output
    load_policy_checkpoint(out / POLICY_FILE)
