"""The resumable run loop that pretraining and MAP-Elites share.

A run is `total` units of work (gradient updates, MAP-Elites iterations) done in compiled
chunks of at most `chunk` units. Every `every` units, and at the end, comes a boundary where
the caller tests or checkpoints; no chunk crosses one, so a run resumed from a boundary's
state replays exactly the chunks an uninterrupted run would have made. The caller supplies
its step (`advance`), what happens at a boundary and after each chunk, and its files; this
module owns the schedule, the progress rate, the run's config file and the message a failed
resume gives. Ctrl-C (KeyboardInterrupt) goes through untouched: the last boundary's files
are what a run leaves, and the CLI says how to go on from them.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, TypeVar

from smax_runtime.devices import is_writer
from smax_runtime.fileio import atomic_write_text

T = TypeVar("T")


@dataclass(frozen=True)
class ChunkSchedule:
    """Where a run of `total` units stops: chunks of at most `chunk`, never past a boundary
    (every `every` units, and the end)."""

    total: int
    every: int
    chunk: int

    def next_chunk(self, done: int) -> int:
        next_boundary = (done // self.every + 1) * self.every
        return min(self.chunk, next_boundary - done, self.total - done)

    def is_boundary(self, done: int) -> bool:
        return done % self.every == 0 or done == self.total


class RateMeter:
    """Work per second since this process started running, boundaries' saves included: a
    single chunk's rate swings with the test or checkpoint that ends it."""

    def __init__(self, done: int, work_per_unit: int = 1):
        self._start, self._done, self._per = time.perf_counter(), done, work_per_unit

    def rate(self, done: int) -> float:
        return (done - self._done) * self._per / max(time.perf_counter() - self._start, 1e-9)


def run_chunks(schedule: ChunkSchedule, done: int, advance: Callable[[int], None],
               at_boundary: Callable[[int], None],
               after_chunk: Callable[[int, bool], None]) -> int:
    """Run the rest of a run from `done` units: `advance(n)` does n units (and raises to
    stop the run), `at_boundary(done)` tests or checkpoints, `after_chunk(done, boundary)`
    reports progress. Returns the units done (`schedule.total`)."""
    while done < schedule.total:
        n = schedule.next_chunk(done)
        advance(n)
        done += n
        boundary = schedule.is_boundary(done)
        if boundary:
            at_boundary(done)
        after_chunk(done, boundary)
    return done


def write_run_config(path: Path, config: dict) -> None:
    """The run's resolved config as indented JSON (only process 0 writes)."""
    if is_writer():
        atomic_write_text(path, json.dumps(config, indent=2) + "\n")


def load_for_resume(load: Callable[[], T], error: type[Exception],
                    fallback: Callable[[], str]) -> T:
    """`load()` the state a resume continues from; if it fails with `error`, raise that error
    again saying what is left to use instead (`fallback()`)."""
    try:
        return load()
    except error as e:
        raise error(f"cannot resume: {e}. {fallback()}") from None


def fallback_advice(check_intact: Callable[[], object], error: type[Exception], what: str,
                    made_at: str, path: Path, use: str) -> str:
    """What is left when a run's state cannot be used: its `what` (written at every
    `made_at`) at `path`, if `check_intact()` reads it without `error`, else nothing but
    starting again."""
    try:
        check_intact()
    except error:
        return f"No intact {what} is left in the run either; start again with --overwrite."
    return (f"The {what} of the last {made_at}, {path}, is intact: {use}, or start the run "
            f"again with --overwrite.")
