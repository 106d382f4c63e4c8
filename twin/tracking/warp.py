"""Sampling tracking windows warped by many motions at once (sections 2.1-2.2 of the X-ray paper).

The paper's M maps "a unit square in the object space to the affine region enclosing the
target tumor in the image space" (section 2.1, Figure 3); features are computed in the
image warped back to that square. We take the unit square centred on the origin,
[-1/2, 1/2]^2 (the paper does not say where its square sits; centring it puts the
rotations and scalings of the hypotheses about the tumor, whose position is the window's
centre, section 3), sampled on a regular (gh, gw) grid of sample centres.

A window is given by a 3x3 homography H from object (x, y, 1) to detector pixels
(u w, v w, w). For a 2D affine M, H = M; for the 3D model, H = P M B (see
`regression.ProjectedWindow`). Detector pixels: u right, v down, origin at the top-left
pixel's corner, so array index (row, col) = (v - 1/2, u - 1/2).

Interpolation is bilinear (cv2.remap with float maps, equal to
scipy.ndimage.map_coordinates(order=1) to float32 round-off and faster; timings in
experiments/results/notes/tracking_performance.md); samples
beyond the image repeat its border pixels (the trackers stop a track whose window leaves
the detector, `failure.py`). `smoothed_region` Gaussian-smooths only the part of a view
under a set of windows (the regression's gradient pre-filter, regression.py).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np


@lru_cache(maxsize=64)
def window_grid(gh: int, gw: int) -> np.ndarray:
    """(3, gh*gw) homogeneous object coordinates (x, y, 1) of the sample centres of a
    (gh, gw) window over the centred unit square, row-major (x along columns). Read-only."""
    y = (np.arange(gh) + 0.5) / gh - 0.5
    x = (np.arange(gw) + 0.5) / gw - 0.5
    X, Y = np.meshgrid(x, y)
    grid = np.stack([X.ravel(), Y.ravel(), np.ones(gh * gw)])
    grid.flags.writeable = False
    return grid


def window_points(homographies: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Detector coordinates (N, gh*gw, 2) (u, v), px, of the sample centres of windows (N, 3, 3)."""
    h = np.asarray(homographies, float) @ window_grid(*shape)
    return np.moveaxis(h[:, :2] / h[:, 2:3], 1, 2)


def sample_windows(image: np.ndarray, homographies: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear samples of `image` (H, W) float32 in windows (N, 3, 3) -> (N, gh, gw) float32."""
    H = np.asarray(homographies, float)
    if H.ndim == 2:
        H = H[None]
    gh, gw = shape
    grid = _grid32(gh, gw)
    # Sample coordinates as float32 products (N, 3) @ (3, gh*gw), one per image axis:
    # faster than broadcasting row by row. float32: 3e-5 px resolution at 512 px.
    H32 = H.astype(np.float32)
    map_u = H32[:, 0, :] @ grid
    map_v = H32[:, 1, :] @ grid
    if not (np.all(H[:, 2, :2] == 0.0) and np.all(H[:, 2, 2] == 1.0)):  # perspective (3DR) windows
        w = H32[:, 2, :] @ grid
        map_u /= w
        map_v /= w
    map_u -= 0.5  # pixel (i, j) has its centre at (u, v) = (j + 1/2, i + 1/2)
    map_v -= 0.5
    img = image if image.dtype == np.float32 else image.astype(np.float32)
    # remap needs both map sides under 32767: one row per window (gh*gw columns).
    out = cv2.remap(img, map_u, map_v, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(H), gh, gw)


@lru_cache(maxsize=64)
def _grid32(gh: int, gw: int) -> np.ndarray:
    grid = window_grid(gh, gw).astype(np.float32)
    grid.flags.writeable = False
    return grid


def smoothed_region(image: np.ndarray, homographies: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of `image` (H, W) under windows (N, 3, 3), Gaussian-smoothed with sigma_px.

    Returns (crop, H'): crop (h, w) float32 is the bounding rectangle of all windows'
    corners grown by 4 sigma + 2 px (clipped to the image), smoothed (cv2.GaussianBlur);
    H' (N, 3, 3) are the windows in the crop's pixels, so that sample_windows(crop, H', ...)
    samples the smoothed image. Smoothing only this rectangle costs far less than smoothing
    the whole view (experiments/results/notes/tracking_performance.md). The image border
    is replicated, as sample_windows does beyond the image.
    """
    H = np.asarray(homographies, float)
    if H.ndim == 2:
        H = H[None]
    img = image if image.dtype == np.float32 else image.astype(np.float32)
    rows, cols = img.shape
    uv = _all_corners(H)
    finite = uv[np.all(np.isfinite(uv), axis=1)]
    margin = 4.0 * sigma_px + 2.0
    if len(finite) == 0:
        j0, j1, i0, i1 = 0, cols, 0, rows
    else:
        j0 = int(np.clip(np.floor(finite[:, 0].min() - margin), 0, cols - 1))
        j1 = int(np.clip(np.ceil(finite[:, 0].max() + margin), j0 + 1, cols))
        i0 = int(np.clip(np.floor(finite[:, 1].min() - margin), 0, rows - 1))
        i1 = int(np.clip(np.ceil(finite[:, 1].max() + margin), i0 + 1, rows))
    crop = np.ascontiguousarray(img[i0:i1, j0:j1])
    if sigma_px > 0.0:
        crop = cv2.GaussianBlur(crop, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
    offset = np.eye(3)
    offset[0, 2], offset[1, 2] = -j0, -i0
    return crop, offset @ H


def _all_corners(H: np.ndarray) -> np.ndarray:
    c = np.array([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0]]).T
    h = H @ c
    return np.moveaxis(h[:, :2] / h[:, 2:3], 1, 2).reshape(-1, 2)


def corners_px(homography: np.ndarray) -> np.ndarray:
    """(4, 2) detector coordinates of a window's corners (object (+-1/2, +-1/2))."""
    c = np.array([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0]]).T
    h = np.asarray(homography, float) @ c
    return (h[:2] / h[2]).T
