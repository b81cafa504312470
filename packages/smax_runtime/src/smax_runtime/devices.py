"""Where the work runs: a one-axis mesh over the devices of every process, and the processes
of a multi-host run (`jax.distributed`).

Every compiled program of pretraining and MAP-Elites takes its mesh as an argument and
places its batch along the mesh's one axis, `AXIS`; one device is the mesh of size one, not
a second code path. Only process 0 writes files (`is_writer`), and every array that is
written or read back to the host comes out of the compiled programs fully replicated, so
each process holds all of it.
"""

from __future__ import annotations

import os
from typing import Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "devices"


class DeviceError(ValueError):
    """A device count or distributed setting that cannot work; says what would."""


def initialize_distributed(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
                           process_id: Optional[int] = None) -> None:
    """Join a multi-process run (one process per host) before any JAX computation.

    Settings not given are read by JAX from its environment (JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID, or a cluster manager such as SLURM). Does nothing
    when no setting is given anywhere, so one process on one host needs no flags.
    """
    given = (coordinator, num_processes, process_id)
    from_env = any(os.environ.get(v) for v in
                   ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"))
    if all(v is None for v in given) and not from_env:
        return
    if num_processes is not None and num_processes < 1:
        raise DeviceError(f"the process count must be at least 1, got {num_processes}")
    if process_id is not None and num_processes is not None and not 0 <= process_id < num_processes:
        raise DeviceError(f"the process id must be in [0, {num_processes}), got {process_id}")
    # CPU devices of different processes talk through gloo (JAX's CPU default has no
    # cross-process collectives); GPUs and TPUs keep their own. Asking which backend runs
    # here would start it, which initialize forbids, so this is set whatever the devices.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except (RuntimeError, ValueError) as e:
        raise DeviceError(f"cannot join the distributed run: {e}") from None


def make_mesh(devices: Optional[int] = None) -> Mesh:
    """A mesh over the first `devices` local devices of every process (default: all of
    them), process by process. Raises DeviceError for a count this process cannot give."""
    local = len(jax.local_devices())
    n = local if devices is None else devices
    if not 1 <= n <= local:
        raise DeviceError(f"--devices must be between 1 and the {local} local device(s) this "
                          f"process sees, got {n}")
    chosen = []
    for p in range(jax.process_count()):
        mine = sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)
        chosen.extend(mine[:n])
    return Mesh(np.array(chosen), (AXIS,))


def check_divides(mesh: Mesh, **sizes: int) -> None:
    """Raise DeviceError unless every size (a batch placed along the mesh) is a multiple of
    the mesh's device count; the message names the sizes that would work."""
    n = mesh.size
    for name, size in sizes.items():
        if size % n:
            lower, upper = (size // n) * n, (size // n + 1) * n
            choices = f"{lower} or {upper}" if lower else f"{upper}"
            raise DeviceError(f"{name} ({size}) must be a multiple of the {n} devices it is "
                              f"split over; use {choices}, or fewer --devices")


def along(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Arrays split along their dimension `axis` over the mesh."""
    return NamedSharding(mesh, PartitionSpec(*([None] * axis), AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicated_shapes(tree, mesh: Mesh):
    """ShapeDtypeStructs of `tree`'s leaves (arrays or ShapeDtypeStructs), replicated over
    `mesh`: what a program that returns its state replicated takes back as input, so that
    ahead-of-time compiled chunks chain without a copy."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(
        x.shape, x.dtype, weak_type=getattr(x, "weak_type", False), sharding=replicated(mesh)),
        tree)


def split_along(tree, mesh: Mesh, axis: int = 0):
    """Inside a compiled program: lay every leaf of `tree` out along dimension `axis`. On one
    device there is nothing to split, and the constraint is left out, so that a one-device
    program is exactly the one it would be without a mesh."""
    if mesh.size == 1:
        return tree
    return jax.lax.with_sharding_constraint(tree, along(mesh, axis))


def to_mesh(tree, mesh: Mesh):
    """Host values (the same on every process) as arrays replicated over the mesh, the
    inputs every compiled program here takes."""
    sharding = replicated(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def is_writer() -> bool:
    """Whether this process writes the run's files: process 0 of a multi-process run."""
    return jax.process_index() == 0


def describe(mesh: Mesh) -> str:
    """'1 cpu device', '4 gpu devices over 2 processes', for progress lines."""
    n, kind = mesh.size, mesh.devices.flat[0].platform
    hosts = jax.process_count()
    where = f" over {hosts} processes" if hosts > 1 else ""
    return f"{n} {kind} device{'s' if n > 1 else ''}{where}"
