"""Sensors in a run: each scenario table that names a sensor gets a sampler, from one registry.

A sampler observes the phantom at its own timestamps (`t_s`, `take`), keeps its
observations (`log`, `arrays()` for obs/<name>.npz: in memory, or with a `store` written to
that chunked store as they come, twin.store) and writes one metrics.json section
(`section`, `metrics()`). A sensor is one module under twin/sensors/ plus one entry in
`SENSORS`: the scenario table that switches it on, the random stream it draws its noise
from, and the sampler's factory. Streams are indexed, not drawn in order, so that switching
one sensor on changes no other sensor's draws.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from twin.groundtruth import SKIN_REGION_CHEST
from twin.phantom import Phantom, PhantomState
from twin.stages import stage
from twin.store import ChunkedWriter


class Sampler(Protocol):
    """Anything that observes the phantom at its own timestamps (ground truth, sensors)."""

    t_s: np.ndarray
    """(T,) sorted timestamps, s."""

    def take(self, index: int, state: PhantomState) -> None:
        """Observe the state at t_s[index]."""


PROGRESS_EVERY_S = 10.0
"""A run not on a terminal prints one progress line this often (wall s) to stderr."""

LANE_DEPTH = 8
"""Observations a lane may hold queued before the simulation waits for it: bounds the memory
of states (and clean Kinect frames) in flight to a few frames."""


class _Lane:
    """One worker thread running its samplers' `take_lane` in the order they were put."""

    def __init__(self, name: str, threads: int | None):
        self.name, self.error = name, None
        self._queue: queue.Queue = queue.Queue(maxsize=LANE_DEPTH)
        self._thread = threading.Thread(target=self._work, args=(threads,), name=f"twin-lane-{name}", daemon=True)
        self._thread.start()

    def _work(self, threads: int | None) -> None:
        try:
            # numba's thread count is per calling thread: this lane's parallel kernels get `threads`.
            # Only once twin.sensors.xray.drr (the parallel kernels' module) has chosen numba's
            # threading layer: launching it before would try the TBB that Open3D brings (too old).
            if threads is not None and "twin.sensors.xray.drr" in sys.modules:
                import numba

                numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
        except BaseException as error:  # noqa: BLE001 - re-raised on the simulation's thread
            self.error = error
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.error is not None:
                continue  # drain: the simulation is told at its next put
            work, stage_name, index, payload = item
            try:
                with stage(stage_name):
                    work(index, payload)
            except BaseException as error:  # noqa: BLE001 - re-raised on the simulation's thread
                self.error = error

    def put(self, work: Callable, stage_name: str, index: int, payload) -> None:
        item = (work, stage_name, index, payload)
        while True:
            self._raise()
            try:
                self._queue.put(item, timeout=1.0)
                return
            except queue.Full:
                if not self._thread.is_alive():
                    self._raise()
                    raise RuntimeError(f"lane {self.name} ended before its work") from None

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def join(self) -> None:
        """Wait for the queued work; re-raise the lane's error, if any."""
        self._queue.put(None)
        self._thread.join()
        self._raise()

    def stop(self) -> None:
        """End the thread without its queued work (after an error on the simulation's thread)."""
        if self._thread.is_alive():
            self.error = self.error or RuntimeError(f"lane {self.name} stopped")
            self._queue.put(None)
            self._thread.join()


def _stage_name(sampler) -> str:
    return getattr(sampler, "stage", type(sampler).__name__)


class _Progress:
    """A progress line every PROGRESS_EVERY_S on stderr (a log), or a tqdm bar on a terminal."""

    def __init__(self, name: str, end_s: float, n_events: int):
        self.name, self.end_s = name, end_s
        self._started = self._last = time.perf_counter()
        self._bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm
            self._bar = tqdm(total=n_events, desc=name, unit="obs", leave=False)

    def update(self, t_s: float) -> None:
        if self._bar is not None:
            self._bar.update()
            return
        now = time.perf_counter()
        if now - self._last >= PROGRESS_EVERY_S:
            self._last = now
            wall = now - self._started
            print(f"{self.name}: {t_s:.1f} of {self.end_s:.1f} s simulated in {wall:.0f} s wall "
                  f"({t_s / wall:.2f}x real time)", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def sample(phantom: Phantom, samplers: list[Sampler], progress_name: str | None = None,
           parallel: bool = False) -> None:
    """Step the phantom through the merged timestamps of all samplers, in time order; a
    timestamp shared by several samplers is one state.

    With `parallel`, each sampler that names a `lane` has its work on that lane's thread:
    its `take_main(index, state)` (if any: work that must stay on this thread, such as GL
    rendering) runs here, in time order, and `take_lane(index, payload)` (else `take`) on
    the lane, in the same order; the phantom steps on while the lanes work. Each sampler
    draws from its own Generator and reads only its states, so the results are the same bit
    for bit as without `parallel` (tests/test_parallel_run.py). BLAS/OpenMP pools are held
    at one thread and each lane's numba kernels at one thread while the lanes run: the
    threads, not the libraries, share the cores. Wall time per sampler goes to twin.stages
    (`simulation` for the phantom's stepping).
    """
    events = sorted((float(t), i, k) for i, sp in enumerate(samplers) for k, t in enumerate(sp.t_s))
    progress = _Progress(progress_name, events[-1][0] if events else 0.0, len(events)) \
        if progress_name is not None else None
    lane_names = sorted({sp.lane for sp in samplers if getattr(sp, "lane", None)}) if parallel else []
    limits = None
    if lane_names:
        from threadpoolctl import threadpool_limits

        limits = threadpool_limits(limits=1)
    lanes = {name: _Lane(name, threads=1) for name in lane_names}
    try:
        state = None
        for t, i, k in events:
            if state is None or state.t_s != t:
                with stage("simulation"):
                    state = phantom.state_at(t)
            sp = samplers[i]
            lane = lanes.get(getattr(sp, "lane", None))
            if lane is None:
                with stage(_stage_name(sp)):
                    sp.take(k, state)
            else:
                take_main = getattr(sp, "take_main", None)
                payload = state
                if take_main is not None:
                    with stage(f"{_stage_name(sp)}.main"):
                        payload = take_main(k, state)
                lane.put(getattr(sp, "take_lane", sp.take), _stage_name(sp), k, payload)
            if progress is not None:
                progress.update(t)
        for lane in lanes.values():
            lane.join()
    finally:
        for lane in lanes.values():
            lane.stop()
        if limits is not None:
            limits.restore_original_limits()
        if progress is not None:
            progress.close()


class StateKeeper:
    """Keeps the states at a few timestamps (for checks that need them after the run)."""

    stage = "keeper"

    def __init__(self, t_s):
        self.t_s, self.states = np.asarray(t_s, float), []

    def take(self, index: int, state: PhantomState) -> None:
        self.states.append(state)


class XraySampler:
    """The kV pair at its own frame rate: renders, corrupts, records truth and flags."""

    section = "xray"
    stage, lane = "xray", "xray"

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None, keep_frames: bool = False,
                 store: ChunkedWriter | None = None):
        from twin.sensors.xray import XrayLog, XrayPair, frame_times

        cfg = phantom.scenario.xray
        self.pair = XrayPair.from_phantom(cfg, phantom)
        self.store = store
        self.log = XrayLog(self.pair, store)
        self._truth_series = store.series("gt_center_m", (3,), np.float64) if store is not None else None
        # Each pair's exposure: its sub-frame times (one per pair when exposure_ms = 0), in order.
        self._pair_t_s = frame_times(cfg, phantom.scenario.scenario.duration_s)
        self._subframes = len(self.pair.exposure_times(0.0))
        self.t_s = np.concatenate([self.pair.exposure_times(t) for t in self._pair_t_s]) if len(self._pair_t_s) \
            else self._pair_t_s
        self._exposure: list[PhantomState] = []
        self.flags: list[str] = []
        self.truth_center_m: list[np.ndarray] = []
        """The true 3D tumor center at each pair (for scoring; obs/xray.npz `gt_center_m`)."""
        self._rng, self._recorder = rng, recorder

    def arrays(self) -> dict[str, np.ndarray]:
        return {**self.log.arrays(), "gt_center_m": np.array(self.truth_center_m).reshape(-1, 3)}

    def take(self, index: int, state: PhantomState) -> None:
        self._exposure.append(state)
        if len(self._exposure) < self._subframes:
            return  # an exposure's earlier sub-frames: rendered with its last
        states, self._exposure = self._exposure, []
        index //= self._subframes
        frame, truth = self.pair.frame(states[len(states) // 2], self._rng, states)
        center = states[len(states) // 2].tumor_center_m
        self.truth_center_m.append(center)  # small: kept in memory also with a store
        if self._truth_series is not None:
            self._truth_series.append(center)
        if index == 0:
            self.flags = self.pair.check(truth)
            if self._recorder is not None:
                self._recorder.log_xray_geometry(self.pair.views)
        if self._recorder is not None:
            self._recorder.log_xray(index, frame, truth)
        self.log.append(frame, truth)

    def metrics(self) -> dict:
        return {"frames": len(self.log), "rate_hz": self.pair.cfg.rate_hz, "flags": self.flags}


class KinectSampler:
    """The Kinect pair: each unit at its own 30 Hz clock (offset, jitter), calibrated once with
    the plate before the breathing frames (eq. 1-2); the frames keep the estimated poses. With
    a marker tracker in the run, the Kinect-NDI cross-calibration too (`link`)."""

    section = "calibration"
    stage, lane = "kinect", "kinect"

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None, keep_frames: bool = False,
                 store: ChunkedWriter | None = None):
        from twin.sensors.calibration import ChessboardPlate, calibrate_rig
        from twin.sensors.kinect import KinectLog, KinectRig, frame_times

        cfg = phantom.scenario.kinect
        clock_rng, calibration_rng, *self._unit_rngs = rng.spawn(2 + len(cfg.poses))
        self.rig = KinectRig.from_phantom(cfg, phantom)
        self.plate = ChessboardPlate.from_config(cfg, phantom.bed_shift_m)
        self.calibration = calibrate_rig(self.rig, self.plate, calibration_rng)
        self.world_from_cam_est = np.stack([c.world_from_cam for c in self.calibration])
        times = frame_times(cfg, phantom.scenario.scenario.duration_s, clock_rng)  # (C, T)
        order = np.argsort(times, axis=None, kind="stable")
        self.t_s = times.ravel()[order]
        self._unit_index = np.stack(np.unravel_index(order, times.shape), axis=1)  # (N, 2): camera, frame
        self.store = store
        self.log = KinectLog(self.rig, times, self.world_from_cam_est, store)
        self._keep, self._recorder = keep_frames, recorder
        self.consumers: list[Callable] = []
        """Pipelines fed each frame as it is captured (observation only: time, depth, color)."""
        self._cross = None
        self._markers: MarkerSampler | None = None
        self._cross_rng: np.random.Generator | None = None
        self.keeper = StateKeeper([])
        """Breathing states the cross-calibration is scored at (sampled with the sensors)."""
        if recorder is not None:
            recorder.log_kinect_rig(self.rig.world_from_cam, self.world_from_cam_est, self.rig.intrinsics.K,
                                    (self.rig.intrinsics.width_px, self.rig.intrinsics.height_px))

    def take(self, index: int, state: PhantomState) -> None:
        self.take_lane(index, self.take_main(index, state))

    def take_main(self, index: int, state: PhantomState):
        """The clean render (GL: on the thread that built the rig) and the clean frames of the
        other units lighting the scene at that moment (interference): the lane's input."""
        camera = int(self._unit_index[index][0])
        with stage(f"kinect{camera}.render"):
            frame, truth = self.rig.render(state, camera)
        return frame, truth, self.rig.interferers(camera)

    def take_lane(self, index: int, payload) -> None:
        """Noise, the log, the consumers (the surface front end) and the recording."""
        camera, k = (int(v) for v in self._unit_index[index])
        frame, truth, others = payload
        if self.rig.cfg.noise:
            with stage(f"kinect{camera}.noise"):
                frame = self.rig.corrupt(frame, truth, self._unit_rngs[camera], others)
        if self._keep:
            self.log.append(camera, k, frame)
        if self.consumers:
            from twin.surface.cloud import DepthFrame

            observed = DepthFrame(t_s=frame.t_s, camera=camera, depth_m=frame.depth_m, color=frame.color)
            for consumer in self.consumers:
                consumer(observed)
        if self._recorder is not None:  # it keeps the frames of [viz] rate_hz (twin.viz)
            self._recorder.log_kinect(camera, k, frame, self.rig.intrinsics.K, self.world_from_cam_est[camera])

    def arrays(self) -> dict[str, np.ndarray]:
        return self.log.arrays()

    def link(self, sensors: dict[str, object], phantom: Phantom, rng: np.random.Generator) -> None:
        """With a marker tracker: the paper's Kinect-NDI cross-calibration (A = R B + T from
        marker placements on the chest at rest, sphere centers fitted in the fused cloud),
        before the breathing frames, scored at a quarter, half and three quarters of a breath."""
        markers = sensors.get("markers")
        if markers is None:
            return
        from twin.sensors.cross_calibration import cross_calibrate, marker_placements

        rest = phantom.state_at(0.0)
        chest = phantom.skin_region == SKIN_REGION_CHEST
        placements = marker_placements(rest.skin, chest, rest.marker_radius_m, rng)
        self._cross = cross_calibrate(self.rig, markers.tracker, placements, rest.marker_radius_m,
                                      self.world_from_cam_est, rng, skin=rest.skin)
        self._markers, self._cross_rng = markers, rng
        period_s, duration_s = phantom.scenario.breathing.period_s, phantom.scenario.scenario.duration_s
        self.keeper = StateKeeper([f * period_s for f in (0.25, 0.5, 0.75) if f * period_s <= duration_s])

    def metrics(self) -> dict:
        """metrics.json `calibration`: plate calibration per unit, and with markers the
        cross-calibration scored on the kept breathing states."""
        from twin.scoring.calibration import calibration_metrics, score_cross_calibration
        from twin.sensors.cross_calibration import capture_cross_calibration

        if self._cross is None:
            return calibration_metrics(self.calibration, self.rig.world_from_cam)
        tracker = self._markers.tracker
        capture = capture_cross_calibration(self._cross, self.rig, tracker, list(self.keeper.states),
                                            self.world_from_cam_est, self._cross_rng)
        score = score_cross_calibration(capture, list(self.keeper.states), tracker.tracker_from_world)
        return calibration_metrics(self.calibration, self.rig.world_from_cam, self._cross, score,
                                   tracker.tracker_from_world)

    def close(self) -> None:
        self.rig.close()


class MarkerSampler:
    """The NDI-like tracker: marker centers at its rate in its own frame, NaN when occluded."""

    section = "markers"
    stage = "markers"

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None, keep_frames: bool = False,
                 store: ChunkedWriter | None = None):
        from twin.sensors.marker_tracker import MarkerLog, MarkerTracker

        self.tracker = MarkerTracker.from_phantom(phantom.scenario.markers, phantom)
        self.t_s = self.tracker.sample_times(phantom.scenario.scenario.duration_s)
        self.store = store
        self.log = MarkerLog(self.t_s, len(phantom.scenario.markers.landmarks), store)
        self._rng, self._recorder = rng, recorder

    def take(self, index: int, state: PhantomState) -> None:
        sample = self.tracker.capture(state, self._rng)
        self.log.append(index, sample)

    def arrays(self) -> dict[str, np.ndarray]:
        return self.log.arrays()

    def metrics(self) -> dict:
        centers = self.log.arrays()["centers_tracker_m"]
        return {"samples": len(self.log), "rate_hz": self.tracker.cfg.rate_hz,
                "occluded_fraction": [float(v) for v in np.isnan(centers[..., 0]).mean(axis=0)]}


@dataclass(frozen=True)
class SensorEntry:
    """One sensor of the registry."""

    table: str
    """Scenario table that switches it on (also its name in the run: obs/<table>.npz)."""
    stream: int
    """Index of its child of the sensors' random stream (fixed: adding a sensor moves no draw)."""
    factory: Callable[..., object]
    """(phantom, rng, recorder, keep_frames, store) -> sampler; `store` (a twin.store.ChunkedWriter
    or None) is where its log writes obs/<table>.zarr, kept as the sampler's `store`."""


SENSORS: list[SensorEntry] = [
    SensorEntry("xray", 0, XraySampler),
    SensorEntry("kinect", 1, KinectSampler),
    SensorEntry("markers", 2, MarkerSampler),
]
"""Every sensor, in the order they are built. Streams 3 and 4 are the cross-calibration's and
the planning channel's (SENSOR_STREAMS)."""

CROSS_CALIBRATION_STREAM, PLANNING_STREAM = 3, 4
SENSOR_STREAMS = 5
"""Children of the sensors' stream spawned per run (spawn(n) gives the same first children for any n)."""
