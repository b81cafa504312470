"""Keeping the resident set small around XLA compilation."""

from __future__ import annotations

import ctypes


def release_free_memory() -> None:
    """Return heap memory the process has freed to the OS.

    Compiling a large XLA program on the CPU allocates and frees around a gigabyte; glibc
    keeps freed memory mapped, so it would stay resident for the whole run (and count
    toward its peak once the replay buffer is allocated). No-op where glibc is absent."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def shape_signature(tree) -> tuple:
    """A hashable key of a pytree's structure, shapes and dtypes (arrays or
    ShapeDtypeStructs alike)."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), jnp.dtype(x.dtype),
                           bool(getattr(x, "weak_type", False))) for x in leaves)


class CompiledPrograms:
    """Programs compiled ahead of time, kept per owner (the built trainer or search whose
    jitted function they compile) and argument shapes, as jit keeps its own: a process
    compiles each once however many runs use it. Compiling before a run's state exists
    lets the compiler's transient heap go back to the OS (`release_free_memory`) before the
    replay buffer is allocated. At most `size` are kept, the oldest dropped first."""

    def __init__(self, size: int = 4):
        self.size = size
        self._programs: dict = {}

    def get(self, owner, template, compile_program):
        """The program of `owner` for arguments shaped like `template`, compiled by
        `compile_program()` the first time."""
        key = (owner, shape_signature(template))
        if key not in self._programs:
            if len(self._programs) >= self.size:
                self._programs.pop(next(iter(self._programs)))
            self._programs[key] = compile_program()
            release_free_memory()
        return self._programs[key]
