"""`qd seeds` as a user runs it, and `qd evolve --seed-policy DIR` reading its output."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import TINY_NET
from qd_cli.main import app
from qd_core.run import load_seed_policies
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint

runner = CliRunner()
TINY_SEEDS = ["--total-steps", "512", "--num-envs", "4", "--buffer-size", "16",
              "--test-envs", "8"]


def invoke(*args):
    result = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in result.output
    return result


def test_seeds_write_one_policy_per_target_that_evolve_reads(tiny_run, tmp_path):
    out = tmp_path / "seeds"
    args = ["seeds", "--init-policy", tiny_run / "policy.safetensors", "--target", "0.1",
            "--target", "0.8", *TINY_SEEDS, "--out", out]
    result = invoke(*args)
    assert result.exit_code == 0, result.output
    table = pd.read_csv(out / "seeds.csv")
    assert table["file"].tolist() == ["seed_0.safetensors", "seed_1.safetensors"]
    assert table["target_movement_share"].tolist() == [0.1, 0.8]
    assert table["test_win_rate"].between(0, 1).all()
    ck = load_policy_checkpoint(out / "seed_1.safetensors")
    assert ck.extra["behaviour_target"] == 0.8 and ck.network == TINY_NET
    params, network = load_seed_policies([str(out)], "2s3z")
    assert len(params) == 2 and network == TINY_NET
    assert "qd evolve --seed-policy" in " ".join(result.output.split())
    again = invoke(*args)
    assert again.exit_code == 2 and "--overwrite" in again.output


def test_a_directory_without_policies_is_a_clean_seed_error(tmp_path):
    with pytest.raises(CheckpointError, match="holds no policy"):
        load_seed_policies([str(tmp_path)], "2s3z")
    result = invoke("evolve", "--seed-policy", tmp_path, "--out", tmp_path / "o")
    assert result.exit_code == 2 and "holds no policy" in result.output


@pytest.mark.parametrize("args, message", [
    (["--target", "1.5"], "a target is a movement share in [0, 1], got 1.5"),
    (["--target", "fast"], "'fast' is not a valid float"),
    (["--init-policy", "nowhere.safetensors"], "does not exist"),
    (["--weight", "0"], "the shaping weight must be positive"),
    (["--total-steps", "10"], "less than one rollout"),
])
def test_bad_seeds_options_fail_cleanly(args, message, tmp_path):
    result = invoke("seeds", *args, "--out", tmp_path / "o")
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not (tmp_path / "o").exists()
