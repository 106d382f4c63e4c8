"""Loss detection (twin/tracking/failure.py): a tracked tumor is never flagged, a lost one is."""

import numpy as np
import pytest

from twin.tracking import METHODS, TrackingParams, make_tracker, run_method
from twin.tracking import synthetic as syn
from twin.tracking.failure import FeatureNovelty, LossParams, jumped, probe_offsets, ray_gap_px
from twin.tracking.sequence import check_initial


def test_ray_gap_is_zero_for_one_point_and_measures_a_view_offset():
    """Rule 2's measure. The pinhole pair's views are orthogonal and share the SI axis (v in
    both): moving the AP estimate 6 px along v pulls its ray 6 AP pixels (at the point) off the
    lateral ray; moving it along u (x, which the lateral view sees along its ray) keeps them
    meeting. Tolerances: 2 % for the rays' tilt off the point's axes (at most 1.5 deg here)."""
    pair = syn.pinhole_pair(256)
    point = np.array([0.01, -0.02, 0.005])
    uv = pair.project(point)
    assert ray_gap_px(pair, uv, point) < 1e-6
    px = pair.pixel_size_m(point)
    along_v = uv.copy()
    along_v[0, 1] += 6.0
    assert ray_gap_px(pair, along_v, point) == pytest.approx(6.0 * px[0] / px.mean(), rel=0.02)
    along_u = uv.copy()
    along_u[0, 0] += 6.0
    assert ray_gap_px(pair, along_u, point) < 0.02 * 6.0


def test_probe_offsets_lie_on_the_scaled_box():
    offsets = probe_offsets(np.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.2]), 2.0)
    assert offsets.shape == (8, 6) and not offsets[:, :4].any()
    assert {tuple(np.round(np.abs(o[4:]), 12)) for o in offsets} == {(0.2, 0.4), (0.2, 0.0), (0.0, 0.4)}
    assert probe_offsets(np.r_[np.zeros(9), 1.0, 1.0, 1.0], 1.0).shape == (26, 12)


def test_novelty_is_0_at_the_held_out_hypotheses_and_1_at_the_probes():
    rng = np.random.default_rng(0)
    train, held_out = rng.normal(size=(300, 20)), rng.normal(size=(41, 20))
    probes = rng.normal(size=(9, 20)) + 2.0
    novelty = FeatureNovelty(train, held_out, probes)
    assert np.median([novelty.score(h) for h in held_out]) == pytest.approx(0.0, abs=1e-5)
    assert np.median([novelty.score(p) for p in probes]) == pytest.approx(1.0, abs=1e-5)
    assert novelty.score(train[3]) < 0.0  # a training vector itself: distance 0


def test_a_jump_is_measured_per_world_axis():
    params = LossParams(max_jump_mm=8.0)
    assert not jumped(np.zeros(3), np.array([7.9e-3, -7.9e-3, 7.9e-3]), params)
    assert jumped(np.zeros(3), np.array([0.0, -8.1e-3, 0.0]), params)
    with pytest.raises(ValueError):
        LossParams(max_ray_gap_px=0.0)


@pytest.fixture(scope="module")
def breathing():
    """The baselines' easy sequence (tests/test_tracking_baselines.py): a textured tumor over
    static anatomy, 10 mm SI breathing (10 px at 256), noise 2 gray levels."""
    rng = np.random.default_rng(4)
    pair = syn.pinhole_pair(256)
    scene = syn.make_scene(rng, background_gray=5.0, n_background=300)
    centers = syn.breathing_centers(12, rate_hz=5.0, si_mm=10.0)
    images = syn.render_sequence(pair, scene, centers, rng, noise_gray=2.0)
    return pair, scene, centers, images, syn.initial_tumor(pair, scene, centers[0])


@pytest.mark.parametrize("method", list(METHODS))
def test_a_tracked_tumor_is_never_flagged(breathing, method):
    """Every method follows this tumor (3D error below 2 px at every frame, the false-alarm
    criterion of the issue), and no frame may be flagged lost."""
    pair, _, centers, images, init = breathing
    result = run_method(method, images, pair, init, TrackingParams(), np.random.default_rng(0))
    err = np.linalg.norm(result.center_m - centers, axis=1) / pair.pixel_size_m(np.zeros(3)).mean()
    assert err.max() < 2.0, err
    assert not result.lost.any(), result.lost


@pytest.mark.parametrize("method", ["2dr", "3dr"])
def test_a_tracked_tumor_over_moving_anatomy_is_never_flagged(method):
    """The twin's regime (tests/test_tracking_regression.py): a uniform tumor over anatomy
    moving 0.6 as far, 15 mm SI; the layered training tracks it (< 1.6 px): no frame lost."""
    rng = np.random.default_rng(1)
    pair = syn.pinhole_pair(256)
    scene = syn.make_scene(rng, n_texture=0, body_gray=20.0, background_gray=10.0)
    centers = syn.breathing_centers(12, si_mm=15.0)
    images = syn.render_sequence(pair, scene, centers, rng, noise_gray=3.0, anatomy_fraction=0.6)
    result = run_method(method, images, pair, syn.initial_tumor(pair, scene, centers[0]), TrackingParams(),
                        np.random.default_rng(1))
    assert not result.lost.any(), result.lost


def test_a_view_pushed_off_the_tumor_is_flagged(breathing):
    """Rule 2: 2DR's AP window pushed 12 px along v (3x the hypotheses' 4 mm = 3.8 px range at
    256, so one regression step cannot pull it back) while the lateral view stays on the
    tumor: the rays part by more than 5 px and that frame is lost; the frames before are not."""
    pair, _, _, images, init = breathing
    check_initial(pair, init)
    tracker = make_tracker("2dr", pair)
    tracker.train(images[0], init, np.random.default_rng(0))
    assert not any(tracker.track(images[t]).lost for t in range(1, 5))
    tracker.M[0] = tracker.M[0].copy()
    tracker.M[0][1, 2] += 12.0
    estimate = tracker.track(images[5])
    assert estimate.lost and tracker.gap_px > LossParams().max_ray_gap_px, tracker.gap_px


@pytest.mark.parametrize("method", ["2dr", "3dr", "phog", "template"])
def test_a_vanished_tumor_is_flagged(breathing, method):
    """Rule 3: from frame 4 on the tumor is gone (the anatomy alone, new noise): the windows
    show what no training hypothesis (2DR, 3DR), no window near the HOG template (PHOG) and no
    template match (template) looked like, and every such frame is lost; frames 1-3 are not.
    OF has no such evidence (it follows the static anatomy's zero flow: measured, no frame
    flagged), hence not here."""
    pair, scene, centers, images, init = breathing
    rng = np.random.default_rng(7)
    background = syn.render_background(pair, scene)
    gone = np.stack([np.clip(background + rng.normal(0.0, 2.0, background.shape), 0, 255).astype(np.float32)
                     for _ in range(4)])
    sequence = np.concatenate([images[:4], gone])
    result = run_method(method, sequence, pair, init, TrackingParams(), np.random.default_rng(0))
    assert not result.lost[:4].any() and result.lost[4:].all(), result.lost
