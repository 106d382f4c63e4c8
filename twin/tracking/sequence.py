"""What a tracker consumes and produces, and the loop that runs one over a sequence.

Input contract (from the X-ray sensor): images (T, 2, H, W) float32 or uint8 (view 0 = AP,
view 1 = lateral); an `XrayViews` (P, source_m, image shape); the tumor at t = 0, known
(the paper: "the initial tumor position is given (by table alignment, etc)", section
2.1): its 3D center and its bounding box in each view, `InitialTumor`.

Output per method, `TrackResult`: center_m (T, 3) world m, uv_px (T, 2, 2) per view,
lost (T,) bool, ms_train, ms_window and ms_per_frame (T,). Frame 0 is the training frame:
its estimate is the given initial position and its time is NaN. A frame flagged lost
keeps the tracker's estimate when it has one; after a window has left the detector the
track is over and every later estimate is NaN (and lost).

Bad input raises `TrackingInputError` (a ValueError) with a one-line message naming what
is wrong and what is allowed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from twin.tracking.backproject import XrayViews

VIEWS = ("ap", "lateral")
MIN_WINDOW_PX = 5
"""Smallest tracking window side, px: one HOG cell (section 2.1: 5 x 5 blocks)."""


class TrackingInputError(ValueError):
    """Input a tracker cannot use (bad images, geometry or initial tumor), one line."""


@dataclass(frozen=True)
class InitialTumor:
    """The tumor at t = 0, known to the tracker (section 2.1)."""

    center_m: np.ndarray
    """(3,) tumor center, world, m."""
    box_px: np.ndarray
    """(2, 4) the tumor's bounding box in each view, (u0, v0, u1, v1), px."""

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, float)
        b = np.asarray(self.box_px, float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise TrackingInputError(f"initial center_m must be 3 finite world coordinates (m), got {c.tolist()}")
        if b.shape != (2, 4) or not np.all(np.isfinite(b)):
            raise TrackingInputError(f"initial box_px must be (2, 4) finite (u0, v0, u1, v1) per view, got shape {b.shape}")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "box_px", b)

    def box_size_px(self) -> np.ndarray:
        """(2, 2) (width, height) of each view's box, px."""
        return np.stack([self.box_px[:, 2] - self.box_px[:, 0], self.box_px[:, 3] - self.box_px[:, 1]], axis=1)


@dataclass(frozen=True)
class Estimate:
    """One frame's output of a tracker."""

    center_m: np.ndarray
    """(3,) tumor center, world, m (NaN when the track is over)."""
    uv_px: np.ndarray
    """(2, 2) tumor center in each view, px."""
    lost: bool
    """The tracker lost the tumor at this frame (failure.py)."""


@dataclass
class TrackResult:
    """A method's estimates over a sequence."""

    method: str
    center_m: np.ndarray
    """(T, 3) world, m."""
    uv_px: np.ndarray
    """(T, 2, 2) per view (u, v), px."""
    lost: np.ndarray
    """(T,) bool."""
    ms_train: float
    """Training time at frame 0, ms (hypotheses, features, fit; window selection excluded)."""
    ms_window: float
    """Optimal-window selection time at frame 0, ms (0 when off)."""
    ms_per_frame: np.ndarray = field(repr=False)
    """(T,) tracking time of each frame, ms (NaN at frame 0)."""

    def arrays(self, prefix: str = "xray") -> dict[str, np.ndarray]:
        """The estimates.npz arrays: {prefix}_{method}_center_m, _uv_px, _lost, _ms_per_frame."""
        key = f"{prefix}_{self.method}"
        return {f"{key}_center_m": self.center_m, f"{key}_uv_px": self.uv_px, f"{key}_lost": self.lost,
                f"{key}_ms_per_frame": self.ms_per_frame}


class Tracker(Protocol):
    """A tumor tracker on an X-ray pair: trained on frame 0, then fed one frame pair at a time."""

    name: str
    ms_window: float

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        """Learn from the first pair (2, H, W) float32 with the tumor known."""

    def track(self, images: np.ndarray) -> Estimate:
        """Estimate the tumor in the next pair (2, H, W) float32."""


def check_images(images: np.ndarray, pair: XrayViews | None = None) -> np.ndarray:
    """Validate a sequence (T, 2, H, W) and return it unchanged (the loop converts frames
    to float32 one at a time: a 900-frame 512 px uint8 sequence stays 470 MB, not 1.9 GB)."""
    a = np.asarray(images)
    if a.ndim != 4 or a.shape[1] != 2:
        raise TrackingInputError(f"images must be (T, 2, H, W) (two views per frame), got shape {a.shape}")
    if a.shape[0] < 2:
        raise TrackingInputError(f"images has {a.shape[0]} frame(s); tracking needs at least 2 "
                                 "(frame 0 trains, later frames are tracked)")
    if a.dtype.kind not in "uif":
        raise TrackingInputError(f"images must be uint8, uint16 or float, got dtype {a.dtype}")
    if pair is not None and a.shape[2:] != pair.image_shape:
        raise TrackingInputError(f"images are {a.shape[2]} x {a.shape[3]} px but the geometry's detector is "
                                 f"{pair.image_shape[0]} x {pair.image_shape[1]} px")
    if a.dtype.kind == "f":
        for t in range(len(a)):  # frame by frame: no sequence-sized boolean temporary
            bad = ~np.isfinite(a[t])
            if bad.any():
                k = int(np.argwhere(bad)[0][0])
                raise TrackingInputError(f"images have {int(bad.sum())} NaN/inf pixel(s) at frame {t}, first in "
                                         f"view {VIEWS[k]}; all pixels must be finite")
    return a


def check_initial(pair: XrayViews, init: InitialTumor) -> None:
    """The initial boxes must lie on the detectors, hold one HOG cell, and contain the
    projection of the initial center."""
    H, W = pair.image_shape
    uv = pair.project(init.center_m)
    for k, name in enumerate(VIEWS):
        u0, v0, u1, v1 = init.box_px[k]
        box = f"({u0:.1f}, {v0:.1f}, {u1:.1f}, {v1:.1f})"
        if not (0.0 <= u0 < u1 <= W and 0.0 <= v0 < v1 <= H):
            raise TrackingInputError(f"initial box of view {name} (u0, v0, u1, v1) = {box} px is not inside the "
                                     f"{W} x {H} px detector; it needs 0 <= u0 < u1 <= {W}, 0 <= v0 < v1 <= {H}")
        if u1 - u0 < MIN_WINDOW_PX or v1 - v0 < MIN_WINDOW_PX:
            raise TrackingInputError(f"initial box of view {name} is {u1 - u0:.1f} x {v1 - v0:.1f} px; a tracking "
                                     f"window must hold one HOG cell, at least {MIN_WINDOW_PX} x {MIN_WINDOW_PX} px")
        if not (u0 <= uv[k, 0] <= u1 and v0 <= uv[k, 1] <= v1):
            raise TrackingInputError(f"initial center projects to (u, v) = ({uv[k, 0]:.1f}, {uv[k, 1]:.1f}) px in "
                                     f"view {name}, outside its box {box}; the box must contain the center")


def track_sequence(tracker: Tracker, images: np.ndarray, pair: XrayViews, init: InitialTumor,
                   rng: np.random.Generator) -> TrackResult:
    """Train `tracker` on frame 0 of images (T, 2, H, W) and track frames 1..T-1."""
    frames = check_images(images, pair)
    check_initial(pair, init)
    T = len(frames)
    center = np.full((T, 3), np.nan)
    uv = np.full((T, 2, 2), np.nan)
    lost = np.zeros(T, bool)
    ms = np.full(T, np.nan)
    first = frames[0].astype(np.float32)
    started = time.perf_counter()
    tracker.train(first, init, rng)
    ms_train = (time.perf_counter() - started) * 1e3 - tracker.ms_window
    center[0], uv[0] = init.center_m, pair.project(init.center_m)
    for t in range(1, T):
        frame = frames[t].astype(np.float32)  # not part of the tracker's time
        started = time.perf_counter()
        est = tracker.track(frame)
        ms[t] = (time.perf_counter() - started) * 1e3
        center[t], uv[t], lost[t] = est.center_m, est.uv_px, est.lost
    return TrackResult(method=tracker.name, center_m=center, uv_px=uv, lost=lost, ms_train=ms_train,
                       ms_window=tracker.ms_window, ms_per_frame=ms)
