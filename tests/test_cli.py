"""End-to-end CLI behaviour as a user sees it: exit codes, messages, files."""

import json

import jax
import pytest
from typer.testing import CliRunner

from qd_cli.main import app

runner = CliRunner()
TINY = ["--hidden-size", "32", "--num-envs", "8", "--test-envs", "16", "--test-every", "0.5",
        "--gradient-steps", "1", "--buffer-size", "64"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "2s4z"], "valid scenarios are"),
        (["--total-steps", "-5"], "--total-steps must be a whole number"),
        (["--total-steps", "lots"], "--total-steps must be a number"),
        (["--num-envs", "0"], "num_envs must be a positive integer"),
        (["--test-every", "2"], "test_every"),
        (["--matmul-dtype", "float64"], "train_matmul_dtype must be one of auto, float32, bfloat16"),
    ],
)
def test_bad_options_fail_cleanly(args, message, tmp_path):
    result = runner.invoke(app, ["pretrain", *args, "--out", str(tmp_path / "o")])
    assert result.exit_code != 0
    assert message in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "o").exists()


def test_pretrain_writes_its_files_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "run"
    # 4096 steps: the run of tests/test_pretrain_failures.py and of the pipeline in
    # tests/test_playstyle_cli.py, so that its programs are compiled once for the three.
    args = ["pretrain", *TINY, "--total-steps", "4096", "--out", str(out)]
    lowered = []

    def count(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(kwargs.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(count)
    try:
        result = runner.invoke(app, args)
    finally:
        jax.monitoring.unregister_event_duration_listener(count)
    assert result.exit_code == 0, result.output
    # The untrained team's test and the later ones take one program (or none: another
    # module of this process compiled it), although a fresh state's arrays and a trained
    # one's differ in type.
    assert lowered.count("jit(test)") <= 1, lowered
    for name in ("policy.safetensors", "config.json", "learning_curve.csv", "learning_curve.png"):
        assert (out / name).stat().st_size > 0
    # The default "auto" matmul dtype is recorded as what it meant (float32 at this size).
    assert json.loads((out / "config.json").read_text())["train_matmul_dtype"] == "float32"
    lines = (out / "learning_curve.csv").read_text().splitlines()
    assert lines[0] == "env_steps,test_return,test_win_rate,loss,wall_time"
    assert len(lines) == 1 + 3  # the untrained test plus one every 50 %
    again = runner.invoke(app, args)
    assert again.exit_code != 0 and "--overwrite" in again.output
    assert runner.invoke(app, [*args, "--overwrite"]).exit_code == 0


@pytest.mark.parametrize(
    "written, advice",
    [
        ((), "stopped before the first test: nothing to keep"),
        (("policy.safetensors",), "no training state was saved yet"),
        (("policy.safetensors", "train_state.safetensors"), "qd pretrain --resume"),
    ],
)
def test_ctrl_c_says_what_was_kept_and_how_to_go_on(written, advice, tmp_path, monkeypatch):
    import qmix_rl.pretrain

    def interrupted(cfg, out, *args, **kwargs):  # Ctrl-C after these files were written
        for name in written:
            (out / name).write_bytes(b"x")
        raise KeyboardInterrupt

    monkeypatch.setattr(qmix_rl.pretrain, "run_pretraining", interrupted)
    out = tmp_path / "o"
    result = runner.invoke(app, ["pretrain", *TINY, "--out", str(out)])
    assert result.exit_code == 130
    assert advice in " ".join(result.output.split())  # rich wraps long lines
    assert "Traceback" not in result.output
    # Nothing trained, nothing kept: the same command can simply run again.
    assert out.exists() == bool(written)

def test_help_shows_an_example():
    result = runner.invoke(app, ["pretrain", "--help"])
    assert result.exit_code == 0 and "Example: qd pretrain" in result.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seed-policy", "nowhere.safetensors"], "does not exist"),
        (["--seed-policy", "builtin:3m"], "no bundled policy"),
        (["--scenario", "3s5z", "--seed-policy", "builtin:2s3z"], "trained on scenario '2s3z'"),
        (["--seed-policy", "builtin:2s3z", "--hidden-size", "32"], "fixes the network sizes"),
        (["--num-envs", "0"], "num_envs must be a positive integer"),
        (["--batch-size", "2", "--pg-offspring", "3"], "--batch-size (2) must be at least"),
        (["--random-init", "0"], "initial population is empty"),
        (["--total-steps", "100"], "less than one iteration"),
        (["--matmul-dtype", "half"], "train_matmul_dtype must be one of auto, float32, bfloat16"),
        (["--rescore-every", "-1"], "rescore_every must be >= 0"),
        (["--rescore-every", "10", "--rescore-envs", "0"], "rescore_envs positive"),
        (["--confirm-envs", "-1"], "confirm_envs must be >= 0"),
        (["--pg-parents", "best"], "pg_parents must be one of uniform, frontier"),
    ],
)
def test_bad_evolve_options_fail_cleanly_before_compiling(args, message, tmp_path):
    result = runner.invoke(app, ["evolve", *args, "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert "Traceback" not in result.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "checkpointed, advice",
    [(False, "stopped before the first checkpoint: nothing to keep"),
     (True, "qd evolve --resume")],
)
def test_ctrl_c_during_evolve_says_how_to_go_on(checkpointed, advice, tmp_path, monkeypatch):
    import qd_core.run

    def interrupted(cfg, out, *args, **kwargs):
        if checkpointed:
            (out / "run_state.safetensors").write_bytes(b"x")
        raise KeyboardInterrupt

    monkeypatch.setattr(qd_core.run, "run_evolution", interrupted)
    out = tmp_path / "o"
    result = runner.invoke(app, ["evolve", "--total-steps", "1e4", "--out", str(out)])
    assert result.exit_code == 130
    assert advice in " ".join(result.output.split())
    assert "Traceback" not in result.output
    assert out.exists() == checkpointed


def test_ctrl_c_in_any_command_exits_130_without_a_traceback(tmp_path, monkeypatch):
    import qd_cli.reevaluate_cmd

    def interrupted(run_dir):
        raise KeyboardInterrupt

    monkeypatch.setattr(qd_cli.reevaluate_cmd, "load_run_repertoire", interrupted)
    result = runner.invoke(app, ["reevaluate", str(tmp_path)])
    assert result.exit_code == 130  # click alone would say "Aborted!" and exit 1
    assert "interrupted" in result.output and "Traceback" not in result.output


def test_evolve_refuses_an_unwritable_out_and_a_bad_resume(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = runner.invoke(app, ["evolve", "--out", str(blocker / "run")])
    assert result.exit_code == 2 and "cannot create output directory" in result.output
    result = runner.invoke(app, ["evolve", "--resume", str(tmp_path)])
    assert result.exit_code == 2 and "not an evolve run directory" in result.output
    result = runner.invoke(app, ["evolve", "--resume", str(tmp_path), "--num-envs", "4"])
    assert result.exit_code == 2 and "--num-envs cannot be changed on --resume" in result.output


def test_export_elite_of_a_missing_run_is_a_clean_error(tmp_path):
    result = runner.invoke(app, ["export-elite", str(tmp_path), "--out", str(tmp_path / "e.st")])
    assert result.exit_code == 2
    assert "does not exist" in result.output and "Traceback" not in result.output


def test_evolve_refuses_a_seed_policy_with_a_flipped_byte(tmp_path):
    from qmix_rl.checkpoint import resolve_policy_path

    raw = bytearray(resolve_policy_path("builtin:2s3z").read_bytes())
    raw[len(raw) // 2] ^= 0x10  # the middle of the weights
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(raw))
    result = runner.invoke(app, ["evolve", "--seed-policy", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert "do not match the checksum" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "o").exists()
