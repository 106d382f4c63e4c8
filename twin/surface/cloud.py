"""The fused thoracoabdominal point cloud: stages 1-5 of the surface paper (seed 000).

"Point Cloud Acquisition System" and "Modeling of Thoracoabdominal Surface With Respiratory
Movement": the two Kinect frames nearest in time are fused into one world cloud with the
calibrated extrinsics (eq. 1-2), denoised (bilateral filter, statistical outlier removal),
finely registered (ICP, eq. 3), segmented (distance and color thresholds) and smoothed
(moving least squares).

Inputs are observations only: `DepthFrame` holds what a Kinect delivers (timestamp, depth,
color), and `CloudScene` what the set-up knows (estimated camera poses from the plate
calibration, intrinsics, the couch's place). Points are world, m (DESIGN.md frames).

Bad input raises `SurfaceInputError` (one line).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from twin.camera import Intrinsics, depth_to_points
from twin.surface.fast_kernels import skin_box, skin_points
from twin.surface.mls_kernel import mls_fit
from twin.surface.voxel import SurfaceInputError


@dataclass(frozen=True)
class DepthFrame:
    """One Kinect frame as the pipeline sees it (no ground-truth channel)."""

    t_s: float
    camera: int
    depth_m: np.ndarray
    """(H, W) float32 z-depth, m, 0 where invalid."""
    color: np.ndarray
    """(H, W, 3) uint8 RGB registered to the depth image."""


@dataclass(frozen=True)
class CloudScene:
    """What the fixed set-up knows: calibrated poses, intrinsics, and where the couch is."""

    world_from_cam: np.ndarray
    """(C, 4, 4) ESTIMATED camera poses (plate calibration, eq. 1-2)."""
    K: np.ndarray
    """(3, 3) depth intrinsics (shared by the units)."""
    bed_shift_m: np.ndarray
    """(3,) bed frame = world + bed_shift_m: the couch top is the bed frame's z = 0."""

    def __post_init__(self) -> None:
        poses = np.asarray(self.world_from_cam, float)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise SurfaceInputError(f"world_from_cam must be (C, 4, 4) camera poses, got shape {poses.shape}")
        bad = [c for c in range(len(poses)) if not np.all(np.isfinite(poses[c]))]
        if bad:
            raise SurfaceInputError(f"camera {bad[0]} has no calibrated pose (NaN); the surface pipeline needs "
                                    "every unit calibrated")
        object.__setattr__(self, "world_from_cam", poses)


@dataclass(frozen=True)
class Cloud:
    """A world point cloud with what each point came from."""

    points_m: np.ndarray
    """(N, 3) world, m."""
    colors: np.ndarray
    """(N, 3) uint8 RGB."""
    camera: np.ndarray
    """(N,) int unit index."""
    normals: np.ndarray | None = None
    """(N, 3) unit normals facing the camera that saw the point, once estimated."""

    def __len__(self) -> int:
        return len(self.points_m)

    def select(self, keep: np.ndarray) -> Cloud:
        return Cloud(self.points_m[keep], self.colors[keep], self.camera[keep],
                     None if self.normals is None else self.normals[keep])


# --- stage 1: approximate synchronization and fusion (eq. 1-2) ----------------------------------

class FrameSynchronizer:
    """Stage 1, approximate synchronization: each frame of unit 0 is paired with the other
    units' frames nearest to it in time ("simultaneous frames of different cameras were fused
    into one frame"; the paper's units run on two computers, so only approximately).

    Streaming: `push` frames in arrival order; a unit-0 frame is released once every other
    unit has delivered a frame at or after it (then its nearest frame is known), or at
    `flush`. A set whose skew exceeds `max_skew_s` (a dropped frame) is not fused and is
    counted in `n_dropped`.
    """

    def __init__(self, n_cameras: int, max_skew_s: float = 1.0 / 60.0):
        if n_cameras < 1:
            raise SurfaceInputError(f"n_cameras must be >= 1, got {n_cameras}")
        self.n_cameras, self.max_skew_s = n_cameras, max_skew_s
        self._pending: list[DepthFrame] = []
        self._recent: list[list[DepthFrame]] = [[] for _ in range(n_cameras)]
        self.n_dropped = 0

    def push(self, frame: DepthFrame) -> list[tuple[DepthFrame, ...]]:
        """Add one frame; returns the frame sets that became complete (time order)."""
        if not 0 <= frame.camera < self.n_cameras:
            raise SurfaceInputError(f"frame from camera {frame.camera}; the rig has units 0..{self.n_cameras - 1}")
        if frame.camera == 0:
            self._pending.append(frame)
        else:
            recent = self._recent[frame.camera]
            recent.append(frame)
            del recent[:-3]  # the nearest frame to a pending one is among the last few
        return self._release(final=False)

    def flush(self) -> list[tuple[DepthFrame, ...]]:
        """The sets still pending at the end of the stream."""
        return self._release(final=True)

    def _release(self, final: bool) -> list[tuple[DepthFrame, ...]]:
        done = []
        while self._pending:
            ref = self._pending[0]
            others = self._recent[1:]
            if not final and not all(r and r[-1].t_s >= ref.t_s for r in others):
                break
            self._pending.pop(0)
            chosen = [min(r, key=lambda f: abs(f.t_s - ref.t_s)) if r else None for r in others]
            if any(f is None or abs(f.t_s - ref.t_s) > self.max_skew_s for f in chosen):
                self.n_dropped += 1
                continue
            done.append((ref, *chosen))
        return done


def frame_set_time_s(frames: Sequence[DepthFrame]) -> float:
    """Timestamp of a fused frame: the mean of its frames' timestamps."""
    return float(np.mean([f.t_s for f in frames]))


# --- stage 2: denoising ----------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class DenoiseParams:
    """Stage 2 settings."""

    bilateral_kernel_px: int = 5
    """Bilateral window, px (odd)."""
    bilateral_depth_sigma_m: float = 0.01
    """Range sigma, m: pixels further apart in depth barely mix, so edges (and the 0 of invalid
    pixels) are kept."""
    bilateral_space_sigma_px: float = 2.0
    """Spatial sigma, px."""
    outlier_neighbors: int = 20
    """Statistical outlier removal: neighbours whose mean distance is compared."""
    outlier_std_ratio: float = 2.0
    """A point is an outlier when its mean neighbour distance exceeds mean + ratio x std."""


def bilateral_depth(depth_m: np.ndarray, params: DenoiseParams = DenoiseParams()) -> np.ndarray:
    """Stage 2a: bilateral filter of a depth image (Tomasi & Manduchi 1998; Open3D
    `t.geometry.Image.filter_bilateral` on float32 metres). Invalid pixels stay 0: their
    depth differs from any valid one by far more than the range sigma."""
    depth = np.ascontiguousarray(depth_m, np.float32)
    if depth.ndim != 2:
        raise SurfaceInputError(f"depth image must be (H, W), got shape {depth.shape}")
    image = o3d.t.geometry.Image(o3d.core.Tensor(depth))
    out = image.filter_bilateral(kernel_size=params.bilateral_kernel_px, value_sigma=params.bilateral_depth_sigma_m,
                                 dist_sigma=params.bilateral_space_sigma_px).as_tensor().numpy().reshape(depth.shape)
    out[depth == 0] = 0.0
    return out


def _legacy(points_m: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points_m, np.float64)))


def remove_outliers(cloud: Cloud, params: DenoiseParams = DenoiseParams()) -> Cloud:
    """Stage 2b: statistical outlier removal (the paper's "statistical filtering", Moore 1978;
    Open3D `remove_statistical_outlier`)."""
    if len(cloud) <= params.outlier_neighbors:
        return cloud
    _, kept = _legacy(cloud.points_m).remove_statistical_outlier(params.outlier_neighbors, params.outlier_std_ratio)
    return cloud.select(np.asarray(kept, np.int64))


def fuse(frames: Sequence[DepthFrame], scene: CloudScene, params: DenoiseParams = DenoiseParams(),
         cam_correction: np.ndarray | None = None) -> Cloud:
    """Stages 1-2a: the frames' bilateral-filtered depth back-projected to one world cloud with
    the estimated poses (eq. 1-2), each unit's points corrected by `cam_correction[c]` (4, 4)
    world-from-world (stage 3's ICP) when given."""
    points, colors, cams = [], [], []
    for f in frames:
        if not 0 <= f.camera < len(scene.world_from_cam):
            raise SurfaceInputError(f"frame from camera {f.camera}; the scene has {len(scene.world_from_cam)} poses")
        pose = scene.world_from_cam[f.camera]
        if cam_correction is not None:
            pose = cam_correction[f.camera] @ pose
        intrinsics = Intrinsics.from_matrix(scene.K, f.depth_m.shape)
        p, vu = depth_to_points(bilateral_depth(f.depth_m, params), intrinsics, pose)
        points.append(p)
        colors.append(f.color[vu[:, 0], vu[:, 1]])
        cams.append(np.full(len(p), f.camera))
    if not points or sum(len(p) for p in points) == 0:
        raise SurfaceInputError("the fused frame has no valid depth pixel (missing camera data); "
                                "each unit must deliver a depth image")
    return Cloud(np.concatenate(points), np.concatenate(colors), np.concatenate(cams))


# --- stage 3: fine registration ------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class ICPParams:
    """Stage 3 settings."""

    mode: str = "once"
    """"once": registered on the first fused frame and reused (the units are fixed); "per_frame":
    every frame; "off": calibration only."""
    max_correspondence_m: float = 0.01
    """Pairs further apart are not matched."""
    downsample_m: float = 0.005
    """Voxel size the clouds are thinned to before ICP."""
    max_iterations: int = 30

    def __post_init__(self) -> None:
        if self.mode not in ("once", "per_frame", "off"):
            raise SurfaceInputError(f"icp mode {self.mode!r} is unknown; allowed: once, per_frame, off")


def register_icp(source_m: np.ndarray, target_m: np.ndarray, params: ICPParams = ICPParams()) -> np.ndarray:
    """Stage 3, eq. 3: the rigid (4, 4) world-from-world transform that moves the source cloud
    onto the target, point-to-plane ICP (Open3D legacy `registration_icp`; eq. 3 is the
    point-to-point error, point-to-plane converges in fewer iterations on a smooth body
    surface to the same minimum for exact overlap; the tensor `t.pipelines` ICP is slower
    here: experiments/results/notes/surface_front_end.md). Starts at the identity: the
    calibration is already close."""
    src = _legacy(source_m).voxel_down_sample(params.downsample_m)
    tgt = _legacy(target_m).voxel_down_sample(params.downsample_m)
    if len(src.points) < 10 or len(tgt.points) < 10:
        raise SurfaceInputError(f"ICP needs two overlapping clouds; got {len(src.points)} and {len(tgt.points)} points")
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * params.downsample_m, max_nn=30))
    result = o3d.pipelines.registration.registration_icp(
        src, tgt, params.max_correspondence_m, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=params.max_iterations))
    return np.asarray(result.transformation)


# --- stage 4: segmentation -------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SegmentParams:
    """Stage 4: the thoracoabdominal region by distance and color thresholds (bed frame, m)."""

    min_height_m: float = 0.03
    """Points lower than this above the couch top are couch or its edge."""
    max_height_m: float = 0.5
    half_width_m: float = 0.3
    """|x| from the couch's midline."""
    y_range_m: tuple[float, float] = (-0.35, 0.3)
    """The thoracoabdominal span along the couch (the phantom's torso lies in it)."""
    min_red_chromaticity: float = 0.37
    """r / (r + g + b) of skin (the couch is blue, the markers white: 1/3)."""
    min_red_minus_blue: int = 25


def _skin_colored(rgb: np.ndarray, params: SegmentParams) -> np.ndarray:
    """(...) bool of (..., 3) uint8 RGB: stage 4's color rule (red chromaticity, red over blue)."""
    r, g, b = (rgb[..., k].astype(np.int32) for k in range(3))  # channel by channel: a sum over a
    total = r + g + b                                             # last axis of 3 is numpy's slow path
    return (r >= params.min_red_chromaticity * np.maximum(total, 1)) & (r - b >= params.min_red_minus_blue)


def _in_box(points_m: np.ndarray, scene: CloudScene, params: SegmentParams) -> np.ndarray:
    """(N,) bool: stage 4's distance rule (the thoracoabdominal box over the couch, bed frame)."""
    p = points_m + scene.bed_shift_m
    return ((p[:, 2] >= params.min_height_m) & (p[:, 2] <= params.max_height_m)
            & (np.abs(p[:, 0]) <= params.half_width_m)
            & (p[:, 1] >= params.y_range_m[0]) & (p[:, 1] <= params.y_range_m[1]))


_NOTHING_SEGMENTED = ("segmentation left no point (no skin-colored point in the thoracoabdominal box over "
                      "the couch); check the camera poses and [surface] segmentation thresholds")


def segment(cloud: Cloud, scene: CloudScene, params: SegmentParams = SegmentParams()) -> Cloud:
    """Stage 4: keep the points inside the thoracoabdominal box over the couch (distance
    thresholds) whose color is skin-like (the auxiliary color limit). The paper gives no
    numbers; the box and a red-chromaticity rule are the simplest reading."""
    keep = _in_box(cloud.points_m, scene, params) & _skin_colored(cloud.colors, params)
    if not keep.any():
        raise SurfaceInputError(_NOTHING_SEGMENTED)
    return cloud.select(keep)


def fuse_segmented(frames: Sequence[DepthFrame], scene: CloudScene, denoise: DenoiseParams = DenoiseParams(),
                   params: SegmentParams = SegmentParams(), cam_correction: np.ndarray | None = None) -> Cloud:
    """Stages 1-2a and 4: `segment(fuse(frames, scene, denoise, cam_correction), scene, params)`,
    the same cloud point for point and in the same order (the errors too), in one compiled
    pass per unit over its filtered pixels (twin.surface.fast_kernels.skin_points): the color
    rule is applied to a pixel before it is back-projected and the box after, so only
    skin-colored pixels (~11 % of a default image) become points. Each point depends on its
    pixel alone, so back-projecting fewer changes none; and each filtered depth on its window
    alone, so the filter runs on the box of the skin-colored pixels plus half a window
    (`skin_box`, ~12 % of a default image: 0.3 ms against 1.8 ms a unit)."""
    points, colors, cams = [], [], []
    any_valid = False
    box_min = np.array([0.0, params.y_range_m[0], params.min_height_m])
    box_max = np.array([params.half_width_m, params.y_range_m[1], params.max_height_m])
    for f in frames:
        if not 0 <= f.camera < len(scene.world_from_cam):
            raise SurfaceInputError(f"frame from camera {f.camera}; the scene has {len(scene.world_from_cam)} poses")
        pose = scene.world_from_cam[f.camera]
        if cam_correction is not None:
            pose = cam_correction[f.camera] @ pose
        intrinsics = Intrinsics.from_matrix(scene.K, f.depth_m.shape)
        color = np.ascontiguousarray(f.color, np.uint8)
        rule = float(params.min_red_chromaticity), int(params.min_red_minus_blue)
        v0, v1, u0, u1, valid = skin_box(f.depth_m, color, *rule)
        # The filter on the skin pixels' box and its half window only: a pixel's filtered depth is
        # a function of its window, so the box's pixels are those of the whole image's filter.
        half = denoise.bilateral_kernel_px // 2
        rows = slice(max(v0 - half, 0), min(v1 + half, f.depth_m.shape[0]))
        cols = slice(max(u0 - half, 0), min(u1 + half, f.depth_m.shape[1]))
        # (u - cx) with the crop's origin moved into cx: exact in float64, so the same points
        p, c = skin_points(bilateral_depth(f.depth_m[rows, cols], denoise), np.ascontiguousarray(color[rows, cols]),
                              float(intrinsics.fx_px), float(intrinsics.fy_px), float(intrinsics.cx_px) - cols.start,
                              float(intrinsics.cy_px) - rows.start, np.ascontiguousarray(pose, np.float64),
                              np.asarray(scene.bed_shift_m, np.float64), box_min, box_max, *rule)
        any_valid = any_valid or valid > 0
        points.append(p)
        colors.append(c)
        cams.append(np.full(len(p), f.camera))
    if not any_valid:
        raise SurfaceInputError("the fused frame has no valid depth pixel (missing camera data); "
                                "each unit must deliver a depth image")
    if sum(len(p) for p in points) == 0:
        raise SurfaceInputError(_NOTHING_SEGMENTED)
    return Cloud(np.concatenate(points), np.concatenate(colors), np.concatenate(cams))


# --- stage 5: moving least squares -------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class MLSParams:
    """Stage 5 settings."""

    neighbors: int = 40
    """Points in each local fit: on the 3 mm thinned cloud they reach ~11 mm, several times
    the Kinect's 1-2 mm depth noise (with fewer, the noise tilted some local planes:
    experiments/results/notes/surface_front_end.md)."""
    radius_m: float = 0.015
    """Gaussian weight scale h: w = exp(-d^2 / h^2)."""


def mls_smooth(cloud: Cloud, scene: CloudScene, params: MLSParams = MLSParams()) -> Cloud:
    """Stage 5: moving least squares (Breitkopf et al. 2005): at each point a weighted local
    plane (weighted PCA of its K neighbours), then a weighted quadratic height
    w(u, v) = a + b u + c v + d u^2 + e uv + f v^2 over it; the point moves onto the quadratic
    and its normal is the quadratic's, turned to face the unit that saw it. Open3D has no MLS;
    this is scipy's KD-tree neighbours and a compiled local quadratic fit per point
    (twin.surface.mls_kernel)."""
    p = cloud.points_m
    k = min(params.neighbors, len(p))
    if k < 6:
        raise SurfaceInputError(f"MLS needs at least 6 points for its quadratic fits, got {len(p)}")
    dist, idx = cKDTree(p).query(p, k=k, workers=-1)
    # An ill-conditioned fit (neighbours nearly on a line, at a rim) tilts the quadratic wildly:
    # where its slope exceeds 30 deg from the local plane, the plane's projection is kept.
    moved, normal = mls_fit(np.ascontiguousarray(p, np.float64), idx, dist, params.radius_m,
                            np.tan(np.deg2rad(30.0)))
    to_camera = scene.world_from_cam[cloud.camera, :3, 3] - moved
    normal *= np.where(np.einsum("nd,nd->n", normal, to_camera) < 0, -1.0, 1.0)[:, None]
    return Cloud(moved, cloud.colors, cloud.camera, normal)


# --- stages 1-5 together -----------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class CloudParams:
    """Stages 1-5 settings."""

    denoise: DenoiseParams = field(default_factory=DenoiseParams)
    icp: ICPParams = field(default_factory=ICPParams)
    segment: SegmentParams = field(default_factory=SegmentParams)
    mls: MLSParams = field(default_factory=MLSParams)
    downsample_m: float = 0.003
    """The segmented cloud is thinned to one point per voxel of this size before MLS (the two
    units overlap on the midline, and the later stages cost per point)."""


def icp_correction(frames: Sequence[DepthFrame], scene: CloudScene, params: CloudParams = CloudParams()) -> np.ndarray:
    """Stage 3 for a frame set: (C, 4, 4) corrections that register every unit's cloud onto
    unit 0's (identity for unit 0). As in the paper, ICP runs before segmentation, on the
    whole scene over the couch: the flat couch top pins the rotation about the torso's long
    axis, which the nearly cylindrical torso alone leaves free (on the segmented torso only,
    ICP turned unit 1 far off a close calibration:
    experiments/results/notes/surface_front_end.md)."""
    cloud = fuse(frames, scene, params.denoise)
    p = cloud.points_m + scene.bed_shift_m
    near = ((np.abs(p[:, 0]) <= params.segment.half_width_m + 0.1) & (p[:, 2] > -0.05)
            & (p[:, 1] >= params.segment.y_range_m[0] - 0.1) & (p[:, 1] <= params.segment.y_range_m[1] + 0.1))
    cloud = cloud.select(near)
    correction = np.tile(np.eye(4), (len(scene.world_from_cam), 1, 1))
    target = cloud.points_m[cloud.camera == 0]
    for c in np.unique(cloud.camera):
        if c != 0:
            correction[c] = register_icp(cloud.points_m[cloud.camera == c], target, params.icp)
    return correction


def thin(cloud: Cloud, voxel_m: float) -> Cloud:
    """One point per occupied voxel of edge voxel_m (the first in input order)."""
    keys = np.floor(cloud.points_m / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return cloud.select(np.sort(first))


def surface_cloud(frames: Sequence[DepthFrame], scene: CloudScene, params: CloudParams = CloudParams(),
                  cam_correction: np.ndarray | None = None) -> Cloud:
    """Stages 1-5 for one frame set: fuse (eq. 1-2) with the ICP correction (eq. 3) and the
    bilateral filter, segmentation, thinning, outlier removal, MLS. Returns the smoothed
    thoracoabdominal cloud with outward normals. The paper removes outliers before ICP and
    segmentation; here it runs after them: ICP is computed once (`icp_correction`), and on
    the whole scene the couch's points, which segmentation drops anyway, would be most of
    its cost (experiments/results/notes/surface_front_end.md)."""
    cloud = fuse(frames, scene, params.denoise, cam_correction)
    cloud = segment(cloud, scene, params.segment)
    cloud = remove_outliers(thin(cloud, params.downsample_m), params.denoise)
    return mls_smooth(cloud, scene, params.mls)
