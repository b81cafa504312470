#!/usr/bin/env bash
# The thesis pretraining on a GPU machine in one command: the thesis configuration of
# `qd pretrain` (2s3z, hidden 256, 16 envs, 8 gradient steps, tests of 512 envs every 5 %)
# for up to TOTAL_STEPS env steps, stopped with Ctrl-C's signal after BUDGET_S seconds, so
# that the last good policy and the learning curve so far are kept in the folder $OUT.
#
# On a machine with network access, first: bash bench/device/wheels.sh (fills the
# git-ignored .whl/). Copy the repository with .whl/ to the GPU machine and run there
# (install ~0.5 min, throughput bench ~1.5 min, then BUDGET_S):
#     OUT=/tmp/out bash bench/device/thesis_pretrain.sh
# Knobs (environment): TOTAL_STEPS (1e7), BUDGET_S (360), SEED (0), EXTRA (more qd pretrain
# options) and BENCH_ARGS (the throughput bench's, "--updates 5"). A dry run on a CPU:
#     OUT=/tmp/o BUDGET_S=120 TOTAL_STEPS=2e4 EXTRA="--hidden-size 32 --test-envs 32" \
#         BENCH_ARGS="--hidden-size 32 --updates 2" PYTHON=.venv/bin/python bash bench/device/thesis_pretrain.sh
#
# $OUT receives: throughput.txt (bench/pretrain_throughput.py: env steps/s and memory of the
# loop, compilation excluded), pretrain.log, and the run's learning_curve.csv/.png,
# config.json and policy.safetensors.
set -uo pipefail
cd "$(dirname "$0")/../.."
: "${OUT:?OUT must name the folder to write the results into}"
TOTAL_STEPS=${TOTAL_STEPS:-1e7}
BUDGET_S=${BUDGET_S:-360}
SEED=${SEED:-0}
EXTRA=${EXTRA:-}
BENCH_ARGS=${BENCH_ARGS:---updates 5}
PY=${PYTHON:-python3}
export PYTHONUNBUFFERED=1

if [ -d .whl ]; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site .whl/*.whl || exit 1
    export PYTHONPATH=/tmp/site${PYTHONPATH:+:$PYTHONPATH}
fi
command -v nvidia-smi >/dev/null && nvidia-smi -L
"$PY" -c "import jax, flax, optax, jaxmarl, qdax, qmix_rl; print('jax', jax.__version__, \
'flax', flax.__version__, 'optax', optax.__version__, 'devices', jax.devices())" || exit 1

# Throughput first (about a minute): it is the figure to keep if the run below is cut short.
# shellcheck disable=SC2086  # BENCH_ARGS and EXTRA are lists of options
"$PY" bench/pretrain_throughput.py $BENCH_ARGS 2>&1 | tee "$OUT/throughput.txt"

run=/tmp/thesis_pretrain
rm -rf "$run"
start=$(date +%s)
# SIGINT is what Ctrl-C sends: qd pretrain then keeps the last good policy and its curve.
# shellcheck disable=SC2086
timeout -s INT -k 30 "$BUDGET_S" "$PY" -m qd_cli.main pretrain --total-steps "$TOTAL_STEPS" \
    --seed "$SEED" --out "$run" $EXTRA 2>&1 | tee "$OUT/pretrain.log"
status=${PIPESTATUS[0]}
echo "qd pretrain exit status $status after $(( $(date +%s) - start )) s" | tee -a "$OUT/pretrain.log"
for f in learning_curve.csv learning_curve.png config.json policy.safetensors; do
    [ -f "$run/$f" ] && cp "$run/$f" "$OUT/"
done
[ -f "$run/learning_curve.csv" ] && cat "$run/learning_curve.csv"
exit 0
