"""The NDI-like marker tracker and the Kinect-NDI cross-calibration (A = R B + T)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy import stats
from scipy.spatial.transform import Rotation

from twin.config import parse_scenario
from twin.geometry import kabsch
from twin.groundtruth import SKIN_REGION_CHEST
from twin.phantom import Phantom
from twin.phantom.state import Mesh
from twin.scoring import calibration_metrics, score_cross_calibration, transform_error
from twin.sensors.calibration import CameraCalibration, ChessboardPlate, calibrate_rig
from twin.sensors.kinect import KinectConfig, KinectRig
from twin.sensors.cross_calibration import (PLACEMENT_KINECT_FRAMES, _placement_capture, capture_cross_calibration,
                                            cloud_marker_centers, cross_calibrate, fit_sphere, marker_placements,
                                            match_by_shape)
from twin.sensors.marker_tracker import MarkerTracker, MarkerTrackerConfig, segments_blocked

LANDMARKS = ["xiphoid", "umbilicus", "chest_left", "abdomen_right"]


@pytest.fixture(scope="module")
def phantom():
    scenario = parse_scenario({"scenario": {"duration_s": 4.0}, "markers": {"landmarks": LANDMARKS}})
    return Phantom(scenario, np.random.default_rng(0))


@pytest.fixture(scope="module")
def rest(phantom):
    return phantom.state_at(0.0)


@pytest.fixture(scope="module")
def breathing(phantom, rest):
    return [phantom.state_at(t) for t in (0.6, 1.4, 2.2)]   # exhale, inhale, transition of a 4 s cycle


# --- the tracker -------------------------------------------------------------------------------


def test_tracker_reports_exact_centers_in_its_own_frame(phantom, rest):
    tracker = MarkerTracker.from_phantom(MarkerTrackerConfig(), phantom)
    sample = tracker.render(rest)
    assert sample.visible.all() and sample.t_s == 0.0
    back = sample.centers_tracker_m @ tracker.world_from_tracker[:3, :3].T + tracker.world_from_tracker[:3, 3]
    np.testing.assert_allclose(back, rest.marker_centers_m, atol=1e-12)
    assert not np.allclose(tracker.world_from_tracker, np.eye(4))   # a frame the pipelines do not know
    distance = np.linalg.norm(rest.marker_centers_m - tracker.position_m, axis=1)
    assert np.all((distance > 0.95) & (distance < 2.4))             # inside the Polaris pyramid volume
    np.testing.assert_allclose(np.diff(tracker.sample_times(1.0)), 1 / 60.0)


def test_tracker_noise_is_025_mm_rms(phantom, rest):
    """3D RMS of the noise = noise_mm (per axis noise_mm / sqrt(3)); 20 000 samples: 0.5 % precision."""
    tracker = MarkerTracker.from_phantom(MarkerTrackerConfig(noise_mm=0.25), phantom)
    clean = tracker.render(rest)
    rng = np.random.default_rng(1)
    errors = np.concatenate([tracker.corrupt(clean, rng).centers_tracker_m - clean.centers_tracker_m
                             for _ in range(5000)])
    rms_mm = np.sqrt(np.mean(np.sum(errors ** 2, axis=1))) * 1000
    assert rms_mm == pytest.approx(0.25, rel=0.03)
    noiseless = MarkerTracker.from_phantom(MarkerTrackerConfig(noise_mm=0.0), phantom)
    assert np.array_equal(noiseless.corrupt(clean, rng).centers_tracker_m, clean.centers_tracker_m)


def test_segment_test_against_a_box():
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    mesh = Mesh(np.asarray(box.vertices), np.asarray(box.faces, np.int32))
    origin = np.array([0.0, 0.0, 3.0])
    ends = np.array([[0.0, 0.0, 0.6],      # stops before the box
                     [0.0, 0.0, -2.0],     # through it
                     [2.0, 0.0, 0.0],      # passes beside it
                     [0.2, 0.1, 0.0]])     # ends inside (enters the top face)
    assert segments_blocked(origin, ends, mesh).tolist() == [False, True, False, True]


def test_markers_behind_the_body_are_nan(phantom, rest):
    """A tracker low beside the patient's right flank sees the right-side marker and not the
    left-chest one: the body is in the way (ray test on the skin mesh)."""
    low = MarkerTrackerConfig(tracker_eye_mm=(-1500.0, 0.0, 60.0), tracker_target_mm=(0.0, 0.0, 60.0))
    tracker = MarkerTracker.from_phantom(low, phantom)
    sample = tracker.capture(rest, np.random.default_rng(0))
    by_name = dict(zip(LANDMARKS, sample.visible))
    assert by_name["abdomen_right"] and not by_name["chest_left"]
    assert np.isnan(sample.centers_tracker_m[~sample.visible]).all()
    assert np.isfinite(sample.centers_tracker_m[sample.visible]).all()


# --- the cross-calibration's parts -------------------------------------------------------------


def test_sphere_fit_with_known_radius():
    rng = np.random.default_rng(0)
    center, r = np.array([0.1, -0.2, 0.9]), 0.00575
    eye = np.array([0.0, 0.0, 0.0])
    # the cap seen from the eye: directions within 70 deg of the direction to the eye
    to_eye = (eye - center) / np.linalg.norm(eye - center)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d @ to_eye > np.cos(np.radians(70))][:40]
    points = center + r * d
    exact = fit_sphere(points, r, np.tile(eye, (len(points), 1)))
    np.testing.assert_allclose(exact.center_m, center, atol=1e-9)
    noisy = points + rng.normal(0.0, 0.0005, points.shape)
    fit = fit_sphere(noisy, r, np.tile(eye, (len(points), 1)))
    # 40 points, 0.5 mm noise: center error ~ 0.5 mm * sqrt(3 / 40) * (cap conditioning ~ 2) = 0.3 mm
    assert np.linalg.norm(fit.center_m - center) * 1000 < 1.0
    assert fit_sphere(points[:3], r, np.tile(eye, (3, 1))) is None


def test_kabsch_and_shape_matching_recover_a_rigid_motion():
    rng = np.random.default_rng(2)
    B = rng.normal(size=(15, 3))
    R = Rotation.random(random_state=3).as_matrix()
    T = np.array([0.4, -1.0, 2.0])
    A = B @ R.T + T
    R_est, T_est = kabsch(A, B)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(T_est, T, atol=1e-12)
    perm = np.array([2, 0, 1])
    assert match_by_shape(A[:3], B[:3][perm]).tolist() == [1, 2, 0]


# --- cross-calibration end to end ------------------------------------------------------------


def test_marker_log_holds_the_obs_arrays(phantom, rest):
    from twin.sensors.marker_tracker import MarkerLog

    tracker = MarkerTracker.from_phantom(MarkerTrackerConfig(), phantom)
    times = tracker.sample_times(0.05)                               # 0, 1/60, 2/60, 3/60
    log = MarkerLog(times, len(LANDMARKS))
    log.append(0, tracker.capture(rest, np.random.default_rng(0)))
    obs = log.arrays()
    assert obs["centers_tracker_m"].shape == (4, 4, 3) and len(log) == 1
    assert obs["t_s"][0] == 0.0 and np.isnan(obs["t_s"][1:]).all()
    assert np.isfinite(obs["centers_tracker_m"][0]).all() and np.isnan(obs["centers_tracker_m"][1:]).all()


def _cross_calibration(phantom, rest, breathing, noise: bool, seed: int = 0):
    cfg = KinectConfig(noise=noise)
    tracker_cfg = MarkerTrackerConfig(noise_mm=0.25 if noise else 0.0)
    rng = np.random.default_rng(seed)
    with KinectRig.from_phantom(cfg, phantom) as rig:
        tracker = MarkerTracker.from_phantom(tracker_cfg, phantom)
        calibration = calibrate_rig(rig, ChessboardPlate.from_config(cfg, phantom.bed_shift_m), rng)
        estimate = np.stack([c.world_from_cam for c in calibration])
        placements = marker_placements(rest.skin, phantom.skin_region == SKIN_REGION_CHEST, rest.marker_radius_m,
                                       np.random.default_rng(seed))   # the paper: 3 markers, 5 placements
        cal = cross_calibrate(rig, tracker, placements, rest.marker_radius_m, estimate, rng, skin=rest.skin)
        capture = capture_cross_calibration(cal, rig, tracker, breathing, estimate, rng)
        result = score_cross_calibration(capture, breathing, tracker.tracker_from_world)
        metrics = calibration_metrics(calibration, rig.world_from_cam, cal, result, tracker.tracker_from_world)
        json.dumps(metrics, allow_nan=False)                          # metrics.json-ready: no NaN
        assert metrics["ndi_err_max_mm"] == pytest.approx(result.err_max_mm)
        assert len(metrics["kinect_rot_err_deg"]) == 2 and all(metrics["kinect_ok"])
        return cal, result, transform_error(cal, tracker.tracker_from_world)


def test_cross_calibration_without_noise_is_exact_to_01_mm(phantom, rest, breathing):
    """Noise off (clean depth, exact tracker): what remains is the plate calibration's ~0.12 mm,
    mostly common to both units and absorbed by (R, T), and the sphere tessellation (0.01 mm);
    measured 0.05 mm."""
    cal, result, _ = _cross_calibration(phantom, rest, breathing, noise=False)
    assert cal.ok and cal.n_pairs == 15 and cal.residual_rms_mm < 0.1
    assert result.n_missing == 0
    assert result.err_max_mm < 0.1


def test_a_placement_is_one_render_per_unit_with_the_fits_of_one_render_per_frame(phantom, rest):
    """A placement's scene does not move during its capture: each unit renders it once and that
    render is corrupted for each of its frames. The sphere fits equal, bit for bit, those from one
    render per frame (the reference loop below, each frame lit by the other unit's clean render),
    whose noise draws come in the same order."""
    cfg = KinectConfig(noise=True)
    centers = marker_placements(rest.skin, phantom.skin_region == SKIN_REGION_CHEST, rest.marker_radius_m,
                                np.random.default_rng(0))[0]
    scene = {"t_s": 0.0, "skin_vertices_m": rest.skin.vertices_m, "marker_centers_m": centers,
             "marker_radius_m": rest.marker_radius_m}
    with KinectRig.from_phantom(cfg, phantom) as rig:
        tracker = MarkerTracker.from_phantom(MarkerTrackerConfig(), phantom)
        rng = np.random.default_rng(5)
        rendered = [rig.render_scene(camera, **scene) for camera in range(rig.n_cameras)
                    for _ in range(PLACEMENT_KINECT_FRAMES)]
        frames = [rig.corrupt(f, truth, rng, others=[g for g, _ in rendered if g.camera != f.camera][-1:])
                  for f, truth in rendered]
        reference = cloud_marker_centers(frames, rig.world_from_cam, rig, rest.marker_radius_m)
        cameras, render_scene = [], rig.render_scene
        rig.render_scene = lambda camera, **kwargs: cameras.append(camera) or render_scene(camera, **kwargs)
        fits, _ = _placement_capture(rig, tracker, centers, rest.marker_radius_m, rest.skin.vertices_m, rest.skin,
                                     rig.world_from_cam, np.random.default_rng(5), 0.0, PLACEMENT_KINECT_FRAMES, 1)
    assert cameras == [0, 1]
    assert len(fits) == len(reference) > 0
    for fit, expected in zip(fits, reference, strict=True):
        assert np.array_equal(fit.center_m, expected.center_m) and fit.n_points == expected.n_points


NOISY_SEEDS = range(8)
"""Seeds of the noisy cross-calibration (about 3 s each)."""
MEASURED_RMS_MM = 1.97
"""Pooled RMS of the 360 per-marker errors (4 markers x 3 states) of seeds 0-29, mm. They fit
a Maxwell distribution (isotropic 3D Gaussian error, sigma = 1.97 / sqrt 3 = 1.14 mm per axis;
Kolmogorov-Smirnov p = 0.14). Per seed: max 2.1-5.7 mm (4 mm exceeded by 2 of 30 seeds), RMS
1.5-2.6 mm; rotation error 0.07-0.57 deg, translation error 0.8-2.1 mm. Single-frame sphere
centers of an 11.5 mm marker (about 15 pixels per unit) scatter that much under the Kinect
noise (mostly the 1.6 px edge jitter); the transform itself is better."""
MS_SEED_STD_MM2 = 1.11
"""Standard deviation over seeds 0-29 of a seed's mean square error (of its 12 errors), mm^2
(the Maxwell model's: 0.91)."""
SEED_RISK = 1e-5
"""Chance that a seed breaks a per-seed bound under the Maxwell model. Small, because the
measured tail is heavier than the model's: seed 7's 5.7 mm has model probability 1.6e-4 per
seed, and 3 of the 360 errors exceed 4 mm where the model expects 2.2."""


@pytest.fixture(scope="module")
def noisy(phantom, rest, breathing):
    return {seed: _cross_calibration(phantom, rest, breathing, noise=True, seed=seed) for seed in NOISY_SEEDS}


@pytest.mark.parametrize("seed", NOISY_SEEDS)
def test_cross_calibration_with_noise_per_seed(noisy, seed):
    """All imperfections on. The 12 errors of a seed as 12 draws of the Maxwell distribution of
    the measured RMS: their max and their RMS (sigma * sqrt(chi2_36 / 12)) stay below the
    quantiles of risk SEED_RISK. The error against the tracker's own (noisy) sample (the
    paper's Fig. 9) differs from the error against the truth by at most the tracker's noise at
    that marker (triangle inequality): 0.25 mm RMS in 3D, so below its max-of-12 quantile."""
    cal, result, (rot_deg, trans_mm) = noisy[seed]
    sigma_mm = MEASURED_RMS_MM / np.sqrt(3)
    n = result.err_mm.size
    max_bound_mm = stats.maxwell.ppf((1 - SEED_RISK) ** (1 / n), scale=sigma_mm)       # 6.3 mm
    rms_bound_mm = sigma_mm * np.sqrt(stats.chi2.ppf(1 - SEED_RISK, 3 * n) / n)         # 3.0 mm
    tracker_bound_mm = stats.maxwell.ppf((1 - SEED_RISK) ** (1 / n), scale=0.25 / np.sqrt(3))  # 0.8 mm
    assert cal.ok and cal.n_pairs >= 12, cal.reason
    assert result.n_missing == 0 and n == 12
    assert result.err_max_mm < max_bound_mm, (result.err_max_mm, max_bound_mm)
    assert result.err_rms_mm < rms_bound_mm, (result.err_rms_mm, rms_bound_mm)
    assert np.abs(result.err_vs_tracker_mm - result.err_mm).max() < tracker_bound_mm
    assert rot_deg < 1.0 and trans_mm < 5.0   # 1.8 and 2.4 times the worst of the 30 measured seeds


def test_cross_calibration_with_noise_is_within_4_mm(noisy):
    """The paper's bound, max distance error within 4 mm, holds for the max of one seed's 12
    errors in only ~93 % of seeds under the noise model (28 of 30 measured). What the model
    supports for every set of seeds is the share within 4 mm: 1 - 0.6 % per error; of the
    96 errors of the 8 seeds, 5 or more beyond 4 mm (below 95 % within) has probability 1.3e-3
    even at the measured 3/360 rate (binomial).
    Pooled over the seeds the RMS is a sharper check of the calibration: the mean square of
    8 seeds has standard error MS_SEED_STD / sqrt 8; 4 of those above the measured RMS is
    2.34 mm (8-seed windows of seeds 0-29: 1.90-2.12 mm). A systematic error of 1.5 mm at
    every marker would give sqrt(1.90^2 + 1.5^2) = 2.42 mm."""
    errors = np.concatenate([result.err_mm.ravel() for _, result, _ in noisy.values()])
    assert stats.maxwell.sf(4.0, scale=MEASURED_RMS_MM / np.sqrt(3)) < 0.01   # the model's 0.6 %
    assert len(errors) == 96 and np.mean(errors < 4.0) >= 0.95, np.sort(errors)[-6:]
    rms_bound_mm = np.sqrt(MEASURED_RMS_MM**2 + 4 * MS_SEED_STD_MM2 / np.sqrt(len(noisy)))
    assert np.sqrt(np.mean(errors**2)) < rms_bound_mm, (np.sqrt(np.mean(errors**2)), rms_bound_mm)


def test_a_marker_never_visible_is_reported_not_a_crash(phantom, rest, breathing):
    """A tracker under the couch sees nothing: every sample NaN, the cross-calibration fails with
    a reason, the score counts every marker as missing."""
    under = MarkerTrackerConfig(tracker_eye_mm=(0.0, 0.0, -1500.0), tracker_target_mm=(0.0, 0.0, 0.0),
                                noise_mm=0.25)
    tracker = MarkerTracker.from_phantom(under, phantom)
    sample = tracker.capture(rest, np.random.default_rng(0))
    assert not sample.visible.any() and np.isnan(sample.centers_tracker_m).all()
    cfg = KinectConfig(noise=False)
    with KinectRig.from_phantom(cfg, phantom) as rig:
        placements = marker_placements(rest.skin, phantom.skin_region == SKIN_REGION_CHEST, rest.marker_radius_m,
                                       np.random.default_rng(0), n_placements=2)
        cal = cross_calibrate(rig, tracker, placements, rest.marker_radius_m, rig.world_from_cam,
                              np.random.default_rng(0), skin=rest.skin)
        assert not cal.ok and "fewer than 3" in cal.reason and "hidden from the tracker" in cal.reason
        assert np.isnan(cal.R).all()
        capture = capture_cross_calibration(cal, rig, tracker, breathing[:1], rig.world_from_cam,
                                            np.random.default_rng(0))
        result = score_cross_calibration(capture, breathing[:1], tracker.tracker_from_world)
    assert result.n_missing == len(LANDMARKS) and np.isnan(result.err_max_mm)
    failed = [CameraCalibration(0, False, np.full((4, 4), np.nan), "camera 0: calibration plate not found")]
    metrics = calibration_metrics(failed, np.stack([np.eye(4)]), cal, result, tracker.tracker_from_world)
    json.dumps(metrics, allow_nan=False)                              # failures are null and flagged
    assert metrics["kinect_ok"] == [False] and metrics["kinect_rot_err_deg"] == [None]
    assert metrics["ndi_ok"] is False and metrics["ndi_err_max_mm"] is None and metrics["ndi_missing"] == 4
