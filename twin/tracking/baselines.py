"""The baselines of the X-ray paper's section 3: OF, PHOG, and an NCC template tracker.

- OF (`OpticalFlowTracker`): "first finds the tumor motions on the two X-ray views and then
  estimates the 3D tumor position through back projection. We compute the optical flow
  between two consecutive frames in full resolution" (section 3). The paper used Sun, Roth
  & Black's Classic+NL [14]; not available here, we use OpenCV's dense Farneback flow on
  the full image (the closest dense, full-resolution method at hand) and move each view's
  window by the mean flow inside it, then back-project (section 2.3).
- PHOG (`HogParticleFilter`): "a HOG based particle filter ... uses the same number of 3D
  particles as the Pl1 method but computes the observation likelihood from HOG feature
  matching" (section 3). Pl1's particle count is not given; we use 600, the regression's
  hypothesis count. State: the 3D tumor center; motion: Gaussian random walk; likelihood
  exp(-d^2 / 2 sigma^2), d the distance of the concatenated HOG of both projected windows
  to the frame-0 template, sigma the median d of windows displaced by one typical step;
  estimate: the particle of largest weight (the paper speaks of "the mode of the
  approximated pdf"); systematic resampling every frame.
- template (`TemplateTracker`): normalized cross-correlation of each view's frame-0 tumor
  patch over a search region around the previous position (cv2.matchTemplate,
  TM_CCOEFF_NORMED), parabolic sub-pixel peak, back-projection. The reference [7] of the
  paper is a multiple-template NCC tracker; this is its single-template core.
- The paper's l1 particle filter (Pl1, Mei & Ling [15]) is out of scope: not implemented.

Loss rules (failure.py): all baselines stop when a window leaves the detector (rule 1) and
flag a jump of the 3D estimate (rule 4); OF and the template, one 2D estimate per view,
flag views whose rays miss each other (rule 2); PHOG flags a best particle farther from the
frame-0 HOG template than a window one random-walk step off (its likelihood scale sigma),
the template tracker an NCC peak below that of a frame-0 window one tumor step off
(failure.TemplateProbe) (rule 3). They are trained on the whole frame as published: on the
twin their windows, too, are mostly ribs that move less far than the tumor (layers.py),
which OF and the template follow, in both views alike, so that none of the rules sees it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from twin.tracking.backproject import XrayViews, triangulate
from twin.tracking.failure import LossParams, TemplateProbe, inside_detector, jumped, ray_gap_px
from twin.tracking.regression import WindowFeatures, projected_window
from twin.tracking.sequence import Estimate, InitialTumor
from twin.tracking.warp import sample_windows

_NAN_ESTIMATE = (np.full(3, np.nan), np.full((2, 2), np.nan))


@dataclass(frozen=True, kw_only=True)
class OpticalFlowParams:
    """Dense optical flow (OpenCV Farneback) settings."""

    pyr_levels: int = 4
    """Pyramid levels (0: full resolution only); 4 reach motions of ~30 px."""
    window_px: int = 15
    """Averaging window of the polynomial expansion, px."""
    iterations: int = 3
    """Iterations per pyramid level."""
    poly_n: int = 5
    """Neighbourhood of the polynomial expansion, px."""
    poly_sigma: float = 1.1
    """Gaussian sigma of the polynomial expansion, px."""


@dataclass(frozen=True, kw_only=True)
class ParticleParams:
    """HOG particle filter (PHOG) settings."""

    n_particles: int = 600
    """3D particles (the regression's n; the paper: "the same number ... as the Pl1 method")."""
    step_mm: float = 2.0
    """Std of the random-walk motion model per world axis and frame, mm."""


@dataclass(frozen=True, kw_only=True)
class TemplateParams:
    """NCC template tracker settings."""

    search_mm: float = 6.0
    """Half-width of the search region around the previous position, mm at the tumor."""


def _to_u8(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip((image - lo) * (255.0 / max(hi - lo, 1e-6)), 0, 255).astype(np.uint8)


def _planar_frames(center_px: np.ndarray, size_px: np.ndarray) -> np.ndarray:
    """(N, 3, 3) axis-aligned windows of size (w, h) at centres (N, 2)."""
    c = np.atleast_2d(center_px)
    M = np.zeros((len(c), 3, 3))
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = size_px[0], size_px[1], 1.0
    M[:, :2, 2] = c
    return M


def _native_grid(size_px: np.ndarray, cell_px: int = 5) -> tuple[int, int]:
    """One sample per pixel, rounded to whole HOG cells."""
    return (max(1, round(float(size_px[1]) / cell_px)) * cell_px, max(1, round(float(size_px[0]) / cell_px)) * cell_px)


class _BackProjected2D:
    """Common part of the 2D-per-view baselines: windows, loss rules, back-projection."""

    name = ""

    def __init__(self, pair: XrayViews, loss: LossParams | None = None):
        self.pair, self.loss = pair, loss or LossParams()
        self.ms_window = 0.0
        self.center = np.zeros((2, 2))
        self.size = np.zeros((2, 2))
        self.over = False

    def _start(self, images: np.ndarray, init: InitialTumor) -> None:
        self.center = self.pair.project(init.center_m)
        self.size = init.box_size_px()
        self.previous_m = init.center_m
        self.gap_px = 0.0
        self.over = False

    def _finish(self, centers: np.ndarray, own_lost: bool = False) -> Estimate:
        """The estimate from the views' centres (2, 2) px: rule 1 (over), else rules 2 and 4
        and the tracker's own rule 3 (`own_lost`)."""
        corners = np.stack([centers[k] + 0.5 * self.size[k] * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
                            for k in range(2)])
        if not inside_detector(corners, self.pair.image_shape):
            self.over = True
            return Estimate(*_NAN_ESTIMATE, True)
        self.center = centers
        center_m = triangulate(self.pair, centers)
        self.gap_px = ray_gap_px(self.pair, centers, center_m)
        lost = own_lost or self.gap_px > self.loss.max_ray_gap_px or jumped(self.previous_m, center_m, self.loss)
        self.previous_m = center_m
        return Estimate(center_m, centers.copy(), lost)


class OpticalFlowTracker(_BackProjected2D):
    """OF: dense Farneback flow between consecutive frames, mean over the window, back-projected."""

    name = "of"

    def __init__(self, pair: XrayViews, params: OpticalFlowParams | None = None, loss: LossParams | None = None):
        super().__init__(pair, loss)
        self.params = params or OpticalFlowParams()
        self.previous: list[np.ndarray] = []

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        self._start(images, init)
        # 8-bit input for Farneback, with one gray-level window for the whole sequence.
        self.lo = [float(np.percentile(images[k], 0.5)) for k in range(2)]
        self.hi = [float(np.percentile(images[k], 99.5)) for k in range(2)]
        self.previous = [_to_u8(images[k], self.lo[k], self.hi[k]) for k in range(2)]

    def track(self, images: np.ndarray) -> Estimate:
        if self.over:
            return Estimate(*_NAN_ESTIMATE, True)
        p = self.params
        centers = self.center.copy()
        for k in range(2):
            frame = _to_u8(images[k], self.lo[k], self.hi[k])
            flow = cv2.calcOpticalFlowFarneback(self.previous[k], frame, None, 0.5, p.pyr_levels, p.window_px,
                                                p.iterations, p.poly_n, p.poly_sigma, 0)
            self.previous[k] = frame
            window = _planar_frames(self.center[k], self.size[k])
            grid = _native_grid(self.size[k], 1)
            du = sample_windows(np.ascontiguousarray(flow[..., 0]), window, grid).mean()
            dv = sample_windows(np.ascontiguousarray(flow[..., 1]), window, grid).mean()
            centers[k] += (du, dv)
        return self._finish(centers)


class TemplateTracker(_BackProjected2D):
    """template: NCC of the frame-0 patch of each view around the previous position."""

    name = "template"

    def __init__(self, pair: XrayViews, params: TemplateParams | None = None, loss: LossParams | None = None):
        super().__init__(pair, loss)
        self.params = params or TemplateParams()
        self.templates: list[np.ndarray] = []

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        self._start(images, init)
        self.patch_px = np.maximum(np.round(self.size).astype(int), 3)  # (2, 2) template (w, h) in whole pixels
        self.search_px = np.ceil(self.params.search_mm * 1e-3 / self.pair.pixel_size_m(init.center_m)).astype(int)
        self.templates = [self._sample(images[k], self.center[k], self.patch_px[k]) for k in range(2)]
        step_px = self.loss.template_probe_mm * 1e-3 / self.pair.pixel_size_m(init.center_m)
        self.probe = TemplateProbe(self.templates, self._sample, images, self.center, self.patch_px, step_px)
        self.peaks = np.ones(2)

    @staticmethod
    def _sample(image: np.ndarray, center: np.ndarray, size_px: np.ndarray) -> np.ndarray:
        """Pixel-spaced samples (h, w) of a window of size (w, h) px centred at center (u, v)."""
        w, h = int(size_px[0]), int(size_px[1])
        return sample_windows(image, _planar_frames(center, np.array([w, h], float)), (h, w))[0]

    def track(self, images: np.ndarray) -> Estimate:
        if self.over:
            return Estimate(*_NAN_ESTIMATE, True)
        centers = self.center.copy()
        for k in range(2):
            r = self.search_px[k]
            region = self._sample(images[k], self.center[k], self.patch_px[k] + 2 * r)
            score = cv2.matchTemplate(region, self.templates[k], cv2.TM_CCOEFF_NORMED)
            i, j = np.unravel_index(int(np.argmax(score)), score.shape)
            self.peaks[k] = float(score[i, j])
            centers[k] += (j - r + _parabola(score[i, max(j - 1, 0):j + 2], j),
                           i - r + _parabola(score[max(i - 1, 0):i + 2, j], i))
        return self._finish(centers, self.probe.lost(self.peaks))


def _parabola(values: np.ndarray, index: int) -> float:
    """Sub-sample offset of a peak from three samples around it (0 at the border)."""
    if len(values) != 3 or index == 0:
        return 0.0
    a, b, c = values
    denom = a - 2 * b + c
    return float(np.clip(0.5 * (a - c) / denom, -0.5, 0.5)) if denom < 0 else 0.0


class HogParticleFilter:
    """PHOG: 3D particle filter with a HOG likelihood in both views."""

    name = "phog"

    def __init__(self, pair: XrayViews, params: ParticleParams | None = None, loss: LossParams | None = None):
        self.pair, self.params, self.loss = pair, params or ParticleParams(), loss or LossParams()
        self.ms_window = 0.0
        self.over = False

    def _frames(self, centers_m: np.ndarray) -> np.ndarray:
        M = np.broadcast_to(self.M0, (len(centers_m), 4, 4)).copy()
        M[:, :3, 3] = centers_m
        return M

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        self.rng = rng
        c = init.center_m
        sizes = init.box_size_px()
        px_m = self.pair.pixel_size_m(c)
        side_m = float(np.mean(sizes.mean(axis=1) * px_m))
        self.M0 = np.eye(4)
        self.M0[:3, :3] *= side_m
        self.M0[:3, 3] = c
        self.features = WindowFeatures([projected_window(self.pair, k, self.M0, sizes[k], _native_grid(sizes[k]))
                                        for k in range(2)], norm="window")
        self.template = self.features(images, self.M0[None])[0]
        step = self.params.step_mm * 1e-3
        probe = self.features(images, self._frames(c + rng.normal(0.0, step, (200, 3))))
        self.sigma = float(np.median(np.linalg.norm(probe - self.template, axis=1)))
        self.distance = 0.0
        self.previous_m = c
        self.particles = np.broadcast_to(c, (self.params.n_particles, 3)).copy()
        self.over = False

    def track(self, images: np.ndarray) -> Estimate:
        if self.over:
            return Estimate(*_NAN_ESTIMATE, True)
        n = self.params.n_particles
        self.particles = self.particles + self.rng.normal(0.0, self.params.step_mm * 1e-3, (n, 3))
        h = self.features(images, self._frames(self.particles))
        d2 = np.sum((h - self.template) ** 2, axis=1)
        logw = -0.5 * (d2 - d2.min()) / self.sigma**2
        w = np.exp(logw)
        w /= w.sum()
        best = int(np.argmax(w))
        center = self.particles[best].copy()
        self.distance = float(np.sqrt(d2[best])) / self.sigma  # loss rule 3: 1 = one random-walk step off
        # Systematic resampling.
        positions = (self.rng.random() + np.arange(n)) / n
        self.particles = self.particles[np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)]
        if not inside_detector(self.features.corners(self._frames(center[None])[0]), self.pair.image_shape):
            self.over = True
            return Estimate(*_NAN_ESTIMATE, True)
        uv = self.pair.project(center)
        lost = self.distance > self.loss.phog_max_distance or jumped(self.previous_m, center, self.loss)
        self.previous_m = center
        return Estimate(center, uv, lost)
