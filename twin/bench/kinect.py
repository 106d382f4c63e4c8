"""`twin bench kinect`: ms per depth+color frame per camera at 512x424, and per Kinect pair."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from twin.bench.report import reference_numpy_ms
from twin.config import parse_scenario

REAL_TIME_PAIR_MS = 1000.0 / 30.0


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
        rig.corrupt(*rig.render(states[0], c), rngs[c])
    states = states[1:]
    reference_ms = reference_numpy_ms()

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
            rendered = [rig.render(s, c) for c in (0, 1)]
            for c in (0, 1):
                rig.corrupt(*rendered[c], rngs[c], others=[rendered[1 - c][0]])
            times.append(time.perf_counter() - started)
        return np.array(times) * 1e3

    def pipelined_pair() -> float:
        """Mean ms per pair with each frame's corruption on a worker thread while the next renders."""
        with ThreadPoolExecutor(max_workers=1) as worker:
            pending = []
            started = time.perf_counter()
            for s in states:
                rendered = [rig.render(s, c) for c in (0, 1)]
                pending += [worker.submit(rig.corrupt, *rendered[c], rngs[c], [rendered[1 - c][0]]) for c in (0, 1)]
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
