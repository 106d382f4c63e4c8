"""Kinect extrinsic calibration from the checkerboard plate (the surface paper's eq. 1-2)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from twin.config import parse_scenario
from twin.phantom import Phantom
from twin.scoring import pose_error
from twin.sensors.calibration import (
    CAPTURE_FRAMES,
    ChessboardPlate,
    calibrate_camera,
    calibrate_rig,
    plate_visible_fraction,
    world_from_cam_eq12,
)
from twin.sensors.kinect import KinectConfig, KinectRig


@pytest.fixture(scope="module")
def phantom():
    return Phantom(parse_scenario({"scenario": {"duration_s": 2.0}}), np.random.default_rng(0))


def _calibrate(phantom, cfg: KinectConfig, seed: int = 3):
    with KinectRig.from_phantom(cfg, phantom) as rig:
        plate = ChessboardPlate.from_config(cfg, phantom.bed_shift_m)
        results = calibrate_rig(rig, plate, np.random.default_rng(seed))
        return results, rig.world_from_cam.copy(), plate, [plate_visible_fraction(rig, plate, c)
                                                           for c in range(rig.n_cameras)]


def test_eq12_composes_the_plate_poses():
    """x_m = R_s (x_s - t_s), x_c = R_m x_m + t_m applied to points equals the composed pose."""
    rng = np.random.default_rng(0)
    cam_from_plate = np.eye(4)
    cam_from_plate[:3, :3] = Rotation.random(random_state=1).as_matrix()
    cam_from_plate[:3, 3] = [0.1, -0.2, 1.1]
    world_from_plate = np.eye(4)
    world_from_plate[:3, :3] = Rotation.random(random_state=2).as_matrix()
    world_from_plate[:3, 3] = [0.3, 0.0, -0.1]
    pose = world_from_cam_eq12(cam_from_plate, world_from_plate)
    x_s = rng.normal(size=(10, 3))
    R_s, t_s = cam_from_plate[:3, :3].T, cam_from_plate[:3, 3]
    x_m = (x_s - t_s) @ R_s.T                                   # eq. 1
    x_c = x_m @ world_from_plate[:3, :3].T + world_from_plate[:3, 3]   # eq. 2
    np.testing.assert_allclose(x_s @ pose[:3, :3].T + pose[:3, 3], x_c, atol=1e-12)
    np.testing.assert_allclose(pose, world_from_plate @ np.linalg.inv(cam_from_plate), atol=1e-12)


def test_the_plate_pattern_has_one_orientation():
    plate = ChessboardPlate(world_from_plate=np.eye(4))
    cols, rows = plate.inner_corners
    s = plate.square_m
    corner0 = plate.object_points()[0]
    last = plate.object_points()[-1]
    assert plate.is_dark(np.array([corner0[0] - s / 2]), np.array([corner0[1] - s / 2]))[0]       # black
    assert not plate.is_dark(np.array([last[0] + s / 2]), np.array([last[1] + s / 2]))[0]         # white
    surface = plate.surface()
    assert surface.texture.shape == ((rows + 3) * 64, (cols + 3) * 64, 3)


def test_calibration_with_noise_is_within_1_deg_and_5_mm(phantom):
    """Noise on (the color image's sensor noise is what the corner detector sees). Expected from
    the corner accuracy: ~0.06 px RMS over 54 corners at 1.1 m gives ~0.01 deg and ~0.2 mm, far
    inside the bounds 1 deg / 5 mm asserted first."""
    results, truth, _, visible = _calibrate(phantom, KinectConfig(noise=True))
    assert visible == [1.0, 1.0]
    for r in results:
        assert r.ok, r.reason
        error = pose_error(r.world_from_cam, truth[r.camera])
        assert error.rot_err_deg < 1.0 and error.trans_err_mm < 5.0
        assert error.rot_err_deg < 0.1 and error.trans_err_mm < 1.0      # what the twin achieves
        assert r.reprojection_rms_px < 0.1 and r.n_frames == 5


def test_calibration_without_noise_is_sub_millimetre(phantom):
    results, truth, _, _ = _calibrate(phantom, KinectConfig(noise=False))
    for r in results:
        error = pose_error(r.world_from_cam, truth[r.camera])
        # the corners of the rendered (box-filtered) board are found to ~0.055 px RMS, with a
        # small systematic part that PnP turns into ~0.12 mm along the line of sight
        assert error.rot_err_deg < 0.02 and error.trans_err_mm < 0.3


def test_a_plate_turned_half_around_is_still_read_the_right_way(phantom):
    """Yaw 180 deg swaps the pattern's ends in both images; the black-corner check must follow."""
    results, truth, plate, _ = _calibrate(phantom, KinectConfig(noise=False, plate_yaw_deg=180.0))
    for r in results:
        assert r.ok, r.reason
        assert pose_error(r.world_from_cam, truth[r.camera]).rot_err_deg < 0.1


def test_a_tilted_plate_calibrates_or_says_it_cannot(phantom):
    """Tilted 10 deg: both units calibrate within the bounds. Tilted 25 deg the plate faces one
    unit at ~20 deg and the other at ~70 deg, where its squares shrink to ~4 px: that unit may
    not find it, and must then say so rather than return a pose."""
    results, truth, _, _ = _calibrate(phantom, KinectConfig(noise=True, plate_tilt_deg=10.0))
    for r in results:
        assert r.ok, r.reason
        error = pose_error(r.world_from_cam, truth[r.camera])
        assert error.rot_err_deg < 1.0 and error.trans_err_mm < 5.0
    results, truth, _, _ = _calibrate(phantom, KinectConfig(noise=True, plate_tilt_deg=25.0))
    assert results[0].ok
    for r in results:
        if r.ok:
            error = pose_error(r.world_from_cam, truth[r.camera])
            assert error.rot_err_deg < 1.0 and error.trans_err_mm < 5.0
        else:
            assert "plate not found" in r.reason and np.isnan(r.world_from_cam).all()


def test_a_plate_out_of_view_is_a_reported_failure(phantom):
    cfg = KinectConfig(noise=True, plate_center_mm=(0.0, 2500.0, 120.0))   # 2.5 m beyond the head end
    results, _, _, visible = _calibrate(phantom, cfg)
    assert visible == [0.0, 0.0]
    for r in results:
        assert not r.ok and "plate not found" in r.reason and "\n" not in r.reason
        assert np.isnan(r.world_from_cam).all()
        error = pose_error(r.world_from_cam, np.eye(4))
        assert np.isnan(error.rot_err_deg) and np.isnan(error.trans_err_mm)


def test_the_static_capture_is_one_render_per_unit_with_the_frames_of_one_render_per_frame(phantom):
    """The plate scene does not move during the capture: calibrate_rig renders it once per unit and
    corrupts that render for each capture frame. Its estimates equal, bit for bit, those from one
    render per capture frame (the reference loop below), whose noise draws come in the same order."""
    cfg = KinectConfig(noise=True)
    with KinectRig.from_phantom(cfg, phantom) as rig:
        plate = ChessboardPlate.from_config(cfg, phantom.bed_shift_m)
        surface, rng = plate.surface(), np.random.default_rng(3)
        reference = []
        for camera in range(rig.n_cameras):
            colors = []
            for _ in range(CAPTURE_FRAMES):
                frame, truth = rig.render_scene(camera, t_s=0.0, plate=surface)
                colors.append(rig.corrupt(frame, truth, rng, others=[]).color)
            reference.append(calibrate_camera(colors, camera, plate, rig.intrinsics))
        rendered, render_scene = [], rig.render_scene
        rig.render_scene = lambda camera, **kwargs: rendered.append(camera) or render_scene(camera, **kwargs)
        results = calibrate_rig(rig, plate, np.random.default_rng(3))
    assert rendered == [0, 1]
    for result, expected in zip(results, reference, strict=True):
        assert result.n_frames == CAPTURE_FRAMES
        assert np.array_equal(result.world_from_cam, expected.world_from_cam)
        assert result.reprojection_rms_px == expected.reprojection_rms_px
