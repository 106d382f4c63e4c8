"""Histograms of oriented gradients of many tracking windows at once (section 2.1 of the X-ray paper).

The paper: "HOG has 8-bin histograms for each 5x5 block within the tracking window,
concatenated into a single column vector." It names no gradient filter, binning or
normalization, so we follow scikit-image's `skimage.feature.hog` exactly, with
orientations=8, pixels_per_cell=(5, 5), cells_per_block=(1, 1):

- gradient: central differences [-1, 0, 1] along rows and columns, zero on the window's
  first and last row (row gradient) and first and last column (column gradient);
- orientation: unsigned, atan2(g_row, g_col) folded into [0, 180) degrees, hard-binned
  into `orientations` equal bins (no interpolation), each vote weighted by the gradient
  magnitude; a cell's histogram is divided by the cell's pixel count;
- cells tile the window from its top-left corner; rows/columns left over are ignored;
- output order: cells row-major, orientations fastest (skimage's `feature_vector=True`).

Normalization (`norm`):
- "l2hys-cell": skimage's default L2-Hys applied to each 1x1-cell block, i.e. per cell
  (eps = 1e-5): what `hog(..., cells_per_block=(1, 1))` returns. Used to check this module
  against skimage.
- "window": the raw cell histograms of a window divided by their joint L2 norm. This is
  what the trackers use: per-cell normalization blows up the noise of the low-contrast
  cells around a tumor (ablation "hog_l2hys_cell" of experiments/bench_tracking.py), and
  without any normalization the two views of 3DR weigh by their contrast ("hog_none");
  a whole-window norm only removes the window's global contrast. History of these
  ablations: experiments/results/notes/regression_training.md.
- "none": the raw cell histograms.

`hog` is vectorized over a batch of windows (N, h, w) with one `bincount` per chunk of
~64k pixels (chunks keep the temporaries in cache; timings in
experiments/results/notes/tracking_performance.md).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np

HogNorm = Literal["l2hys-cell", "window", "none"]
_EPS = 1e-5  # skimage's eps in _hog_normalize_block
_CHUNK_PIXELS = 1 << 16


@lru_cache(maxsize=64)
def _bin_base(n: int, h: int, w: int, cell_px: int, orientations: int) -> tuple[np.ndarray, np.ndarray | None, int, int]:
    """For a batch (n, h, w): the histogram index of bin 0 of every pixel's cell, (n, h, w)
    int, and a 0/1 mask of the pixels inside whole cells (None when all are)."""
    cy, cx = h // cell_px, w // cell_px
    row = np.arange(h) // cell_px
    col = np.arange(w) // cell_px
    inside = (row < cy)[:, None] & (col < cx)[None, :]
    cell = np.where(inside, row[:, None] * cx + col[None, :], 0)
    base = (np.arange(n)[:, None, None] * (cy * cx) + cell[None]) * orientations
    base.flags.writeable = False
    mask = None if inside.all() else inside.astype(np.float32)
    return base, mask, cy, cx


def cell_histograms(windows: np.ndarray, orientations: int = 8, cell_px: int = 5) -> np.ndarray:
    """Unnormalized HOG cell histograms of windows (N, h, w) (or one (h, w)).

    Returns (N, h // cell_px, w // cell_px, orientations) float64, skimage's
    `orientation_histogram` for each window. Computed in the windows' float precision
    (float32 windows: float32 gradients).
    """
    windows = np.asarray(windows)
    single = windows.ndim == 2
    if single:
        windows = windows[None]
    if windows.ndim != 3:
        raise ValueError(f"windows must be (N, h, w) or (h, w), got shape {windows.shape}")
    if windows.dtype not in (np.float32, np.float64):
        windows = windows.astype(np.float64)
    N, h, w = windows.shape
    if h < cell_px or w < cell_px:
        raise ValueError(f"a HOG window must hold at least one {cell_px} x {cell_px} cell, got {h} x {w} px")
    # Chunks of about 64k pixels keep every temporary in cache (faster than one pass).
    chunk = max(1, _CHUNK_PIXELS // (h * w))
    if N > chunk:
        out = np.empty((N, h // cell_px, w // cell_px, orientations))
        for i in range(0, N, chunk):
            out[i:i + chunk] = _cell_histograms(windows[i:i + chunk], orientations, cell_px)
    else:
        out = _cell_histograms(windows, orientations, cell_px)
    return out[0] if single else out


def _cell_histograms(windows: np.ndarray, orientations: int, cell_px: int) -> np.ndarray:
    N, h, w = windows.shape
    base, mask, cy, cx = _bin_base(N, h, w, cell_px, orientations)
    g_row = np.zeros_like(windows)
    g_col = np.zeros_like(windows)
    np.subtract(windows[:, 2:, :], windows[:, :-2, :], out=g_row[:, 1:-1, :])
    np.subtract(windows[:, :, 2:], windows[:, :, :-2], out=g_col[:, :, 1:-1])
    magnitude = g_row * g_row
    magnitude += g_col * g_col
    np.sqrt(magnitude, out=magnitude)
    if mask is not None:
        magnitude *= mask
    # skimage: orientation = rad2deg(arctan2(g_row, g_col)) % 180, and bin i holds
    # [i, i + 1) * 180 / orientations degrees. The same arithmetic in degrees (so that bin
    # edges such as 45 deg fall the same way), the fold written out (numpy's float % is slow).
    degrees = np.arctan2(g_row, g_col)
    degrees *= 180.0 / np.pi
    degrees += (degrees < 0) * degrees.dtype.type(180.0)
    degrees /= 180.0 / orientations
    bins = degrees.astype(np.intp)
    bins[bins >= orientations] = 0  # exactly 180 deg (g_row = 0, g_col < 0) is 0 deg after % 180
    bins += base
    hist = np.bincount(bins.ravel(), weights=magnitude.ravel(), minlength=N * cy * cx * orientations)
    return hist.reshape(N, cy, cx, orientations) / (cell_px * cell_px)


def normalize(hist: np.ndarray, norm: HogNorm) -> np.ndarray:
    """Normalize cell histograms (N, cy, cx, B) and flatten to feature vectors (N, cy*cx*B)."""
    N = hist.shape[0]
    if norm == "l2hys-cell":
        out = hist / np.sqrt(np.sum(hist**2, axis=-1, keepdims=True) + _EPS**2)
        np.minimum(out, 0.2, out=out)
        out /= np.sqrt(np.sum(out**2, axis=-1, keepdims=True) + _EPS**2)
        return out.reshape(N, -1)
    flat = hist.reshape(N, -1)
    if norm == "window":
        return flat / np.sqrt(np.sum(flat**2, axis=1, keepdims=True) + _EPS**2)
    if norm == "none":
        return flat
    raise ValueError(f"HOG normalization must be 'l2hys-cell', 'window' or 'none', got {norm!r}")


def hog(windows: np.ndarray, orientations: int = 8, cell_px: int = 5, norm: HogNorm = "l2hys-cell") -> np.ndarray:
    """HOG feature vectors of windows (N, h, w) -> (N, m), m = (h//cell_px)(w//cell_px) orientations.

    With the defaults and norm="l2hys-cell" each row equals
    `skimage.feature.hog(window, orientations=8, pixels_per_cell=(5, 5), cells_per_block=(1, 1))`.
    One window (h, w) gives one vector (m,).
    """
    windows = np.asarray(windows)
    single = windows.ndim == 2
    hist = cell_histograms(windows[None] if single else windows, orientations, cell_px)
    out = normalize(hist, norm)
    return out[0] if single else out
