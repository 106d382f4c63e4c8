"""Stream a twin run's ground truth to Rerun; the only module of `twin` that imports rerun.

Entity tree (paths are fixed: tests and later modules rely on them)::

    /__properties/scenario   recording property: resolved scenario, flat dotted keys
    world                    static ViewCoordinates RIGHT_HAND_Z_UP (x left, y superior,
                             z anterior = up; DESIGN.md "Frames and units"), units m
      phantom/<organ>        Mesh3D per organ: skin, lung_left, lung_right, heart,
                             diaphragm, spine, ribs, tumor
      bed                    Mesh3D, all static (only when a bed is given)
      tumor/center           Points3D, one point: GT tumor mass center
      markers                Points3D, skin-marker sphere centers, radius marker_radius_m
    plots
      drivers/abdomen        Scalars, true abdominal driver (0 end-exhale, 1 end-inhale)
      drivers/chest          Scalars, true thoracic driver
      phase                  Scalars, +1 inhale / -1 exhale
      tumor/si_mm            Scalars, tumor center displacement along y, mm
      tumor/ap_mm            Scalars, along z, mm
      tumor/lr_mm            Scalars, along x, mm
      tumor/si_mm_surface    Scalars, the surface pipeline's estimate (eq. 5 on the LLE feature), mm
      tumor/si_mm_marker     Scalars, the marker baseline's estimate, mm
      surface/volume_l       Scalars, V of the voxel model, litres
      surface/area_dm2       Scalars, S of the voxel model, dm^2
      surface/feature        Scalars, the LLE dimension eq. 5 uses
    world/surface/voxels     Points3D, the voxel model's surface voxels, once a second
    world/kinect/<c>/image   Pinhole of Kinect c; depth (EncodedDepthImage, 16-bit mm PNG),
                             color (EncodedImage, JPEG); world/kinect/<c>/points, its cloud
    world/xray/<view>/image  Pinhole of an X-ray view; the image (EncodedImage, JPEG for
                             8 bits, else PNG), gt_center, gt_box, est_<method>

Timelines: `frame` (sequence, the GT frame index) and `sim_time` (duration, s), both set
on every `log_state`; `kinect_<c>_frame` and `xray_frame` on the sensors' frames.

Bounded logging: topology and appearance (triangle indices, normals, albedo, face
rendering, point radii and colors, series styling) are logged once as static in
`log_scene`; `log_state` logs only the moving part of each entity (vertex positions as
float32, point positions, scalars). Vertex positions are never logged as static: static
data shadows temporal data of the same component in Rerun, so the meshes first appear
with the first `log_state`. Normals are those of the scene state; they are not updated
as the meshes deform (a shading approximation only).

Bounded rates and sizes (`[viz]`, twin.config.VizConfig): the skin and tumor meshes and the
Kinect streams at `rate_hz`, the internal organs at `organ_rate_hz`, each stream the first
sample of every 1 / rate interval of sim time (`RateGate`); images are compressed (Kinect
color and 8-bit X-ray as JPEG through Rerun's image compression, Kinect depth as 16-bit mm in
a lossless PNG); a stream switched off in `[viz]` is not logged at all.

Displacements in `plots/tumor/*` are relative to the tumor center of the state given to
`log_scene` (normally the first GT frame).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Literal

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from twin.camera import Intrinsics, depth_to_points
from twin.config import VizConfig
from twin.phantom.lung_trees import TREES
from twin.phantom.state import Mesh, PhantomState

APPLICATION_ID = "twin"
PROPERTY_NAME = "scenario"
"""Recording property (entity `/__properties/scenario`) holding the resolved scenario."""

PHANTOM_PATH = "world/phantom"
BED_PATH = "world/bed"
TUMOR_CENTER_PATH = "world/tumor/center"
MARKERS_PATH = "world/markers"
DRIVER_ABDOMEN_PATH = "plots/drivers/abdomen"
DRIVER_CHEST_PATH = "plots/drivers/chest"
PHASE_PATH = "plots/phase"
TUMOR_SI_PATH = "plots/tumor/si_mm"
TUMOR_AP_PATH = "plots/tumor/ap_mm"
TUMOR_LR_PATH = "plots/tumor/lr_mm"

KINECT_PATH = "world/kinect"
XRAY_PATH = "world/xray"
XRAY_RIG_PATH = "world/xray_rig"
XRAY_RGBA = (120, 200, 255, 255)
XRAY_FRAME_TIMELINE = "xray_frame"
ESTIMATE_RGBA = {"2dr": (0, 200, 255, 255), "3dr": (0, 255, 120, 255), "2dr-layered": (0, 110, 255, 255),
                 "3dr-layered": (0, 170, 60, 255), "of": (255, 140, 0, 255), "phog": (200, 0, 255, 255),
                 "pl1": (255, 60, 140, 255), "template": (255, 255, 255, 255)}

FRAME_TIMELINE = "frame"
SIM_TIME_TIMELINE = "sim_time"

Mode = Literal["save", "spawn", "connect", "none"]

# RGBA albedo per organ; alpha is the mesh opacity (Mesh3D albedo_factor, Rerun 0.41).
ORGAN_RGBA: dict[str, tuple[int, int, int, int]] = {
    "skin": (236, 188, 170, 70),
    "lung_left": (244, 196, 204, 150),
    "lung_right": (244, 196, 204, 150),
    "heart": (170, 40, 50, 255),
    "diaphragm": (200, 120, 90, 200),
    "spine": (240, 236, 222, 255),
    "ribs": (248, 246, 236, 255),
    "sternum": (248, 246, 236, 255),
    "clavicles": (248, 246, 236, 255),
    "scapulae": (240, 236, 222, 255),
    "costal_cartilage": (200, 215, 225, 255),
    "liver": (120, 45, 40, 230),
    "tumor": (230, 20, 20, 255),
}
DEFAULT_ORGAN_RGBA = (180, 180, 180, 255)
BED_RGBA = (70, 80, 95, 255)
TUMOR_CENTER_RGBA = (255, 230, 0, 255)
TUMOR_CENTER_RADIUS_M = 0.003
MARKER_RGBA = (200, 200, 210, 255)
STATE_SERIES_PATHS = (DRIVER_ABDOMEN_PATH, DRIVER_CHEST_PATH, PHASE_PATH, TUMOR_SI_PATH, TUMOR_AP_PATH, TUMOR_LR_PATH)
"""The ground truth's plots, one value per GT frame (`RunRecorder.log_state`)."""

SERIES_BATCH_FRAMES = 50
"""GT frames whose scalars go in one `send_columns` per plot (a second at the default 50 Hz: a
live viewer's plots then trail the 3D view by at most that)."""

SERIES_RGBA: dict[str, tuple[int, int, int, int]] = {
    DRIVER_ABDOMEN_PATH: (31, 119, 180, 255),
    DRIVER_CHEST_PATH: (255, 127, 14, 255),
    PHASE_PATH: (127, 127, 127, 255),
    TUMOR_SI_PATH: (214, 39, 40, 255),
    TUMOR_AP_PATH: (44, 160, 44, 255),
    TUMOR_LR_PATH: (148, 103, 189, 255),
}

M_TO_MM = 1000.0

SENSOR_SEEN_ORGANS = ("skin", "tumor")
"""Organs logged at `[viz] rate_hz` (what the Kinects and the X-ray trackers see); every other
organ of the scene at `[viz] organ_rate_hz`."""
KINECT_POINT_STRIDE_PX = 8
"""The Kinect clouds keep every 8th pixel each way (~3.5k points of the phantom per frame)."""
DEPTH_MM_PER_M = 1000.0
"""Kinect depth goes to the recording as uint16 millimetres, the device's own unit and
resolution (Kinect for Windows SDK 2.0: depth frames are UINT16 millimetres); 0 = no depth."""
PNG_DEPTH_OPTIONS = (cv2.IMWRITE_PNG_COMPRESSION, 3, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
                     cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE)
"""OpenCV's PNG options for the depth images: zlib level 3, each row filtered by its left neighbour
(SUB) and deflated as runs (RLE). A depth image is mostly runs (the background's zeros, smooth
skin): on a default Kinect frame 4.2 ms and 39.2 kB, against 12.2 ms and 40.9 kB with OpenCV's
adaptive filters and default strategy at the same level (experiments/results/notes/run_speed.md)."""

SAVE_FLUSH_TICK_S = 10.0
"""Rerun's batcher flushes a saved recording's chunks every 10 s of wall time (or at 2 MiB,
Rerun's default), not every 0.2 s (Rerun's default tick): each chunk carries ~1.3 kB of
schema, and a run slower than real time would write one per entity and tick, for scalars
logged a few at a time."""


class RateGate:
    """Which samples of a stream a bounded-rate recording keeps: the first at or after each
    multiple of 1 / rate_hz of sim time (so a 30 Hz source at 3 Hz keeps one frame in 10, the
    same ones in every run of the scenario)."""

    def __init__(self, rate_hz: float):
        self.rate_hz = float(rate_hz)
        self._last: dict[str, int] = {}

    def due(self, stream: str, t_s: float) -> bool:
        """True for the first sample of `stream` in its 1 / rate_hz interval; records it."""
        slot = int(np.floor(t_s * self.rate_hz + 1e-9))  # 1e-9: t_s = k / rate in floating point
        if self._last.get(stream) == slot:
            return False
        self._last[stream] = slot
        return True


def depth_png_mm(depth_m: np.ndarray) -> bytes:
    """(H, W) metric depth (0 invalid) as a single-channel 16-bit PNG of millimetres, rounded."""
    mm = np.clip(np.rint(np.nan_to_num(depth_m, nan=0.0) * DEPTH_MM_PER_M), 0, np.iinfo(np.uint16).max)
    ok, png = cv2.imencode(".png", mm.astype(np.uint16), list(PNG_DEPTH_OPTIONS))
    if not ok:
        raise RuntimeError(f"PNG encoding of a {depth_m.shape} depth image failed")
    return png.tobytes()


def _compressed_image(image: np.ndarray, jpeg_quality: int):
    """A uint8 gray or RGB image as JPEG (Rerun's compression); any other as a lossless PNG."""
    if image.dtype == np.uint8 and (image.ndim == 2 or image.shape[-1] == 3):
        encoded = rr.Image(image).compress(jpeg_quality=jpeg_quality)
        if not isinstance(encoded, rr.EncodedImage):  # Rerun logs and returns the raw image on failure
            raise RuntimeError(f"JPEG compression of a {image.shape} {image.dtype} image failed")
        return encoded
    ok, png = cv2.imencode(".png", image[..., ::-1] if image.ndim == 3 else image)
    if not ok:
        raise RuntimeError(f"PNG encoding of a {image.shape} {image.dtype} image failed")
    return rr.EncodedImage(contents=png.tobytes(), media_type="image/png")

# Descriptors built once: logging a bare component batch under a prebuilt descriptor
# costs less than `rr.Mesh3D.from_fields(vertex_positions=...)` (timing in
# experiments/results/notes/sensors_and_recording.md) and writes the same column.
_VERTEX_POSITIONS = rr.Mesh3D.descriptor_vertex_positions()
_POINT_POSITIONS = rr.Points3D.descriptor_positions()


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """Area-weighted unit vertex normals of `mesh`: (V, 3) float32, world.

    Faces are counter-clockwise seen from outside, so the normals point outward.
    """
    v = mesh.vertices_m
    f = mesh.faces
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0.0, length, 1.0)).astype(np.float32)


def _positions(points_m: np.ndarray, descriptor: rr.ComponentDescriptor) -> list[rr.DescribedComponentBatch]:
    """(N, 3) positions, world m, as a float32 partial update of one component."""
    points = np.asarray(points_m, dtype=np.float32).reshape(-1, 3)
    return [rr.components.Position3DBatch(points).described(descriptor)]


def default_blueprint(xray_views: tuple[str, ...] = (), kinect_units: int = 0) -> rrb.Blueprint:
    """What a user wants on first open: the 3D scene (phantom, cameras, X-ray sources, true
    and estimated tumor) on the left; the X-ray views with the true and estimated centers
    and the Kinect depth images in the middle (only the sensors the run has); on the right
    the tumor SI, true against every estimate, the surface features and the drivers."""
    images = [rrb.Spatial2DView(name=f"X-ray {name}", origin=f"{XRAY_PATH}/{name}/image") for name in xray_views]
    images += [rrb.Spatial2DView(name=f"Kinect {c} depth", origin=f"{KINECT_PATH}/{c}/image",
                                 contents=[f"{KINECT_PATH}/{c}/image/depth"]) for c in range(kinect_units)]
    plots = rrb.Vertical(
        rrb.TimeSeriesView(name="Tumor displacement (mm): truth and estimates", origin="plots/tumor"),
        rrb.TimeSeriesView(name="Surface features", origin="plots/surface"),
        rrb.TimeSeriesView(name="Breathing drivers", origin="plots", contents=["plots/drivers/**", PHASE_PATH]),
    )
    columns = [rrb.Spatial3DView(name="Phantom", origin="world", contents="world/**")]
    if images:
        columns.append(rrb.Grid(*images))
    columns.append(plots)
    return rrb.Blueprint(rrb.Horizontal(*columns, column_shares=[2, 2, 1.5][:len(columns)]), collapse_panels=False)


def _property_value(value: object) -> object:
    """A value `rr.AnyValues` keeps: it silently drops None, so None becomes "None"."""
    if value is None:
        return "None"
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        return list(value)
    return str(value)


class RunRecorder:
    """Streams one twin run to Rerun.

    Each recorder owns its own `rr.RecordingStream` (application "twin", recording name
    `run_name`), never the global one, so several recordings in one process do not mix.

    mode: "save" writes `rrd_path` (complete on disk after `close`); "spawn" spawns a
    viewer; "connect" connects to `connect_url` (None = Rerun's default gRPC url);
    "none" makes every method a no-op that never calls Rerun.
    properties: the resolved scenario as flat dotted keys -> values, sent once as the
    recording property "scenario" so that recordings of a sweep can be told apart.
    viz: the rates and streams (`[viz]`; None: VizConfig's defaults).
    """

    def __init__(
        self,
        *,
        run_name: str,
        mode: Mode,
        rrd_path: Path | None = None,
        properties: Mapping[str, object] | None = None,
        connect_url: str | None = None,
        blueprint: rrb.Blueprint | None = None,
        viz: VizConfig | None = None,
    ) -> None:
        if mode not in ("save", "spawn", "connect", "none"):
            raise ValueError(f"mode must be 'save', 'spawn', 'connect' or 'none', got {mode!r}")
        if mode == "save" and rrd_path is None:
            raise ValueError("mode 'save' needs rrd_path")
        if mode != "save" and rrd_path is not None:
            raise ValueError(f"rrd_path is only used with mode 'save', got mode {mode!r}")
        if mode != "connect" and connect_url is not None:
            raise ValueError(f"connect_url is only used with mode 'connect', got mode {mode!r}")
        self.run_name = run_name
        self.mode: Mode = mode
        self.rrd_path = None if rrd_path is None else Path(rrd_path)
        self.viz = VizConfig() if viz is None else viz
        self._gate = RateGate(self.viz.rate_hz)
        self._organ_gate = RateGate(self.viz.organ_rate_hz)
        self._rec: rr.RecordingStream | None = None
        self._organ_vertex_counts: dict[str, int] = {}
        self._tumor_ref_m: np.ndarray | None = None
        self._xray_names: list[str] = []
        self._state_series: list[tuple] = []
        """log_state's scalars not yet sent: (frame, t_s, *one value per STATE_SERIES_PATHS)."""
        self._closed = False
        if mode == "none":
            return

        # A file is read whole, so it is batched for size: fewer, larger chunks (each chunk carries
        # ~1.3 kB of schema); a live viewer keeps Rerun's default low latency.
        rec = rr.RecordingStream(APPLICATION_ID, batcher_config=rr.ChunkBatcherConfig(flush_tick=SAVE_FLUSH_TICK_S)
                                 if mode == "save" else None)
        blueprint = default_blueprint() if blueprint is None else blueprint
        if mode == "save":
            rec.save(self.rrd_path, default_blueprint=blueprint)
        elif mode == "spawn":
            rec.spawn(default_blueprint=blueprint)
        else:
            rec.connect_grpc(connect_url, default_blueprint=blueprint)
        rec.send_recording_name(run_name)
        if properties:
            rec.send_property(
                PROPERTY_NAME,
                rr.AnyValues(**{key: _property_value(v) for key, v in properties.items()}),
            )
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec = rec

    def log_scene(self, state: PhantomState, bed: Mesh | None = None) -> None:
        """Log the static parts of the scene, once, before the first `log_state`.

        Per organ: triangle indices, vertex normals (of `state`), albedo and face
        rendering. The bed, which never moves, is logged entirely static. Also the
        styling of the points and plots, and the tumor reference position for
        `plots/tumor/*`.
        """
        rec = self._live_stream()
        if rec is None:
            return
        if self._organ_vertex_counts:
            raise RuntimeError("log_scene was already called for this recording")
        for name, mesh in state.organs.items():
            if not self._organ_logged(name):
                continue
            rec.log(
                f"{PHANTOM_PATH}/{name}",
                rr.Mesh3D.from_fields(
                    triangle_indices=mesh.faces.astype(np.uint32, copy=False),
                    vertex_normals=vertex_normals(mesh),
                    albedo_factor=ORGAN_RGBA.get(name, DEFAULT_ORGAN_RGBA),
                    face_rendering=rr.components.MeshFaceRendering.Front,
                ),
                static=True,
            )
            self._organ_vertex_counts[name] = mesh.vertices_m.shape[0]
        if bed is not None:
            rec.log(
                BED_PATH,
                rr.Mesh3D(
                    vertex_positions=bed.vertices_m.astype(np.float32),
                    triangle_indices=bed.faces.astype(np.uint32, copy=False),
                    vertex_normals=vertex_normals(bed),
                    albedo_factor=BED_RGBA,
                ),
                static=True,
            )
        rec.log(
            TUMOR_CENTER_PATH,
            rr.Points3D.from_fields(radii=TUMOR_CENTER_RADIUS_M, colors=TUMOR_CENTER_RGBA),
            static=True,
        )
        rec.log(
            MARKERS_PATH,
            rr.Points3D.from_fields(radii=float(state.marker_radius_m), colors=MARKER_RGBA),
            static=True,
        )
        for path, rgba in SERIES_RGBA.items():
            rec.log(path, rr.SeriesLines(colors=rgba, names=path.rsplit("/", 1)[-1]), static=True)
        self._tumor_ref_m = np.array(state.tumor_center_m, dtype=np.float64)

    def log_state(self, frame: int, state: PhantomState) -> None:
        """Log the moving part of the ground truth at GT frame `frame`, time `state.t_s`.

        Raises RuntimeError before `log_scene`, ValueError when an organ's vertex count
        differs from the scene's (topology must not change within a run), KeyError when
        an organ of the scene is missing.
        """
        rec = self._live_stream()
        if rec is None:
            return
        if not self._organ_vertex_counts:
            raise RuntimeError("log_scene must be called before log_state")
        rec.set_time(FRAME_TIMELINE, sequence=frame)
        rec.set_time(SIM_TIME_TIMELINE, duration=state.t_s)
        organs_due = self._organ_gate.due("organs", state.t_s)
        for name, n_vertices in self._organ_vertex_counts.items():
            due = self._gate.due(name, state.t_s) if name in SENSOR_SEEN_ORGANS else organs_due
            if not due:
                continue
            vertices = state.organs[name].vertices_m
            if vertices.shape[0] != n_vertices:
                raise ValueError(
                    f"organ {name!r} has {vertices.shape[0]} vertices at frame {frame}, "
                    f"{n_vertices} in the scene"
                )
            rec.log(f"{PHANTOM_PATH}/{name}", _positions(vertices, _VERTEX_POSITIONS))
        center_m = np.asarray(state.tumor_center_m, dtype=np.float64)
        rec.log(TUMOR_CENTER_PATH, _positions(center_m[None], _POINT_POSITIONS))
        rec.log(MARKERS_PATH, _positions(state.marker_centers_m, _POINT_POSITIONS))
        assert self._tumor_ref_m is not None  # set by log_scene
        lr_mm, si_mm, ap_mm = (center_m - self._tumor_ref_m) * M_TO_MM
        self._state_series.append((frame, state.t_s, state.driver_abdomen, state.driver_chest, float(state.phase),
                                   si_mm, ap_mm, lr_mm))
        if len(self._state_series) >= SERIES_BATCH_FRAMES:
            self._send_state_series()

    def _send_state_series(self) -> None:
        """The ground-truth frames' scalars buffered by `log_state`, one column per plot: the same
        values at the same frames and times as one `log` per frame and plot (0.11 ms a call on the
        2-core machine): log_state took 0.30 ms a frame against 1.12 ms
        (experiments/results/notes/run_speed.md)."""
        if not self._state_series or self._rec is None:
            return
        frames, t_s, *values = (np.array(column) for column in zip(*self._state_series))
        self._state_series = []
        times = [rr.TimeColumn(FRAME_TIMELINE, sequence=frames.astype(np.int64)),
                 rr.TimeColumn(SIM_TIME_TIMELINE, duration=t_s)]
        for path, column in zip(STATE_SERIES_PATHS, values, strict=True):
            self._rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=column.astype(float)))

    def _organ_logged(self, name: str) -> bool:
        """Whether `[viz]` records this organ's mesh at all."""
        if name == "skin":
            return self.viz.skin
        if name.startswith(tuple(f"{tree}_" for tree in TREES)):
            return self.viz.organs and self.viz.lung_trees
        return name in SENSOR_SEEN_ORGANS or self.viz.organs

    def log_xray_geometry(self, views) -> None:
        """Once: each X-ray view as a pinhole at its source (OpenCV axes, image plane at the
        detector), the source point and the detector outline in 3D (world/xray/<view>)."""
        rec = self._live_stream()
        if rec is None:
            return
        for view in views:
            path = f"{XRAY_PATH}/{view.name}"
            H, W = view.size_px
            rec.log(path, rr.Transform3D(translation=view.source_m, mat3x3=view.world_from_cam[:3, :3]), static=True)
            rec.log(path, rr.Pinhole(image_from_camera=view.K, resolution=[W, H], camera_xyz=rr.ViewCoordinates.RDF,
                                     image_plane_distance=view.sdd_m), static=True)
            corners = np.asarray(view.detector_corners_m, dtype=np.float32)
            rig = f"{XRAY_RIG_PATH}/{view.name}"  # 3D parts: not under the pinhole (its children are 2D)
            rec.log(f"{rig}/detector", rr.LineStrips3D([np.r_[corners, corners[:1]]], colors=XRAY_RGBA), static=True)
            rec.log(f"{rig}/source", rr.Points3D([view.source_m], radii=0.01, colors=XRAY_RGBA), static=True)
        self._xray_names = [view.name for view in views]

    def log_xray(self, index: int, frame, truth) -> None:
        """One X-ray pair on its own frame: each view's image (compressed, `[viz] xray_images`)
        with the GT center and box."""
        rec = self._live_stream()
        if rec is None:
            return
        rec.set_time(XRAY_FRAME_TIMELINE, sequence=index)
        rec.set_time(SIM_TIME_TIMELINE, duration=frame.t_s)
        for k, name in enumerate(self._xray_names):
            path = f"{XRAY_PATH}/{name}/image"
            if self.viz.xray_images:
                rec.log(path, _compressed_image(np.asarray(frame.images[k]), self.viz.jpeg_quality))
            rec.log(f"{path}/gt_center", rr.Points2D([truth.uv_px[k]], radii=2.0, colors=TUMOR_CENTER_RGBA))
            rec.log(f"{path}/gt_box", rr.Boxes2D(array=truth.box_px[k], array_format=rr.Box2DFormat.XYXY,
                                                 colors=TUMOR_CENTER_RGBA))

    def log_kinect_rig(self, world_from_cam_true: np.ndarray, world_from_cam_est: np.ndarray, K: np.ndarray,
                       resolution: tuple[int, int]) -> None:
        """Once: each Kinect as a pinhole at its calibrated pose (world/kinect/<c>, where its
        images and point cloud go) and its true pose as axes (world/kinect_true/<c>)."""
        rec = self._live_stream()
        if rec is None:
            return
        for c, (true, est) in enumerate(zip(world_from_cam_true, world_from_cam_est)):
            pose = est if np.all(np.isfinite(est)) else true
            rec.log(f"{KINECT_PATH}/{c}", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]), static=True)
            rec.log(f"{KINECT_PATH}/{c}/image", rr.Pinhole(image_from_camera=K, resolution=list(resolution),
                                                           camera_xyz=rr.ViewCoordinates.RDF,
                                                           image_plane_distance=0.3), static=True)
            rec.log(f"world/kinect_true/{c}", rr.Transform3D(translation=true[:3, 3], mat3x3=true[:3, :3]),
                    static=True)
            rec.log(f"world/kinect_true/{c}", rr.TransformAxes3D(0.1), static=True)

    def log_kinect(self, camera: int, index: int, frame, K: np.ndarray, world_from_cam_est: np.ndarray) -> None:
        """A Kinect frame (call it with every frame: those of `[viz] rate_hz` per unit are kept)
        on the unit's own timeline (kinect_<c>_frame): depth (16-bit mm PNG), color (JPEG), and
        its point cloud in the camera frame (placed in the world by the calibrated pose), each
        as `[viz]` switches it."""
        rec = self._live_stream()
        viz = self.viz
        if rec is None or not (viz.kinect_depth or viz.kinect_color or viz.kinect_points):
            return
        if not self._gate.due(f"kinect_{camera}", frame.t_s):
            return
        rec.set_time(f"kinect_{camera}_frame", sequence=index)
        rec.set_time(SIM_TIME_TIMELINE, duration=frame.t_s)
        path = f"{KINECT_PATH}/{camera}"
        if viz.kinect_depth:
            rec.log(f"{path}/image/depth", rr.EncodedDepthImage(blob=depth_png_mm(frame.depth_m), media_type="image/png",
                                                                meter=DEPTH_MM_PER_M))
        if viz.kinect_color:
            rec.log(f"{path}/image/color", _compressed_image(frame.color, viz.jpeg_quality))
        if viz.kinect_points:
            stride = np.zeros(frame.depth_m.shape, bool)
            stride[::KINECT_POINT_STRIDE_PX, ::KINECT_POINT_STRIDE_PX] = True
            points, vu = depth_to_points(frame.depth_m, Intrinsics.from_matrix(K, frame.depth_m.shape), mask=stride)
            rec.log(f"{path}/points", rr.Points3D(points.astype(np.float32), radii=0.003,
                                                  colors=frame.color[vu[:, 0], vu[:, 1]]))

    def log_xray_estimates(self, method: str, uv_px: np.ndarray, center_m: np.ndarray, lost: np.ndarray,
                           t_s: np.ndarray) -> None:
        """A tracker's estimates on the X-ray frames: its center in each view
        (world/xray/<view>/image/est_<method>) and in 3D (world/tumor/est_<method>); lost
        frames are left out."""
        rec = self._live_stream()
        if rec is None:
            return
        color = ESTIMATE_RGBA.get(method, (255, 255, 255, 255))
        for k in np.flatnonzero(~np.asarray(lost, bool) & np.all(np.isfinite(center_m), axis=1)):
            rec.set_time(XRAY_FRAME_TIMELINE, sequence=int(k))
            rec.set_time(SIM_TIME_TIMELINE, duration=float(t_s[k]))
            for v, name in enumerate(self._xray_names):
                rec.log(f"{XRAY_PATH}/{name}/image/est_{method}", rr.Points2D([uv_px[k, v]], radii=2.0, colors=color))
            rec.log(f"world/tumor/est_{method}", rr.Points3D([center_m[k]], radii=0.002, colors=color))

    def log_surface(self, arrays: Mapping[str, np.ndarray], grids) -> None:
        """The surface pipeline: its features and tumor SI estimates on the surface frames
        (sent as columns, one call each), and the voxel model's outer voxels once a second
        (`[viz] voxels`)."""
        rec = self._live_stream()
        if rec is None:
            return
        t = np.asarray(arrays["surface_t_s"], float)
        times = [rr.TimeColumn(SIM_TIME_TIMELINE, duration=t)]
        ref = self._tumor_ref_m[1] if self._tumor_ref_m is not None else 0.0
        series = {"plots/surface/volume_l": arrays["surface_volume_m3"] * 1e3,
                  "plots/surface/area_dm2": arrays["surface_area_m2"] * 1e2,
                  "plots/surface/feature": arrays["surface_surrogate"],
                  f"{TUMOR_SI_PATH}_surface": (arrays["surface_tumor_center_m"][:, 1] - ref) * M_TO_MM}
        if "marker_tumor_center_m" in arrays:
            series[f"{TUMOR_SI_PATH}_marker"] = (arrays["marker_tumor_center_m"][:, 1] - ref) * M_TO_MM
        for path, values in series.items():
            rec.send_columns(path, indexes=times, columns=rr.Scalars.columns(scalars=np.asarray(values, float)))
        rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else 1.0
        for k in range(0, len(grids) if self.viz.voxels else 0, max(1, round(rate))):
            g = grids[k]
            p = np.pad(g.occupancy, 1)
            inner = (p[:-2, 1:-1, 1:-1] & p[2:, 1:-1, 1:-1] & p[1:-1, :-2, 1:-1] & p[1:-1, 2:, 1:-1]
                     & p[1:-1, 1:-1, :-2] & p[1:-1, 1:-1, 2:])
            shell = g.occupancy & ~inner
            centers = (np.argwhere(shell) + g.index_min + 0.5) * g.voxel_m
            rec.set_time(SIM_TIME_TIMELINE, duration=float(t[k]))
            rec.log("world/surface/voxels", rr.Points3D(centers.astype(np.float32), radii=g.voxel_m / 2,
                                                        colors=(230, 160, 120, 255)))

    def log_hybrid(self, arrays: Mapping[str, np.ndarray]) -> None:
        """The hybrid loop: its tumor SI estimate at every surrogate frame and its latency
        prediction at the time it is for (beside the true SI of log_state, plots/tumor/si_mm),
        the localizations as points at their instants, and the correlation residual there
        (|model - localization|, mm); sent as columns."""
        rec = self._live_stream()
        if rec is None:
            return
        ref = self._tumor_ref_m[1] if self._tumor_ref_m is not None else 0.0
        t = np.asarray(arrays["hybrid_t_s"], float)
        latency_s = float(arrays.get("hybrid_latency_s", 0.0))
        lines = {f"{TUMOR_SI_PATH}_hybrid": (t, arrays["hybrid_center_m"][:, 1]),
                 f"{TUMOR_SI_PATH}_hybrid_predicted": (t + latency_s, arrays["hybrid_predicted_center_m"][:, 1])}
        for path, (times, si_m) in lines.items():
            ok = np.isfinite(si_m)
            rec.send_columns(path, indexes=[rr.TimeColumn(SIM_TIME_TIMELINE, duration=times[ok])],
                             columns=rr.Scalars.columns(scalars=(si_m[ok] - ref) * M_TO_MM))
        xt = np.asarray(arrays["hybrid_xray_t_s"], float)
        xs = np.asarray(arrays["hybrid_xray_center_m"], float)[:, 1]
        ok = np.isfinite(xs)
        rec.log(f"{TUMOR_SI_PATH}_xray", rr.SeriesPoints(colors=(255, 255, 255, 255), markers="cross",
                                                          marker_sizes=4.0), static=True)
        rec.send_columns(f"{TUMOR_SI_PATH}_xray", indexes=[rr.TimeColumn(SIM_TIME_TIMELINE, duration=xt[ok])],
                         columns=rr.Scalars.columns(scalars=(xs[ok] - ref) * M_TO_MM))
        residual_mm = np.linalg.norm(np.asarray(arrays["hybrid_xray_residual_m"], float), axis=1) * M_TO_MM
        ok = np.isfinite(residual_mm)
        rec.log("plots/tumor/hybrid_residual_mm", rr.SeriesPoints(markers="diamond", marker_sizes=4.0), static=True)
        rec.send_columns("plots/tumor/hybrid_residual_mm", indexes=[rr.TimeColumn(SIM_TIME_TIMELINE, duration=xt[ok])],
                         columns=rr.Scalars.columns(scalars=residual_mm[ok]))

    def close(self) -> None:
        """Flush and finish the recording; with mode "save" the .rrd is then complete.

        Idempotent; logging after it raises RuntimeError.
        """
        self._closed = True
        rec = self._rec
        if rec is None:
            return
        self._send_state_series()
        self._rec = None
        rec.flush()
        rec.disconnect()

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _live_stream(self) -> rr.RecordingStream | None:
        """The stream to log to (None in mode "none"); raises once closed."""
        if self._closed:
            raise RuntimeError(f"recording {self.run_name!r} is closed")
        return self._rec
