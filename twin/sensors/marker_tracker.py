"""An NDI Polaris-like optical tracker of the skin markers, and its cross-calibration with the Kinects.

Tracker (the surface paper's NDI Polaris Spectra, 0.25 mm RMS): it reports the center of
each passive marker sphere at 60 Hz in its own frame, a rigid transform of the world that
the pipelines do not know. A marker whose line of sight from the tracker is blocked by
the body or the couch, or that is outside the tracker's range, is NaN in that sample.
The clean sample is exact (ground truth mapped to the tracker frame); `corrupt` adds the
measurement noise with an explicit Generator.

Tracker frame: x right, y down, z along the tracker's line of sight (camera-like), m.

Cross-calibration (the paper, "Comparison of Marker Position Obtained by Point Cloud and
NDI Method"): three markers are placed on the chest five times; for each placement the
Kinect pair and the tracker record together. Marker pixels are segmented in the Kinect
color images (chromaticity), back-projected with the ESTIMATED extrinsics into one cloud,
clustered, and a sphere of the known radius is fitted to each cluster (least squares);
the fitted centers B and the tracker's centers A give A = R B + T (Kabsch / Umeyama
without scale, over all placements). `capture_cross_calibration` maps the cloud-fitted
centers of the run's own markers at a few breathing states through (R, T), beside the
tracker's samples of the same states; twin.scoring.calibration measures their distance to
the tracker's measurement (the paper's Fig. 9 error) and to the exact centers in the
tracker frame (ground truth).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated

import numpy as np
from pydantic import Field, model_validator

from twin.camera import depth_to_points
from twin.geometry import kabsch, transform_points
from twin.schema import Frozen
from twin.sensors.kinect import LookAt

if TYPE_CHECKING:  # twin.phantom imports twin.config, which imports MarkerTrackerConfig
    from twin.phantom.state import Mesh, PhantomState
    from twin.sensors.kinect import KinectFrame, KinectRig

# --- configuration (to merge into [markers]) ---------------------------------------------------

Vec3 = tuple[float, float, float]


class MarkerTrackerConfig(Frozen):
    """The optical marker tracker; its keys belong in the scenario's [markers] table (twin.config's
    MarkersConfig can subclass this to add landmarks and diameter_mm)."""

    noise_mm: Annotated[float, Field(ge=0.0, le=5.0)] = 0.25
    """RMS 3D error of one marker position, mm (NDI Polaris Spectra: 0.25 mm RMS); 0 is noise-free."""
    rate_hz: Annotated[float, Field(gt=0.0, le=60.0)] = 60.0
    """Sample rate, Hz (NDI Polaris Spectra: up to 60 Hz)."""
    tracker_eye_mm: Vec3 = (0.0, -1500.0, 1000.0)
    """Position of the tracker, bed frame, mm (default: on a stand beyond the patient's feet, 1 m up)."""
    tracker_target_mm: Vec3 = (0.0, -50.0, 150.0)
    """Point the tracker is aimed at, bed frame, mm (the middle of the anterior surface)."""

    @model_validator(mode="after")
    def _eye_is_not_target(self) -> MarkerTrackerConfig:
        if np.linalg.norm(np.subtract(self.tracker_target_mm, self.tracker_eye_mm)) < 1.0:
            raise ValueError("tracker_target_mm must differ from tracker_eye_mm")
        return self


TRACKER_RANGE_M = (0.95, 3.0)
"""Distances from the tracker at which markers are measured, m (NDI Polaris Spectra measurement
volume: from 950 mm, extended pyramid to 3000 mm; its lateral limits are not modeled)."""

MARKER_COLOR_SPREAD = 0.12
"""Marker pixels in the color image: (max - min) / max of R, G, B below this (the light-gray
spheres are achromatic at any shading; skin is about 0.33, the couch about 0.64)."""

MARKER_MIN_LEVEL = 40
"""... and the brightest channel above this (8-bit): the background is darker."""

CLUSTER_LINK_M = 0.015
"""Marker-colored points closer than this belong to the same sphere, m: generous, so that the
marker's flying and edge-jittered pixels (up to a few cm off) stay with their sphere and are
rejected by the fit, not taken for another sphere (markers are at least 5 cm apart; only
marker-colored points are linked)."""

MIN_SPHERE_POINTS = 6
"""Fewest points a sphere fit accepts (a 11.5 mm sphere at 1 m covers about 15 pixels per camera)."""

SPHERE_INLIER_MM = 1.5
"""Robust scale of the sphere fit (Cauchy loss), and the floor of its final outlier cut
max(this, 3 robust sigma), mm: about the axial noise of one pixel at 1 m."""

PLACEMENT_KINECT_FRAMES = 5
"""Kinect frames per camera fused for each cross-calibration placement (the scene is static)."""

PLACEMENT_TRACKER_SAMPLES = 10
"""Tracker samples averaged for each cross-calibration placement."""


def tracker_pose(cfg: MarkerTrackerConfig, bed_from_world: np.ndarray) -> np.ndarray:
    """(4, 4) world_from_tracker (ground truth; the pipelines do not know it). The tracker's image
    up is the vertical, or superior when it looks (nearly) straight up or down."""
    view = np.subtract(cfg.tracker_target_mm, cfg.tracker_eye_mm)
    vertical = abs(view[2]) > np.cos(np.radians(10.0)) * np.linalg.norm(view)
    up = (0.0, 1.0, 0.0) if vertical else (0.0, 0.0, 1.0)
    return LookAt(eye_mm=cfg.tracker_eye_mm, target_mm=cfg.tracker_target_mm, up=up).world_from_cam(bed_from_world)


@dataclass(frozen=True)
class MarkerSample:
    """One tracker sample."""

    t_s: float
    centers_tracker_m: np.ndarray
    """(M, 3) float64 marker centers in the tracker frame, m; NaN rows where not seen."""
    visible: np.ndarray
    """(M,) bool: which markers the tracker saw."""
    corrupted: bool = False


def face_radii_m(mesh: Mesh) -> np.ndarray:
    """(F,) distance from each triangle's centroid to its farthest vertex, m."""
    tri = mesh.vertices_m[mesh.faces]
    return np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=2).max(axis=1)


def segments_blocked(origin: np.ndarray, ends: np.ndarray, mesh: Mesh, eps_m: float = 1e-6,
                     face_radius_m: np.ndarray | None = None) -> np.ndarray:
    """(M,) bool: does the segment origin -> ends[m] cross the mesh (before its end)?

    Moller-Trumbore on the triangles near each segment: those whose bounding sphere
    (centroid, face_radius_m; computed if None) reaches the segment.
    """
    ends = np.asarray(ends, float).reshape(-1, 3)
    blocked = np.zeros(len(ends), bool)
    if len(ends) == 0 or len(mesh.faces) == 0:
        return blocked
    tri = mesh.vertices_m[mesh.faces]                                  # (F, 3, 3)
    centroid = tri.sum(axis=1) / 3.0
    radius = face_radii_m(mesh) if face_radius_m is None else face_radius_m
    rel = centroid - origin
    d = ends - origin
    length = np.linalg.norm(d, axis=1)
    usable = np.isfinite(length) & (length > 0)
    directions = d / np.where(usable, length, 1.0)[:, None]
    # (F, M) projections, written out: numpy's (F, 3) @ (3, M) takes a slow path for small M
    proj = rel[:, :1] * directions[:, 0] + rel[:, 1:2] * directions[:, 1] + rel[:, 2:] * directions[:, 2]
    along = np.clip(proj, 0.0, length[None, :])
    off2 = (rel * rel).sum(axis=1)[:, None] - 2 * along * proj + along ** 2
    near = off2 <= (radius * radius)[:, None]
    for m in np.flatnonzero(usable & near.any(axis=0)):
        direction, t_near = directions[m], tri[near[:, m]]
        a, b, v0 = t_near[:, 1] - t_near[:, 0], t_near[:, 2] - t_near[:, 0], t_near[:, 0]
        p = np.cross(direction, b)
        det = np.einsum("ij,ij->i", a, p)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, a)
        w = (q @ direction) * inv
        t = np.einsum("ij,ij->i", b, q) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > eps_m) & (t < length[m] - eps_m)
        blocked[m] = bool(hit.any())
    return blocked


class MarkerTracker:
    """The tracker of one scene: its true pose, occlusion against the body and the couch, noise."""

    def __init__(self, cfg: MarkerTrackerConfig, *, bed_from_world: np.ndarray | None = None,
                 bed: Mesh | None = None):
        self.cfg = cfg
        bed_from_world = np.zeros(3) if bed_from_world is None else np.asarray(bed_from_world, float)
        self.world_from_tracker = tracker_pose(cfg, bed_from_world)
        """(4, 4) true pose (ground truth)."""
        self.tracker_from_world = np.linalg.inv(self.world_from_tracker)
        self.bed = bed
        self._radii: tuple[np.ndarray, np.ndarray] | None = None   # (skin faces, per-face radius bound)

    @classmethod
    def from_phantom(cls, cfg: MarkerTrackerConfig, phantom) -> MarkerTracker:
        return cls(cfg, bed_from_world=phantom.bed_from_world, bed=phantom.bed())

    @property
    def position_m(self) -> np.ndarray:
        return self.world_from_tracker[:3, 3]

    def sample_times(self, duration_s: float) -> np.ndarray:
        """(T,) sample timestamps in [0, duration_s], s (the tracker's clock is regular)."""
        return np.arange(0.0, duration_s + 1e-9, 1.0 / self.cfg.rate_hz)

    def visibility(self, centers_world_m: np.ndarray, skin: Mesh | None) -> np.ndarray:
        """(M,) bool: in range and in line of sight (not behind the skin or the couch)."""
        centers = np.asarray(centers_world_m, float).reshape(-1, 3)
        distance = np.linalg.norm(centers - self.position_m, axis=1)
        lo, hi = TRACKER_RANGE_M
        seen = (distance >= lo) & (distance <= hi)
        if skin is not None and seen.any():
            if self._radii is None or self._radii[0] is not skin.faces:
                # the topology is fixed; 1.5x + 1 mm covers the triangles' stretch under breathing
                self._radii = (skin.faces, 1.5 * face_radii_m(skin) + 1e-3)
            seen &= ~segments_blocked(self.position_m, centers, skin, face_radius_m=self._radii[1])
        if self.bed is not None and seen.any():
            seen &= ~segments_blocked(self.position_m, centers, self.bed)
        return seen

    def measure(self, t_s: float, centers_world_m: np.ndarray, skin: Mesh | None) -> MarkerSample:
        """Clean sample of marker spheres at given world centers (skin: the occluding body surface)."""
        centers = np.asarray(centers_world_m, float).reshape(-1, 3)
        seen = self.visibility(centers, skin)
        in_tracker = transform_points(self.tracker_from_world, centers)
        in_tracker[~seen] = np.nan
        return MarkerSample(t_s=float(t_s), centers_tracker_m=in_tracker, visible=seen)

    def render(self, state: PhantomState) -> MarkerSample:
        """Clean sample of the state's markers (exact centers in the tracker frame, NaN when occluded)."""
        return self.measure(state.t_s, state.marker_centers_m, state.skin)

    def corrupt(self, sample: MarkerSample, rng: np.random.Generator) -> MarkerSample:
        """Add isotropic Gaussian noise, noise_mm / sqrt(3) per axis (3D RMS = noise_mm)."""
        if sample.corrupted:
            raise ValueError("sample is already corrupted; corrupt the clean sample")
        sigma = self.cfg.noise_mm / 1000.0 / np.sqrt(3.0)
        noisy = sample.centers_tracker_m + rng.normal(0.0, sigma, sample.centers_tracker_m.shape)
        return MarkerSample(t_s=sample.t_s, centers_tracker_m=noisy, visible=sample.visible, corrupted=True)

    def capture(self, state: PhantomState, rng: np.random.Generator) -> MarkerSample:
        """render + corrupt: the sample a run records (NaN rows stay NaN)."""
        return self.corrupt(self.render(state), rng)


class MarkerLog:
    """The obs/markers.npz arrays, filled sample by sample and readable at any point."""

    def __init__(self, times: np.ndarray, n_markers: int):
        self._times = np.asarray(times, float)
        self._centers = np.full((len(self._times), n_markers, 3), np.nan)
        self._taken = np.zeros(len(self._times), bool)

    def __len__(self) -> int:
        return int(self._taken.sum())

    def append(self, index: int, sample: MarkerSample) -> None:
        self._centers[index] = sample.centers_tracker_m
        self._taken[index] = True

    def arrays(self) -> dict[str, np.ndarray]:
        """t_s (T,) s (NaN for samples not taken), centers_tracker_m (T, M, 3) m, NaN when occluded."""
        return {"t_s": np.where(self._taken, self._times, np.nan), "centers_tracker_m": self._centers.copy()}


# --- spheres in the fused cloud ----------------------------------------------------------------


def marker_mask(color: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose color is a marker's (achromatic and not dark)."""
    c = color.astype(np.int16)
    hi, lo = c.max(axis=2), c.min(axis=2)
    return (hi > MARKER_MIN_LEVEL) & ((hi - lo) < MARKER_COLOR_SPREAD * hi)


def marker_points(frames: Sequence[KinectFrame], world_from_cam: np.ndarray,
                  rig: KinectRig) -> tuple[np.ndarray, np.ndarray]:
    """Marker-colored points of the frames in one cloud (world via world_from_cam, the estimate):
    points (N, 3) and the index (N,) of the camera that saw each."""
    points, cams = [], []
    for f in frames:
        p, _ = depth_to_points(f.depth_m, rig.intrinsics, world_from_cam[f.camera], mask=marker_mask(f.color))
        points.append(p)
        cams.append(np.full(len(p), f.camera))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, int)
    return np.concatenate(points), np.concatenate(cams)


def clusters(points: np.ndarray, link_m: float = CLUSTER_LINK_M,
             min_points: int = MIN_SPHERE_POINTS) -> list[np.ndarray]:
    """Index arrays of the connected groups of points (single linkage at link_m), largest first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return []
    pairs = cKDTree(points).query_pairs(link_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    _, labels = connected_components(graph, directed=False)
    groups = [np.flatnonzero(labels == k) for k in np.unique(labels)]
    return sorted([g for g in groups if len(g) >= min_points], key=len, reverse=True)


@dataclass(frozen=True)
class SphereFit:
    center_m: np.ndarray
    """(3,) fitted center, cloud frame, m."""
    rms_mm: float
    n_points: int


def fit_sphere(points: np.ndarray, radius_m: float, eyes: np.ndarray) -> SphereFit | None:
    """Least-squares sphere of known radius fitted to a marker's points.

    points: (N, 3) cloud points; eyes: (N, 3) center of the camera that saw each point.
    Minimizes sum rho(|p - c| - r) with a Cauchy loss of scale SPHERE_INLIER_MM (robust to
    the flying and edge-jittered pixels on the sphere's rim), then drops points off by
    more than max(SPHERE_INLIER_MM, 3 robust sigma) and refits by plain least squares.
    The start is the median point moved r/2 away from the cameras. None if fewer than
    MIN_SPHERE_POINTS remain.
    """
    from scipy.optimize import least_squares

    pts = np.asarray(points, float)
    if len(pts) < MIN_SPHERE_POINTS:
        return None
    scale = SPHERE_INLIER_MM / 1000.0

    def residual(c: np.ndarray, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(p - c, axis=1) - radius_m

    def jacobian(c: np.ndarray, p: np.ndarray) -> np.ndarray:
        diff = c - p
        return diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-12)[:, None]

    view = pts - eyes
    inward = (view / np.linalg.norm(view, axis=1, keepdims=True)).mean(axis=0)
    start = np.median(pts, axis=0) + 0.5 * radius_m * inward / np.linalg.norm(inward)
    robust = least_squares(residual, start, jac=jacobian, args=(pts,), loss="cauchy", f_scale=scale)
    res = residual(robust.x, pts)
    sigma = 1.4826 * np.median(np.abs(res - np.median(res)))
    keep = np.abs(res) <= max(scale, 3 * sigma)
    if keep.sum() < MIN_SPHERE_POINTS:
        return None
    final = least_squares(residual, robust.x, jac=jacobian, args=(pts[keep],))
    res = residual(final.x, pts[keep])
    return SphereFit(center_m=final.x, rms_mm=float(np.sqrt(np.mean(res ** 2)) * 1000.0), n_points=int(keep.sum()))


def cloud_marker_centers(frames: Sequence[KinectFrame], world_from_cam: np.ndarray, rig: KinectRig,
                         radius_m: float) -> list[SphereFit]:
    """Sphere centers of all markers found in the frames' fused cloud (cloud frame = world_from_cam's)."""
    points, cams = marker_points(frames, world_from_cam, rig)
    fits = []
    for group in clusters(points):
        fit = fit_sphere(points[group], radius_m, world_from_cam[cams[group], :3, 3])
        if fit is not None:
            fits.append(fit)
    return fits


# --- A = R B + T -------------------------------------------------------------------------------


def match_by_shape(A: np.ndarray, B: np.ndarray) -> np.ndarray | None:
    """Permutation p with B[p[i]] the point corresponding to A[i], from the pairwise distances (rigid
    invariants); None unless len(A) == len(B) <= 6."""
    n = len(A)
    if n != len(B) or n > 6 or n == 0:
        return None
    da = np.linalg.norm(A[:, None] - A[None], axis=2)
    db = np.linalg.norm(B[:, None] - B[None], axis=2)
    best, best_cost = None, np.inf
    for perm in itertools.permutations(range(n)):
        p = np.array(perm)
        cost = np.abs(da - db[np.ix_(p, p)]).sum()
        if cost < best_cost:
            best, best_cost = p, cost
    return best


@dataclass(frozen=True)
class CrossCalibration:
    """A = R B + T from the placements: tracker frame from the Kinect cloud's frame."""

    ok: bool
    R: np.ndarray
    """(3, 3) rotation (NaN if not ok)."""
    T: np.ndarray
    """(3,) translation, m."""
    n_pairs: int
    """Marker correspondences used."""
    residual_rms_mm: float
    """RMS of |A - (R B + T)| over the correspondences."""
    reason: str = ""
    """Why it failed, or which placements were skipped."""

    def apply(self, points_cloud_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_cloud_m) @ self.R.T + self.T


def marker_placements(skin: Mesh, region: np.ndarray, radius_m: float, rng: np.random.Generator,
                      n_placements: int = 5, n_markers: int = 3, min_separation_m: float = 0.05,
                      min_side_difference_m: float = 0.01) -> np.ndarray:
    """(P, M, 3) marker centers, world: n_markers spheres resting on the skin vertices where
    region is True (e.g. the anterior chest), n_placements times; the markers of a placement
    are min_separation_m apart and their pairwise distances differ by min_side_difference_m
    (so that the placement's shape identifies each marker)."""
    import trimesh

    normals = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False).vertex_normals
    candidates = np.flatnonzero(region & (normals[:, 2] > 0.7))
    if len(candidates) < n_markers:
        raise ValueError(f"only {len(candidates)} skin vertices to place markers on")
    placements = []
    for _ in range(n_placements):
        for _attempt in range(1000):
            pick = rng.choice(candidates, n_markers, replace=False)
            c = skin.vertices_m[pick] + radius_m * normals[pick]
            d = np.linalg.norm(c[:, None] - c[None], axis=2)[np.triu_indices(n_markers, 1)]
            sides = np.sort(d)
            if d.min() >= min_separation_m and (np.diff(sides) >= min_side_difference_m).all():
                placements.append(c)
                break
        else:
            raise ValueError("could not find a marker placement with distinct, separated markers")
    return np.array(placements)


def _placement_capture(rig: KinectRig, tracker: MarkerTracker, centers_world: np.ndarray, radius_m: float,
                       skin_vertices_m: np.ndarray | None, skin: Mesh | None, world_from_cam_est: np.ndarray,
                       rng: np.random.Generator, t_s: float, n_frames: int, n_samples: int
                       ) -> tuple[list[SphereFit], np.ndarray]:
    frames = []
    for camera in range(rig.n_cameras):
        for _ in range(n_frames if rig.cfg.noise else 1):
            frames.append(rig.render_scene(camera, t_s=t_s, skin_vertices_m=skin_vertices_m,
                                           marker_centers_m=centers_world, marker_radius_m=radius_m))
    if rig.cfg.noise:
        clean = {f.camera: f for f in frames}
        frames = [rig.corrupt(f, rng, others=[g for c, g in clean.items() if c != f.camera]) for f in frames]
    fits = cloud_marker_centers(frames, world_from_cam_est, rig, radius_m)
    clean_sample = tracker.measure(t_s, centers_world, skin)
    samples = [tracker.corrupt(clean_sample, rng).centers_tracker_m for _ in range(n_samples)]
    return fits, np.mean(samples, axis=0)


def cross_calibrate(rig: KinectRig, tracker: MarkerTracker, placements_world_m: np.ndarray, radius_m: float,
                    world_from_cam_est: np.ndarray, rng: np.random.Generator, *, skin: Mesh | None = None,
                    t_s: float = 0.0, n_frames: int = PLACEMENT_KINECT_FRAMES,
                    n_samples: int = PLACEMENT_TRACKER_SAMPLES) -> CrossCalibration:
    """Solve A = R B + T from marker placements (P, M, 3), world (the paper: 3 markers, 5 placements).

    For each placement the rig renders the couch, the skin (if given: the patient at rest)
    and the placement's spheres; both units' frames are corrupted (cfg.noise) and fused
    with world_from_cam_est; sphere centers B are fitted; the tracker measures A (average
    of n_samples). Correspondence within a placement comes from its shape (pairwise
    distances). Placements where a marker is hidden from the tracker or missing in the
    cloud are skipped (listed in `reason`); fewer than 3 correspondences in all is a failure.
    """
    A, B, skipped = [], [], []
    skin_vertices = None if skin is None else skin.vertices_m
    for k, centers in enumerate(np.asarray(placements_world_m, float)):
        fits, measured = _placement_capture(rig, tracker, centers, radius_m, skin_vertices, skin,
                                            world_from_cam_est, rng, t_s, n_frames, n_samples)
        seen = np.all(np.isfinite(measured), axis=1)
        cloud = np.array([f.center_m for f in fits]).reshape(-1, 3)
        if not seen.all():
            skipped.append(f"placement {k}: {int((~seen).sum())} marker(s) hidden from the tracker")
            continue
        perm = match_by_shape(measured, cloud)
        if perm is None:
            skipped.append(f"placement {k}: {len(cloud)} spheres found in the cloud for {len(measured)} markers")
            continue
        A.append(measured)
        B.append(cloud[perm])
    nan = CrossCalibration(False, np.full((3, 3), np.nan), np.full(3, np.nan), 0, float("nan"))
    if not A or sum(len(a) for a in A) < 3:
        return CrossCalibration(False, nan.R, nan.T, 0, float("nan"),
                                "cross-calibration failed: fewer than 3 marker correspondences ("
                                + ("; ".join(skipped) or "no placements") + ")")
    A_all, B_all = np.concatenate(A), np.concatenate(B)
    R, T = kabsch(A_all, B_all)
    residual = np.linalg.norm(A_all - (B_all @ R.T + T), axis=1)
    return CrossCalibration(True, R, T, len(A_all), float(np.sqrt(np.mean(residual ** 2)) * 1000.0),
                            "; ".join(skipped))


@dataclass(frozen=True)
class CrossCalibrationCapture:
    """The cross-calibration put to use at a few evaluation states: the Kinect-derived marker
    centers mapped into the tracker frame, beside the tracker's own samples of the same
    instants (observations only; twin.scoring.calibration compares them with the truth)."""

    cloud_centers_tracker_m: tuple[np.ndarray, ...]
    """Per state (K, 3): the sphere centers fitted in the fused cloud, mapped by (R, T), m, in
    the order found (largest cluster first); (0, 3) when the cross-calibration failed."""
    tracker_centers_m: np.ndarray
    """(S, M, 3) the tracker's sample of each state, m; NaN rows where a marker was not seen."""


def capture_cross_calibration(cal: CrossCalibration, rig: KinectRig, tracker: MarkerTracker,
                              states: Sequence[PhantomState], world_from_cam_est: np.ndarray,
                              rng: np.random.Generator) -> CrossCalibrationCapture:
    """Map the cloud-fitted centers of the states' markers into the tracker frame.

    Per state both units render it (the same instant: the comparison isolates calibration
    from time offsets), frames are corrupted (cfg.noise), spheres fitted in the fused cloud
    and mapped with (R, T); the tracker samples the same state.
    """
    mapped, samples = [], []
    for state in states:
        clean = [rig.render(state, c) for c in range(rig.n_cameras)]
        frames = [rig.corrupt(f, rng, others=[g for g in clean if g.camera != f.camera]) for f in clean] \
            if rig.cfg.noise else clean
        fits = cloud_marker_centers(frames, world_from_cam_est, rig, state.marker_radius_m)
        samples.append(tracker.capture(state, rng).centers_tracker_m)
        # one center at a time, as the score has always been computed (same rounding)
        centers = [cal.apply(fit.center_m) for fit in fits] if cal.ok else []
        mapped.append(np.array(centers, float).reshape(-1, 3))
    n_markers = len(states[0].marker_centers_m) if states else 0
    return CrossCalibrationCapture(cloud_centers_tracker_m=tuple(mapped),
                                   tracker_centers_m=np.array(samples, float).reshape(len(states), n_markers, 3))
