"""One run of a scenario: simulate, record ground truth, run the pipelines, write the run folder.

The sensors come from twin.run.sensors.SENSORS and the pipelines from the registry in
twin.run.pipelines: nothing here names either.

The run folder (twin.run.folder): a run whose simulation finished but one pipeline could not
(e.g. the surface pipeline on a sequence too short for LLE) keeps everything else,
metrics.json included, with that section holding only its `error`; its status is
"error: <pipeline>: ..." and `run_scenario` raises `PipelineError` after writing. A run that
failed before keeps what it computed, but has no metrics.json.
"""

from __future__ import annotations

import sys
import time
from concurrent import futures
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from twin.blas import one_thread_per_library
from twin.config import Scenario, flat_parameters
from twin.groundtruth import open_gt, open_gt_store
from twin.phantom import Phantom, PhantomState, check_motion
from twin.provenance import machine
from twin.run.folder import RunFolder, error_line
from twin.run.pipelines import pipelines_for
from twin.scoring import motion_metrics
from twin.stages import CLOCK, TimedCalls, stage
from twin.store import CHUNK_BYTES, NPZ_BUDGET_BYTES, ChunkedWriter, open_store, read_all
from twin.run.sensors import CROSS_CALIBRATION_STREAM, PLANNING_STREAM, SENSOR_STREAMS, SENSORS, sample

RerunMode = Literal["save", "spawn", "connect", "none"]


class PipelineError(RuntimeError):
    """A pipeline failed on a finished simulation; the run folder has everything else."""


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    metrics: dict
    gt_note: str | None = None
    """None when the run wrote gt.npz; else why it did not and how to get it (twin export-gt)."""

    @property
    def gt(self) -> dict[str, object]:
        """The run's ground truth (twin.groundtruth.open_gt: the skin on disk for a store)."""
        return open_gt(self.out_dir)


def _timed_copy(folder: RunFolder, npz_budget_bytes: int):
    with stage("write"):
        return folder.write_npz_copies(npz_budget_bytes)


def _close_pipelines(pipelines: list) -> None:
    for pipeline in pipelines:
        if hasattr(pipeline, "close"):
            pipeline.close()


def default_out_dir(scenario: Scenario) -> Path:
    return Path("runs") / f"{scenario.scenario.name}-{datetime.now():%Y%m%d-%H%M%S}"


class GroundTruthLog:
    """The gt arrays (twin.groundtruth), filled frame by frame at gt_rate_hz, the skin at every
    `skin_every`-th frame; each frame also goes to the Rerun recorder.

    In memory (`arrays()`, readable at any point: a failed run keeps them), or with `store`
    written to that chunked store (twin.store) as frames come, with the gt.npz dtypes, so that
    a run's memory does not grow with its length; `truth()` then reads the store back with the
    skin left on disk.
    """

    stage = "gt"

    def __init__(self, phantom: Phantom, t_s: np.ndarray, recorder=None, skin_every: int = 1,
                 store: ChunkedWriter | None = None):
        self.t_s = t_s
        self.skin_every = skin_every
        self._recorder = recorder
        self._bed = phantom.bed()
        self._static = {"skin_faces": phantom.anatomy.organs["skin"].faces, "skin_region": phantom.skin_region}
        self._n_markers = len(phantom.scenario.markers.landmarks) if phantom.scenario.markers else 0
        self._taken = 0
        self._frames: dict[str, list] = {k: [] for k in (
            "t_s", "tumor_center_m", "tumor_world_from_body", "skin_vertices_m", "marker_centers_m", "phase",
            "driver_chest", "driver_abdomen", "skin_t_s")}
        self.store = store
        if store is not None:
            n_vertices = len(phantom.skin_region)
            layout = {"t_s": ((), np.float64), "tumor_center_m": ((3,), np.float64),
                      "tumor_world_from_body": ((4, 4), np.float64),
                      "marker_centers_m": ((self._n_markers, 3), np.float32), "phase": ((), np.int8),
                      "driver_chest": ((), np.float64), "driver_abdomen": ((), np.float64),
                      "skin_t_s": ((), np.float64), "skin_vertices_m": ((n_vertices, 3), np.float32)}
            self._series = {k: store.series(k, shape, dtype) for k, (shape, dtype) in layout.items()}
            for name, value in self._static.items():
                store.put(name, value)

    def __len__(self) -> int:
        return self._taken

    def take(self, index: int, state: PhantomState) -> None:
        if self._recorder is not None:
            if index == 0:
                self._recorder.log_scene(state, self._bed)
            self._recorder.log_state(index, state)
        row = {"t_s": state.t_s, "tumor_center_m": state.tumor_center_m,
               "tumor_world_from_body": state.tumor_world_from_body, "marker_centers_m": state.marker_centers_m,
               "phase": state.phase, "driver_chest": state.driver_chest, "driver_abdomen": state.driver_abdomen}
        if index % self.skin_every == 0:  # the skin is computed only when read (PhantomState.organs)
            row["skin_t_s"] = state.t_s
            row["skin_vertices_m"] = state.skin.vertices_m.astype(np.float32)
        if self.store is not None:
            for name, value in row.items():
                self._series[name].append(value)
        else:
            for name, value in row.items():
                self._frames[name].append(value)
        self._taken += 1

    def close(self) -> None:
        """Write what the store still buffers (no-op in memory)."""
        if self.store is not None:
            self.store.close()

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array in memory (read from the store when there is one)."""
        if self.store is not None:
            self.store.flush()
            return read_all(open_store(self.store.path))
        out = {k: np.array(v) for k, v in self._frames.items()}
        out["phase"] = out["phase"].astype(np.int8)
        out["marker_centers_m"] = out["marker_centers_m"].reshape(len(self), self._n_markers, 3)
        out["skin_vertices_m"] = out["skin_vertices_m"].reshape(-1, len(self._static["skin_region"]), 3)
        return {**out, **self._static}

    def truth(self) -> dict[str, object]:
        """The arrays for scoring and pipelines: from the store (closed first) with the skin a
        Zarr array read by time slice (twin.groundtruth.open_gt); in memory, `arrays()`."""
        if self.store is None:
            return self.arrays()
        self.close()
        return open_gt_store(self.store.path)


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
    """What one simulation produced: the ground truth, each sensor's sampler and the
    pipelines the scenario asked for (causal ones already fed)."""

    gt: GroundTruthLog
    sensors: dict[str, object]
    bed_shift_m: np.ndarray
    """Translation (3,) from world to the bed frame (twin.phantom.Phantom.bed_shift_m):
    set-up knowledge a pipeline may use (the couch is where the plan put it)."""
    pipelines: list = field(default_factory=list)
    """The scenario's pipelines (twin.run.pipelines), in registration order."""
    parallel: bool = False
    """Whether the run's lanes work beside the phantom's stepping (pipelines may use a process)."""
    sensor_metrics: dict[str, dict] = field(default_factory=dict)
    """Each sensor's metrics.json section (`section` of its sampler), taken before the sensors
    close (the Kinect's scores the cross-calibration by rendering)."""

    def pipeline(self, name: str):
        """The pipeline registered as `name`, or None."""
        return next((p for p in self.pipelines if p.name == name), None)

    def close_pipelines(self) -> None:
        """Close every pipeline that has a `close` (a process still running is ended)."""
        _close_pipelines(self.pipelines)

    @property
    def surface(self):
        """The surface pipeline's front end (twin.surface.pipeline.SurfaceFrontEnd), or None."""
        surface = self.pipeline("surface")
        return surface.front if surface is not None else None


def simulate(scenario: Scenario, recorder=None, progress: bool = False,
             on_start=None, keep_kinect_frames: bool = False, sensors: bool = True,
             gt_store: Path | None = None, obs_dir: Path | None = None,
             chunk_bytes: int = CHUNK_BYTES, parallel: bool | None = None,
             hold_pipelines: bool = False) -> Simulation:
    """Simulate the scenario with every sensor it declares (none with sensors=False: the
    phantom and its ground truth alone) and its causal pipelines attached. `on_start(simulation)`
    is called once all is built, before stepping (a caller may keep it to look at a failed run).

    With `gt_store` the ground truth goes to that chunked store as the run goes, and with
    `obs_dir` each sensor's observations to obs_dir/<sensor>.zarr (the Kinect's frames kept),
    in chunks of about `chunk_bytes` per array (twin.store); otherwise they stay in memory.
    The stores are closed when the simulation ends, also when it fails.

    parallel: the sensors' lanes on threads beside the phantom's stepping (twin.run.sensors.sample)
    and a pipeline's consumer in a process where it has one (twin.run.pipelines; the same results
    bit for bit); None takes the scenario's `scenario.parallel`.

    hold_pipelines: the causal pipelines are finished but neither waited for nor closed (work
    in a process of its own goes on while the caller runs the others: `run_scenario`), and the
    caller closes them (`Simulation.close_pipelines`); by default all is done on return."""
    meta = scenario.scenario
    parallel = meta.parallel if parallel is None else parallel
    setup_started, setup_cpu_started = time.perf_counter(), time.thread_time()
    streams = random_streams(scenario)
    pipelines = pipelines_for(scenario) if sensors else []
    stores: list[ChunkedWriter] = []

    def store(path: Path | None) -> ChunkedWriter | None:
        if path is None:
            return None
        stores.append(ChunkedWriter(path, chunk_bytes))
        return stores[-1]

    try:
        if parallel:  # what takes long to start (a process and its imports) starts beside the phantom's build
            for pipeline in pipelines:
                if hasattr(pipeline, "prepare"):
                    pipeline.prepare()
        with stage("setup.phantom"):
            phantom = Phantom(scenario, streams.phantom)
        sim = Simulation(
            gt=GroundTruthLog(phantom, np.arange(0.0, meta.duration_s + 1e-9, 1.0 / meta.gt_rate_hz), recorder,
                              skin_every=meta.skin_every, store=store(gt_store)),
            sensors={}, bed_shift_m=phantom.bed_shift_m, pipelines=pipelines, parallel=parallel)
        sensor_rngs = streams.sensors.spawn(SENSOR_STREAMS)
        for entry in SENSORS:
            if sensors and getattr(scenario, entry.table) is not None:
                with stage(f"setup.{entry.table}"):
                    sim.sensors[entry.table] = entry.factory(
                        phantom, sensor_rngs[entry.stream], recorder,
                        keep_frames=keep_kinect_frames or obs_dir is not None,
                        store=store(obs_dir / f"{entry.table}.zarr" if obs_dir is not None else None))
        extra: list = []
        for pipeline in sim.pipelines:
            with stage(f"setup.{pipeline.name}"):
                extra += pipeline.attach(sim, sensor_rngs[PLANNING_STREAM])
        for name, sampler in sim.sensors.items():
            link = getattr(sampler, "link", None)
            if link is not None:
                with stage(f"setup.{name}.link"):  # e.g. the Kinect-NDI cross-calibration
                    link(sim.sensors, phantom, sensor_rngs[CROSS_CALIBRATION_STREAM])
        keepers = [s.keeper for s in sim.sensors.values() if hasattr(s, "keeper")]
        CLOCK.add("setup", time.perf_counter() - setup_started,  # phantom, rigs, calibrations
                  time.thread_time() - setup_cpu_started)
        if on_start is not None:
            on_start(sim)
        try:
            sample(phantom, [sim.gt, *sim.sensors.values(), *extra, *keepers], meta.name if progress else None,
                   parallel=parallel)
            for pipeline in sim.pipelines:
                if pipeline.causal:
                    pipeline.finish()
            with stage("sensors.metrics"):  # the Kinect-NDI cross-calibration's scoring renders
                sim.sensor_metrics = {sampler.section: sampler.metrics() for sampler in sim.sensors.values()}
            if not hold_pipelines:
                for pipeline in sim.pipelines:
                    if hasattr(pipeline, "wait"):
                        pipeline.wait()
        finally:
            for sampler in sim.sensors.values():
                if hasattr(sampler, "close"):
                    sampler.close()
    except BaseException:
        hold_pipelines = False   # a failed simulation leaves no pipeline's process behind
        raise
    finally:
        if not hold_pipelines:
            _close_pipelines(pipelines)
        for writer in stores:
            writer.close()
    return sim


def _run_pipelines(sim: Simulation, truth: dict[str, np.ndarray], scenario: Scenario, recorder) -> list[tuple]:
    """Each pipeline's `run` after the simulation, in registration order: ((arrays, section), None),
    or (None, error) for one of its input errors. In a parallel run the pipelines that read no
    other pipeline's estimates (no `reads_pipelines`) run at once, each on a thread (the X-ray
    trackers beside the surface estimate: each has its own copy of the pipelines' stream, so the
    results are the same bit for bit), and the others after them."""
    def one(pipeline) -> tuple:
        try:
            with stage(f"{pipeline.name}.run"):
                return pipeline.run(sim, truth, random_streams(scenario).pipelines, recorder), None
        except pipeline.input_errors as error:
            return None, error

    if not sim.parallel:
        return [one(pipeline) for pipeline in sim.pipelines]
    first = [pipeline for pipeline in sim.pipelines if not getattr(pipeline, "reads_pipelines", ())]
    with futures.ThreadPoolExecutor(max_workers=max(1, len(first)), thread_name_prefix="twin-pipeline") as pool:
        started = {pipeline.name: pool.submit(one, pipeline) for pipeline in first}
        done = {name: job.result() for name, job in started.items()}
    return [done[pipeline.name] if pipeline.name in done else one(pipeline) for pipeline in sim.pipelines]


def run_scenario(scenario: Scenario, out_dir: Path, rerun: RerunMode = "save", progress: bool = False,
                 save_obs: bool = False, chunk_bytes: int = CHUNK_BYTES,
                 npz_budget_bytes: int = NPZ_BUDGET_BYTES, parallel: bool | None = None) -> RunResult:
    """Run the scenario into out_dir (see the module docstring for what is written). The ground
    truth (and with save_obs the observations) go to chunked stores as the run goes; each that
    holds at most npz_budget_bytes is written as its .npz at the end (twin.run.folder). parallel:
    as in `simulate`. Wall time per stage goes to twin.stages (Rerun logging as `rerun`, the
    pipelines' post-run work as `<pipeline>.run`, the run folder's files as `write`)."""
    check_motion(scenario, random_streams(scenario).phantom)  # refused before a run folder exists
    with one_thread_per_library():  # the run's lanes and processes keep the cores busy (twin.blas)
        return _run_into_folder(scenario, out_dir, rerun, progress, save_obs, chunk_bytes, npz_budget_bytes,
                                parallel)


def _run_into_folder(scenario: Scenario, out_dir: Path, rerun: RerunMode, progress: bool, save_obs: bool,
                     chunk_bytes: int, npz_budget_bytes: int, parallel: bool | None) -> RunResult:
    """run_scenario's work, once the scenario's motion is checked."""
    from twin.viz import RunRecorder  # the only Rerun import site

    folder = RunFolder(out_dir)
    folder.start(scenario)
    rrd = folder.recording if rerun == "save" else None
    started = time.perf_counter()
    writer = futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="twin-write")
    copying: futures.Future | None = None
    sim: Simulation | None = None
    try:
        from twin.sensors.xray.geometry import VIEW_NAMES
        from twin.viz import default_blueprint

        blueprint = default_blueprint(xray_views=VIEW_NAMES if scenario.xray is not None else (),
                                      kinect_units=len(scenario.kinect.poses) if scenario.kinect is not None else 0)
        with RunRecorder(run_name=scenario.scenario.name, mode=rerun, rrd_path=rrd,
                         properties=flat_parameters(scenario), blueprint=blueprint,
                         viz=scenario.viz) as rerun_recorder:
            recorder = TimedCalls(rerun_recorder, "rerun")
            sim = simulate(scenario, recorder, progress, gt_store=folder.gt_store,
                           obs_dir=folder.obs_dir if save_obs else None, chunk_bytes=chunk_bytes, parallel=parallel,
                           hold_pipelines=True)  # a pipeline's process finishes while the ones before it run
            sensor_metrics = dict(sim.sensor_metrics)
            estimates: dict[str, np.ndarray] = {}
            truth = sim.gt.truth()
            # gt.npz (zlib, which leaves the interpreter lock) is written from the closed store
            # while the pipelines read it; the store is removed once both are done.
            copying = writer.submit(_timed_copy, folder, npz_budget_bytes)
            failures: list[str] = []
            for pipeline, (result, error) in zip(sim.pipelines, _run_pipelines(sim, truth, scenario, recorder)):
                if error is not None:
                    sensor_metrics[pipeline.section] = {"error": str(error)}
                    failures.append(f"{pipeline.name}: {error}")
                    continue
                arrays, section = result
                estimates.update(arrays)
                sensor_metrics.setdefault(pipeline.section, {}).update(section)
            sim.close_pipelines()
            gt_metrics = motion_metrics(truth)
            del truth  # the store may be turned into gt.npz and removed below
            kept = copying.result()
    except BaseException as error:
        if sim is not None:
            sim.close_pipelines()
        if copying is not None:
            futures.wait([copying])
        if copying is not None and copying.exception() is None:
            folder.remove_copied_stores()
        else:
            folder.keep_truth_and_observations(npz_budget_bytes)
        folder.finish(f"error: {error_line(error)}")
        raise
    finally:
        writer.shutdown(wait=True)
    wall_s = time.perf_counter() - started
    with stage("write"):
        folder.remove_copied_stores()
    metrics = {
        "gt": gt_metrics,
        **sensor_metrics,
        "run": {"duration_s": scenario.scenario.duration_s, "wall_s": wall_s,
                "realtime_factor": scenario.scenario.duration_s / wall_s, "rerun": rerun,
                "parallel": sim.parallel, "argv": sys.argv, "machine": machine()},
    }
    if kept.gt_note is not None:
        metrics["run"]["gt"] = kept.gt_note
    with stage("write"):
        folder.save_results(estimates, metrics)
    if failures:
        folder.finish(f"error: {failures[0]}")
        raise PipelineError(failures[0])
    folder.finish("ok")
    return RunResult(out_dir=out_dir, metrics=metrics, gt_note=kept.gt_note)
