"""One run of a scenario: simulate, record ground truth, write the run folder.

Run folder (DESIGN.md): scenario.toml (resolved), gt.npz, estimates.npz, metrics.json,
recording.rrd (with Rerun saving) and `status`, written last: "ok", or "error: ..." for a
run that failed (then whatever was computed is kept, but there is no metrics.json). A run
whose simulation finished but one pipeline could not (e.g. the surface pipeline on a
sequence too short for LLE) keeps everything else, metrics.json included, with that
section holding only its `error`; its status is "error: <pipeline>: ..." and
`run_scenario` raises `PipelineError` after writing. A folder without `status` is a run
that was interrupted. Starting a run removes the
folder's old status and metrics first, so a stale "ok" never stands next to new data.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal, NamedTuple, Protocol

import numpy as np

from twin.config import Scenario, flat_parameters, scenario_to_toml
from twin.groundtruth import SKIN_REGION_CHEST, motion_metrics, save_gt
from twin.phantom import Phantom, PhantomState
from twin.provenance import machine

RerunMode = Literal["save", "spawn", "connect", "none"]


class PipelineError(RuntimeError):
    """A pipeline failed on a finished simulation; the run folder has everything else."""


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    metrics: dict
    gt: dict[str, np.ndarray]


def default_out_dir(scenario: Scenario) -> Path:
    return Path("runs") / f"{scenario.scenario.name}-{datetime.now():%Y%m%d-%H%M%S}"


class Sampler(Protocol):
    """Anything that observes the phantom at its own timestamps (ground truth, sensors)."""

    t_s: np.ndarray
    """(T,) sorted timestamps, s."""

    def take(self, index: int, state: PhantomState) -> None:
        """Observe the state at t_s[index]."""


class GroundTruthLog:
    """The gt.npz arrays, filled frame by frame, readable at any point (a failed run keeps
    them); each frame also goes to the Rerun recorder."""

    def __init__(self, phantom: Phantom, t_s: np.ndarray, recorder=None):
        self.t_s = t_s
        self._recorder = recorder
        self._bed = phantom.bed()
        self._static = {"skin_faces": phantom.anatomy.organs["skin"].faces, "skin_region": phantom.skin_region}
        self._n_markers = len(phantom.scenario.markers.landmarks) if phantom.scenario.markers else 0
        self._frames: dict[str, list] = {k: [] for k in (
            "t_s", "tumor_center_m", "tumor_world_from_body", "skin_vertices_m", "marker_centers_m",
            "phase", "driver_chest", "driver_abdomen")}

    def __len__(self) -> int:
        return len(self._frames["t_s"])

    def take(self, index: int, state: PhantomState) -> None:
        if self._recorder is not None:
            if index == 0:
                self._recorder.log_scene(state, self._bed)
            self._recorder.log_state(index, state)
        f = self._frames
        f["t_s"].append(state.t_s)
        f["tumor_center_m"].append(state.tumor_center_m)
        f["tumor_world_from_body"].append(state.tumor_world_from_body)
        f["skin_vertices_m"].append(state.skin.vertices_m.astype(np.float32))
        f["marker_centers_m"].append(state.marker_centers_m)
        f["phase"].append(state.phase)
        f["driver_chest"].append(state.driver_chest)
        f["driver_abdomen"].append(state.driver_abdomen)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.array(v) for k, v in self._frames.items()}
        out["phase"] = out["phase"].astype(np.int8)
        out["marker_centers_m"] = out["marker_centers_m"].reshape(len(self), self._n_markers, 3)
        return {**out, **self._static}


def sample(phantom: Phantom, samplers: list[Sampler], progress_name: str | None = None) -> None:
    """Step the phantom through the merged timestamps of all samplers, in time order; a
    timestamp shared by several samplers is one state."""
    events = sorted((float(t), i, k) for i, sp in enumerate(samplers) for k, t in enumerate(sp.t_s))
    if progress_name is not None:
        from tqdm import tqdm
        events = tqdm(events, desc=progress_name, unit="obs", leave=False)
    state = None
    for t, i, k in events:
        if state is None or state.t_s != t:
            state = phantom.state_at(t)
        samplers[i].take(k, state)


class XraySampler:
    """The kV pair at its own frame rate: renders, corrupts, records truth and flags."""

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None):
        from twin.sensors.xray import XrayLog, XrayPair, frame_times

        cfg = phantom.scenario.xray
        self.pair = XrayPair.for_phantom(cfg, phantom)
        self.log = XrayLog(self.pair)
        self.t_s = frame_times(cfg, phantom.scenario.scenario.duration_s)
        self.flags: list[str] = []
        self.truth_center_m: list[np.ndarray] = []
        """The true 3D tumor center at each pair (for scoring; obs/xray.npz `gt_center_m`)."""
        self._rng, self._recorder = rng, recorder

    def arrays(self) -> dict[str, np.ndarray]:
        return {**self.log.arrays(), "gt_center_m": np.array(self.truth_center_m).reshape(-1, 3)}

    def take(self, index: int, state: PhantomState) -> None:
        frame, truth = self.pair.frame(state, self._rng)
        self.truth_center_m.append(state.tumor_center_m)
        if index == 0:
            self.flags = self.pair.check(truth)
            if self._recorder is not None:
                self._recorder.log_xray_geometry(self.pair.views)
        if self._recorder is not None:
            self._recorder.log_xray(index, frame, truth)
        self.log.append(frame, truth)

    def metrics(self) -> dict:
        return {"frames": len(self.log), "rate_hz": self.pair.cfg.rate_hz, "flags": self.flags}


def track_xray(scenario: Scenario, xray: dict[str, np.ndarray], rng: np.random.Generator,
               recorder=None) -> tuple[dict[str, np.ndarray], dict]:
    """Run the [tracking] methods on the X-ray sequence; returns the estimates.npz arrays and
    the metrics.json `xray` tracking figures. The trackers see the images, the geometry and
    the tumor's true position in the first pair only (the paper's known initial position);
    scoring compares them with the truth. A method that cannot run is a failure with its
    one-line reason, not a crash."""
    from twin.scoring import xray_tracking_metrics
    from twin.tracking import (InitialTumor, RegressionParams, TrackingInputError, TrackingParams, WindowParams,
                               XrayPair, run_method)

    cfg = scenario.tracking
    pair = XrayPair(P=xray["P"], source_m=xray["source_m"], image_shape=xray["images"].shape[-2:])
    init = InitialTumor(center_m=xray["gt_center_m"][0], box_px=xray["gt_box_px"][0])
    params = TrackingParams(regression=RegressionParams(n_hypotheses=cfg.n_hypotheses, max_step_mm=cfg.max_step_mm),
                            window=WindowParams(optimal=cfg.optimal_window))
    T = len(xray["t_s"])
    estimates: dict[str, np.ndarray] = {"xray_t_s": xray["t_s"]}
    timing, errors = {}, {}
    for method, method_rng in zip(cfg.methods, rng.spawn(len(cfg.methods))):
        try:
            result = run_method(method, xray["images"], pair, init, params, rng=method_rng)
            arrays = result.arrays("xray")
            arrays.pop(f"xray_{method}_ms_per_frame")
            timing[method] = {"ms_per_frame": float(np.nanmean(result.ms_per_frame[1:])) if T > 1 else None,
                              "ms_train": float(result.ms_train)}
        except TrackingInputError as error:
            arrays = {f"xray_{method}_center_m": np.full((T, 3), np.nan),
                      f"xray_{method}_uv_px": np.full((T, 2, 2), np.nan), f"xray_{method}_lost": np.ones(T, bool)}
            timing[method] = {"ms_per_frame": None, "ms_train": None}
            errors[method] = str(error)
        estimates.update(arrays)
        if recorder is not None:
            recorder.log_xray_estimates(method, arrays[f"xray_{method}_uv_px"], arrays[f"xray_{method}_center_m"],
                                        arrays[f"xray_{method}_lost"], xray["t_s"])
    px_at_iso_m = float(xray["pitch_m"]) * scenario.xray.sad_mm / scenario.xray.sdd_mm
    metrics = xray_tracking_metrics(estimates, list(cfg.methods), xray["gt_center_m"], xray["gt_uv_px"],
                                    px_at_iso_m, timing)
    for method, message in errors.items():
        metrics[method]["error"] = message
    return estimates, metrics


def estimate_surface(scenario: Scenario, sim: Simulation, gt: dict[str, np.ndarray],
                     recorder=None) -> tuple[dict[str, np.ndarray], dict]:
    """Stages 10-14 of the surface pipeline on the frames its front end turned into voxel
    models during the run; returns the estimates.npz arrays and the metrics.json `surface`
    section (scored against the exact tumor center). Raises SurfaceInputError (one line)."""
    from twin.scoring import surface_metrics
    from twin.surface import surface_params
    from twin.surface.pipeline import estimate_tumor
    from twin.surface.voxel import SurfaceInputError

    front = sim.surface
    if not front.grids:
        reason = front.failed[0][1] if front.failed else "no Kinect frame set was complete"
        raise SurfaceInputError(f"no frame gave a voxel model ({len(front.failed)} failed; first: {reason})")
    markers = sim.sensors.get("markers")
    marker_obs = markers.arrays() if markers is not None else {}
    result = estimate_tumor(np.array(front.t_s), front.grids, sim.planning.t_s, sim.planning.center_m,
                            surface_params(scenario.surface), marker_obs.get("t_s"), marker_obs.get("centers_tracker_m"))
    metrics = surface_metrics(result.arrays, gt["t_s"], gt["tumor_center_m"])
    timing = front.ms_per_frame()
    metrics.update({
        "mode": scenario.surface.mode, **result.info,
        "frames_failed": len(front.failed), "frame_sets_dropped": front.sync.n_dropped,
        "voxel_iou_fast_vs_faithful": float(np.mean([v for _, v in front.iou_checks])) if front.iou_checks else None,
        "voxel_iou_checks": len(front.iou_checks),
        "ms_per_frame_faithful": timing.get("faithful_total"), "ms_per_frame_fast": timing.get("fast_total"),
        "ms_per_stage": timing,
    })
    if front.failed:
        metrics["first_failure"] = front.failed[0][1]
    if recorder is not None:
        recorder.log_surface(result.arrays, front.grids)
    return result.arrays, metrics


KINECT_RERUN_EVERY = 6
"""Kinect frames logged to Rerun: every 6th per unit (5 Hz of 30), which bounds the recording
(a 512x424 depth and color pair is ~1.5 MB); obs/kinect.npz keeps every frame."""


class KinectSampler:
    """The Kinect pair: each unit at its own 30 Hz clock (offset, jitter), calibrated once with
    the plate before the breathing frames (eq. 1-2); the frames keep the estimated poses."""

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None, keep_frames: bool = False):
        from twin.sensors.calibration import ChessboardPlate, calibrate_rig
        from twin.sensors.kinect import KinectLog, KinectRig, frame_times

        cfg = phantom.scenario.kinect
        clock_rng, calibration_rng, *self._unit_rngs = rng.spawn(2 + len(cfg.poses))
        self.rig = KinectRig.from_phantom(cfg, phantom)
        self.plate = ChessboardPlate.from_config(cfg, phantom.bed_from_world)
        self.calibration = calibrate_rig(self.rig, self.plate, calibration_rng)
        self.world_from_cam_est = np.stack([c.world_from_cam for c in self.calibration])
        times = frame_times(cfg, phantom.scenario.scenario.duration_s, clock_rng)  # (C, T)
        order = np.argsort(times, axis=None, kind="stable")
        self.t_s = times.ravel()[order]
        self._unit_index = np.stack(np.unravel_index(order, times.shape), axis=1)  # (N, 2): camera, frame
        self.log = KinectLog(self.rig, times, self.world_from_cam_est)
        self._keep, self._recorder = keep_frames, recorder
        self.consumers: list = []
        """Pipelines fed each frame as it is captured (observation only: time, depth, color)."""
        if recorder is not None:
            recorder.log_kinect_rig(self.rig.world_from_cam, self.world_from_cam_est, self.rig.intrinsics.K,
                                    (self.rig.intrinsics.width_px, self.rig.intrinsics.height_px))

    def take(self, index: int, state: PhantomState) -> None:
        camera, k = (int(v) for v in self._unit_index[index])
        frame = self.rig.capture(state, camera, self._unit_rngs[camera])
        if self._keep:
            self.log.append(camera, k, frame)
        if self.consumers:
            from twin.surface.cloud import DepthFrame

            observed = DepthFrame(t_s=frame.t_s, camera=camera, depth_m=frame.depth_m, color=frame.color)
            for consumer in self.consumers:
                consumer(observed)
        if self._recorder is not None and k % KINECT_RERUN_EVERY == 0:
            self._recorder.log_kinect(camera, k, frame, self.rig.intrinsics.K, self.world_from_cam_est[camera])

    def arrays(self) -> dict[str, np.ndarray]:
        return self.log.arrays()

    def cross_calibrate(self, markers: MarkerSampler, phantom: Phantom, rng: np.random.Generator) -> None:
        """The paper's Kinect-NDI cross-calibration (A = R B + T from marker placements on the
        chest at rest, sphere centers fitted in the fused cloud), before the breathing frames."""
        from twin.sensors.marker_tracker import cross_calibrate, marker_placements

        rest = phantom.state_at(0.0)
        chest = phantom.skin_region == SKIN_REGION_CHEST
        placements = marker_placements(rest.skin, chest, rest.marker_radius_m, rng)
        self._cross = cross_calibrate(self.rig, markers.tracker, placements, rest.marker_radius_m,
                                      self.world_from_cam_est, rng, skin=rest.skin)
        self._markers, self._cross_rng = markers, rng

    def metrics(self, states: list[PhantomState] = ()) -> dict:
        """metrics.json `calibration`: plate calibration per unit, and with markers the
        cross-calibration scored on `states` (breathing states kept during the run)."""
        from twin.sensors.calibration import calibration_metrics
        from twin.sensors.marker_tracker import score_cross_calibration

        cross = getattr(self, "_cross", None)
        if cross is None:
            return calibration_metrics(self.calibration, self.rig.world_from_cam)
        tracker = self._markers.tracker
        score = score_cross_calibration(cross, self.rig, tracker, list(states), self.world_from_cam_est,
                                        self._cross_rng)
        return calibration_metrics(self.calibration, self.rig.world_from_cam, cross, score,
                                   tracker.tracker_from_world)

    def close(self) -> None:
        self.rig.close()


class PlanningSampler:
    """Planning labels for the surface correlation model: the tumor center measured over the
    training part of the run (a planning 4D image or fluoroscopy with fiducials; the surface
    paper knew its phantom's tumor motion over the first half), at 30 Hz, with Gaussian noise
    of `labels_noise_mm` per axis. Nothing after the training part is measured."""

    RATE_HZ = 30.0

    def __init__(self, phantom: Phantom, rng: np.random.Generator):
        cfg = phantom.scenario.surface
        duration = phantom.scenario.scenario.duration_s
        # to the end of the training part, plus a margin for the frames' jitter
        end = min(duration, cfg.train_fraction * duration + 0.2)
        self.t_s = np.arange(0.0, end + 1e-9, 1.0 / self.RATE_HZ)
        self.center_m = np.full((len(self.t_s), 3), np.nan)
        self._sigma_m, self._rng = cfg.labels_noise_mm / 1000.0, rng

    def take(self, index: int, state: PhantomState) -> None:
        noise = self._rng.normal(0.0, self._sigma_m, 3) if self._sigma_m > 0 else 0.0
        self.center_m[index] = state.tumor_center_m + noise


class StateKeeper:
    """Keeps the states at a few timestamps (for checks that need them after the run)."""

    def __init__(self, t_s: np.ndarray):
        self.t_s, self.states = np.asarray(t_s, float), []

    def take(self, index: int, state: PhantomState) -> None:
        self.states.append(state)


class MarkerSampler:
    """The NDI-like tracker: marker centers at its rate in its own frame, NaN when occluded."""

    def __init__(self, phantom: Phantom, rng: np.random.Generator, recorder=None):
        from twin.sensors.marker_tracker import MarkerLog, MarkerTracker

        self.tracker = MarkerTracker.from_phantom(phantom.scenario.markers, phantom)
        self.t_s = self.tracker.sample_times(phantom.scenario.scenario.duration_s)
        self.log = MarkerLog(self.t_s, len(phantom.scenario.markers.landmarks))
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


class RandomStreams(NamedTuple):
    phantom: np.random.Generator
    sensors: np.random.Generator
    pipelines: np.random.Generator


def random_streams(scenario: Scenario) -> RandomStreams:
    """Independent generators for the phantom, the sensors' noise and the pipelines, all
    from the scenario seed, so that switching a sensor on changes no other draw."""
    return RandomStreams(*np.random.default_rng(scenario.scenario.seed).spawn(3))


@dataclass
class Simulation:
    """What one simulation produced: the ground truth and each sensor's sampler."""

    gt: GroundTruthLog
    sensors: dict[str, Sampler]
    calibration: dict | None = None
    """metrics.json `calibration` (with a Kinect pair)."""
    surface: object | None = None
    """The surface pipeline's front end (twin.surface.pipeline.SurfaceFrontEnd), fed during the run."""
    planning: PlanningSampler | None = None


def simulate(scenario: Scenario, recorder=None, progress: bool = False,
             on_start=None, keep_kinect_frames: bool = False, sensors: bool = True) -> Simulation:
    """Simulate the scenario with every sensor it declares (none with sensors=False: the
    phantom and its ground truth alone). `on_start(simulation)` is called once all is
    built, before stepping (the runner keeps it to save a failed run)."""
    meta = scenario.scenario
    streams = random_streams(scenario)
    phantom = Phantom(scenario, streams.phantom)
    sim = Simulation(
        gt=GroundTruthLog(phantom, np.arange(0.0, meta.duration_s + 1e-9, 1.0 / meta.gt_rate_hz), recorder),
        sensors={})
    xray_rng, kinect_rng, marker_rng, cross_rng, planning_rng = streams.sensors.spawn(5)
    if not sensors:
        scenario = scenario.model_copy(update={"kinect": None, "xray": None, "markers": None, "surface": None,
                                               "tracking": None})
    if scenario.xray is not None:
        sim.sensors["xray"] = XraySampler(phantom, xray_rng, recorder)
    if scenario.kinect is not None:
        sim.sensors["kinect"] = KinectSampler(phantom, kinect_rng, recorder, keep_frames=keep_kinect_frames)
    if scenario.markers is not None:
        sim.sensors["markers"] = MarkerSampler(phantom, marker_rng, recorder)
    samplers: list = []
    if scenario.surface is not None:
        from twin.surface import front_end_params
        from twin.surface.cloud import CloudScene
        from twin.surface.pipeline import SurfaceFrontEnd

        kinect = sim.sensors["kinect"]
        scene = CloudScene(world_from_cam=kinect.world_from_cam_est, K=kinect.rig.intrinsics.K,
                           bed_from_world=phantom.bed_from_world)
        sim.surface = SurfaceFrontEnd(scene, front_end_params(scenario.surface, scenario.kinect.rate_hz))
        kinect.consumers.append(sim.surface.push)
        sim.planning = PlanningSampler(phantom, planning_rng)
        samplers.append(sim.planning)
    keeper = StateKeeper([])
    if "kinect" in sim.sensors and "markers" in sim.sensors:
        # Cross-calibration is scored at three breathing states (quarter, half, three quarters of a breath).
        sim.sensors["kinect"].cross_calibrate(sim.sensors["markers"], phantom, cross_rng)
        keeper = StateKeeper([f * scenario.breathing.period_s for f in (0.25, 0.5, 0.75)
                              if f * scenario.breathing.period_s <= meta.duration_s])
    if on_start is not None:
        on_start(sim)
    try:
        sample(phantom, [sim.gt, *sim.sensors.values(), *samplers, keeper], meta.name if progress else None)
        if sim.surface is not None:
            sim.surface.finish()
        if "kinect" in sim.sensors:
            sim.calibration = sim.sensors["kinect"].metrics(keeper.states)
    finally:
        if "kinect" in sim.sensors:
            sim.sensors["kinect"].close()
    return sim


def _save(out_dir: Path, sim: Simulation, save_obs: bool, gt: dict[str, np.ndarray] | None = None) -> None:
    """gt.npz (`gt`: the log's arrays if already built), and with save_obs the sensors'
    obs/*.npz (also for a failed run: what there is)."""
    if len(sim.gt):
        save_gt(out_dir / "gt.npz", sim.gt.arrays() if gt is None else gt)
    if save_obs:
        (out_dir / "obs").mkdir(exist_ok=True)
        for name, sampler in sim.sensors.items():
            if len(sampler.log):
                np.savez_compressed(out_dir / "obs" / f"{name}.npz", **sampler.arrays())


def run_scenario(scenario: Scenario, out_dir: Path, rerun: RerunMode = "save", progress: bool = False,
                 save_obs: bool = False) -> RunResult:
    """Run the scenario into out_dir (see the module docstring for what is written)."""
    from twin.viz import RunRecorder  # the only Rerun import site

    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("status", "metrics.json"):
        (out_dir / stale).unlink(missing_ok=True)
    (out_dir / "scenario.toml").write_text(scenario_to_toml(scenario))
    rrd = out_dir / "recording.rrd" if rerun == "save" else None
    started = time.perf_counter()
    built: list[Simulation] = []
    try:
        from twin.sensors.xray.geometry import VIEW_NAMES
        from twin.viz import default_blueprint

        blueprint = default_blueprint(xray_views=VIEW_NAMES if scenario.xray is not None else (),
                                      kinect_units=len(scenario.kinect.poses) if scenario.kinect is not None else 0)
        with RunRecorder(run_name=scenario.scenario.name, mode=rerun, rrd_path=rrd,
                         properties=flat_parameters(scenario), blueprint=blueprint) as recorder:
            sim = simulate(scenario, recorder, progress, on_start=built.append, keep_kinect_frames=save_obs)
            sensor_metrics = {name: sampler.metrics() for name, sampler in sim.sensors.items() if name != "kinect"}
            if sim.calibration is not None:
                sensor_metrics["calibration"] = sim.calibration
            estimates: dict[str, np.ndarray] = {}
            if scenario.tracking is not None:
                xray_estimates, xray_metrics = track_xray(scenario, sim.sensors["xray"].arrays(),
                                                          random_streams(scenario).pipelines, recorder)
                estimates.update(xray_estimates)
                sensor_metrics["xray"].update(xray_metrics)
            gt = sim.gt.arrays()
            failures: list[str] = []
            if scenario.surface is not None:
                from twin.surface.voxel import SurfaceInputError

                try:
                    surface_estimates, sensor_metrics["surface"] = estimate_surface(scenario, sim, gt, recorder)
                    estimates.update(surface_estimates)
                except SurfaceInputError as error:
                    sensor_metrics["surface"] = {"error": str(error)}
                    failures.append(f"surface: {error}")
    except BaseException as error:
        if built:
            _save(out_dir, built[0], save_obs)
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        (out_dir / "status").write_text(f"error: {message}\n")
        raise
    wall_s = time.perf_counter() - started
    _save(out_dir, sim, save_obs, gt)
    np.savez_compressed(out_dir / "estimates.npz", **estimates)
    metrics = {
        "gt": motion_metrics(gt),
        **sensor_metrics,
        "run": {"duration_s": scenario.scenario.duration_s, "wall_s": wall_s,
                "realtime_factor": scenario.scenario.duration_s / wall_s, "rerun": rerun,
                "argv": sys.argv, "machine": machine()},
    }
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if failures:
        (out_dir / "status").write_text(f"error: {failures[0]}\n")
        raise PipelineError(failures[0])
    (out_dir / "status").write_text("ok\n")
    return RunResult(out_dir=out_dir, metrics=metrics, gt=gt)
