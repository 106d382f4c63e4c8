"""Wall and CPU time per named stage of a run, process-wide, for `twin bench run`.

A stage is a name (`kinect0.render`, `surface.front_end`, ...); `stage(name)` adds the wall
time of its block, and the CPU time its thread spent in it, to that name's totals and call
count. The totals are kept in one thread-safe `StageClock` (`CLOCK`), so that work on worker
threads (twin.run.sensors' parallel lanes) is counted too; with lanes running at the same time
the stages' wall sum exceeds the run's wall time, which is the point of the lanes.

The CPU time is the calling thread's own (time.thread_time): it is what bounds a run on a
machine whose cores are all busy, where a stage's wall time also holds its waits for a core.
It leaves out what a stage hands to other threads (numba's parallel kernels, Mesa's llvmpipe
rasterizer, a pool's workers), which the process's total CPU time still counts. Stages may nest
(a stage's totals then include the inner one's). Timing costs two clock reads of each kind and
a lock per block: it is always on. Nothing here imports the rest of twin.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class StageClock:
    """Totals of wall time (s), thread CPU time (s) and calls per stage name."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._totals: dict[str, list] = {}

    def add(self, name: str, seconds: float, cpu_s: float) -> None:
        with self._lock:
            entry = self._totals.setdefault(name, [0.0, 0, 0.0])
            entry[0] += seconds
            entry[1] += 1
            entry[2] += cpu_s

    def merge(self, totals: dict[str, dict[str, float]]) -> None:
        """Add another clock's `totals()` (a child process's stages) to this one."""
        with self._lock:
            for name, entry in totals.items():
                mine = self._totals.setdefault(name, [0.0, 0, 0.0])
                mine[0] += entry["s"]
                mine[1] += entry["calls"]
                mine[2] += entry["cpu_s"]

    def reset(self) -> None:
        with self._lock:
            self._totals.clear()

    def totals(self) -> dict[str, dict[str, float]]:
        """{name: {"s": total wall s, "calls": n, "cpu_s": total thread CPU s}}, names sorted."""
        with self._lock:
            return {name: {"s": s, "calls": n, "cpu_s": cpu} for name, (s, n, cpu) in sorted(self._totals.items())}


CLOCK = StageClock()
"""The process's stage clock (reset by `twin bench run` before it runs)."""


@contextmanager
def stage(name: str) -> Iterator[None]:
    """Add the block's wall time and its thread's CPU time to stage `name` of CLOCK (also when
    the block raises)."""
    started, cpu_started = time.perf_counter(), time.thread_time()
    try:
        yield
    finally:
        CLOCK.add(name, time.perf_counter() - started, time.thread_time() - cpu_started)


def timed(function: Callable, name: str) -> Callable:
    """`function` with each call's wall time added to stage `name`."""
    @functools.wraps(function)
    def call(*args, **kwargs):
        with stage(name):
            return function(*args, **kwargs)
    return call


class TimedCalls:
    """A proxy of `target` whose public method calls are timed as stage `name` (the Rerun
    recorder: its logging is one stage wherever it is called from)."""

    def __init__(self, target, name: str) -> None:
        self._target, self._name = target, name

    def __getattr__(self, attribute: str):
        value = getattr(self._target, attribute)
        if callable(value) and not attribute.startswith("_"):
            return timed(value, self._name)
        return value
