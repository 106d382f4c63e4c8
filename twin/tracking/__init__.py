"""X-ray tumor tracking: the regression trackers of Li & Porikli 2013 (seed 001) and baselines.

Methods (registry `METHODS`, built by `make_tracker`):

- "3dr": one 3D affine regression model on both views (section 2.2), `Regression3DR`;
- "2dr": a 2D affine regression model per view, back-projected (section 2.3), `Regression2DR`;
- "of": dense optical flow per view, back-projected, `OpticalFlowTracker`;
- "phog": HOG particle filter with 3D particles, `HogParticleFilter`;
- "template": NCC template matching per view, back-projected, `TemplateTracker`.

The paper's l1 particle filter (Pl1) is out of scope.

Usage, from a notebook::

    pair = XrayViews(P=P, source_m=sources, image_shape=(512, 512))
    init = InitialTumor(center_m=c0, box_px=boxes)
    result = run_method("3dr", images, pair, init, TrackingParams(), np.random.default_rng(0))
    result.center_m, result.uv_px, result.lost, result.ms_train, result.ms_per_frame

Modules follow the paper's stages: `lie` (eq. 3-5), `hog` (section 2.1 features), `warp`
(windows), `layers` (the training frame split into tumor and anatomy), `regression` (eq.
1-6, 2DR, 3DR), `window` (section 2.4), `backproject` (section 2.3), `baselines`,
`failure` (loss detection), `sequence` (contracts and the per-sequence loop), `synthetic`
(test scenes).

On the twin's DRRs the regression trackers are trained on two layers moved independently
(the tumor by each hypothesis, the anatomy over it by an independent translation), not on
the whole frame as in the paper's Figure 3: the twin's ribs move less far than its
tumor and carry most of the window's gradients (layers.py, regression.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from twin.tracking.backproject import XrayViews, ray_midpoint, triangulate
from twin.tracking.baselines import (
    HogParticleFilter,
    OpticalFlowParams,
    OpticalFlowTracker,
    ParticleParams,
    TemplateParams,
    TemplateTracker,
)
from twin.tracking.failure import LossParams
from twin.tracking.regression import Regression2DR, Regression3DR, RegressionParams
from twin.tracking.sequence import Estimate, InitialTumor, Tracker, TrackingInputError, TrackResult, track_sequence
from twin.tracking.window import WindowParams


@dataclass(frozen=True, kw_only=True)
class TrackingParams:
    """Settings of every method (each reads its own part)."""

    regression: RegressionParams = field(default_factory=RegressionParams)
    """2DR and 3DR."""
    window: WindowParams = field(default_factory=WindowParams)
    """Optimal tracking window (2DR, 3DR)."""
    loss: LossParams = field(default_factory=LossParams)
    """Failure detection (all methods)."""
    of: OpticalFlowParams = field(default_factory=OpticalFlowParams)
    """OF baseline."""
    phog: ParticleParams = field(default_factory=ParticleParams)
    """PHOG baseline."""
    template: TemplateParams = field(default_factory=TemplateParams)
    """NCC template baseline."""

    @classmethod
    def from_config(cls, cfg) -> TrackingParams:
        """From a scenario's [tracking] table (twin.config.TrackingConfig); the rest at defaults."""
        return cls(regression=RegressionParams(n_hypotheses=cfg.n_hypotheses, max_step_mm=cfg.max_step_mm),
                   window=WindowParams(optimal=cfg.optimal_window))


METHODS: dict[str, Callable[[XrayViews, TrackingParams], Tracker]] = {
    "2dr": lambda pair, p: Regression2DR(pair, p.regression, p.window, p.loss),
    "3dr": lambda pair, p: Regression3DR(pair, p.regression, p.window, p.loss),
    "of": lambda pair, p: OpticalFlowTracker(pair, p.of, p.loss),
    "phog": lambda pair, p: HogParticleFilter(pair, p.phog, p.loss),
    "template": lambda pair, p: TemplateTracker(pair, p.template, p.loss),
}
"""Tracker factories by method name (the names of a scenario's `[tracking] methods`)."""


def make_tracker(method: str, pair: XrayViews, params: TrackingParams | None = None) -> Tracker:
    """A fresh tracker for `method` (one of METHODS)."""
    if method not in METHODS:
        raise TrackingInputError(f"unknown tracking method {method!r}; allowed: {', '.join(METHODS)}")
    return METHODS[method](pair, params or TrackingParams())


def run_method(method: str, images: np.ndarray, pair: XrayViews, init: InitialTumor,
               params: TrackingParams | None = None, rng: np.random.Generator | None = None) -> TrackResult:
    """Train `method` on frame 0 of images (T, 2, H, W) and track the rest."""
    tracker = make_tracker(method, pair, params)
    return track_sequence(tracker, images, pair, init, rng if rng is not None else np.random.default_rng(0))


__all__ = ["METHODS", "Estimate", "HogParticleFilter", "InitialTumor", "LossParams", "OpticalFlowParams",
           "OpticalFlowTracker", "ParticleParams", "Regression2DR", "Regression3DR", "RegressionParams",
           "TemplateParams", "TemplateTracker", "TrackResult", "Tracker", "TrackingInputError", "TrackingParams",
           "WindowParams", "XrayViews", "make_tracker", "ray_midpoint", "run_method", "track_sequence",
           "triangulate"]
