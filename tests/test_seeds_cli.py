"""`qd seeds` as a user runs it, and `qd evolve --seed-policy DIR` reading its output."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from conftest import TINY_NET
from qd_cli.main import app
from qd_core.run import load_seed_policies
from qmix_rl.checkpoint import CheckpointError, load_policy_checkpoint, resolve_policy_path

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
    # Same seed and options, same seeds, bit for bit (tensors and metadata; safetensors may
    # order a header's metadata keys differently from one write to the next).
    twin = tmp_path / "twin"
    assert invoke(*args[:-1], twin).exit_code == 0
    assert (twin / "seeds.csv").read_text() == (out / "seeds.csv").read_text()
    for name in ("seed_0.safetensors", "seed_1.safetensors"):
        a, b = (load_policy_checkpoint(d / name) for d in (out, twin))
        assert (a.config, a.extra) == (b.config, b.extra)
        for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_a_directory_without_policies_is_a_clean_seed_error(tmp_path):
    with pytest.raises(CheckpointError, match="holds no policy"):
        load_seed_policies([str(tmp_path)], "2s3z")
    result = invoke("evolve", "--seed-policy", tmp_path, "--out", tmp_path / "o")
    assert result.exit_code == 2 and "holds no policy" in result.output


@pytest.mark.parametrize("args, message", [
    (["--target", "1.5"], "a target is a movement share in [0, 1], got 1.5"),
    (["--target", "fast"], "Invalid value for '--target'"),
    (["--init-policy", "nowhere.safetensors"], "does not exist"),
    (["--weight", "0"], "the shaping weight must be positive"),
    (["--total-steps", "10"], "less than one rollout"),
])
def test_bad_seeds_options_fail_cleanly(args, message, tmp_path):
    result = invoke("seeds", *args, "--out", tmp_path / "o")
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not (tmp_path / "o").exists()


def test_the_bundled_seeds_load_as_a_directory_of_the_bundled_size():
    params, network = load_seed_policies(["builtin:2s3z_seeds"], "2s3z")
    builtin = load_policy_checkpoint("builtin:2s3z")
    assert len(params) == 49 and network == builtin.network
    folder = resolve_policy_path("builtin:2s3z_seeds")
    table = pd.read_csv(folder / "seeds.csv")
    assert table["file"].tolist() == [f"seed_{i}.safetensors" for i in range(len(params))]
    for ref, run in table.groupby("init_policy"):  # each round ordered by target, as made
        assert run["target_movement_share"].is_monotonic_increasing
        assert resolve_policy_path(ref).is_file(), ref  # its starting team ships with it
    for r in table.itertuples():  # the table says what each file's own metadata says
        extra = load_policy_checkpoint(folder / r.file).extra
        assert extra["init_policy"] == r.init_policy
        assert extra["test_win_rate"] == pytest.approx(r.test_win_rate, abs=1e-4)
        if np.isnan(r.target_ally_spread):  # the seeds trained toward a movement share only
            assert "spread_target" not in extra
        else:
            assert extra["spread_target"] == pytest.approx(r.target_ally_spread)
    with pytest.raises(CheckpointError, match="builtin:2s3z_seeds"):
        load_policy_checkpoint("builtin:nothing")  # the error lists what is bundled


def test_a_seeds_directory_lists_its_seeds_in_index_order(tmp_path):
    from qmix_rl.checkpoint import policy_files

    for i in (10, 2, 0, 1):
        (tmp_path / f"seed_{i}.safetensors").write_bytes(b"")
    assert [p.name for p in policy_files(tmp_path)] == [
        "seed_0.safetensors", "seed_1.safetensors", "seed_2.safetensors", "seed_10.safetensors"]
    (tmp_path / "policy.safetensors").write_bytes(b"")  # a pretrain run: its one policy
    assert [p.name for p in policy_files(tmp_path)] == ["policy.safetensors"]
