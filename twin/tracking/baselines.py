"""The baselines of the X-ray paper's section 3: OF, PHOG, Pl1, and an NCC template tracker.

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
- Pl1 (`L1ParticleFilter`): "l1-based particle filter [15]" (section 3), Mei & Ling's l1
  tracker (ICCV 2009; TPAMI 33(11), 2011) with the 3D particles the paper gives it (PHOG
  "uses the same number of 3D particles as the Pl1 method"). Observation: each particle's
  windows in both views, sampled on a 12 x 15 grid; the candidate y is approximated by
  target templates T and positive and negative trivial templates (Mei & Ling section 3:
  min ||B c - y||^2 + lambda ||c||_1, B = [T, I, -I], c >= 0), solved by scikit-learn's
  Lasso with positive=True; likelihood exp(-alpha ||y - T a_T||^2) from the target
  templates' reconstruction alone; their template update (Algorithm 1). Their paper is not
  in this repository's seeds: equation numbers are not quoted. The settings are checked
  against the public code of the authors' group, the L1-APG release (Bao, Wu, Ling & Ji,
  CVPR 2012, which says it reduces to [15] with its lambda = [a, a, 0]; `Demo_Car4.m` and
  `L1TrackingBPR_APGup.m` as mirrored in github.com/jwlim/tracker_benchmark,
  matlab/trackers/L1APG): 10 target templates of 12 x 15 samples, as here; 600 particles
  (here 300: `L1Params.n_particles`), a template replaced when the angle between the
  candidate and its best template exceeds 40 degrees (here 25.8, `update_cosine` 0.9), a
  fixed likelihood scale alpha = 50 on unit-norm candidates (here set from frame 0's
  residuals). Table 1 ran with the settings here (experiments/results/table1_pl1_*).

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

import warnings
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse

from twin.tracking.backproject import XrayViews, triangulate
from twin.tracking.failure import LossParams, TemplateProbe, inside_detector, jumped, ray_gap_px
from twin.tracking.regression import WindowFeatures, projected_window
from twin.tracking.sequence import Estimate, InitialTumor
from twin.tracking.warp import corners_px, sample_windows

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
class L1Params:
    """Pl1 (Mei & Ling's l1 tracker in a 3D particle filter) settings."""

    n_particles: int = 300
    """3D particles (the X-ray paper does not give Pl1's count; the L1-APG demo of the l1
    tracker's authors draws 600 affine particles; with 300, one Lasso over all particles, a
    frame took 0.2-1.6 s in the 900-pair Table 1 as recorded, some on shared cores,
    experiments/results/table1_pl1_*)."""
    step_mm: float = 2.0
    """Std of the random-walk motion model per world axis and frame, mm (as PHOG)."""
    n_templates: int = 10
    """Target templates (Mei & Ling: 10)."""
    template_grid: tuple[int, int] = (15, 12)
    """(rows, columns) samples of each view's window (Mei & Ling: 12 x 15 templates)."""
    lam: float = 0.01
    """lambda of min ||B c - y||^2 + lambda ||c||_1, candidates at unit norm (our choice: the
    trivial templates absorb residuals above about lambda / 2 per sample)."""
    update_cosine: float = 0.9
    """Template update (Mei & Ling Algorithm 1): a template is replaced when the cosine of y
    and the template of largest coefficient falls below this (they threshold the angle: 40
    degrees, cosine 0.77, in the L1-APG demo; 0.9, 25.8 degrees, is our choice)."""
    max_weight: float = 0.3
    """Cap of a template weight after normalization (Algorithm 1: 0.3)."""

    def __post_init__(self) -> None:
        if self.n_particles < 1 or self.n_templates < 1 or min(self.template_grid) < 2:
            raise ValueError("n_particles, n_templates >= 1 and template_grid >= 2 x 2")
        if self.step_mm <= 0 or self.lam <= 0 or not 0 < self.max_weight <= 1:
            raise ValueError("step_mm, lam > 0 and max_weight in (0, 1]")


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


def _cube_frame(pair: XrayViews, init: InitialTumor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The initial box's sizes (2, 2) px, the pixel size at its center per view, and the 4x4
    frame of a cube at the tumor center whose side is the box's mean size in metres."""
    c = init.center_m
    sizes = init.box_size_px()
    px_m = pair.pixel_size_m(c)
    M0 = np.eye(4)
    M0[:3, :3] *= float(np.mean(sizes.mean(axis=1) * px_m))
    M0[:3, 3] = c
    return sizes, px_m, M0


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
        sizes, px_m, self.M0 = _cube_frame(self.pair, init)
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


def capped_weights(w: np.ndarray, cap: float) -> np.ndarray:
    """Weights w (n,) summing to 1, none above cap (Mei & Ling's Algorithm 1, "adjust w such
    that max(w) = 0.3"): those above are set to cap and the rest rescaled to the remainder,
    until none is above (cap * n >= 1 assumed; otherwise all equal)."""
    w = np.asarray(w, float).copy()
    if cap * len(w) <= 1.0:
        return np.full(len(w), 1.0 / len(w))
    capped = np.zeros(len(w), bool)
    while np.any(w[~capped] > cap + 1e-12):
        capped |= w > cap
        free = ~capped
        w[capped] = cap
        rest = w[free].sum()
        w[free] = (w[free] / rest if rest > 0 else 1.0 / free.sum()) * (1.0 - cap * capped.sum())
    return w


class L1ParticleFilter:
    """Pl1: Mei & Ling's l1 tracker (ICCV 2009, "Robust visual tracking using l1
    minimization"; TPAMI 2011) with 3D particles, the X-ray paper's baseline [15].

    - State and motion model: the 3D tumor center, Gaussian random walk of `step_mm` per
      axis (Mei & Ling use a 2D affine state; the X-ray paper's Pl1 has 3D particles).
    - Observation y (d,), d = 2 x 12 x 15: the particle's projected windows in both views
      (regression.projected_window, the tumor's box at t = 0), sampled on `template_grid`,
      each view made zero-mean and of norm 1/sqrt(2) so that y has unit norm and the views
      weigh alike.
    - Sparse representation (Mei & Ling section 3): y = [T, I, -I] c, c >= 0, by min
      ||B c - y||_2^2 + lambda ||c||_1, solved for all particles at once by scikit-learn's
      Lasso(positive=True) on the sparse B (its objective is ours divided by 2 d: alpha =
      lambda / (2 d)). T (d, n_templates): the frame-0 windows at the center and at centers
      moved by up to one pixel (their "perturbation of one pixel"), column norms = the
      template weights w.
    - Likelihood: exp(-alpha ||y - T a_T||^2), a_T the target templates'
      coefficients; alpha = 1 / (2 sigma^2), sigma the median ||y - T a_T|| of frame-0
      windows one random-walk step off (as PHOG's).
    - Estimate: the particle of largest likelihood; systematic resampling every frame.
    - Template update (Algorithm 1): w_i <- w_i exp(a_i); when the cosine of y and the
      template of largest a_i is below `update_cosine`, the template of least weight is
      replaced by y with weight median(w); w normalized to sum 1, capped at `max_weight`,
      renormalized; ||t_i|| = w_i.
    - Loss rule 3 (failure.py): the best particle's residual ||y - T a_T|| over sigma above
      LossParams.pl1_max_distance.
    """

    name = "pl1"

    def __init__(self, pair: XrayViews, params: L1Params | None = None, loss: LossParams | None = None):
        self.pair, self.params, self.loss = pair, params or L1Params(), loss or LossParams()
        self.ms_window = 0.0
        self.over = False
        self.replaced = 0
        """Templates replaced by the update so far."""
        self.unconverged = 0
        """Lasso solves stopped at max_iter before the duality gap reached tol (seen on twin
        DRRs, gaps up to 2.1 x tol; none on the synthetic test sequences)."""

    def _frames(self, centers_m: np.ndarray) -> np.ndarray:
        M = np.broadcast_to(self.M0, (len(centers_m), 4, 4)).copy()
        M[:, :3, 3] = centers_m
        return M

    def _observe(self, images: np.ndarray, centers_m: np.ndarray) -> np.ndarray:
        """(N, d) candidates y of the windows at centers_m (N, 3): per view zero-mean, norm 1/sqrt(2)."""
        frames = self._frames(centers_m)
        parts = []
        for w in self.windows:
            patch = sample_windows(images[w.view], w.homographies(frames), self.params.template_grid)
            patch = patch.reshape(len(frames), -1).astype(np.float64)
            patch -= patch.mean(axis=1, keepdims=True)
            patch /= np.maximum(np.linalg.norm(patch, axis=1, keepdims=True), 1e-12) * np.sqrt(2.0)
            parts.append(patch)
        return np.hstack(parts)

    def _dictionary(self) -> tuple[scipy.sparse.csc_matrix, np.ndarray]:
        """B = [T, I, -I] (d, n_templates + 2 d) sparse, and T (d, n_templates), its columns of norm w_i."""
        T = self.templates / np.linalg.norm(self.templates, axis=0) * self.weights
        d = T.shape[0]
        eye = scipy.sparse.identity(d, format="csc")
        return scipy.sparse.hstack([scipy.sparse.csc_matrix(T), eye, -eye], format="csc"), T

    def _solve(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target-template coefficients a_T (N, n_templates) and residuals ||y - T a_T|| (N,)
        of candidates y (N, d): the non-negative l1 problem by Lasso(positive=True)."""
        from sklearn.exceptions import ConvergenceWarning  # here: scikit-learn takes ~1 s to import, and
        from sklearn.linear_model import Lasso             # a scenario's config imports this module

        B, T = self._dictionary()
        d = B.shape[0]
        lasso = Lasso(alpha=self.params.lam / (2 * d), positive=True, fit_intercept=False, max_iter=1000, tol=1e-4)
        with warnings.catch_warnings(record=True) as caught:  # counted, not printed once per particle
            warnings.simplefilter("always", ConvergenceWarning)
            lasso.fit(B, y.T)
        self.unconverged += sum(issubclass(w.category, ConvergenceWarning) for w in caught)
        coef = np.atleast_2d(lasso.coef_)
        a = coef[:, :T.shape[1]]
        return a, np.linalg.norm(y - a @ T.T, axis=1)

    def train(self, images: np.ndarray, init: InitialTumor, rng: np.random.Generator) -> None:
        p = self.params
        self.rng = rng
        c = init.center_m
        sizes, px_m, self.M0 = _cube_frame(self.pair, init)
        self.windows = [projected_window(self.pair, k, self.M0, sizes[k], p.template_grid) for k in range(2)]
        one_px_m = float(np.max(px_m))
        offsets = np.vstack([np.zeros(3), rng.uniform(-one_px_m, one_px_m, (p.n_templates - 1, 3))])
        self.templates = self._observe(images, c + offsets).T  # (d, n_templates)
        self.weights = np.full(p.n_templates, 1.0 / p.n_templates)
        step = p.step_mm * 1e-3
        _, residual = self._solve(self._observe(images, c + rng.normal(0.0, step, (100, 3))))
        self.sigma = max(float(np.median(residual)), 1e-9)
        self.distance = 0.0
        self.previous_m = c
        self.particles = np.broadcast_to(c, (p.n_particles, 3)).copy()
        self.over = False
        self.replaced = 0
        self.unconverged = 0

    def _update_templates(self, y: np.ndarray, a: np.ndarray) -> None:
        """Mei & Ling's Algorithm 1 with the chosen target y (d,) and its coefficients a."""
        p = self.params
        w = self.weights * np.exp(a)
        t_m = self.templates[:, int(np.argmax(a))]
        cosine = float(y @ t_m) / max(float(np.linalg.norm(y) * np.linalg.norm(t_m)), 1e-12)
        if cosine < p.update_cosine:
            i0 = int(np.argmin(w))
            self.templates[:, i0] = y
            w[i0] = np.median(w)
            self.replaced += 1
        self.weights = capped_weights(w / w.sum(), p.max_weight)

    def track(self, images: np.ndarray) -> Estimate:
        if self.over:
            return Estimate(*_NAN_ESTIMATE, True)
        n = self.params.n_particles
        self.particles = self.particles + self.rng.normal(0.0, self.params.step_mm * 1e-3, (n, 3))
        y = self._observe(images, self.particles)
        a, residual = self._solve(y)
        logw = -0.5 * (residual**2 - residual.min() ** 2) / self.sigma**2
        w = np.exp(logw)
        w /= w.sum()
        best = int(np.argmax(w))
        center = self.particles[best].copy()
        self.distance = float(residual[best]) / self.sigma
        positions = (self.rng.random() + np.arange(n)) / n
        self.particles = self.particles[np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)]
        corners = np.stack([corners_px(wv.homographies(self._frames(center[None]))[0]) for wv in self.windows])
        if not inside_detector(corners, self.pair.image_shape):
            self.over = True
            return Estimate(*_NAN_ESTIMATE, True)
        self._update_templates(y[best], a[best])
        uv = self.pair.project(center)
        lost = self.distance > self.loss.pl1_max_distance or jumped(self.previous_m, center, self.loss)
        self.previous_m = center
        return Estimate(center, uv, lost)
