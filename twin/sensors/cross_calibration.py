"""The Kinect-NDI cross-calibration of the surface paper.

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
from typing import TYPE_CHECKING

import numpy as np

from twin.camera import depth_to_points
from twin.geometry import kabsch, transform_points
from twin.sensors.marker_tracker import MarkerTracker

if TYPE_CHECKING:
    from twin.phantom.state import Mesh, PhantomState
    from twin.sensors.kinect import KinectFrame, KinectRig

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


def marker_mask(color: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose color is a marker's (achromatic and not dark). Channel by
    channel: numpy's max over a last axis of 3 is ~10x slower (11 ms a Kinect frame)."""
    r, g, b = color[..., 0], color[..., 1], color[..., 2]
    hi = np.maximum(np.maximum(r, g), b).astype(np.int16)
    lo = np.minimum(np.minimum(r, g), b).astype(np.int16)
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
    # The scene is static: one clean render per unit serves its n_frames captures (they differ by
    # their noise only), with the same frames bit for bit as one render per capture.
    rendered = [rig.render_scene(camera, t_s=t_s, skin_vertices_m=skin_vertices_m, marker_centers_m=centers_world,
                                 marker_radius_m=radius_m) for camera in range(rig.n_cameras)]
    frames = [f for f, _ in rendered]
    if rig.cfg.noise:
        frames = [rig.corrupt(f, truth, rng, others=[g for g in frames if g.camera != f.camera])
                  for f, truth in rendered for _ in range(n_frames)]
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
        rendered = [rig.render(state, c) for c in range(rig.n_cameras)]
        clean = [f for f, _ in rendered]
        frames = [rig.corrupt(f, truth, rng, others=[g for g in clean if g.camera != f.camera])
                  for f, truth in rendered] if rig.cfg.noise else clean
        fits = cloud_marker_centers(frames, world_from_cam_est, rig, state.marker_radius_m)
        samples.append(tracker.capture(state, rng).centers_tracker_m)
        # one center at a time, as the score has always been computed (same rounding)
        centers = [cal.apply(fit.center_m) for fit in fits] if cal.ok else []
        mapped.append(np.array(centers, float).reshape(-1, 3))
    n_markers = len(states[0].marker_centers_m) if states else 0
    return CrossCalibrationCapture(cloud_centers_tracker_m=tuple(mapped),
                                   tracker_centers_m=np.array(samples, float).reshape(len(states), n_markers, 3))
