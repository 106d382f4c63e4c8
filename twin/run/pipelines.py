"""Pipelines in a run: observations in, estimates out, scored into one metrics.json section.

A pipeline is registered with `register_pipeline` (one module plus one registration; the
runner is never edited). The runner builds every registered pipeline whose `enabled(scenario)`
holds; in a parallel run, lets it `prepare` before the phantom is built (optional: start what
takes long to start, a process); lets it `attach` to the sensors before the phantom steps (a
causal pipeline subscribes to a sensor's frames there and may add samplers of its own, such as
a planning channel); `finish`es the causal ones when the stream ends; and after the simulation
calls `run`, which returns the estimates.npz arrays and its metrics section (scored by
twin.scoring against the truth the runner hands it); a pipeline whose `run` reads another's
estimates names it in `reads_pipelines` (in a parallel run the others run at once, on threads).
A pipeline that cannot run on this input raises one of its `input_errors`: the run keeps
everything else, the section holds only the `error`, and the run's status names it. A pipeline's optional `close()` is called once the
pipelines have run, also when the run fails (a process to end).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np

from twin.config import Scenario
from twin.stages import stage, timed

if TYPE_CHECKING:
    from twin.run.runner import Simulation


class Pipeline(Protocol):
    """What the runner needs of a pipeline (see the module docstring)."""

    name: str
    """Its name in estimates (prefix), status lines and the registry."""
    section: str
    """The metrics.json section its scorer writes (merged into a sensor's section of the same name)."""
    consumes: tuple[str, ...]
    """Sensors whose observations it reads."""
    causal: bool
    """Fed frame by frame during the run (True) or run on the finished observations (False)."""
    input_errors: tuple[type[Exception], ...]
    """Errors that mean "this input is not enough": recorded, not raised."""
    # Optional: reads_pipelines, the names of the pipelines whose estimates its `run` reads
    # (it runs after them; the others may run at once in a parallel run).

    def attach(self, sim: Simulation, rng: np.random.Generator) -> list:
        """Before stepping: subscribe to sensors; returns extra samplers to step with them."""

    def finish(self) -> None:
        """Causal pipelines only: after the last frame (flush what is pending). Work in a process
        of its own may go on after it; an optional `wait()` waits for it (`run` does too)."""

    def run(self, sim: Simulation, truth: dict[str, np.ndarray], rng: np.random.Generator,
            recorder) -> tuple[dict[str, np.ndarray], dict]:
        """After the simulation: (estimates.npz arrays, metrics section). `truth` holds the gt
        arrays (twin.groundtruth) in memory, except `skin_vertices_m`, which in a run is a Zarr
        array on disk (read it by time slice; `np.asarray` on it reads a long run's skin whole)."""


PipelineFactory = Callable[[Scenario], "Pipeline | None"]

PIPELINES: dict[str, PipelineFactory] = {}
"""name -> factory(scenario) -> the pipeline, or None where the scenario does not ask for it.
In registration order: the order pipelines run in on one thread and their results are merged
in; in a parallel run those without `reads_pipelines` run at once (twin.run.runner)."""


def register_pipeline(name: str) -> Callable[[PipelineFactory], PipelineFactory]:
    """Decorator: register `factory(scenario) -> Pipeline | None` under `name`."""
    def register(factory: PipelineFactory) -> PipelineFactory:
        if name in PIPELINES:
            raise ValueError(f"pipeline {name!r} is already registered")
        PIPELINES[name] = factory
        return factory
    return register


def unregister_pipeline(name: str) -> None:
    """Remove a registered pipeline (tests that register toy pipelines)."""
    PIPELINES.pop(name, None)


def pipelines_for(scenario: Scenario) -> list[Pipeline]:
    """The registered pipelines that this scenario asks for, in registration order."""
    built = (factory(scenario) for factory in PIPELINES.values())
    return [p for p in built if p is not None]


# -- the X-ray paper's trackers ------------------------------------------------------------

class XrayTrackingPipeline:
    """[tracking]: the X-ray trackers on the finished X-ray sequence (twin.tracking). The
    trackers see the images, the geometry and the tumor's true position in the first pair
    only (the paper's known initial position); twin.scoring compares them with the truth. A
    method that cannot run is a failure with its one-line reason, not a crash."""

    name, section, consumes, causal, input_errors = "tracking", "xray", ("xray",), False, ()

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.estimates: dict[str, np.ndarray] | None = None
        """Its estimates.npz arrays once run (the hybrid loop's X-ray localizations)."""

    def attach(self, sim: Simulation, rng: np.random.Generator) -> list:
        return []

    def run(self, sim: Simulation, truth: dict[str, np.ndarray], rng: np.random.Generator,
            recorder) -> tuple[dict[str, np.ndarray], dict]:
        from twin.scoring import xray_tracking_metrics
        from twin.tracking import InitialTumor, TrackingInputError, TrackingParams, XrayViews, run_method

        cfg, xray = self.scenario.tracking, sim.sensors["xray"].arrays()
        pair = XrayViews(P=xray["P"], source_m=xray["source_m"], image_shape=xray["images"].shape[-2:])
        init = InitialTumor(center_m=xray["gt_center_m"][0], box_px=xray["gt_box_px"][0])
        params = TrackingParams.from_config(cfg)
        T = len(xray["t_s"])
        estimates: dict[str, np.ndarray] = {"xray_t_s": xray["t_s"]}
        timing, errors = {}, {}
        for method, method_rng in zip(cfg.methods, rng.spawn(len(cfg.methods))):
            try:
                with stage(f"tracking.{method}"):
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
        px_at_iso_m = float(xray["pitch_m"]) * self.scenario.xray.sad_mm / self.scenario.xray.sdd_mm
        metrics = xray_tracking_metrics(estimates, list(cfg.methods), xray["gt_center_m"], xray["gt_uv_px"],
                                        px_at_iso_m, timing)
        for method, message in errors.items():
            metrics[method]["error"] = message
        self.estimates = estimates
        return estimates, metrics


@register_pipeline("tracking")
def _tracking(scenario: Scenario) -> XrayTrackingPipeline | None:
    return XrayTrackingPipeline(scenario) if scenario.tracking is not None else None


# -- the surface paper's surrogate -------------------------------------------------------

class PlanningSampler:
    """Planning labels for the surface correlation model: the tumor center measured over the
    training part of the run (a planning 4D image or fluoroscopy with fiducials; the surface
    paper knew its phantom's tumor motion over the first half), at 30 Hz, with Gaussian noise
    of `labels_noise_mm` per axis. Nothing after the training part is measured."""

    RATE_HZ = 30.0
    stage = "surface.planning"

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        cfg = scenario.surface
        duration = scenario.scenario.duration_s
        # to the end of the training part, plus a margin for the frames' jitter
        end = min(duration, cfg.train_fraction * duration + 0.2)
        self.t_s = np.arange(0.0, end + 1e-9, 1.0 / self.RATE_HZ)
        self.center_m = np.full((len(self.t_s), 3), np.nan)
        self._sigma_m, self._rng = cfg.labels_noise_mm / 1000.0, rng

    def take(self, index: int, state) -> None:
        noise = self._rng.normal(0.0, self._sigma_m, 3) if self._sigma_m > 0 else 0.0
        self.center_m[index] = state.tumor_center_m + noise


class SurfacePipeline:
    """[surface]: the surface paper's pipeline (twin.surface). Causal front end (stages 1-9)
    fed with each Kinect frame as it is captured; after the run, stages 10-14 on its voxel
    models with the planning labels, scored against the exact tumor center."""

    name, section, consumes, causal = "surface", "surface", ("kinect", "markers"), True

    def __init__(self, scenario: Scenario):
        from twin.surface.voxel import SurfaceInputError

        self.scenario = scenario
        self.input_errors = (SurfaceInputError,)
        self._front = None
        self._process = None
        self._process_ended = False
        self.planning: PlanningSampler | None = None
        self.arrays: dict[str, np.ndarray] | None = None
        """Its estimates.npz arrays once run (the hybrid loop's surface surrogate)."""

    @property
    def front(self):
        """The front end (twin.surface.pipeline.SurfaceFrontEnd); in a parallel run, once `finish`
        has ended its stream, the first read waits for its process to hand it back (`wait`)."""
        self.wait()
        return self._front

    def wait(self) -> None:
        """After `finish`: wait for the front end's process to work through the frames it still
        has and hand the front end back (no-op without one, or once done)."""
        if self._process is not None and self._process_ended:
            with stage("surface.finish"):
                self._front, self._process = self._process.result(), None

    def prepare(self) -> None:
        """In a parallel run, before the phantom is built: start the front end's process (its
        imports, ~2 s, then overlap the build instead of the first frames)."""
        from twin.run.consumer_process import ConsumerProcess

        self._process = ConsumerProcess(None, stage_name="surface.front_end", preload=("twin.surface.pipeline",))

    def attach(self, sim: Simulation, rng: np.random.Generator) -> list:
        from twin.surface.cloud import CloudScene
        from twin.surface.pipeline import FrontEndParams, SurfaceFrontEnd

        kinect = sim.sensors["kinect"]
        scene = CloudScene(world_from_cam=kinect.world_from_cam_est, K=kinect.rig.intrinsics.K,
                           bed_shift_m=sim.bed_shift_m)
        params = FrontEndParams.from_config(self.scenario.surface, self.scenario.kinect.rate_hz)
        if sim.parallel:  # beside the simulation on the other core (the result is the same bit for bit)
            if self._process is None:
                self.prepare()
            self._process.start(SurfaceFrontEnd, scene, params)
            self._process_ended = False
            kinect.consumers.append(timed(self._process.push, "surface.send"))
        else:
            self._front = SurfaceFrontEnd(scene, params)
            kinect.consumers.append(timed(self._front.push, "surface.front_end"))
        self.planning = PlanningSampler(self.scenario, rng)
        return [self.planning]

    def finish(self) -> None:
        if self._process is not None:
            self._process.end()
            self._process_ended = True
        else:
            self._front.finish()

    def close(self) -> None:
        """End the front end's process if its front end was not taken (a run that stopped early)."""
        if self._process is not None:
            self._process.close()
            self._process = None

    def run(self, sim: Simulation, truth: dict[str, np.ndarray], rng: np.random.Generator,
            recorder) -> tuple[dict[str, np.ndarray], dict]:
        from twin.scoring import surface_metrics
        from twin.surface import SurfaceParams
        from twin.surface.pipeline import estimate_tumor
        from twin.surface.voxel import SurfaceInputError

        import sklearn.decomposition  # noqa: F401 - stage 10's PCA (~1 s to import), while the front end's process ends
        front = self.front
        if not front.grids:
            reason = front.failed[0][1] if front.failed else "no Kinect frame set was complete"
            raise SurfaceInputError(f"no frame gave a voxel model ({len(front.failed)} failed; first: {reason})")
        markers = sim.sensors.get("markers")
        marker_obs = markers.arrays() if markers is not None else {}
        with stage("surface.estimate"):  # stages 10-14: LLE, correlation
            result = estimate_tumor(np.array(front.t_s), front.grids, self.planning.t_s, self.planning.center_m,
                                    SurfaceParams.from_config(self.scenario.surface), marker_obs.get("t_s"),
                                    marker_obs.get("centers_tracker_m"))
        metrics = surface_metrics(result.arrays, truth["t_s"], truth["tumor_center_m"])
        timing = front.ms_per_frame()
        metrics.update({
            "mode": self.scenario.surface.mode, **result.info,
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
        self.arrays = result.arrays
        return result.arrays, metrics


@register_pipeline("surface")
def _surface(scenario: Scenario) -> SurfacePipeline | None:
    return SurfacePipeline(scenario) if scenario.surface is not None else None


# -- the hybrid correlation loop ---------------------------------------------------------

class OracleLocalizer:
    """The hybrid loop's oracle localization: the true tumor center at t = 0, xray_every_s, ...,
    plus Gaussian noise of oracle_noise_mm per axis (a localizer whose error is known, so that
    the correlation error can be told apart from the localization error)."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        cfg = scenario.hybrid
        self.t_s = np.arange(0.0, scenario.scenario.duration_s + 1e-9, cfg.xray_every_s)
        self.center_m = np.full((len(self.t_s), 3), np.nan)
        self._sigma_m, self._rng = cfg.oracle_noise_mm / 1000.0, rng

    def take(self, index: int, state) -> None:
        noise = self._rng.normal(0.0, self._sigma_m, 3) if self._sigma_m > 0 else 0.0
        self.center_m[index] = state.tumor_center_m + noise


def xray_instants(pair_t_s: np.ndarray, every_s: float, duration_s: float) -> np.ndarray:
    """Indices of the X-ray pairs nearest t = 0, every_s, 2 every_s, ... (each pair once)."""
    targets = np.arange(0.0, duration_s + 1e-9, every_s)
    if not len(pair_t_s):
        return np.zeros(0, int)
    nearest = np.abs(pair_t_s[None, :] - targets[:, None]).argmin(axis=1)
    return np.unique(nearest)


class HybridPipeline:
    """[hybrid]: the Synchrony-style correlation loop (twin.hybrid) on the run's surrogate
    streams (the marker tracker's samples, the surface pipeline's features) and intermittent
    localizations (an X-ray tracker's per-pair estimates, or the oracle); scored against the
    true tumor at every surrogate frame (twin.scoring.hybrid). Runs after the tracking and
    surface pipelines (`reads_pipelines`) and reads their estimates."""

    name, section, consumes, causal = "hybrid", "hybrid", ("markers", "xray", "kinect"), False
    reads_pipelines = ("tracking", "surface")

    def __init__(self, scenario: Scenario):
        from twin.hybrid import HybridInputError

        self.scenario = scenario
        self.input_errors = (HybridInputError,)
        self.oracle: OracleLocalizer | None = None

    def attach(self, sim: Simulation, rng: np.random.Generator) -> list:
        if self.scenario.hybrid.localization != "oracle":
            return []
        self.oracle = OracleLocalizer(self.scenario, rng)
        return [self.oracle]

    def streams(self, sim: Simulation) -> list:
        """The surrogate streams of the finished run (twin.hybrid.Stream), in `surrogate` order."""
        from twin.hybrid import HybridInputError, Stream

        streams = []
        for name in self.scenario.hybrid.streams:
            if name == "markers":
                obs = sim.sensors["markers"].arrays()
                ok = np.isfinite(obs["t_s"])
                centers = obs["centers_tracker_m"][ok]
                streams.append(Stream("markers", obs["t_s"][ok], centers.reshape(len(centers), -1)))
            else:
                surface = sim.pipeline("surface")
                arrays = surface.arrays if surface is not None else None
                if arrays is None:
                    raise HybridInputError("surrogate 'surface' needs the surface pipeline's features, and it gave none")
                values = np.concatenate([arrays["surface_psi"], arrays["surface_volume_m3"][:, None],
                                         arrays["surface_area_m2"][:, None]], axis=1)
                streams.append(Stream("surface", arrays["surface_t_s"], values))
        return streams

    def localizations(self, sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
        """(J,) times, s, and (J, 3) centers, m, world (NaN: lost) of the localizations."""
        from twin.hybrid import HybridInputError

        cfg = self.scenario.hybrid
        if self.oracle is not None:
            return self.oracle.t_s, self.oracle.center_m
        tracking = sim.pipeline("tracking")
        estimates = tracking.estimates if tracking is not None else None
        if estimates is None:
            raise HybridInputError(f"localization = {cfg.localization!r} needs the tracking pipeline's estimates, and it gave none")
        t_s = estimates["xray_t_s"]
        chosen = xray_instants(t_s, cfg.xray_every_s, self.scenario.scenario.duration_s)
        center = estimates[f"xray_{cfg.localization}_center_m"][chosen].copy()
        lost = estimates.get(f"xray_{cfg.localization}_lost")
        if lost is not None:
            center[lost[chosen].astype(bool)] = np.nan
        return t_s[chosen], center

    def run(self, sim: Simulation, truth: dict[str, np.ndarray], rng: np.random.Generator,
            recorder) -> tuple[dict[str, np.ndarray], dict]:
        from twin.hybrid import HybridLoop
        from twin.scoring import hybrid_metrics

        cfg = self.scenario.hybrid
        loc_t_s, loc_center_m = self.localizations(sim)
        result = HybridLoop(cfg).run(self.streams(sim), loc_t_s, loc_center_m)
        metrics = hybrid_metrics(result.arrays, truth["t_s"], truth["tumor_center_m"], cfg.latency_ms / 1000.0,
                                 self.scenario.scenario.duration_s, cfg.dose_per_radiograph_mgy)
        metrics.update({"surrogate": cfg.surrogate, "model": cfg.model, "update": cfg.update,
                        "predictor": cfg.predictor, "localization": cfg.localization,
                        "xray_every_s": cfg.xray_every_s, "latency_ms": cfg.latency_ms, **result.info})
        if recorder is not None:
            recorder.log_hybrid(result.arrays)
        return result.arrays, metrics


@register_pipeline("hybrid")
def _hybrid(scenario: Scenario) -> HybridPipeline | None:
    return HybridPipeline(scenario) if scenario.hybrid is not None else None
