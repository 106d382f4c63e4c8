"""`twin bench sim`: simulated seconds per wall second of the phantom, without and with Rerun saving."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from twin.config import load_scenario
from twin.provenance import relative_path
from twin.run import simulate
from twin.stages import CLOCK


def bench_sim(scenario_path: Path, seconds: float) -> dict:
    """Simulated seconds per wall second of the phantom and its ground truth (the scenario's
    sensors switched off; building excluded, timed apart), without and with Rerun saving; and, as a same-run reference, the bare mj_step cost of
    the same model, so that runs on a noisy machine can be compared by ratio."""
    from twin.phantom import Phantom
    from twin.viz import RunRecorder

    sc = load_scenario(scenario_path, {"scenario.duration_s": seconds})
    started = time.perf_counter()
    phantom = Phantom(sc, np.random.default_rng(sc.scenario.seed))
    build_s = time.perf_counter() - started

    steps = 200
    started = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(phantom.model, phantom.data)
    bare_step_ms = (time.perf_counter() - started) / steps * 1e3

    def timed(recorder) -> float:
        """simulate()'s wall time less its own set-up (its phantom build, `setup` in twin.stages):
        a build measured apart is no reference, as the anatomy is cached after the first one."""
        CLOCK.reset()
        started = time.perf_counter()
        simulate(sc, recorder, sensors=False)
        return time.perf_counter() - started - CLOCK.totals()["setup"]["s"]

    wall = timed(None)
    with tempfile.TemporaryDirectory() as tmp:
        with RunRecorder(run_name="bench", mode="save", rrd_path=Path(tmp) / "bench.rrd") as recorder:
            wall_rerun = timed(recorder)
    timestep = sc.phantom.timestep_s
    return {
        "benchmark": "sim",
        "scenario": relative_path(scenario_path),
        "simulated_s": seconds,
        "resolution": sc.phantom.resolution,
        "nodes": int(len(phantom.tet.nodes_m)),
        "tets": int(len(phantom.tet.tets)),
        "timestep_s": timestep,
        "gt_rate_hz": sc.scenario.gt_rate_hz,
        "build_s": build_s,
        "realtime_factor": seconds / wall,
        "realtime_factor_rerun": seconds / wall_rerun,
        "ms_per_step": wall / (seconds / timestep) * 1e3,
        "reference_bare_mj_step_ms": bare_step_ms,
    }
