"""Regression tracking on the affine Lie group: 2DR and 3DR (section 2 of the X-ray paper).

Training (section 2.1, eq. 1, 2, 6; Figure 3): on the first image pair only, draw n random
incremental motions dM_i = exp(y_i) around the identity, take the features h_{0,i} in the
window M_0 dM_i^{-1} (the tumor seen as if it had moved by dM_i), stack X = (h_{0,i}^T)
(n x m) and Y = (log dM_i^T) = (y_i^T) (n x d), and solve the ridge regression
Omega = (X^T X + lambda I)^{-1} X^T Y (eq. 2). Tracking (eq. 3-5): M_t = M_{t-1} exp(h_t^T Omega),
h_t the features of frame t in the window M_{t-1}.

- 2DR (section 2.3): one 2D model per view, M 3x3 from the centred unit square to detector
  pixels; the two window centres are back-projected to the midpoint of the shortest
  segment between the rays from the sources (`backproject.ray_midpoint`).
- 3DR (section 2.2): one joint model, M* 4x4 from the centred unit cube to the world (m);
  each view's window is the projection through P of a planar patch of the cube (see
  `projected_window`), the two views' features are concatenated, d = 12.

Two settings of the same classes (twin.tracking.METHODS):
- "2dr", "3dr": the paper as published (`PAPER_REGRESSION`, `window.PAPER_WINDOW`): the
  whole frame warped by each hypothesis (Figure 3), HOG on the image at native resolution,
  the section 2.4 optimal window.
- "2dr-layered", "3dr-layered": this project's training (`LAYERED_REGRESSION`, a fixed
  1.4 x box). On the twin's DRRs the window holds a faint tumor over ribs that move less
  far than it, and a model trained on the whole frame warped by each hypothesis reads the
  ribs and follows the tumor at a fraction of its motion. So each hypothesis moves the
  tumor layer by dM_i and the anatomy layer by an independent translation within
  `anatomy_shift_mm` (layers.py); tracking (eq. 3) is unchanged. The layered training is
  for the twin's regime (an untextured tumor over anatomy that does not move with it);
  where the window's texture moves with the tumor (a textured tumor, the paper's 4DCT
  lungs) the paper's training is the better one: the radial tumor layer leaves the texture
  in the anatomy, which the model learns to ignore. tests/test_tracking_regression.py
  checks both regimes.

Choices where the paper is vague (each compared with its alternatives on twin runs and on
the synthetic sequences of experiments/bench_tracking.py --run --run-ablations):
- Hypotheses are drawn uniformly in the Lie algebra (the same as drawing dM and taking its
  log). Translation within +-`max_step_mm` per world axis: the paper bounds the sampling
  by "the maximum translational and rotational motion constraints typical for tumor
  motion"; 4 mm covers the largest step of 15 mm SI breathing at 5 Hz with a margin.
  Translation only (`max_linear` 0): the paper's "the motion can be constrained to be
  translational only"; with the anatomy layer moving independently, the nine linear
  coefficients of 3DR would absorb anatomy motion.
- The anatomy layer's translation is uniform within `anatomy_shift_mm` per world axis
  (x left, y superior, z anterior), drawn independently of the tumor's hypothesis: it
  must cover the tumor's displacement relative to the overlying anatomy over the whole
  sequence, not a per-frame step; wider bounds cost accuracy. In 2DR the bound is
  projected into each view with the projection's Jacobian at the tumor.
- n = 600 (the paper's value, given for 2D) for both models. The layered variants keep
  n > m (section 2.1) by sampling each window on a grid of at most (n - 1) / (8 views) HOG
  cells (`grid_shape`); the paper's sample the image at native resolution.
- lambda is not given: lambda = `ridge` * trace(X_c^T X_c) / m (X_c: X centred), so that the
  regularization does not depend on the features' scale.
- No intercept, as eq. 1-3.
- HOG normalization is not given: whole-window L2 (`hog.py`). Its gradient filter is not
  given either: the layered variants smooth the image with a Gaussian of `smooth_px` first (only under the
  windows, warp.smoothed_region), because on the twin's 8-bit DRRs the noise has more
  [-1, 0, 1]-gradient energy around the tumor than the tumor's own faint rim.
- One regression step per frame, as eq. 3.
- A window is centred on the projection of the known 3D centre; its size is chosen by
  section 2.4 (the paper's variants) or 1.4 times the tumor's box (the layered variants,
  window.py): the tumor's whole outline is in it, which the layered training needs.

History and ablations: experiments/results/notes/regression_training.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.linalg

from twin.blas import one_blas_thread
from twin.tracking import lie
from twin.tracking.backproject import XrayViews, triangulate
from twin.tracking.failure import FeatureNovelty, LossParams, inside_detector, jumped, probe_offsets, ray_gap_px
from twin.tracking.hog import HogNorm, hog
from twin.tracking.layers import split_layers
from twin.tracking.sequence import Estimate, InitialTumor
from twin.tracking.warp import corners_px, sample_windows, smoothed_region
from twin.tracking.window import WindowParams, optimal_scale


@dataclass(frozen=True, kw_only=True)
class RegressionParams:
    """Regression tracker (2DR and 3DR) settings."""

    n_hypotheses: int = 600
    """n, random motion hypotheses of the training set (section 2.1: 600)."""
    max_step_mm: float = 4.0
    """Translation bound of the hypotheses, per world axis, mm at the tumor: the largest
    tumor increment between two frames (15 mm SI breathing at 4 s and 5 Hz: about 3 mm)."""
    max_linear: float = 0.0
    """Bound of each linear (rotation/scale/shear) coefficient of the hypotheses' log-motion
    (0.01: about 0.6 deg of rotation or 1 % of scale per frame; 0 = translation only)."""
    ridge: float = 0.1
    """lambda of eq. 1-2, relative to the mean feature variance."""
    intercept: bool = False
    """Fit an (unpenalized) intercept; the paper's eq. 1-3 have none."""
    iterations: int = 1
    """Regression steps per frame (eq. 3 once per frame: 1)."""
    hog_norm: HogNorm = "window"
    """HOG normalization (hog.py)."""
    orientations: int = 8
    """HOG bins (section 2.1: 8)."""
    cell_px: int = 5
    """HOG cell side in window samples (section 2.1: 5)."""
    retrain_ratio: float | None = None
    """Re-train on the current frame when the feature residual exceeds this many typical
    increments (section 2.1: "the model can be relearned ... if necessary"); None: never."""
    anatomy_shift_mm: tuple[float, float, float] = (3.0, 8.0, 3.0)
    """Bounds along the world axes (x left, y superior, z anterior), mm, of the anatomy
    layer's translation in the training hypotheses, independent of the tumor's (layers.py);
    all 0: the paper's training, the whole frame warped by each hypothesis."""
    smooth_px: float = 1.5
    """Gaussian sigma, detector px, of the smoothing before the HOG gradients (0: none)."""
    grid: Literal["capped", "native"] = "capped"
    """Window sampling: "native", one sample per detector pixel rounded to whole HOG cells
    (the paper's HOG on the image itself); "capped", the same coarsened until m < n
    (`grid_shape`)."""

    def __post_init__(self) -> None:
        if self.n_hypotheses < 2 * self.orientations + 2:
            raise ValueError(f"n_hypotheses = {self.n_hypotheses} is too small for one HOG cell per view")
        if self.iterations < 1:
            raise ValueError(f"iterations = {self.iterations} must be >= 1")
        if len(self.anatomy_shift_mm) != 3 or min(self.anatomy_shift_mm) < 0 or self.smooth_px < 0:
            raise ValueError("anatomy_shift_mm and smooth_px must be >= 0")
        if self.grid not in ("capped", "native"):
            raise ValueError(f"grid = {self.grid!r} must be 'capped' or 'native'")

    def grid_of(self, size_px: np.ndarray, n_views: int) -> tuple[int, int]:
        """The sampling grid (gh, gw) of a window of size_px (w, h) in a model of n_views views."""
        return grid_shape(size_px, n_views, self.n_hypotheses, self.cell_px, self.orientations, self.intercept,
                          cap=self.grid == "capped")


PAPER_REGRESSION = RegressionParams(anatomy_shift_mm=(0.0, 0.0, 0.0), smooth_px=0.0, grid="native")
"""The X-ray paper's regression as published (methods "2dr", "3dr"): the whole training frame
warped by each hypothesis (Figure 3, no layers), HOG of 8 bins on 5 x 5-pixel cells of the
image at native resolution (section 2.1: no resampling, no cap on the cells, no smoothing
before the gradients). The rest is as `RegressionParams`: n = 600, translation-only
hypotheses within +-4 mm (section 2.1 allows both), lambda and the whole-window HOG norm
(the paper gives neither). At native resolution a window of 9 x 9 cells or more (from about
43 px, 2DR) or 7 x 7 per view (from about 33 px, 3DR) has m >= n, against section 2.1's n > m: the ridge term keeps eq. 2 well
posed; the paper states n = 600 and does not resample."""

LAYERED_REGRESSION = RegressionParams()
"""This project's regression (methods "2dr-layered", "3dr-layered"): the layered tumor/anatomy
training (layers.py), smoothing of 1.5 px before the HOG gradients, the grid capped so that
m < n (74 cells for 2DR, 37 per view for 3DR at n = 600)."""


def grid_shape(size_px: np.ndarray, n_views: int, n_hypotheses: int, cell_px: int = 5,
               orientations: int = 8, intercept: bool = False, cap: bool = True) -> tuple[int, int]:
    """Sampling grid (gh, gw) of a window of size_px (w, h): one sample per pixel rounded to
    whole cells, and with cap coarsened (keeping the aspect) until the feature length m of
    all n_views views stays below n_hypotheses (section 2.1: n > m)."""
    cx = max(1, round(float(size_px[0]) / cell_px))
    cy = max(1, round(float(size_px[1]) / cell_px))
    if not cap:
        return cy * cell_px, cx * cell_px
    budget = (n_hypotheses - 1 - int(intercept)) // (orientations * n_views)
    if cx * cy > budget:
        f = np.sqrt(budget / (cx * cy))
        cx, cy = max(1, int(cx * f)), max(1, int(cy * f))
        while cx * cy > budget:
            if cx >= cy:
                cx -= 1
            else:
                cy -= 1
    return cy * cell_px, cx * cell_px


@dataclass(frozen=True)
class ViewWindow:
    """One view's tracking window as a function of the motion state M (D x D):
    H(M) = pre @ M @ post, a homography from the window's unit square to detector pixels.
    2D: pre = post = I (H = M). 3D (`ProjectedWindow`): pre = P_k, post = B_k."""

    view: int
    pre: np.ndarray
    """(3, D)."""
    post: np.ndarray
    """(D, 3)."""
    grid: tuple[int, int]
    """(gh, gw) samples of the window."""

    def homographies(self, frames: np.ndarray) -> np.ndarray:
        """(N, 3, 3) windows of the states frames (N, D, D)."""
        return self.pre @ frames @ self.post


def projected_window(pair: XrayViews, view: int, M0: np.ndarray, size_px: np.ndarray,
                     grid: tuple[int, int]) -> ViewWindow:
    """The 3DR window of one view (section 2.2: "we project dM_i^* on the orthogonal X-ray
    image planes"): the planar patch c + x a + y b of the 3D object (x, y in [-1/2, 1/2]),
    with a, b orthogonal to the view's central axis and projecting at the tumor centre c to
    the 2D window's sides (w, 0) and (0, h) px. Such a patch keeps its depth, so at M0 its
    projection is exactly the view's 2D window; under a 3D motion M it is the exact
    perspective image of the moved patch, H = P M B."""
    c = M0[:3, 3]
    axis = pair.P[view, 2, :3] / np.linalg.norm(pair.P[view, 2, :3])
    A = np.vstack([pair.jacobian(c, view), axis])
    a = np.linalg.solve(A, [size_px[0], 0.0, 0.0])
    b = np.linalg.solve(A, [0.0, size_px[1], 0.0])
    world_patch = np.zeros((4, 3))
    world_patch[:3, 0], world_patch[:3, 1], world_patch[:3, 2], world_patch[3, 2] = a, b, c, 1.0
    return ViewWindow(view=view, pre=pair.P[view], post=np.linalg.inv(M0) @ world_patch, grid=grid)


class WindowFeatures:
    """Concatenated HOG features of the windows of all views, batched over motion states."""

    def __init__(self, windows: list[ViewWindow], norm: HogNorm, orientations: int = 8, cell_px: int = 5,
                 smooth_px: float = 0.0):
        self.windows = list(windows)
        self.norm, self.orientations, self.cell_px, self.smooth_px = norm, orientations, cell_px, smooth_px
        self.m = sum((w.grid[0] // cell_px) * (w.grid[1] // cell_px) * orientations for w in self.windows)

    def __call__(self, images: np.ndarray, frames: np.ndarray, anatomy: np.ndarray | None = None,
                 anatomy_frames: np.ndarray | None = None) -> np.ndarray:
        """Features (N, m) of images (V, H, W) float32 in the windows of states (N, D, D).

        With anatomy (V, H, W) and anatomy_frames (N, D, D), each window is the sum of the
        images' window at `frames` and the anatomy's window at `anatomy_frames` (the two
        layers of layers.py moved independently). Each image is smoothed with smooth_px
        (only the region under the windows) before sampling."""
        out = np.empty((len(frames), self.m))
        col = 0
        for w in self.windows:
            H = w.homographies(frames)
            image, H = smoothed_region(images[w.view], H, self.smooth_px)
            if anatomy is not None:
                back, HB = smoothed_region(anatomy[w.view], w.homographies(anatomy_frames), self.smooth_px)
            m = (w.grid[0] // self.cell_px) * (w.grid[1] // self.cell_px) * self.orientations
            # Sample and describe ~64k pixels at a time: the temporaries stay in cache.
            chunk = max(1, (1 << 16) // (w.grid[0] * w.grid[1]))
            for i in range(0, len(H), chunk):
                windows = sample_windows(image, H[i:i + chunk], w.grid)
                if anatomy is not None:
                    windows += sample_windows(back, HB[i:i + chunk], w.grid)
                out[i:i + chunk, col:col + m] = hog(windows, self.orientations, self.cell_px, self.norm)
            col += m
        return out

    def corners(self, frame: np.ndarray) -> np.ndarray:
        """(V, 4, 2) detector corners of each view's window at state frame (D, D)."""
        return np.stack([corners_px(w.homographies(frame[None])[0]) for w in self.windows])


def ridge_fit(X: np.ndarray, Y: np.ndarray, ridge: float, intercept: bool) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2: Omega (m, d) = (X^T X + lambda I)^{-1} X^T Y, lambda = ridge * trace(X_c^T X_c) / m.
    With intercept, X and Y are centred first and the bias (d,) returned; else bias = 0."""
    m = X.shape[1]
    mean_x = X.mean(axis=0)
    lam = ridge * float(np.sum((X - mean_x) ** 2)) / m
    if intercept:
        Xf, Yf = X - mean_x, Y - Y.mean(axis=0)
    else:
        Xf, Yf = X, Y
    X32 = Xf.astype(np.float32)
    with one_blas_thread():
        G = (X32.T @ X32).astype(np.float64)  # float32 Gram: faster; lambda keeps it well conditioned
        G[np.diag_indices(m)] += max(lam, 1e-12)
        omega = scipy.linalg.cho_solve(scipy.linalg.cho_factor(G, check_finite=False), Xf.T @ Yf,
                                       check_finite=False)
    bias = (Y.mean(axis=0) - mean_x @ omega) if intercept else np.zeros(Y.shape[1])
    return omega, bias


class LieRegression:
    """The regression model of one motion state: training (eq. 1, 2, 6) and tracking (eq. 3-5).

    k = 2 (3x3 M, d = 6) or 3 (4x4 M, d = 12); `bounds` (d,) are the half-widths of the
    uniform hypothesis distribution in algebra coordinates (lie.py's order).
    """

    def __init__(self, k: int, features: WindowFeatures, params: RegressionParams, bounds: np.ndarray,
                 loss: LossParams, anatomy_bounds: np.ndarray | None = None):
        self.k, self.features, self.params, self.loss = k, features, params, loss
        self.bounds = np.asarray(bounds, float)
        if self.bounds.shape != (lie.n_params(k),):
            raise ValueError(f"bounds must have {lie.n_params(k)} entries")
        self.anatomy_bounds = None if anatomy_bounds is None else np.asarray(anatomy_bounds, float)
        if self.anatomy_bounds is not None and self.anatomy_bounds.shape != self.bounds.shape:
            raise ValueError(f"anatomy_bounds must have {lie.n_params(k)} entries")
        self.omega = np.zeros((features.m, lie.n_params(k)))
        self.bias = np.zeros(lie.n_params(k))
        self.check_rms = 1.0
        self.active = self.bounds > 0
        self.retrained = 0

    def train(self, images: np.ndarray, M0: np.ndarray, rng: np.random.Generator,
              layers: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Fit Omega on images (V, H, W) around the state M0 (Figure 3: windows M0 dM_i^{-1}).

        With layers (tumor, anatomy), each (V, H, W) and summing to images, and
        anatomy_bounds set, hypothesis i shows the tumor layer in the window M0 dM_i^{-1}
        and the anatomy layer in M0 exp(-z_i), z_i an independent draw within
        anatomy_bounds (layers.py); the label is still log dM_i."""
        n, d = self.params.n_hypotheses, lie.n_params(self.k)
        n_check = max(32, n // 10)  # held-out hypotheses: references of residual_ratio and the novelty
        y = rng.uniform(-1.0, 1.0, (n + n_check, d)) * self.bounds
        frames = M0 @ lie.exp(lie.hat(-y, self.k))
        if layers is not None and self.anatomy_bounds is not None and np.any(self.anatomy_bounds > 0):
            z = rng.uniform(-1.0, 1.0, (n + n_check, d)) * self.anatomy_bounds
            X = self.features(layers[0], frames, layers[1], M0 @ lie.exp(lie.hat(-z, self.k)))
        else:
            X = self.features(images, frames)
        self.omega, self.bias = ridge_fit(X[:n], y[:n], self.params.ridge, self.params.intercept)
        held_out = (X[n:] @ self.omega + self.bias - y[n:])[:, self.active] / self.bounds[self.active]
        self.check_rms = max(float(np.sqrt(np.mean(held_out**2))), 1e-9)
        # Loss rule 3 (failure.py): frame-0 windows displaced beyond the hypotheses' range.
        translation = np.zeros(d)
        translation[-self.k:] = self.bounds[-self.k:]
        probes = M0 @ lie.exp(lie.hat(-probe_offsets(translation, self.loss.probe_range), self.k))
        probe_features = self.features(images, probes)
        with one_blas_thread():
            self.novelty = FeatureNovelty(X[:n], X[n:], probe_features)

    def residual_ratio(self, h: np.ndarray) -> float:
        """The model's reading of features h (m,) taken in the window it has just moved to:
        the log-motion it would still apply, per coordinate in units of the hypotheses'
        half-width, RMS, over the same RMS of its errors on the held-out training
        hypotheses. It is no higher on windows pushed off the tumor than at well-tracked
        inhale frames (the model reads little motion in anatomy it never saw), so it is the
        re-training trigger (`retrain_ratio`), not a loss rule (failure.py; figures in
        experiments/results/notes/loss_detection.md)."""
        z = self.predict(h)[self.active] / self.bounds[self.active]
        return float(np.sqrt(np.mean(z**2))) / self.check_rms

    def predict(self, h: np.ndarray) -> np.ndarray:
        """Log-motion y (d,) = h^T Omega (+ bias) of features h (m,)."""
        return h @ self.omega + self.bias

    def step(self, images: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 3: M_t = M_{t-1} exp(h_t^T Omega), `iterations` times. Returns M_t and the
        features at M_t (for the loss rules and re-training)."""
        for _ in range(self.params.iterations):
            h = self.features(images, M[None])[0]
            M = M @ lie.exp(lie.hat(self.predict(h), self.k))
        return M, self.features(images, M[None])[0]


def _planar_frame(center_px: np.ndarray, size_px: np.ndarray) -> np.ndarray:
    """3x3 M mapping the centred unit square to an axis-aligned window (section 2.1)."""
    return np.array([[size_px[0], 0.0, center_px[0]], [0.0, size_px[1], center_px[1]], [0.0, 0.0, 1.0]])


def _view_scales(pair: XrayViews, images: np.ndarray, init: InitialTumor, window: WindowParams,
                 n_views_per_model: int, params: RegressionParams) -> np.ndarray:
    """(2,) optimal window side scale of each view (section 2.4), 1 when selection is off."""
    if not window.optimal:
        return np.full(2, window.box_scale)
    uv = pair.project(init.center_m)
    box = init.box_size_px()

    def grid_for(size: np.ndarray) -> tuple[int, int]:
        return params.grid_of(size, n_views_per_model)

    return np.array([optimal_scale(images[k], uv[k], box[k], grid_for, window, min_px=params.cell_px,
                                   cell_px=params.cell_px, orientations=params.orientations)[0]
                     for k in range(2)])


def _layers(images: np.ndarray, boxes_px: np.ndarray, shift_px: np.ndarray | None,
            params: RegressionParams) -> tuple[np.ndarray, np.ndarray] | None:
    """layers.split_layers of images (2, H, W) with the tumor boxes (2, 4) moved by shift_px
    (2, 2) (re-training at a later frame); None for the paper's training."""
    if max(params.anatomy_shift_mm) <= 0:
        return None
    boxes = np.asarray(boxes_px, float)
    if shift_px is not None:
        boxes = boxes + np.tile(shift_px, 2)
    return split_layers(images, boxes)


_OVER = Estimate(np.full(3, np.nan), np.full((2, 2), np.nan), True)


class _RegressionTracker:
    """What 2DR and 3DR share: their parameters, state flags and the section 2.4 window step."""

    name = ""

    def __init__(self, pair: XrayViews, regression: RegressionParams | None = None,
                 window: WindowParams | None = None, loss: LossParams | None = None, name: str | None = None):
        self.name = name or self.name
        """The method's name in twin.tracking.METHODS (the variants share a class)."""
        self.pair = pair
        self.params = regression or RegressionParams()
        self.window = window or WindowParams()
        self.loss = loss or LossParams()
        self.scales = np.ones(2)
        self.residual = np.zeros(2)
        self.novelty = np.zeros(2)
        """(2,) FeatureNovelty score of the last frame, per view (3DR: the joint model's, twice)."""
        self.gap_px = 0.0
        """Ray gap of the last frame, px (2DR; failure.py rule 2)."""
        self.ms_window = 0.0
        self.over = False
        self.previous_m = np.zeros(3)

    def _choose_window(self, images: np.ndarray, init: InitialTumor, dims: int) -> None:
        """Section 2.4 window scale per view (timed apart: ms_window)."""
        started = time.perf_counter()
        self.scales = _view_scales(self.pair, images, init, self.window, dims, self.params)
        self.ms_window = (time.perf_counter() - started) * 1e3 if self.window.optimal else 0.0


class Regression2DR(_RegressionTracker):
    """2DR (section 2.3): a 2D regression model per view, back-projected to 3D.

    uv_px of an estimate are the two windows' centres (the tracker's own 2D output);
    center_m is their back-projection (`backproject.triangulate`)."""

    name = "2dr"

    def __init__(self, pair: XrayViews, regression: RegressionParams | None = None,
                 window: WindowParams | None = None, loss: LossParams | None = None, name: str | None = None):
        super().__init__(pair, regression, window, loss, name)
        self.models: list[LieRegression] = []
        self.M: list[np.ndarray] = []

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        """Section 2.4 window per view, then eq. 1-2 per view on frame 0 (2, H, W)."""
        p = self.params
        self._choose_window(images, init, 1)
        uv = self.pair.project(init.center_m)
        px_m = self.pair.pixel_size_m(init.center_m)
        box = init.box_size_px()
        self.models, self.M, self.over, self.rng, self.box, self.uv0 = [], [], False, rng, init.box_px, uv
        layers = _layers(images, init.box_px, None, p)
        self.previous_m = init.center_m
        for k in range(2):
            size = self.scales[k] * box[k]
            grid = p.grid_of(size, 1)
            feats = WindowFeatures([ViewWindow(view=k, pre=np.eye(3), post=np.eye(3), grid=grid)],
                                   p.hog_norm, p.orientations, p.cell_px, p.smooth_px)
            step_px = p.max_step_mm * 1e-3 / px_m[k]
            bounds = np.r_[np.full(4, p.max_linear), step_px / size[0], step_px / size[1]]
            anatomy_px = np.abs(self.pair.jacobian(init.center_m, k)) @ (np.asarray(p.anatomy_shift_mm) * 1e-3)
            anatomy_bounds = np.r_[np.zeros(4), anatomy_px / size]
            model = LieRegression(2, feats, p, bounds, self.loss, anatomy_bounds)
            M0 = _planar_frame(uv[k], size)
            model.train(images, M0, rng, layers)
            self.models.append(model)
            self.M.append(M0)

    def track(self, images: np.ndarray) -> Estimate:
        """Eq. 3 in each view, then the ray midpoint (section 2.3)."""
        if self.over:
            return _OVER
        updated = []
        for k, model in enumerate(self.models):
            M, h = model.step(images, self.M[k])
            if not inside_detector(model.features.corners(M), self.pair.image_shape):
                self.over = True
                return _OVER
            self.residual[k] = model.residual_ratio(h)
            with one_blas_thread():  # a BLAS-threaded GEMV costs more than it saves here (see twin.blas)
                self.novelty[k] = model.novelty.score(h)
            updated.append(M)
        self.M = updated
        uv = np.stack([M[:2, 2] for M in self.M])
        if self.params.retrain_ratio is not None and np.any(self.residual > self.params.retrain_ratio):
            layers = _layers(images, self.box, uv - self.uv0, self.params)
            for k, model in enumerate(self.models):
                if self.residual[k] > self.params.retrain_ratio:
                    model.train(images, self.M[k], self.rng, layers)
                    model.retrained += 1
        center = triangulate(self.pair, uv)
        self.gap_px = ray_gap_px(self.pair, uv, center)
        lost = (bool(np.any(self.novelty > self.loss.max_novelty)) or self.gap_px > self.loss.max_ray_gap_px
                or jumped(self.previous_m, center, self.loss))
        self.previous_m = center
        return Estimate(center, uv, lost)


class Regression3DR(_RegressionTracker):
    """3DR (section 2.2): one joint 3D regression model on both views' concatenated features.

    center_m is the centre of the tracked 3D window (M* applied to the cube's centre);
    uv_px its projections."""

    name = "3dr"

    def __init__(self, pair: XrayViews, regression: RegressionParams | None = None,
                 window: WindowParams | None = None, loss: LossParams | None = None, name: str | None = None):
        super().__init__(pair, regression, window, loss, name)
        self.model: LieRegression | None = None
        self.M = np.eye(4)

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        """Section 2.4 window per view, then eq. 1-2 with 3D hypotheses projected into both views."""
        p = self.params
        self._choose_window(images, init, 2)
        c = init.center_m
        px_m = self.pair.pixel_size_m(c)
        sizes = self.scales[:, None] * init.box_size_px()
        side_m = float(np.mean(sizes.mean(axis=1) * px_m))  # the object cube's side, m
        M0 = np.eye(4)
        M0[:3, :3] *= side_m
        M0[:3, 3] = c
        windows = [projected_window(self.pair, k, M0, sizes[k], p.grid_of(sizes[k], 2)) for k in range(2)]
        feats = WindowFeatures(windows, p.hog_norm, p.orientations, p.cell_px, p.smooth_px)
        bounds = np.r_[np.full(9, p.max_linear), np.full(3, p.max_step_mm * 1e-3 / side_m)]
        anatomy_bounds = np.r_[np.zeros(9), np.asarray(p.anatomy_shift_mm) * 1e-3 / side_m]
        self.box, self.uv0 = init.box_px, self.pair.project(c)
        layers = _layers(images, self.box, None, p)
        self.previous_m = c
        self.model = LieRegression(3, feats, p, bounds, self.loss, anatomy_bounds)
        self.model.train(images, M0, rng, layers)
        self.M, self.over, self.rng = M0, False, rng

    def track(self, images: np.ndarray) -> Estimate:
        """Eq. 3 with the 4x4 motion."""
        if self.over:
            return _OVER
        model = self.model
        M, h = model.step(images, self.M)
        if not inside_detector(model.features.corners(M), self.pair.image_shape):
            self.over = True
            return _OVER
        self.M = M
        self.residual[:] = model.residual_ratio(h)
        with one_blas_thread():
            self.novelty[:] = model.novelty.score(h)
        center = M[:3, 3].copy()
        uv = self.pair.project(center)
        if self.params.retrain_ratio is not None and self.residual[0] > self.params.retrain_ratio:
            model.train(images, M, self.rng, _layers(images, self.box, uv - self.uv0, self.params))
            model.retrained += 1
        lost = bool(self.novelty[0] > self.loss.max_novelty) or jumped(self.previous_m, center, self.loss)
        self.previous_m = center
        return Estimate(center, uv, lost)
