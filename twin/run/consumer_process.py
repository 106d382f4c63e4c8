"""A causal pipeline's frame consumer in a process of its own, beside the simulation.

The sensor lanes of twin.run.sensors are threads, and Python threads share one interpreter
lock: the surface front end (numpy on small arrays, Open3D calls that keep the lock while they
compute) held it for most of a run, so the lanes gave 1.04x over serial
(experiments/results/bench_run.json at 03a72d0; py-spy --gil: a thread held the lock ~85 % of
the run). A process has its own lock and uses the second core.

`ConsumerProcess(factory, *args)` spawns a child that builds `factory(*args)` (an object with
`push(frame)` and `finish()`, e.g. twin.surface.pipeline.SurfaceFrontEnd), sends it each pushed
frame through a bounded queue (pickled; the queue's bound holds the parent back when the child
falls behind) and, at `finish`, returns the object as the child left it. The child sees the
same frames in the same order and draws no random number, so the result is that of the object
run in the parent, bit for bit (tests/test_parallel_run.py); its BLAS and OpenMP pools have
`threads` threads (the parent's simulation has the other core). Its stage times
(twin.stages) are added to the parent's CLOCK at `finish`. An error in the child is raised
in the parent at the next `push` or at `finish`; `close` ends a child that is not finished.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
import traceback
from collections.abc import Callable

from twin.stages import CLOCK, stage

QUEUE_FRAMES = 96
"""Frames the parent may have in flight before `push` waits (96 Kinect frames: ~145 MB): enough
for the ~2 s a faithful surface check holds the child (with 16 the simulation waited 9 s of a
57 s default run)."""

POLL_S = 1.0
"""How often a waiting parent checks that the child is still alive, s."""

_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def _serve(recipe: bytes, frames, results, stage_name: str, threads: int) -> None:
    """The child: build the consumer, push it every frame until None, finish, send it back."""
    os.environ.update({name: str(threads) for name in _THREAD_ENV})  # before the recipe imports them
    try:
        factory, args = pickle.loads(recipe)
        consumer = factory(*args)
        while (frame := frames.get()) is not None:
            with stage(stage_name):
                consumer.push(frame)
        consumer.finish()
        results.put(("done", pickle.dumps((consumer, CLOCK.totals()), protocol=pickle.HIGHEST_PROTOCOL)))
    except BaseException as error:  # noqa: BLE001 - handed to the parent, which raises it
        try:
            payload = pickle.dumps(error)
        except Exception:  # noqa: BLE001 - an error that does not pickle goes as its text
            payload = pickle.dumps(RuntimeError("".join(traceback.format_exception(error)).strip()))
        results.put(("error", payload))


class ConsumerProcess:
    """`factory(*args)` run in a spawned child process: `push` frames, `finish` for the result."""

    def __init__(self, factory: Callable, *args, stage_name: str, threads: int = 1):
        context = multiprocessing.get_context("spawn")  # a fork would copy the parent's GL and threads
        self._frames = context.Queue(maxsize=QUEUE_FRAMES)
        self._results = context.Queue()
        self._name = getattr(factory, "__name__", str(factory))
        recipe = pickle.dumps((factory, args), protocol=pickle.HIGHEST_PROTOCOL)
        self._process = context.Process(target=_serve, args=(recipe, self._frames, self._results, stage_name,
                                                              threads), name=f"twin-{self._name}", daemon=True)
        self._process.start()
        self._finished = False

    def push(self, frame) -> None:
        """Send one frame (waits while QUEUE_FRAMES are in flight); raises the child's error."""
        self._put(frame)

    def finish(self):
        """After the last frame: the consumer as the child finished it (its stage times added
        to CLOCK); raises the child's error."""
        self._put(None)
        kind, payload = self._get()
        self._process.join()
        self._finished = True
        if kind == "error":
            raise pickle.loads(payload)
        consumer, totals = pickle.loads(payload)
        CLOCK.merge(totals)
        return consumer

    def close(self) -> None:
        """End the child if it has not finished (after an error in the parent)."""
        if not self._finished and self._process.is_alive():
            self._process.terminate()
        self._process.join()
        self._finished = True

    def _put(self, item) -> None:
        while True:
            self._raise_error()
            try:
                self._frames.put(item, timeout=POLL_S)
                return
            except queue.Full:
                self._require_alive()

    def _get(self) -> tuple[str, bytes]:
        while True:
            try:
                return self._results.get(timeout=POLL_S)
            except queue.Empty:
                self._require_alive()

    def _raise_error(self) -> None:
        try:
            kind, payload = self._results.get_nowait()
        except queue.Empty:
            return
        self._finished = True
        self._process.join()
        raise pickle.loads(payload) if kind == "error" else RuntimeError(f"{self._name} finished before its last frame")

    def _require_alive(self) -> None:
        if not self._process.is_alive():
            self._raise_error()
            self._finished = True
            raise RuntimeError(f"the {self._name} process ended (exit code {self._process.exitcode}) before its result")
