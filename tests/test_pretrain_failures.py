"""A NaN loss or Ctrl-C mid-run must leave the last good policy and say where it is; an
interrupted run resumes to the same result as an uninterrupted one."""

import json
import shutil

import jax.numpy as jnp
import pytest
from typer.testing import CliRunner

import qmix_rl.pretrain as pretrain_module
from conftest import tiny_config
from qd_cli.main import app
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint, params_to_tensors
from qmix_rl.pretrain import (
    POLICY_FILE, TRAIN_STATE_FILE, TrainingDiverged, read_run_config, run_pretraining,
)


def sabotage(monkeypatch, on_call, at: int = 2):
    """Wrap the real compiled updates so that chunk number `at` misbehaves."""
    real = pretrain_module.compile_updates

    def compile_updates(trainer, template):
        compiled = real(trainer, template)
        calls = []

        def run_updates(state, n):
            calls.append(n)
            state, metrics = compiled(state, n)
            if len(calls) == at:
                return on_call(state, metrics)
            return state, metrics

        return run_updates

    monkeypatch.setattr(pretrain_module, "compile_updates", compile_updates)


def test_nan_loss_stops_with_a_clear_error_and_keeps_the_policy(monkeypatch, tmp_path):
    sabotage(monkeypatch, lambda s, m: (s, m._replace(loss_sum=jnp.float32(jnp.nan))))
    with pytest.raises(TrainingDiverged, match="last good policy is kept in") as info:
        run_pretraining(tiny_config(), tmp_path)
    assert str(tmp_path / POLICY_FILE) in str(info.value)
    kept = load_policy_checkpoint(tmp_path / POLICY_FILE)
    assert kept.extra["env_steps"] > 0  # the first chunk's policy, not the untrained one


def interrupt(state, metrics):
    raise KeyboardInterrupt


def strip_wall_time(run_dir):
    return [line.rsplit(",", 1)[0]
            for line in (run_dir / "learning_curve.csv").read_text().splitlines()]


def test_an_interrupted_and_resumed_run_ends_like_an_uninterrupted_one(
        monkeypatch, tiny_run, tmp_path):
    # tiny_config: 6 updates in chunks of 1, tests after updates 3 and 6. Interrupting the
    # 5th chunk leaves the train state of the test after update 3.
    sabotage(monkeypatch, interrupt, at=5)
    with pytest.raises(KeyboardInterrupt):
        run_pretraining(tiny_config(), tmp_path)
    monkeypatch.undo()
    assert (tmp_path / TRAIN_STATE_FILE).is_file()
    assert len(strip_wall_time(tmp_path)) == 1 + 2  # header, tests at 0 and 3
    damaged = tmp_path.parent / f"{tmp_path.name}_damaged"
    shutil.copytree(tmp_path, damaged)
    raw = bytearray((damaged / TRAIN_STATE_FILE).read_bytes())
    raw[len(raw) // 2] ^= 0x01
    (damaged / TRAIN_STATE_FILE).write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="cannot resume.*do not match the checksum.*"
                                              "policy of the last test.*is intact"):
        run_pretraining(read_run_config(damaged), damaged, resume=True)
    summary = run_pretraining(read_run_config(tmp_path), tmp_path, resume=True)
    assert summary["env_steps"] == tiny_config().num_updates * tiny_config().steps_per_update
    want, got = (params_to_tensors(load_policy_checkpoint(d / POLICY_FILE).params)
                 for d in (tiny_run, tmp_path))
    assert want.keys() == got.keys()
    assert all(want[k].tobytes() == got[k].tobytes() for k in want)
    assert strip_wall_time(tmp_path) == strip_wall_time(tiny_run)
    # A complete run keeps no train state: it is GBs at the thesis size and of no further use.
    assert not (tmp_path / TRAIN_STATE_FILE).exists() and not (tiny_run / TRAIN_STATE_FILE).exists()
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(CheckpointError, match="no train_state.safetensors to resume from"):
        run_pretraining(read_run_config(tmp_path), tmp_path, resume=True)


CLI_RUN = ["pretrain", "--hidden-size", "32", "--num-envs", "8", "--test-envs", "16",
           "--buffer-size", "64", "--gradient-steps", "1", "--total-steps", "4096",
           "--test-every", "0.5"]


def test_ctrl_c_keeps_the_policy_says_where_and_resumes(monkeypatch, tmp_path):
    sabotage(monkeypatch, interrupt, at=3)  # after the test at update 2 of 4
    out = tmp_path / "run"
    runner = CliRunner()
    result = runner.invoke(app, [*CLI_RUN, "--out", str(out)])
    assert result.exit_code == 130
    assert "interrupted" in result.output and POLICY_FILE in result.output
    assert f"qd pretrain --resume {out}" in result.output
    load_policy_checkpoint(out / POLICY_FILE)
    monkeypatch.undo()

    # Settings come from the run; giving any is refused before anything is touched.
    refused = runner.invoke(app, ["pretrain", "--resume", str(out), "--seed", "3"])
    assert refused.exit_code == 2 and "--seed cannot be given with --resume" in refused.output
    config = out / "config.json"
    original = config.read_text()
    config.write_text(json.dumps({**json.loads(original), "learning_rate": 0.1}))
    edited = runner.invoke(app, ["pretrain", "--resume", str(out)])
    assert edited.exit_code == 2 and "another config" in edited.output
    config.write_text(original)

    resumed = runner.invoke(app, ["pretrain", "--resume", str(out)])
    assert resumed.exit_code == 0, resumed.output
    assert "resumed at 2,048 env steps" in resumed.output and "done in" in resumed.output
    assert load_policy_checkpoint(out / POLICY_FILE).extra["env_steps"] == 4096
    assert [line.split(",")[0] for line in strip_wall_time(out)[1:]] == ["0", "2048", "4096"]
    again = runner.invoke(app, ["pretrain", "--resume", str(out)])
    assert again.exit_code == 2 and "the run finished" in again.output
    missing = runner.invoke(app, ["pretrain", "--resume", str(tmp_path / "nowhere")])
    assert missing.exit_code == 2 and "not a pretraining run directory" in missing.output
