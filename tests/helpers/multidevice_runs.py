"""Runs `qd evolve` and `qd pretrain` on 1 and on 4 devices of one process, for
tests/test_devices.py, which starts it with XLA's host platform split into 4 CPU devices
(the split must be set before JAX starts, so it cannot happen inside the test process).

    python tests/helpers/multidevice_runs.py OUT_DIR

Writes the run directories into OUT_DIR and `exits.json`: each command's exit code and the
last lines of its output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from typer.testing import CliRunner

from qd_cli.main import app

# Batch 8 (4 PG + 4 Iso+LineDD) splits over 4 devices; the 3 random genotypes of the initial
# population do not, and are padded. The PG offspring are aimed (their targets split over the
# devices with them): most cells are empty and count as weaker, so most of them have a target.
EVOLVE = ["evolve", "--num-envs", "2", "--batch-size", "8", "--pg-offspring", "4",
          "--random-init", "3", "--hidden-size", "8", "--mixer-embed-dim", "8",
          "--mixer-hypernet-hidden", "8", "--gradient-steps", "1", "--minibatch-episodes", "4",
          "--buffer-episodes", "64", "--checkpoint-every", "2", "--chunk-iterations", "1",
          "--pg-aim", "neighbours", "--frontier-fitness", "0.1"]
ITERATION = 8 * 2 * 100  # env steps
PRETRAIN = ["pretrain", "--total-steps", "2048", "--num-envs", "8", "--batch-size", "8",
            "--hidden-size", "8", "--gradient-steps", "2", "--buffer-size", "64",
            "--learning-starts", "0", "--test-every", "0.5", "--test-envs", "8"]


def main(out: Path) -> None:
    runner = CliRunner()
    exits = {}

    def qd(name, *args):
        result = runner.invoke(app, [str(a) for a in args])
        exits[name] = {"code": result.exit_code, "output": result.output[-2000:]}

    for n in (1, 4):
        qd(f"evolve_{n}", *EVOLVE, "--total-steps", 4 * ITERATION, "--devices", n,
           "--out", out / f"evolve_{n}")
    qd("evolve_4_first", *EVOLVE, "--total-steps", 2 * ITERATION, "--devices", 4,
       "--out", out / "evolve_4_resumed")
    qd("evolve_4_resume", "evolve", "--resume", out / "evolve_4_resumed", "--total-steps",
       4 * ITERATION, "--devices", 4)
    for n in (1, 4):
        qd(f"pretrain_{n}", *PRETRAIN, "--devices", n, "--out", out / f"pretrain_{n}")
    # A batch that does not split, and more devices than there are.
    qd("evolve_3", *EVOLVE, "--total-steps", ITERATION, "--devices", 3, "--out", out / "bad")
    qd("evolve_5", *EVOLVE, "--total-steps", ITERATION, "--devices", 5, "--out", out / "bad")
    (out / "exits.json").write_text(json.dumps(exits, indent=1))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
