"""`twin bench run`: the default scenario end to end, as `twin run` runs it.

One run of the scenario (every sensor and pipeline it declares, Rerun saving to a file, the
run folder written) in this process: its wall time, realtime factor, wall and thread CPU time
per stage (twin.stages: the phantom's stepping, ground-truth logging, each Kinect's render and
noise, the surface front end, the X-ray pair and its noise, each tracker, the surface estimate
with LLE, Rerun logging, writing), peak memory (ru_maxrss of this process, taken right after the
run), the CPU time it took (user + system, of this process and the child processes it waited
for, os.times; the children's apart: the surface front end's process) with this process's part
by thread (`ThreadCPU`: the lanes, llvmpipe's rasterizer, numba's and OpenMP's workers, the
writer), and the sizes of recording.rrd, gt.npz and estimates.npz.

The CPU time bounds what overlapping can give: on n cores a run cannot go faster than
simulated_s * n / cpu_s times real time (`realtime_factor_cpu_bound`), however its work is split.

Same-run references, because machines here differ by up to 4x (DESIGN.md, Performance): the
numpy yardstick of `twin bench kinect` (twin.bench.report.reference_numpy_ms) timed before and
after the run, and the bare mj_step of the same phantom; the run's wall time is also given
over the yardstick. Optionally (`serial`) the same run with everything on one thread, so that
the parallel lanes' gain is a ratio of two runs on the same machine minutes apart, and the
bare phantom (sensors off, no recording) as `twin bench sim` times it. With stages overlapping
on threads the stages' sum exceeds the wall time.
"""

from __future__ import annotations

import json
import os
import re
import resource
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from twin.bench.report import reference_numpy_ms
from twin.provenance import relative_path


def _imports_s() -> float:
    """Wall time to import what a run imports (0 where already imported)."""
    started = time.perf_counter()
    import twin.run  # noqa: F401
    import twin.sensors.kinect  # noqa: F401
    import twin.sensors.xray  # noqa: F401
    import twin.sensors.xray.drr  # noqa: F401
    import twin.surface.pipeline  # noqa: F401
    import twin.tracking  # noqa: F401
    import twin.viz  # noqa: F401
    import sklearn.decomposition  # noqa: F401 - the surface pipeline's PCA (imported where it runs)
    return time.perf_counter() - started


def _size(path: Path) -> int | None:
    if path.is_file():
        return path.stat().st_size
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return None


def _bare_step_ms(scenario, steps: int = 200) -> float:
    """Bare mj_step of the scenario's phantom, ms per step (mean of `steps`)."""
    import mujoco

    from twin.phantom import Phantom

    phantom = Phantom(scenario, np.random.default_rng(scenario.scenario.seed))
    started = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(phantom.model, phantom.data)
    return (time.perf_counter() - started) / steps * 1e3


THREAD_SAMPLE_S = 0.5
"""How often `ThreadCPU` reads the threads' CPU times, s: a thread that lives less long may be
missed; a reading costs ~1 ms of CPU (counted in the run's CPU time, not in any thread's)."""


def _thread_group(name: str) -> str:
    """A thread's name without its pool or worker number (`llvmpipe-1`, `twin-write_0`)."""
    return re.sub(r"[-_]\d+$", "", name)


class ThreadCPU:
    """CPU time (user + system, s) of this process's threads over a block, by thread name, read
    from /proc/self/task every THREAD_SAMPLE_S: Python's threads by their names (`MainThread`,
    `twin-lane-xray`, ...), native ones by the name their library gives them (`llvmpipe`);
    threads a library leaves unnamed (numba's and OpenMP's workers) share the process's name.
    Each thread counts from the block's start (a thread older than the block from its CPU time
    then) to its last reading: what a thread spends after it, if it ends before the next, is in
    no thread's group but in `unread` (the process's CPU time over the block, os.times, less the
    groups: the sampler's own readings are there too). `groups` is None where /proc is not there
    (not Linux)."""

    def __init__(self) -> None:
        self.groups: dict[str, float] | None = None
        self._start: dict[str, float] = {}
        self._last: dict[str, tuple[str, float]] = {}
        self._names: dict[str, str] = {}
        self._stop = threading.Event()
        self._tick = 100
        self._process_cpu_s = 0.0

    def _read(self) -> dict[str, tuple[str, float]]:
        """{thread id: (its OS name, its CPU s)} of the threads alive now."""
        out = {}
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat", "rb") as f:
                    stat = f.read()
            except OSError:  # the thread ended meanwhile
                continue
            name, _, rest = stat.partition(b" (")[2].rpartition(b")")
            fields = rest.split()
            out[tid] = (name.decode(errors="replace"), (int(fields[11]) + int(fields[12])) / self._tick)  # utime, stime
        return out

    def _sample(self) -> None:
        for thread in threading.enumerate():
            if thread.native_id is not None:
                self._names[str(thread.native_id)] = thread.name
        self._last.update(self._read())

    def _loop(self) -> None:
        while not self._stop.wait(THREAD_SAMPLE_S):
            self._sample()

    def __enter__(self) -> ThreadCPU:
        if os.path.isdir("/proc/self/task"):
            self._tick = os.sysconf("SC_CLK_TCK")  # the unit of /proc's utime and stime
            self._process_cpu_s = _own_cpu_s()
            self._start = {tid: cpu for tid, (_, cpu) in self._read().items()}
            self._thread = threading.Thread(target=self._loop, name="twin-bench-threads", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if not self._start:
            return
        self._stop.set()
        self._thread.join()
        self._sample()
        groups: dict[str, float] = {}
        for tid, (comm, cpu) in self._last.items():
            name = self._names.get(tid, comm)
            if name != "twin-bench-threads":
                key = _thread_group(name)
                groups[key] = groups.get(key, 0.0) + cpu - self._start.get(tid, 0.0)
        self.groups = dict(sorted(groups.items(), key=lambda item: -item[1]))
        self.groups["unread"] = _own_cpu_s() - self._process_cpu_s - sum(self.groups.values())


def _own_cpu_s() -> float:
    """User + system CPU time of this process (its threads, not its children), s."""
    t = os.times()
    return t.user + t.system


def timed_run(scenario, out_dir: Path, parallel: bool) -> dict:
    """One run of `scenario` into out_dir (Rerun saving): its wall and CPU time (this process,
    its children apart, and by thread), the stage clock's totals and its metrics.json."""
    from twin.run import PipelineError, run_scenario
    from twin.stages import CLOCK

    CLOCK.reset()
    cpu_before = os.times()
    started = time.perf_counter()
    with ThreadCPU() as threads:
        try:
            run_scenario(scenario, out_dir, rerun="save", parallel=parallel)
        except PipelineError:
            pass  # a pipeline that cannot run on this input: its status and metrics.json say so
    wall_s = time.perf_counter() - started
    cpu_after = os.times()
    cpu_s = sum(cpu_after[k] - cpu_before[k] for k in range(4))  # user, system; children's user, system
    children_cpu_s = sum(cpu_after[k] - cpu_before[k] for k in (2, 3))
    metrics = json.loads((out_dir / "metrics.json").read_text())
    return {"wall_s": wall_s, "cpu_s": cpu_s, "children_cpu_s": children_cpu_s, "thread_cpu_s": threads.groups,
            "stages": CLOCK.totals(), "metrics": metrics}


def _stage_table(stages: dict, duration_s: float) -> dict:
    """Each stage: total wall s, calls, ms per call and its share of one simulated second, and the
    same of the CPU time its own thread spent in it (twin.stages: what it hands to other threads,
    numba's or llvmpipe's, is not in it)."""
    return {name: {"s": v["s"], "calls": v["calls"], "ms_per_call": v["s"] / v["calls"] * 1e3,
                   "s_per_simulated_s": v["s"] / duration_s, "cpu_s": v["cpu_s"],
                   "cpu_ms_per_call": v["cpu_s"] / v["calls"] * 1e3, "cpu_s_per_simulated_s": v["cpu_s"] / duration_s}
            for name, v in stages.items()}


def bench_run(scenario_path: Path, seconds: float | None = None, serial: bool = True, bare: bool = True,
              work_dir: Path | None = None) -> dict:
    """The run benchmark (module docstring): `seconds` overrides the scenario's duration."""
    from twin.config import load_scenario

    imports_s = _imports_s()
    overrides = {"scenario.duration_s": seconds} if seconds is not None else None
    sc = load_scenario(scenario_path, overrides)
    duration_s = sc.scenario.duration_s
    reference_before_ms = reference_numpy_ms()
    bare_step_ms = _bare_step_ms(sc)
    with tempfile.TemporaryDirectory(prefix="twin-bench-run-", dir=work_dir) as tmp:
        run_dir = Path(tmp) / "run"
        main = timed_run(sc, run_dir, parallel=sc.scenario.parallel)
        peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        sizes = {f"{name}_bytes": _size(run_dir / name)
                 for name in ("recording.rrd", "gt.npz", "gt.zarr", "estimates.npz", "metrics.json")}
        status = (run_dir / "status").read_text().strip()
        reference_after_ms = reference_numpy_ms()
        other = timed_run(sc, Path(tmp) / "serial", parallel=not sc.scenario.parallel) if serial else None
    reference_ms = min(reference_before_ms, reference_after_ms)
    metrics = main["metrics"]
    surface, xray = metrics.get("surface", {}), metrics.get("xray", {})
    out = {
        "benchmark": "run",
        "scenario": relative_path(scenario_path),
        "simulated_s": duration_s,
        "parallel": sc.scenario.parallel,
        "status": status,
        "wall_s": main["wall_s"],
        "realtime_factor": duration_s / main["wall_s"],
        "cpu_s": main["cpu_s"],
        "cpu_s_per_simulated_s": main["cpu_s"] / duration_s,
        "children_cpu_s": main["children_cpu_s"],
        "thread_cpu_s": main["thread_cpu_s"],
        "cores": os.cpu_count(),
        "realtime_factor_cpu_bound": duration_s * os.cpu_count() / main["cpu_s"],
        "imports_s": imports_s,
        "peak_rss_bytes": peak_rss,
        "peak_rss_gb": peak_rss / 1e9,
        **sizes,
        "recording_mb": (sizes["recording.rrd_bytes"] or 0) / 1e6,
        "stages": _stage_table(main["stages"], duration_s),
        "surface_ms_per_stage": surface.get("ms_per_stage"),
        "surface_s_lle_fit": surface.get("s_lle_fit"),
        "tracking_ms_per_frame": {m: v.get("ms_per_frame") for m, v in xray.items()
                                  if isinstance(v, dict) and "ms_per_frame" in v},
        "reference_numpy_ms": reference_ms,
        "reference_numpy_ms_before_after": [reference_before_ms, reference_after_ms],
        "wall_s_over_reference_numpy": main["wall_s"] / (reference_ms / 1e3),
        "reference_bare_mj_step_ms": bare_step_ms,
        "load_average_1min": os.getloadavg()[0],
    }
    if other is not None:
        key = "serial" if sc.scenario.parallel else "parallel"
        out[f"{key}_wall_s"] = other["wall_s"]
        out[f"{key}_realtime_factor"] = duration_s / other["wall_s"]
        out[f"{key}_cpu_s"] = other["cpu_s"]
        out[f"{key}_thread_cpu_s"] = other["thread_cpu_s"]
        out["serial_over_parallel_wall"] = (other["wall_s"] / main["wall_s"]) if sc.scenario.parallel \
            else (main["wall_s"] / other["wall_s"])
        out[f"{key}_stages"] = _stage_table(other["stages"], duration_s)
    if bare:
        from twin.bench.sim import bench_sim

        phantom = bench_sim(scenario_path, duration_s)
        out["phantom_realtime_factor"] = phantom["realtime_factor"]
        out["phantom_ms_per_step"] = phantom["ms_per_step"]
        out["phantom_ms_per_step_over_bare_mj_step"] = phantom["ms_per_step"] / phantom["reference_bare_mj_step_ms"]
        out["phantom_reference_bare_mj_step_ms"] = phantom["reference_bare_mj_step_ms"]
    return out
