"""Pinhole cameras: intrinsics, projection and depth back-projection (the one copy).

OpenCV convention (DESIGN.md): camera x right, y down, z forward; pixel (u, v) = (column,
row) has its center at integer coordinates; u = fx x / z + cx, v = fy y / z + cy; no
distortion. Depth images are metric z-depth along the optical axis, m, 0 where nothing
valid is seen. The Kinect sensor (twin.sensors.kinect), the surface pipeline
(twin.surface.cloud) and the viewer (twin.viz) all back-project through `depth_to_points`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.geometry import transform_points


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics, OpenCV convention (pixel centers at integers), no distortion."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_matrix(cls, K: np.ndarray, shape: tuple[int, int]) -> Intrinsics:
        """The intrinsics of a (3, 3) camera matrix K for images of shape (H, W)."""
        return cls(width_px=int(shape[1]), height_px=int(shape[0]), fx_px=float(K[0, 0]), fy_px=float(K[1, 1]),
                   cx_px=float(K[0, 2]), cy_px=float(K[1, 2]))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def fov_x_deg(self) -> float:
        """Horizontal field of view from fx, deg: 2 atan(W / 2 fx) = 70.0 for the Kinect v2
        (Microsoft quotes 70.6 x 60)."""
        return float(np.degrees(2 * np.arctan(self.width_px / (2 * self.fx_px))))

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view from fy, deg: 60.2 for the Kinect v2."""
        return float(np.degrees(2 * np.arctan(self.height_px / (2 * self.fy_px))))

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame rays through each pixel center, z = 1."""
        u = (np.arange(self.width_px, dtype=np.float64) - self.cx_px) / self.fx_px
        v = (np.arange(self.height_px, dtype=np.float64) - self.cy_px) / self.fy_px
        rays = np.empty((self.height_px, self.width_px, 3), dtype=np.float32)
        rays[..., 0] = u[None, :]
        rays[..., 1] = v[:, None]
        rays[..., 2] = 1.0
        return rays

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u, v) of camera-frame points (N, 3) with z > 0."""
        z = points_cam[:, 2]
        return np.stack([self.fx_px * points_cam[:, 0] / z + self.cx_px,
                         self.fy_px * points_cam[:, 1] / z + self.cy_px], axis=1)


def depth_to_points(depth_m: np.ndarray, intrinsics: Intrinsics, world_from_cam: np.ndarray | None = None,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image: (N, 3) float64 points and (N, 2) int pixel (v, u) indices.

    depth_m: (H, W) z-depth, m. Points are in the camera frame, or in world if
    world_from_cam (4, 4) is given (the pipelines pass the ESTIMATED pose from calibration).
    Only pixels with depth > 0 (and in mask, (H, W) bool), in row-major order.
    """
    keep = depth_m > 0
    if mask is not None:
        keep &= mask
    v, u = np.nonzero(keep)
    z = depth_m[v, u].astype(np.float64)
    points = np.stack([(u - intrinsics.cx_px) / intrinsics.fx_px * z,
                       (v - intrinsics.cy_px) / intrinsics.fy_px * z, z], axis=1)
    if world_from_cam is not None:
        points = transform_points(world_from_cam, points)
    return points, np.stack([v, u], axis=1)


__all__ = ["Intrinsics", "depth_to_points"]
