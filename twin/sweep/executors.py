"""Where a sweep's points run, and what one point's run returns (its outcome).

Executors (a small registry, `EXECUTORS`): `serial` in this process; `process`, a local
`ProcessPoolExecutor` (spawned workers, each limited to cpus / workers threads); `ray`, plain
Ray tasks (`ray.init()` honours RAY_ADDRESS: the same command runs on a Ray cluster whose
nodes have twin installed), the optional extra `twin[ray]`. Timing columns
(`is_timing_column`) differ between runs; every other column is the same for every executor.

The ray executor assumes no shared filesystem: a task runs its point in a scratch folder of
its node and returns the outcome and the run folder's files through Ray's object store; the
driver alone writes the point folders and the table. A task whose node dies (or whose worker
process is killed) is retried by Ray on another node (`RAY_MAX_RETRIES`); the driver records
a point once, when its result arrives, so no point is lost or recorded twice.

Each point runs with `rerun="none"` (no recording; `twin run` a point's scenario.toml to see it).
A point whose status is not "ok" (a diverging simulation, a pipeline that failed, a crashed
worker) is a row with status "failed" and its error, and the sweep goes on.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from twin.sweep.fields import SweepError

if TYPE_CHECKING:
    from twin.config import Scenario
    from twin.sweep.spec import Point


def run_point(scenario: Scenario, point_dir: str, threads: int | None = None) -> dict[str, Any]:
    """Run one point into its folder (in whatever process the executor chose) and return its
    outcome: status ("ok" / "failed"), error (the status file's line), metrics (metrics.json,
    also for a pipeline that failed after the simulation), wall_s. Never raises for a failed
    run: the sweep goes on. A worker with one thread runs its point on one thread
    (`parallel=False`, the same results bit for bit): its sensor lanes and front-end process
    would only take turns on the worker's core, and the process's start costs its imports."""
    _worker_setup(threads)
    from twin.run import run_scenario
    from twin.run.folder import error_line

    folder = Path(point_dir)
    started = time.perf_counter()
    raised = None
    try:
        run_scenario(scenario, folder, rerun="none", parallel=False if threads == 1 else None)
    except Exception as error:  # recorded from the status file; the sweep goes on
        raised = error_line(error)
    wall_s = time.perf_counter() - started
    return outcome_from_folder(folder, wall_s, raised)


def run_point_here(scenario: Scenario, threads: int | None = None) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Run one point in a scratch folder of the machine that runs it (removed after) and
    return its outcome (as `run_point`) and the run folder's files, relative POSIX path ->
    bytes: for executors whose workers share no filesystem with the driver."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="twin-point-") as scratch:
        outcome = run_point(scenario, scratch, threads)
        root = Path(scratch)
        files = {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    return outcome, files


def write_point_folder(point_dir: Path, files: dict[str, bytes]) -> None:
    """Write a run folder sent back by `run_point_here` into point_dir (its old content
    removed), `status` last: a folder without status is an unfinished run (twin.run.folder)."""
    import shutil

    point_dir = Path(point_dir)
    if point_dir.exists():
        shutil.rmtree(point_dir)
    point_dir.mkdir(parents=True)
    root = point_dir.resolve()
    for name in sorted(files, key=lambda n: n == "status"):
        path = (point_dir / name).resolve()
        if root not in path.parents:
            raise SweepError(f"a worker sent back {name!r}: outside its point folder")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(files[name])


def outcome_from_folder(folder: Path, wall_s: float | None = None, raised: str | None = None) -> dict[str, Any]:
    status_file = folder / "status"
    status = status_file.read_text().strip() if status_file.is_file() else None
    metrics_file = folder / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else None
    if status == "ok":
        return {"status": "ok", "error": None, "metrics": metrics, "wall_s": wall_s}
    error = status.removeprefix("error:").strip() if status else (raised or "run ended without a status")
    return {"status": "failed", "error": error, "metrics": metrics, "wall_s": wall_s}


def _worker_setup(threads: int | None) -> None:
    if threads is None:
        return
    # Workers share the cores: each gets cpus / workers threads (numba's DRR, BLAS), not all.
    import sys

    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads)
    if "numba" in sys.modules:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    else:
        os.environ["NUMBA_NUM_THREADS"] = str(threads)


@dataclass(frozen=True)
class Task:
    point: Point
    point_dir: Path
    threads: int | None


Outcome = dict[str, Any]


class Executor(Protocol):
    """Runs tasks and yields each with its outcome as it finishes (any order)."""

    name: str
    workers: int

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]: ...


def _crashed(error: BaseException) -> Outcome:
    from twin.run.folder import error_line

    return {"status": "failed", "error": f"worker died: {error_line(error)}", "metrics": None, "wall_s": None}


class SerialExecutor:
    name = "serial"

    def __init__(self, workers: int | None = None):
        self.workers = 1

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        for task in tasks:
            yield task, run_point(task.point.scenario, str(task.point_dir), task.threads)


class ProcessExecutor:
    """A local pool of spawned processes (not forked: numba's and EGL's state do not survive a fork)."""

    name = "process"

    def __init__(self, workers: int | None = None):
        self.workers = workers or os.cpu_count() or 1

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if not tasks:
            return
        threads = max(1, (os.cpu_count() or 1) // self.workers)
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)),
                                   mp_context=multiprocessing.get_context("spawn"), initializer=_die_with_parent)
        try:
            futures = {pool.submit(run_point, t.point.scenario, str(t.point_dir), threads): t for t in tasks}
            for future in as_completed(futures):
                try:
                    outcome = future.result()
                except Exception as error:  # the worker process died (BrokenProcessPool): recorded, resumable
                    outcome = _crashed(error)
                yield futures[future], outcome
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _die_with_parent() -> None:
    """A pool worker ends with the sweep (Linux): a killed sweep leaves no orphan still writing
    into a point folder that the resumed sweep runs again."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


RAY_MAX_RETRIES = 3
"""Times Ray runs a point again after its node or worker process died (Ray's `max_retries`,
system failures only: a point that fails in twin is a row with status "failed", not retried)."""


def _ray_point(scenario: Scenario, threads: int | None) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A Ray task: `run_point_here`, with the outcome's `node` the Ray node that ran it."""
    import ray

    outcome, files = run_point_here(scenario, threads)
    outcome["node"] = ray.get_runtime_context().get_node_id()
    return outcome, files


class RayExecutor:
    """Plain Ray tasks, one CPU each, named `point <id>` (the worker's process title while it
    runs). `ray.init()` honours RAY_ADDRESS; without it a local Ray of its own starts with
    `workers` CPUs (all, when not given). At most `workers` tasks are in flight (the cluster's CPUs when not
    given). Results come back through Ray only (module docstring)."""

    name = "ray"

    def __init__(self, workers: int | None = None):
        self.workers = workers or 0

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        try:
            import ray
        except ImportError:
            raise SweepError("--executor ray needs Ray: pip install 'twin[ray]'") from None
        if not tasks:
            return
        started_here = not ray.is_initialized()
        if started_here:
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "warning"}
            if not os.environ.get("RAY_ADDRESS"):
                # A Ray of its own: never a cluster that `ray start` left on this machine (Ray
                # would join it, or refuse num_cpus), which only RAY_ADDRESS names.
                options["address"] = "local"
                if self.workers:
                    options["num_cpus"] = self.workers
            ray.init(**options)
        if not self.workers:
            self.workers = int(ray.cluster_resources().get("CPU", 1))
        remote = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES)(_ray_point)
        try:
            queue = list(tasks)
            pending: dict[Any, Task] = {}
            while queue or pending:
                while queue and len(pending) < self.workers:
                    task = queue.pop(0)
                    ref = remote.options(name=f"point {task.point.point_id}").remote(task.point.scenario, 1)
                    pending[ref] = task
                done, _ = ray.wait(list(pending), num_returns=1)
                task = pending.pop(done[0])
                try:
                    outcome, files = ray.get(done[0])
                except Exception as error:  # retries spent (RayError): recorded, resumable
                    outcome = _crashed(error)
                else:
                    write_point_folder(task.point_dir, files)
                yield task, outcome
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if started_here:
                ray.shutdown()


EXECUTORS: dict[str, Callable[[int | None], Executor]] = {
    "serial": SerialExecutor, "process": ProcessExecutor, "ray": RayExecutor}
