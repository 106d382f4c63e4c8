"""Benchmarks behind `twin bench NAME`: each returns a dict and is written as JSON with the machine."""

from __future__ import annotations

import json
import os
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import mujoco
import numpy as np

from twin.config import load_scenario, parse_scenario
from twin.provenance import provenance, relative_path, revision_label
from twin.run import simulate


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
        started = time.perf_counter()
        simulate(sc, recorder, sensors=False)
        return time.perf_counter() - started

    # simulate() builds its own phantom: subtract the build time measured above.
    wall = timed(None) - build_s
    with tempfile.TemporaryDirectory() as tmp:
        with RunRecorder(run_name="bench", mode="save", rrd_path=Path(tmp) / "bench.rrd") as recorder:
            wall_rerun = timed(recorder) - build_s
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


REAL_TIME_PAIR_MS = 1000.0 / 30.0


def _reference_ms() -> float:
    """A fixed numpy workload (2e6-element float32 arithmetic and a sort), ms, best of 9: the yardstick."""
    rng = np.random.default_rng(0)
    x = rng.random(2_000_000, dtype=np.float32)
    best = np.inf
    for _ in range(9):
        started = time.perf_counter()
        y = np.sqrt(x * x + 1.0) * 0.5
        np.sort(y[:200_000])
        best = min(best, time.perf_counter() - started)
    return best * 1e3


def bench_kinect(frames: int = 60) -> dict:
    """Timings of the Kinect pair on `frames` successive 30 Hz states (after one warm-up frame)."""
    scenario = parse_scenario({"scenario": {"duration_s": frames / 30.0 + 1.0},
                               "markers": {"landmarks": ["xiphoid", "umbilicus", "chest_left"]}})
    from twin.phantom import Phantom
    from twin.sensors.kinect import KinectConfig, KinectRig

    phantom = Phantom(scenario, np.random.default_rng(0))
    states = [phantom.state_at(0.1 + k / 30.0) for k in range(frames + 1)]
    rig = KinectRig.from_phantom(KinectConfig(), phantom)
    rngs = [np.random.default_rng(1), np.random.default_rng(2)]
    for c in (0, 1):
        rig.corrupt(rig.render(states[0], c), rngs[c])
    states = states[1:]
    reference_ms = _reference_ms()

    def clean_pair() -> np.ndarray:
        times = []
        for s in states:
            started = time.perf_counter()
            for c in (0, 1):
                rig.render(s, c)
            times.append(time.perf_counter() - started)
        return np.array(times) * 1e3

    def noisy_pair() -> np.ndarray:
        times = []
        for s in states:
            started = time.perf_counter()
            frames_ = [rig.render(s, c) for c in (0, 1)]
            for c in (0, 1):
                rig.corrupt(frames_[c], rngs[c], others=[frames_[1 - c]])
            times.append(time.perf_counter() - started)
        return np.array(times) * 1e3

    def pipelined_pair() -> float:
        """Mean ms per pair with each frame's corruption on a worker thread while the next renders."""
        with ThreadPoolExecutor(max_workers=1) as worker:
            pending = []
            started = time.perf_counter()
            for s in states:
                frames_ = [rig.render(s, c) for c in (0, 1)]
                pending += [worker.submit(rig.corrupt, frames_[c], rngs[c], [frames_[1 - c]]) for c in (0, 1)]
            for p in pending:
                p.result()
            return (time.perf_counter() - started) / len(states) * 1e3

    clean = clean_pair()
    noisy = noisy_pair()
    pipelined = pipelined_pair()
    rig.close()
    return {
        "benchmark": "kinect",
        "frames": frames,
        "resolution_px": [512, 424],
        "skin_triangles": int(len(phantom.anatomy.organs["skin"].faces)),
        "ms_per_frame_per_camera_clean": float(np.median(clean)) / 2,
        "ms_per_frame_per_camera": float(np.median(noisy)) / 2,
        "ms_pair_30hz_clean": float(np.median(clean)),
        "ms_pair_30hz": float(np.median(noisy)),
        "ms_pair_30hz_min": float(noisy.min()),
        "ms_pair_30hz_p90": float(np.percentile(noisy, 90)),
        "ms_pair_30hz_pipelined": pipelined,
        "real_time_pair": bool(min(float(np.median(noisy)), pipelined) < REAL_TIME_PAIR_MS),
        "reference_numpy_ms": reference_ms,
        "ms_pair_30hz_over_reference": float(np.median(noisy)) / reference_ms,
        "load_average_1min": os.getloadavg()[0],
    }


def report(result: dict, out: Path | None) -> None:
    """Print a two-column table and write the JSON (if out is given) with its provenance
    (twin.provenance: revision, clean tree, packages, machine, command)."""
    result = {**result, "provenance": provenance()}
    width = max(len(k) for k in result)
    for key, value in result.items():
        if key != "provenance":
            shown = f"{value:.3f}" if isinstance(value, float) else value
            print(f"{key:<{width}}  {shown}")
    prov = result["provenance"]
    m = prov["machine"]
    print(f"{'machine':<{width}}  {m['node']} ({m['processor']}, {m['cpus']} cpus), git {revision_label(prov)}")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
