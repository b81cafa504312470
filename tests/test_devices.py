"""Devices as a mesh: `qd evolve` and `qd pretrain` split over 4 devices (XLA's host platform
split into 4 CPU devices, in a subprocess) end where they end on 1; a 2-process
`jax.distributed` run on localhost ends where one process does, and only process 0 writes;
bad device settings give clear errors."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from qd_cli.main import app
from smax_runtime.devices import DeviceError, check_divides, initialize_distributed, make_mesh
from smax_runtime.fileio import load_safetensors

HELPERS = Path(__file__).parent / "helpers"


def tensors(path: Path) -> dict:
    loaded = load_safetensors(path)
    return loaded[0] if isinstance(loaded, tuple) else loaded


def env_with(devices: int) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={devices}").strip()
    return env


def test_a_device_count_must_exist_and_divide_the_batch():
    assert make_mesh().size == len(jax.local_devices())
    with pytest.raises(DeviceError, match="between 1 and the 1 local device"):
        make_mesh(len(jax.local_devices()) + 1)
    with pytest.raises(DeviceError, match="between 1"):
        make_mesh(0)
    four = type("FourDevices", (), {"size": 4})()
    check_divides(four, batch_size=8, pg_offspring=0)
    with pytest.raises(DeviceError, match=r"batch_size \(5\) must be a multiple of the 4 "
                                          r"devices it is split over; use 4 or 8"):
        check_divides(four, batch_size=5)
    with pytest.raises(DeviceError, match=r"use 4,"):
        check_divides(four, pg_offspring=3)


def test_no_distributed_setting_means_one_process(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    initialize_distributed()  # nothing to join: no error, still one process
    assert jax.process_count() == 1
    with pytest.raises(DeviceError, match=r"process id must be in \[0, 2\)"):
        initialize_distributed("localhost:1", 2, 2)


@pytest.mark.parametrize("command", [["evolve", "--random-init", "2"],
                                     ["pretrain", "--total-steps", "1e3"]])
def test_more_devices_than_there_are_is_a_clean_error(command, tmp_path):
    result = CliRunner().invoke(app, [*command, "--devices", "7", "--out", str(tmp_path / "o")])
    assert result.exit_code == 2, result.output
    assert "--devices must be between 1 and the 1 local device" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def four_device_runs(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("multidevice")
    done = subprocess.run([sys.executable, HELPERS / "multidevice_runs.py", out],
                          env=env_with(4), capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, json.loads((out / "exits.json").read_text())


def test_evolve_on_4_devices_ends_as_on_1(four_device_runs):
    """The same cells hold elites with the same fitness; scores and genotypes agree to float32
    rounding. They are not bit for bit the same: a device compiles the scoring of its 2
    genotypes as a batch of 2, one device as a batch of 8, and XLA sums some reductions in
    another order for another batch shape (differences seen: 2e-7 in a descriptor, 1e-10 in
    a weight). A difference that moved an elite to another cell would fail the test."""
    out, exits = four_device_runs
    for name in ("evolve_1", "evolve_4"):
        assert exits[name]["code"] == 0, exits[name]["output"]
    assert "on 4 cpu devices" in exits["evolve_4"]["output"]
    assert_same_search(*(out / f"evolve_{n}" for n in (1, 4)))


def assert_same_search(one_device: Path, other: Path) -> None:
    """The same cells hold elites of the same fitness, and scores and genotypes agree to
    float32 rounding."""
    one, other = (tensors(d / "repertoire.safetensors") for d in (one_device, other))
    assert one.keys() == other.keys()
    filled = np.isfinite(one["fitness"])
    assert filled.sum() >= 5
    np.testing.assert_array_equal(filled, np.isfinite(other["fitness"]))
    np.testing.assert_allclose(one["fitness"][filled], other["fitness"][filled], atol=1e-5)
    for name in one:
        if name != "fitness":
            np.testing.assert_allclose(other[name][filled], one[name][filled], rtol=1e-4,
                                       atol=1e-6, err_msg=name)


def test_evolve_resumed_on_4_devices_ends_as_uninterrupted(four_device_runs):
    out, exits = four_device_runs
    for name in ("evolve_4_first", "evolve_4_resume"):
        assert exits[name]["code"] == 0, exits[name]["output"]
    resumed = tensors(out / "evolve_4_resumed" / "repertoire.safetensors")
    straight = tensors(out / "evolve_4" / "repertoire.safetensors")
    for name in straight:
        np.testing.assert_array_equal(resumed[name], straight[name], err_msg=name)


def test_pretrain_on_4_devices_ends_as_on_1(four_device_runs):
    """Data-parallel: each device steps 2 of the 8 envs and takes 2 of the 8 segments of each
    minibatch, and the loss (so the gradient) is summed across devices, in another order than
    one device sums it: the same policy to float32 rounding after 16 gradient steps."""
    out, exits = four_device_runs
    for name in ("pretrain_1", "pretrain_4"):
        assert exits[name]["code"] == 0, exits[name]["output"]
    one, four = (tensors(out / f"pretrain_{n}" / "policy.safetensors") for n in (1, 4))
    assert one.keys() == four.keys()
    for name in one:
        np.testing.assert_allclose(four[name], one[name], rtol=1e-4, atol=1e-6, err_msg=name)
    losses = [line.split(",")[3] for line in
              (out / "pretrain_4" / "learning_curve.csv").read_text().splitlines()[2:]]
    assert all(float(x) > 0 for x in losses), "no gradient step: it would compare untrained teams"


def test_a_batch_that_does_not_split_over_the_devices_is_refused(four_device_runs):
    _, exits = four_device_runs
    three = exits["evolve_3"]
    assert three["code"] == 2
    assert "--batch-size (8) must be a multiple of the 3 devices" in three["output"]
    five = exits["evolve_5"]
    assert five["code"] == 2 and "between 1 and the 4 local device" in five["output"]
    assert "Traceback" not in three["output"] + five["output"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_end_as_one_and_only_process_0_writes(four_device_runs, tmp_path):
    """Each process scores half of every batch on its one device: the run ends as on one
    device of one process (`evolve_1` of the four-device runs), to float32 rounding as on 4
    devices, for the same reason."""
    from helpers.multidevice_runs import EVOLVE, ITERATION

    args = [sys.executable, "-m", "qd_cli.main", *EVOLVE, "--total-steps", str(4 * ITERATION)]
    coordinator = f"localhost:{free_port()}"
    procs = [subprocess.Popen(
        [*args, "--out", str(tmp_path / f"process_{i}"), "--coordinator", coordinator,
         "--num-processes", "2", "--process-id", str(i)],
        env=env_with(1), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for i in range(2)]
    outputs = [p.communicate(timeout=900)[0] for p in procs]
    for p, output in zip(procs, outputs):
        assert p.returncode == 0, output[-3000:]
    assert "on 2 cpu devices over 2 processes" in outputs[0]
    reference, exits = four_device_runs
    assert exits["evolve_1"]["code"] == 0, exits["evolve_1"]["output"]
    # Each process was given its own --out: the second one's stays unwritten.
    assert not (tmp_path / "process_1").exists()
    assert_same_search(reference / "evolve_1", tmp_path / "process_0")
