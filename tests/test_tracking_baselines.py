"""The baselines (OF, PHOG, NCC template) follow the same contract and track an easy sequence."""

import numpy as np
import pytest

from twin.tracking import TrackingParams, run_method
from twin.tracking import synthetic as syn

HOG_CELL_PX = 5
"""PHOG's HOG cell side (twin.tracking.baselines samples its windows one sample per pixel)."""


@pytest.fixture(scope="module")
def sequence():
    """10 mm SI breathing (10 px at 256) from end-inhale to exhale in 12 frames at 5 Hz. Not
    more: PHOG's random walk (2 mm per axis and frame) covers this sequence's largest step
    (2.1 px); at 15 mm the steps outrun it and PHOG tests its motion model, not its wiring."""
    rng = np.random.default_rng(4)
    pair = syn.pinhole_pair(256)
    scene = syn.make_scene(rng, background_gray=5.0, n_background=300)
    centers = syn.breathing_centers(12, rate_hz=5.0, si_mm=10.0)
    images = syn.render_sequence(pair, scene, centers, rng, noise_gray=2.0)
    return pair, centers, images, syn.initial_tumor(pair, scene, centers[0])


def error_px(pair, centers, estimate_m):
    """(T,) 3D error of the estimates, px at the isocenter."""
    return np.linalg.norm(estimate_m - centers, axis=1) / pair.pixel_size_m(np.zeros(3)).mean()


def motionless_px(pair, centers):
    """(T,) error of a tracker that stands still at the frame-0 center."""
    return error_px(pair, centers, np.broadcast_to(centers[0], centers.shape))


def bound_px(method, pair, centers):
    """Mean 3D error each baseline must beat on `sequence`. Not how good it is
    (experiments/bench_tracking.py): that it is wired right (frames, signs, back-projection)
    and follows the motion.
    - template: half a pixel, the resolution of the integer NCC peak; its parabolic
      refinement does better (measured 0.13 px).
    - phog: half a HOG cell: windows that differ by less are hard to tell apart by their
      cell histograms, and the estimate is the best particle (measured 0.69 px).
    - of: the fraction 1 - pi / 4 (21 %) of the motion, the corners of the window outside the
      tumor's disk: were their flow zero (static anatomy), the window mean would lag the
      tumor by that share of its motion (measured 5 %, 0.37 px)."""
    return {"template": 0.5, "phog": HOG_CELL_PX / 2,
            "of": (1 - np.pi / 4) * motionless_px(pair, centers).mean()}[method]


@pytest.mark.parametrize("method", ["of", "phog", "template"])
def test_baseline_tracks(sequence, method):
    pair, centers, images, init = sequence
    result = run_method(method, images, pair, init, TrackingParams(), np.random.default_rng(0))
    err = error_px(pair, centers, result.center_m)
    assert result.method == method
    assert result.center_m.shape == (12, 3) and result.uv_px.shape == (12, 2, 2) and result.lost.dtype == bool
    assert not result.lost.any(), result.lost
    assert err.mean() < bound_px(method, pair, centers), err
    arrays = result.arrays()
    assert set(arrays) == {f"xray_{method}_{k}" for k in ("center_m", "uv_px", "lost", "ms_per_frame")}


def test_standing_still_fails_every_bound(sequence):
    """The bounds tell tracking from standing still: a tracker that keeps the frame-0 center
    scores the tumor's mean displacement from frame 0, 6.7 px, at least twice every bound
    (for OF by construction, a fraction of it)."""
    pair, centers, _, _ = sequence
    still = motionless_px(pair, centers).mean()
    assert still == pytest.approx(6.74, abs=0.01)  # 10.9 mm peak-to-peak (SI 10, AP 4, LR 1.5 mm), 1.04 mm/px
    for method in ("of", "phog", "template"):
        assert still > 2 * bound_px(method, pair, centers), method
