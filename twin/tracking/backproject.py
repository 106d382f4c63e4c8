"""The X-ray pair as the trackers see it, and back-projection of 2D positions (section 2.3 of the X-ray paper).

`XrayViews` holds only what the sensor contract gives: two 3x4 projection matrices P
(world m -> detector px, u right, v down, origin at the top-left pixel's corner), the
two source points and the detector size. It depends on nothing in `twin.sensors`.

2DR and the 2D baselines (OF, template) track one point per view and meet in 3D by
back-projection: "we first connect p_t^1 and c_1 to form lines l_t^1, p_t^2, and c_2 to form
line l_t^2 and then compute p_t as the intersection ... In practice, l_t^1 and l_t^2 may
not necessarily intersect with each other; thus we choose the midpoint of the shortest
path connecting these lines" (section 2.3): `ray_midpoint`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.tracking.sequence import TrackingInputError


@dataclass(frozen=True)
class XrayViews:
    """Two X-ray views. View 0 = AP (coronal image), view 1 = lateral (sagittal image)."""

    P: np.ndarray
    """(2, 3, 4) world (m, homogeneous) -> detector pixels (homogeneous), per view."""
    source_m: np.ndarray
    """(2, 3) focal spots, world, m."""
    image_shape: tuple[int, int]
    """(H, W) detector rows and columns, px (both views)."""

    def __post_init__(self) -> None:
        P = np.asarray(self.P, float)
        s = np.asarray(self.source_m, float)
        if P.shape != (2, 3, 4) or not np.all(np.isfinite(P)):
            raise TrackingInputError(f"P must be (2, 3, 4) finite projection matrices, got shape {P.shape}")
        if s.shape != (2, 3) or not np.all(np.isfinite(s)):
            raise TrackingInputError(f"source_m must be (2, 3) finite world points (m), got shape {s.shape}")
        if len(self.image_shape) != 2 or min(self.image_shape) < 16:
            raise TrackingInputError(f"image_shape must be (H, W) with both >= 16 px, got {self.image_shape}")
        for k in range(2):
            if abs(np.linalg.det(P[k, :, :3])) < 1e-12 * np.abs(P[k, :, :3]).max() ** 3:
                raise TrackingInputError(f"P[{k}] has a singular left 3x3 block: not a projection from a point source")
            # The source is the projection centre: P [s, 1] = 0 (relative to the scale of P).
            residual = np.abs(P[k, :, :3] @ s[k] + P[k, :, 3]).max()
            scale = np.abs(P[k, :, :3]).max() * max(1.0, np.abs(s[k]).max())
            if residual > 1e-6 * scale:
                raise TrackingInputError(f"source_m[{k}] = {s[k].tolist()} is not the centre of projection of "
                                         f"P[{k}] (P [s, 1] must vanish)")
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "source_m", s)
        object.__setattr__(self, "image_shape", (int(self.image_shape[0]), int(self.image_shape[1])))

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """World points (..., 3), m -> detector coordinates (..., 2, 2): [view, (u, v)], px."""
        X = np.asarray(points_m, float)
        h = np.einsum("kij,...j->...ki", self.P[:, :, :3], X) + self.P[:, :, 3]
        return h[..., :2] / h[..., 2:3]

    def directions(self, uv_px: np.ndarray) -> np.ndarray:
        """Unit world directions (..., 2, 3) of the rays from each source through the
        detector points uv (..., 2, 2), px. The sign is the one in front of the source
        for a P whose third homogeneous coordinate is positive there."""
        uv = np.asarray(uv_px, float)
        h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        inv = np.linalg.inv(self.P[:, :, :3])
        d = np.einsum("kij,...kj->...ki", inv, h)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pixel_size_m(self, point_m: np.ndarray) -> np.ndarray:
        """(2,) size of one detector pixel at a world point (back-projected to its depth), m:
        the mean of the two singular values of the projection's Jacobian there, inverted."""
        out = np.empty(2)
        for k in range(2):
            out[k] = 1.0 / np.mean(np.linalg.svd(self.jacobian(point_m, k), compute_uv=False)[:2])
        return out

    def jacobian(self, point_m: np.ndarray, view: int) -> np.ndarray:
        """(2, 3) derivative of the detector coordinates of view `view` by the world point, px/m."""
        X = np.asarray(point_m, float)
        P = self.P[view]
        h = P[:, :3] @ X + P[:, 3]
        return (P[:2, :3] * h[2] - np.outer(h[:2], P[2, :3])) / h[2] ** 2

    def inside(self, uv_px: np.ndarray) -> np.ndarray:
        """Boolean mask (...) of detector coordinates (..., 2) inside the detector [0, W] x [0, H]."""
        uv = np.asarray(uv_px, float)
        H, W = self.image_shape
        return (uv[..., 0] >= 0) & (uv[..., 0] <= W) & (uv[..., 1] >= 0) & (uv[..., 1] <= H)


def ray_midpoint(origins_m: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Midpoint of the shortest segment between two lines (section 2.3).

    origins_m (..., 2, 3) points on the lines (the sources), directions (..., 2, 3) (any
    length, any sign: the lines are infinite). Returns (..., 3). Parallel lines have no
    unique shortest segment: ValueError.
    """
    o = np.asarray(origins_m, float)
    d = np.asarray(directions, float)
    o1, o2, d1, d2 = o[..., 0, :], o[..., 1, :], d[..., 0, :], d[..., 1, :]
    w0 = o1 - o2
    a = np.sum(d1 * d1, -1)
    b = np.sum(d1 * d2, -1)
    c = np.sum(d2 * d2, -1)
    dd = np.sum(d1 * w0, -1)
    e = np.sum(d2 * w0, -1)
    denom = a * c - b * b
    if np.any(denom <= 1e-12 * a * c):
        raise ValueError("the two back-projected rays are parallel: no unique closest point")
    s = (b * e - c * dd) / denom
    t = (a * e - b * dd) / denom
    return 0.5 * ((o1 + s[..., None] * d1) + (o2 + t[..., None] * d2))


def triangulate(pair: XrayViews, uv_px: np.ndarray) -> np.ndarray:
    """World points (..., 3), m, from one detector point per view uv (..., 2, 2), px: the
    midpoint of the rays from the two sources (section 2.3)."""
    d = pair.directions(uv_px)
    o = np.broadcast_to(pair.source_m, d.shape)
    return ray_midpoint(o, d)
