"""Extrinsic calibration of the Kinect units with a checkerboard plate (the surface paper, eq. 1-2).

The calibration capture shows a checkerboard plate at a known world pose over the empty
couch (no patient, before the breathing frames). Each unit's color image (registered to
its depth image, the Kinect's own intrinsics) is searched for the plate's inner corners
(OpenCV findChessboardCorners + cornerSubPix, averaged over a few frames); PnP gives the
plate in the camera, cam_from_plate = (R, t). The paper's equations then give the camera
in the world:

    eq. 1  x_m = R_s (x_s - t_s)    camera -> plate, R_s = R^T, t_s = t (the plate center in
                                    the camera frame)
    eq. 2  x_c = R_m x_m + t_m      plate -> world, (R_m, t_m) the plate's known world pose

so world_from_cam_est = [R_m R_s | t_m - R_m R_s t_s]. The pipelines use this estimate, not
the true pose; twin.scoring.calibration compares the two (rotation error, deg; camera-center
error, mm).

Plate frame: origin at the center of the inner-corner grid, x along the grid's columns,
y along its rows, z out of the printed face. Square (column 0, row 0), diagonally outside
the first inner corner, is black; the pattern has one odd and one even count of squares
per side, so the square diagonally outside the last corner is white, which tells the
plate's two 180-degree orientations apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from twin.sensors.kinect import ALBEDO_RGB, LABEL_PLATE

if TYPE_CHECKING:
    from twin.camera import Intrinsics
    from twin.sensors.kinect import KinectConfig, KinectRig

CAPTURE_FRAMES = 5
"""Frames per unit in the calibration capture; their corner detections are averaged."""

SUBPIX_WINDOW_PX = 3
"""cornerSubPix half window, px (a 7 x 7 window: smaller than a square foreshortened at 45 deg
and 1.1 m, 40 mm x 365.5 px/m / 1.1 m x cos 45 deg = 9 px)."""

TEXTURE_PX_PER_SQUARE = 64


@dataclass(frozen=True)
class PlateSurface:
    """The plate as a textured mesh in world coordinates (for the renderer)."""

    vertices_m: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray


@dataclass(frozen=True)
class ChessboardPlate:
    """A checkerboard calibration plate at a known world pose."""

    world_from_plate: np.ndarray
    """(4, 4) plate frame -> world, m (R_m, t_m of eq. 2)."""
    inner_corners: tuple[int, int] = (9, 6)
    """Inner corners (columns, rows)."""
    square_m: float = 0.04
    """Side of a square, m; the white border around the squares (the quiet zone that
    findChessboardCorners needs) is one square wide."""
    thickness_m: float = 0.005

    @property
    def margin_m(self) -> float:
        return self.square_m

    @classmethod
    def from_config(cls, cfg: KinectConfig, bed_shift_m: np.ndarray) -> ChessboardPlate:
        """The plate of [kinect] plate_* keys: center in the bed frame, yaw about the vertical, tilt
        about its long side; at yaw 0 its columns run along the couch (superior)."""
        yaw, tilt = np.radians(cfg.plate_yaw_deg), np.radians(cfg.plate_tilt_deg)
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        # at yaw = tilt = 0: x_plate = superior (world y), z_plate = up, y_plate = z x x = -x_world
        base = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
        pose = np.eye(4)
        pose[:3, :3] = rz @ base @ rx
        pose[:3, 3] = np.asarray(cfg.plate_center_mm, float) / 1000.0 - np.asarray(bed_shift_m, float)
        return cls(world_from_plate=pose, inner_corners=tuple(cfg.plate_inner_corners),
                   square_m=cfg.plate_square_mm / 1000.0)

    @property
    def half_extent_m(self) -> tuple[float, float]:
        cols, rows = self.inner_corners
        return ((cols + 1) / 2 * self.square_m + self.margin_m, (rows + 1) / 2 * self.square_m + self.margin_m)

    def object_points(self) -> np.ndarray:
        """(N, 3) float64 inner corners in the plate frame, row by row (columns fastest), m."""
        cols, rows = self.inner_corners
        i, j = np.meshgrid(np.arange(cols), np.arange(rows))
        x = (i.ravel() - (cols - 1) / 2) * self.square_m
        y = (j.ravel() - (rows - 1) / 2) * self.square_m
        return np.stack([x, y, np.zeros_like(x)], axis=1)

    def corners_world(self) -> np.ndarray:
        """(N, 3) inner corners in world, m."""
        p = self.object_points()
        return p @ self.world_from_plate[:3, :3].T + self.world_from_plate[:3, 3]

    def is_dark(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """True on black squares (plate-frame coordinates, m)."""
        cols, rows = self.inner_corners
        c = np.floor(x_m / self.square_m + (cols + 1) / 2).astype(int)
        r = np.floor(y_m / self.square_m + (rows + 1) / 2).astype(int)
        inside = (c >= 0) & (c <= cols) & (r >= 0) & (r <= rows)
        return inside & ((c + r) % 2 == 0)

    def surface(self) -> PlateSurface:
        """The printed face (textured) and the plate's edges and back, world frame."""
        ax, ay = self.half_extent_m
        cols, rows = self.inner_corners
        # texel edges on the square edges; widths are multiples of 64 (GL row alignment)
        w, h = (cols + 3) * TEXTURE_PX_PER_SQUARE, (rows + 3) * TEXTURE_PX_PER_SQUARE
        x = -ax + (np.arange(w) + 0.5) / w * 2 * ax
        y = ay - (np.arange(h) + 0.5) / h * 2 * ay      # texture row 0 is the top (v = 1) in pyrender
        dark = self.is_dark(x[None, :], y[:, None])
        light = np.array(ALBEDO_RGB[LABEL_PLATE], np.uint8)
        texture = np.where(dark[..., None], np.uint8(12), light[None, None, :]).astype(np.uint8)
        t = self.thickness_m
        top = np.array([[-ax, -ay, 0.0], [ax, -ay, 0.0], [ax, ay, 0.0], [-ax, ay, 0.0]])
        uv_top = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        box = np.array([[sx * ax, sy * ay, z] for z in (0.0, -t) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        uv_box = np.full((8, 2), 0.5 * self.margin_m / (2 * ax))   # a white texel of the margin
        faces = [[0, 1, 2], [0, 2, 3]]                             # printed face, +z
        b = 4
        faces += [[b + 4, b + 6, b + 5], [b + 4, b + 7, b + 6]]    # back, -z
        for k in range(4):                                          # edges
            k2 = (k + 1) % 4
            faces += [[b + k, b + k + 4, b + k2 + 4], [b + k, b + k2 + 4, b + k2]]
        vertices = np.concatenate([top, box])
        vertices = vertices @ self.world_from_plate[:3, :3].T + self.world_from_plate[:3, 3]
        return PlateSurface(vertices_m=vertices, faces=np.asarray(faces, np.int32),
                            uv=np.concatenate([uv_top, uv_box]), texture=texture)


@dataclass(frozen=True)
class CameraCalibration:
    """One unit's calibration from the plate: the estimate, or why there is none."""

    camera: int
    ok: bool
    """False when the plate was not found (then world_from_cam is all NaN and `reason` says why)."""
    world_from_cam: np.ndarray
    """(4, 4) estimated camera -> world (eq. 1-2), m."""
    reason: str = ""
    n_frames: int = 0
    """Capture frames in which the plate was found."""
    reprojection_rms_px: float = float("nan")
    """RMS distance between the detected corners and the plate's corners projected with the estimate."""


def detect_corners(color: np.ndarray, inner_corners: tuple[int, int]) -> np.ndarray | None:
    """(N, 2) float32 sub-pixel inner corners (OpenCV order) in an RGB image, or None if not found."""
    import cv2

    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(
        gray, tuple(inner_corners), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(gray, corners, (SUBPIX_WINDOW_PX, SUBPIX_WINDOW_PX), (-1, -1), criteria)
    return corners.reshape(-1, 2)


def _candidates(corners: np.ndarray, inner_corners: tuple[int, int]) -> list[np.ndarray]:
    """The detected grid in its four possible correspondences with the plate's corners."""
    cols, rows = inner_corners
    grid = corners.reshape(rows, cols, 2)
    return [g.reshape(-1, 2) for g in (grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1])]


def _intensity(gray: np.ndarray, uv: np.ndarray) -> float:
    u, v = int(round(uv[0])), int(round(uv[1]))
    if not (0 <= v < gray.shape[0] and 0 <= u < gray.shape[1]):
        return float("nan")
    return float(gray[max(v - 1, 0): v + 2, max(u - 1, 0): u + 2].mean())


def cam_from_plate(corners: np.ndarray, color: np.ndarray, plate: ChessboardPlate,
                   K: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(4, 4) plate -> camera from detected corners (PnP), and the reprojection RMS, px.

    Of the grid's four correspondences with the plate's corners, the one kept has the
    camera in front of the printed face (+z) and the black square (0, 0) dark in the
    image; None if none qualifies.
    """
    import cv2

    obj = plate.object_points()
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    cols, rows = plate.inner_corners
    s = plate.square_m
    first = np.array([[-(cols - 1) / 2 * s - s / 2, -(rows - 1) / 2 * s - s / 2, 0.0]])  # square (0, 0): black
    last = np.array([[(cols - 1) / 2 * s + s / 2, (rows - 1) / 2 * s + s / 2, 0.0]])     # square (cols, rows): white
    best = None
    for image_points in _candidates(corners, plate.inner_corners):
        ok, rvec, tvec = cv2.solvePnP(obj, image_points.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(obj, image_points.astype(np.float64), K, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        camera_in_plate = -R.T @ tvec.ravel()
        if camera_in_plate[2] <= 0:
            continue
        proj = cv2.projectPoints(np.concatenate([first, last]), rvec, tvec, K, None)[0].reshape(-1, 2)
        dark, light = _intensity(gray, proj[0]), _intensity(gray, proj[1])
        if not dark < light:
            continue
        reproj = cv2.projectPoints(obj, rvec, tvec, K, None)[0].reshape(-1, 2)
        rms = float(np.sqrt(np.mean(np.sum((reproj - image_points) ** 2, axis=1))))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, tvec.ravel()
        if best is None or rms < best[1]:
            best = (pose, rms)
    return best


def world_from_cam_eq12(cam_from_plate_pose: np.ndarray, world_from_plate: np.ndarray) -> np.ndarray:
    """Surface paper eq. 1-2: camera -> world from the plate in the camera and the plate in the world."""
    R_s = cam_from_plate_pose[:3, :3].T          # eq. 1: x_m = R_s (x_s - t_s)
    t_s = cam_from_plate_pose[:3, 3]             # the plate center in the camera frame
    R_m, t_m = world_from_plate[:3, :3], world_from_plate[:3, 3]   # eq. 2: x_c = R_m x_m + t_m
    pose = np.eye(4)
    pose[:3, :3] = R_m @ R_s
    pose[:3, 3] = t_m - R_m @ R_s @ t_s
    return pose


def calibrate_camera(colors: list[np.ndarray], camera: int, plate: ChessboardPlate,
                     intrinsics: Intrinsics) -> CameraCalibration:
    """Calibrate one unit from its capture frames' color images (see the module docstring)."""
    detections = [c for c in (detect_corners(color, plate.inner_corners) for color in colors) if c is not None]
    nan = np.full((4, 4), np.nan)
    if not detections:
        cols, rows = plate.inner_corners
        return CameraCalibration(camera, False, nan,
                                 f"camera {camera}: calibration plate not found in any of {len(colors)} capture frames "
                                 f"(no {cols} x {rows} inner-corner checkerboard in view)")
    # the detector's order is the same in every frame of a static scene unless it flips; align to the first
    ref = detections[0]
    aligned = []
    for d in detections:
        options = _candidates(d, plate.inner_corners)
        aligned.append(min(options, key=lambda o: float(np.abs(o - ref).sum())))
    corners = np.mean(aligned, axis=0)
    solved = cam_from_plate(corners, colors[0], plate, intrinsics.K)
    if solved is None:
        return CameraCalibration(camera, False, nan,
                                 f"camera {camera}: plate corners found but no consistent plate pose "
                                 "(orientation check failed)", n_frames=len(detections))
    pose, rms = solved
    return CameraCalibration(camera, True, world_from_cam_eq12(pose, plate.world_from_plate),
                             n_frames=len(detections), reprojection_rms_px=rms)


def calibrate_rig(rig: KinectRig, plate: ChessboardPlate, rng: np.random.Generator,
                  n_frames: int = CAPTURE_FRAMES, t_s: float = 0.0) -> list[CameraCalibration]:
    """The calibration capture (plate over the empty couch) and each unit's eq. 1-2 estimate.

    Frames are corrupted when rig.cfg.noise is on (the color noise is what the corner
    detector sees); one estimate (or failure) per unit, in unit order.
    """
    surface = plate.surface()
    results = []
    for camera in range(rig.n_cameras):
        # The scene is static: one clean render serves every capture frame (the frames differ by
        # their noise only), a fifth of the renders of one per frame with the same frames bit for bit.
        frame, truth = rig.render_scene(camera, t_s=t_s, plate=surface)
        colors = [rig.corrupt(frame, truth, rng, others=[]).color for _ in range(n_frames)] if rig.cfg.noise \
            else [frame.color]
        results.append(calibrate_camera(colors, camera, plate, rig.intrinsics))
    return results


def plate_visible_fraction(rig: KinectRig, plate: ChessboardPlate, camera: int) -> float:
    """Fraction of the plate's inner corners inside the unit's image and in front of it (geometry only)."""
    corners = plate.corners_world()
    cam_from_world = np.linalg.inv(rig.world_from_cam[camera])
    p = corners @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    front = p[:, 2] > 0
    uv = rig.intrinsics.project(np.where(front[:, None], p, 1.0))
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] <= rig.intrinsics.width_px - 1) & (uv[:, 1] >= 0) & (
        uv[:, 1] <= rig.intrinsics.height_px - 1)
    return float(inside.mean())


__all__ = ["CAPTURE_FRAMES", "CameraCalibration", "ChessboardPlate", "PlateSurface", "calibrate_camera",
           "calibrate_rig", "cam_from_plate", "detect_corners", "plate_visible_fraction", "world_from_cam_eq12"]
