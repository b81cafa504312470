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
