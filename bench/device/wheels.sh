#!/usr/bin/env bash
# Gather, on a machine with network access, the wheels that a GPU machine without it lacks,
# into .whl/ (git-ignored), for bench/device/thesis_pretrain.sh to install there.
#
# The GPU image this targets has jax with CUDA, flax, optax, chex, typer, rich, pandas,
# matplotlib, imageio and safetensors, but not JaxMARL, QDax or what JaxMARL imports at
# start-up (brax, mujoco, trimesh, jaxopt, glfw). Its own jax is used (the CUDA plugin
# wheels are gigabytes), so only those packages travel, at the versions uv.lock pins, plus
# this workspace's four packages as wheels (about 27 MB).
#
#     bash bench/device/wheels.sh            # for the GPU image's Python 3.12
#     PY=3.11 bash bench/device/wheels.sh    # for a dry run of the install with Python 3.11
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-3.12}
# Missing from the image and imported by `import qd_cli.main` and the pipeline's modules
# (found with importlib.metadata.packages_distributions over sys.modules).
CARRIED="brax glfw jaxmarl jaxopt mujoco mujoco-core mujoco-mjx mujoco-studio qdax trimesh"

grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
rm -rf .whl && mkdir .whl
uv build --all-packages --wheel -q -o .whl
pins=$(uv export --frozen --no-hashes --no-emit-workspace --no-dev --no-header 2>/dev/null)
for name in $CARRIED; do
    pin=$(grep -i -E "^${name}==" <<<"$pins" | cut -d';' -f1 | tr -d ' ')
    [ -n "$pin" ] || { echo "error: $name is not pinned in uv.lock; update CARRIED" >&2; exit 1; }
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PY" \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl "$pin"
done
ls -1 .whl
du -sh .whl | awk '{print "wheels for the GPU machine: " $1}'
