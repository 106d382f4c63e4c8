"""The virtual Kinect v2 pair: geometry of the clean render, each imperfection, timing, bad input.

Clean-render tests use analytic scenes (planes) and a real phantom state; noise tests
compare measured statistics with the model's own coefficients (twin.sensors.tof_noise).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.ndimage import binary_dilation, generate_binary_structure

from twin.camera import depth_to_points
from twin.config import ScenarioError, parse_scenario
from twin.geometry import look_at
from twin.phantom import Phantom
from twin.phantom.state import Mesh, PhantomState
from twin.sensors import tof_noise
from twin.sensors.kinect import (
    CV_FROM_GL,
    KINECT_V2,
    LABEL_BED,
    LABEL_MARKER0,
    LABEL_NONE,
    LABEL_PLATE,
    LABEL_SKIN,
    KinectConfig,
    KinectRig,
    LookAt,
    frame_times,
    schedule,
)
from twin.sensors.cross_calibration import marker_mask
from twin.surface.cloud import CloudScene, DepthFrame, fuse

K = KINECT_V2


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Pixels within `radius` 4-neighbour steps of the mask (scipy: independent of twin's kernels)."""
    return binary_dilation(mask, structure=generate_binary_structure(2, 1), iterations=radius) if radius else mask


def plane_mesh(point: np.ndarray, normal: np.ndarray, half_size_m: float = 3.0) -> Mesh:
    """A square double-sided plane (both windings: visible from either side)."""
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s = half_size_m
    v = np.array([point - s * a - s * b, point + s * a - s * b, point + s * a + s * b, point - s * a + s * b])
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int32))


def fake_state(skin: Mesh, markers: np.ndarray | None = None, radius_m: float = 0.0, t_s: float = 0.0) -> PhantomState:
    markers = np.zeros((0, 3)) if markers is None else markers
    return PhantomState(t_s=t_s, organs={"skin": skin}, tumor_world_from_body=np.eye(4),
                        tumor_center_m=np.zeros(3), marker_centers_m=markers, marker_radius_m=radius_m,
                        driver_abdomen=0.0, driver_chest=0.0, phase=1)


def world_pose(eye_m, target_m, up=(0.0, 1.0, 0.0)) -> LookAt:
    return LookAt(eye_mm=tuple(np.asarray(eye_m, float) * 1000), target_mm=tuple(np.asarray(target_m, float) * 1000),
                  up=up, frame="world")


def analytic_depth(world_from_cam: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """z-depth of the plane (point, normal) at every pixel center: (P0 - C).n / (R r).n, r = (x, y, 1)."""
    rays = K.rays().astype(np.float64)
    d_world = rays @ world_from_cam[:3, :3].T
    return ((point - world_from_cam[:3, 3]) @ normal) / (d_world @ normal)


@pytest.fixture(scope="module")
def phantom():
    scenario = parse_scenario({"scenario": {"duration_s": 3.0},
                               "markers": {"landmarks": ["xiphoid", "umbilicus", "chest_left"]}})
    return Phantom(scenario, np.random.default_rng(0))


@pytest.fixture(scope="module")
def phantom_rig(phantom):
    rig = KinectRig.from_phantom(KinectConfig(), phantom)
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def state(phantom):
    return phantom.state_at(0.7)


# --- intrinsics and poses -------------------------------------------------------------------


def test_intrinsics_are_a_real_kinect_v2():
    assert (K.width_px, K.height_px) == (512, 424)
    assert K.K[0, 0] == K.K[1, 1] == 365.5 and (K.K[0, 2], K.K[1, 2]) == (254.9, 205.4)
    # FOV from fx: 2 atan(256 / 365.5) = 70.0 deg, 2 atan(212 / 365.5) = 60.2 deg
    assert K.fov_x_deg == pytest.approx(70.02, abs=0.01)
    assert K.fov_y_deg == pytest.approx(60.23, abs=0.01)
    assert tof_noise.RANGE_M == (0.5, 4.5)


def test_look_at_is_opencv_and_up_is_up():
    pose = look_at(np.array([1.0, 0.0, 1.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    R = pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    cam_from_world = np.linalg.inv(pose)
    target = cam_from_world[:3, :3] @ np.zeros(3) + cam_from_world[:3, 3]
    above = cam_from_world[:3, :3] @ np.array([0.0, 0.0, 0.1]) + cam_from_world[:3, 3]
    np.testing.assert_allclose(target[:2], 0.0, atol=1e-12)   # on the optical axis
    assert target[2] == pytest.approx(np.sqrt(2.0))            # z forward
    assert above[1] < 0                                        # world up is image up (y down)


def test_default_poses_stand_beside_the_bed_about_1m_from_the_torso(phantom, phantom_rig):
    torso_center = np.array([0.0, 0.0, 0.115]) - phantom.bed_shift_m
    eyes = phantom_rig.world_from_cam[:, :3, 3]
    assert eyes[0, 0] > torso_center[0] + 0.4 and eyes[1, 0] < torso_center[0] - 0.4   # one each side
    distances = np.linalg.norm(eyes - torso_center, axis=1)
    assert np.all((distances > 0.85) & (distances < 1.15))


# --- the clean render --------------------------------------------------------------------------


def test_depth_of_a_tilted_plane_is_analytic():
    """Noise off: depth at every pixel center equals the analytic z-depth within 0.1 mm.

    Physics bound: a 24-bit depth buffer with znear = 0.1 m quantizes z = 1.5 m to
    z^2 / znear * 2^-24 = 1.3 um; float32 rounding adds ~0.1 um. A half-pixel error in
    the OpenCV/OpenGL conversion would show as (z / f) tan(40 deg) / 2 = 1.7 mm here, an
    MSAA sub-sample as 1.3 mm.
    """
    point = np.array([0.1, -0.05, 0.0])
    normal = np.array([0.0, np.sin(np.radians(40.0)), np.cos(np.radians(40.0))])
    mesh = plane_mesh(point, normal)
    cfg = KinectConfig(noise=False, poses=(world_pose([0.0, 0.0, 1.2], [0.0, 0.0, 0.0]),), offset_ms=(0.0,))
    with KinectRig(cfg, skin_faces=mesh.faces) as rig:
        frame, truth = rig.render(fake_state(mesh), 0)
        expected = analytic_depth(rig.world_from_cam[0], point, normal)
    seen = truth.label == LABEL_SKIN
    assert seen.mean() > 0.99
    error_mm = np.abs(frame.depth_m[seen] - expected[seen]) * 1000
    assert error_mm.max() < 0.1
    assert frame.depth_m.dtype == np.float32
    # incidence: the plane's normal against each ray, analytic
    rays = K.rays().astype(np.float64) @ rig.world_from_cam[0][:3, :3].T
    cos = np.abs(rays @ normal) / np.linalg.norm(rays, axis=2)
    assert np.abs(truth.cos_incidence[seen] - cos[seen]).max() < 1e-3


def test_clean_points_lie_on_the_true_skin(phantom_rig, state):
    """Back-projected skin pixels of the clean render are on the ground-truth surface: p99 < 0.5 mm
    (they are the rays' hits on that very mesh; the bound is far above depth quantization)."""
    skin = o3d.t.geometry.RaycastingScene()
    skin.add_triangles(o3d.core.Tensor(state.skin.vertices_m.astype(np.float32)),
                       o3d.core.Tensor(state.skin.faces.astype(np.uint32)))
    for camera in range(phantom_rig.n_cameras):
        frame, truth = phantom_rig.render(state, camera)
        assert frame.t_s == state.t_s and frame.camera == camera and not frame.corrupted
        assert (truth.t_s, truth.camera) == (frame.t_s, frame.camera)
        points, _ = depth_to_points(frame.depth_m, K, phantom_rig.world_from_cam[camera],
                                    mask=truth.label == LABEL_SKIN)
        assert len(points) > 15000
        # Exact point-to-triangle distance (float32 points ~1 m from the origin: ~0.1 um rounding).
        distance = skin.compute_distance(o3d.core.Tensor(points[::6].astype(np.float32))).numpy()
        assert np.percentile(distance, 99) * 1000 < 0.5
    # the surface pipeline's fusion of the pair: one point per valid pixel of either unit
    frames = [phantom_rig.render(state, c)[0] for c in range(phantom_rig.n_cameras)]
    scene = CloudScene(world_from_cam=phantom_rig.world_from_cam, K=K.K, bed_shift_m=np.zeros(3))
    cloud = fuse([DepthFrame(f.t_s, f.camera, f.depth_m, f.color) for f in frames], scene)
    assert len(cloud.points_m) == len(cloud.colors) == len(cloud.camera) == sum(int((f.depth_m > 0).sum())
                                                                                 for f in frames)
    assert set(np.unique(cloud.camera)) == {0, 1}


def test_the_pair_sees_the_anterior_and_lateral_surface(phantom, phantom_rig, state):
    """Every skin vertex that faces up or sideways (not the back on the couch, not the shoulder
    and pelvis end faces) is seen by at least one unit: depth test against the render, 3 mm."""
    skin = trimesh.Trimesh(state.skin.vertices_m, state.skin.faces, process=False)
    normals = skin.vertex_normals
    torso = phantom.anatomy.torso
    y_bed = state.skin.vertices_m[:, 1] + phantom.bed_shift_m[1]
    z_bed = state.skin.vertices_m[:, 2] + phantom.bed_shift_m[2]
    wanted = (normals[:, 2] > -0.3) & (np.abs(normals[:, 1]) < 0.7) & (z_bed > 0.02) \
        & (np.abs(y_bed) < torso.length_m / 2 - 0.03)
    seen = np.zeros(len(normals), bool)
    for camera in range(phantom_rig.n_cameras):
        frame, _ = phantom_rig.render(state, camera)
        cam_from_world = np.linalg.inv(phantom_rig.world_from_cam[camera])
        p = state.skin.vertices_m @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        uv = np.rint(K.project(p)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height_px)
        d = np.zeros(len(p))
        d[inside] = frame.depth_m[uv[inside, 1], uv[inside, 0]]
        seen |= inside & (np.abs(d - p[:, 2]) < 0.003)
    assert seen[wanted].mean() > 0.97


def test_color_separates_skin_bed_and_markers(phantom_rig, state):
    frame, truth = phantom_rig.render(state, 0)
    markers = marker_mask(frame.color)
    labels = truth.label
    assert np.array_equal(markers, labels >= LABEL_MARKER0)   # the chromaticity threshold of the pipeline
    rgb = frame.color.astype(int)
    skin, bed = labels == LABEL_SKIN, labels == LABEL_BED
    assert (rgb[skin, 0] > rgb[skin, 2] + 15).all()           # skin: red over blue
    assert (rgb[bed, 2] > rgb[bed, 0] + 15).all()             # couch: blue over red
    assert (frame.depth_m[labels == LABEL_NONE] == 0).all()
    # a calibration capture with spheres over the plate: still only the spheres pass the marker test
    from twin.sensors.calibration import ChessboardPlate

    plate = ChessboardPlate.from_config(KinectConfig(), phantom_rig.bed_shift_m)
    spheres = plate.corners_world()[[0, 20, 40]] + [0.0, 0.0, 0.00575]
    capture, capture_truth = phantom_rig.render_scene(1, t_s=0.0, plate=plate.surface(), marker_centers_m=spheres,
                                                      marker_radius_m=0.00575)
    assert (capture_truth.label == LABEL_PLATE).sum() > 5000
    # the plate capture box-filters each pixel, so pixels on a border mix two colors: classify
    # the pixels two or more away from any border
    lab = capture_truth.label.astype(int)
    border = np.zeros(lab.shape, bool)
    border[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    border[1:] |= lab[1:] != lab[:-1]
    inner = ~_dilate(border, 2)
    rgb = capture.color.astype(int)
    found = marker_mask(capture.color)
    assert np.array_equal(found[inner], (lab >= LABEL_MARKER0)[inner])
    plate_px = inner & (lab == LABEL_PLATE)
    light = plate_px & (rgb.sum(axis=2) > 200)                   # the cream squares (and their blur)
    assert (rgb[light, 1] > 0.85 * rgb[light, 0]).all()          # green near red (skin: 0.77)
    assert (rgb[light, 0] - rgb[light, 2] > 0.15 * rgb[light, 0]).all()   # not achromatic like a marker


# --- imperfections ----------------------------------------------------------------------------


def _plane_frame(z_m: float, tilt_deg: float = 0.0, effects=("axial",)):
    normal = np.array([0.0, np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg))])
    mesh = plane_mesh(np.array([0.0, 0.0, 0.0]), normal, half_size_m=max(3.0, 2.0 * z_m))
    cfg = KinectConfig(noise=True, effects=effects, poses=(world_pose([0.0, 0.0, z_m], [0.0, 0.0, 0.0]),),
                       offset_ms=(0.0,))
    rig = KinectRig(cfg, skin_faces=mesh.faces)
    return rig, rig.render(fake_state(mesh), 0)   # (frame, truth)


@pytest.mark.parametrize("z_m", [1.0, 2.5])
def test_axial_noise_matches_the_model_sigma(z_m):
    """Fronto-parallel plane, axial noise only: the per-pixel deviations have the model's sigma
    (Fankhauser et al. 2015: 1.3 mm at 1 m, 2.1 mm at 2.5 m) within 10 %. With ~2e5 pixels
    the sampling error of a standard deviation is 1 / sqrt(2N) = 0.2 %."""
    rig, (clean, truth) = _plane_frame(z_m)
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(1))
    valid = clean.depth_m > 0
    deviation = (noisy.depth_m - clean.depth_m)[valid]
    theta = np.arccos(truth.cos_incidence[valid])
    model = tof_noise.axial_sigma_m(clean.depth_m[valid], theta)
    assert np.std(deviation / model) == pytest.approx(1.0, rel=0.1)
    center = np.abs(theta) < np.radians(10)                   # theta term < 0.3 % there
    expected_mm = 1.5 - 0.5 * z_m + 0.3 * z_m ** 2
    assert np.std(deviation[center]) * 1000 == pytest.approx(expected_mm, rel=0.1)
    assert abs(np.mean(deviation)) * 1000 < 0.05             # zero mean


def test_axial_noise_grows_with_incidence():
    """Plane tilted 60 deg at 1 m: sigma = 1.3 + 0.1 (pi/3)^2 / (pi/6)^2 = 1.7 mm (model), within 10 %."""
    rig, (clean, truth) = _plane_frame(1.0, tilt_deg=60.0)
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(2))
    theta = np.arccos(truth.cos_incidence)
    ring = (clean.depth_m > 0) & (np.abs(theta - np.radians(60)) < np.radians(1.0))
    z = clean.depth_m[ring]
    model = tof_noise.axial_sigma_m(z, theta[ring])
    assert np.std((noisy.depth_m - clean.depth_m)[ring] / model) == pytest.approx(1.0, rel=0.1)
    assert np.median(model) > 1.2 * tof_noise.axial_sigma_m(np.float32(1.0), np.float32(0.0))


def test_depth_is_quantized_to_millimetres():
    rig, (clean, truth) = _plane_frame(1.3, tilt_deg=20.0, effects=("axial", "quantize"))
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(3))
    mm = noisy.depth_m[noisy.depth_m > 0].astype(np.float64) * 1000
    assert np.abs(mm - np.rint(mm)).max() < 1e-3             # float32 of whole mm: < 1 um off


def test_out_of_range_and_grazing_pixels_are_invalid():
    rig, (clean, truth) = _plane_frame(4.8, effects=("invalid",))      # beyond the 4.5 m range
    with rig:
        assert (clean.depth_m > 0).mean() > 0.99
        assert (rig.corrupt(clean, truth, np.random.default_rng(0)).depth_m == 0).all()
    rig, (clean, truth) = _plane_frame(1.0, tilt_deg=70.0, effects=("invalid",))
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(0))
    theta = np.degrees(np.arccos(truth.cos_incidence))
    valid = clean.depth_m > 0
    grazing = valid & (theta > tof_noise.MAX_INCIDENCE_DEG + 0.5)
    lo, hi = tof_noise.RANGE_M
    kept = valid & (theta < tof_noise.MAX_INCIDENCE_DEG - 0.5) & (clean.depth_m > lo) & (clean.depth_m < hi)
    assert grazing.sum() > 1000 and (noisy.depth_m[grazing] == 0).all()
    assert (noisy.depth_m[kept] == clean.depth_m[kept]).all()


def _step_scene(effects):
    """A 1.0 m plate in front of a 1.5 m wall: a 0.5 m depth step along the plate's border."""
    wall = plane_mesh(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    plate = trimesh.creation.box(extents=[0.4, 0.4, 0.01])
    plate.apply_translation([0.0, 0.0, 0.5])
    mesh = Mesh(np.concatenate([wall.vertices_m, plate.vertices]),
                np.concatenate([wall.faces, plate.faces + len(wall.vertices_m)]).astype(np.int32))
    cfg = KinectConfig(noise=True, effects=effects, poses=(world_pose([0.0, 0.0, 1.5], [0.0, 0.0, 0.0]),),
                       offset_ms=(0.0,))
    rig = KinectRig(cfg, skin_faces=mesh.faces)
    return rig, rig.render(fake_state(mesh), 0)   # (frame, truth)


def test_flying_pixels_sit_between_the_surfaces_of_a_step():
    rig, (clean, truth) = _step_scene(("flying_pixels",))
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(4))
    edge, _ = tof_noise.edges(clean.depth_m)
    changed = noisy.depth_m != clean.depth_m
    assert changed.any() and not (changed & ~edge).any()                 # only on the discontinuity
    d = noisy.depth_m[changed]
    assert ((d > 0.994) & (d < 1.5)).all()                               # mixed: between plate and wall
    share = changed.sum() / edge.sum()                                    # Binomial(n, 0.5), n ~ 1000
    assert share == pytest.approx(tof_noise.FLYING_PIXEL_PROB, abs=0.06)


def _edges_numpy(d: np.ndarray, jump_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The largest step to a valid 4-neighbour (first of right, left, down, up on ties), in numpy."""
    valid = d > 0
    pad = np.pad(d, 1)
    step, other = np.zeros_like(d), np.zeros_like(d)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        there = pad[1 + dv:1 + dv + d.shape[0], 1 + du:1 + du + d.shape[1]]
        jump = np.where(valid & (there > 0), np.abs(there - d), 0)
        better = jump > step
        step, other = np.where(better, jump, step), np.where(better, there, other)
    mask = step > np.float32(jump_m)
    return mask, np.where(mask, other, 0)


def test_compiled_edges_band_and_incidence_match_numpy(phantom_rig, state):
    # twin.sensors.tof_kernels against plain numpy on a rendered torso frame: the same pixels
    # exactly (integer and comparison results), cos(incidence) to float32 rounding.
    from twin.sensors import tof_kernels

    clean, truth = phantom_rig.render(state, 0)
    depth = clean.depth_m
    mask, other = tof_noise.edges(depth)
    ref_mask, ref_other = _edges_numpy(depth, tof_noise.EDGE_JUMP_M)
    assert mask.sum() > 100 and np.array_equal(mask, ref_mask) and np.array_equal(other, ref_other)
    tie = np.array([[0.5, 1.0, 1.5]], np.float32)           # equal steps left and right: the right one
    assert tof_noise.edges(tie)[1][0, 1] == _edges_numpy(tie, tof_noise.EDGE_JUMP_M)[1][0, 1] == 1.5
    v, u = tof_kernels.band_pixels(mask, depth, 2)
    ref_v, ref_u = np.nonzero(_dilate(mask, 2) & (depth > 0))
    assert np.array_equal(v, ref_v) and np.array_equal(u, ref_u)
    # cos = z / (|n'| |r|), n' = (fx z_u, fy z_v, z + x fx z_u + y fy z_v), z_u = -z^2 (1/z)_u with
    # the one-sided difference of 1/z of smaller magnitude between valid pixels (float32, as numpy
    # writes it): equal to float32 rounding.
    valid = depth > 0
    inv = np.where(valid, 1 / np.where(valid, depth, 1), 0).astype(np.float32)
    grads = []
    for axis in (1, 0):
        pad_inv = np.pad(inv, 1, constant_values=0)
        pad_ok = np.pad(valid, 1)
        sl = [slice(1, -1), slice(1, -1)]
        ahead, behind = list(sl), list(sl)
        ahead[axis], behind[axis] = slice(2, None), slice(None, -2)
        fwd = np.where(valid & pad_ok[tuple(ahead)], pad_inv[tuple(ahead)] - inv, np.float32(1e6))
        bwd = np.where(valid & pad_ok[tuple(behind)], inv - pad_inv[tuple(behind)], np.float32(1e6))
        g = np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd)
        grads.append(np.where(np.abs(g) >= 1e6, np.float32(0), -depth * depth * g))
    r = phantom_rig.rays
    nx, ny = np.float32(K.fx_px) * grads[0], np.float32(K.fy_px) * grads[1]
    nz = depth + r[..., 0] * nx + r[..., 1] * ny
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.where(valid, np.minimum(depth / np.sqrt((nx * nx + ny * ny + nz * nz)
                                                          * (r[..., 0] * r[..., 0] + r[..., 1] * r[..., 1] + 1)), 1), 0)
    assert np.abs(truth.cos_incidence - cos).max() <= 2 * np.finfo(np.float32).eps


def test_compiled_read_back_and_valid_box_match_numpy(phantom_rig, state):
    # tof_kernels.linear_depth against numpy's float32 expression it replaced (the flip, 0 where
    # nothing is hit) bit for bit, on window depths of every kind (0, 1, and between), and
    # valid_box against numpy's any() over rows and columns on a rendered frame, empty, one-pixel
    # and border images.
    from twin.sensors import tof_kernels

    rng = np.random.default_rng(4)
    window = rng.random((424, 512), dtype=np.float32)
    window[rng.random(window.shape) < 0.3] = 1.0
    window[:3] = 0.0
    n, f = np.float32(0.1), np.float32(10.0)
    flipped = window[::-1]
    ref = (np.float32(2.0) * n * f) / (f + n - (flipped * np.float32(2.0) - np.float32(1.0)) * (f - n))
    ref[flipped >= np.float32(1.0)] = 0.0
    assert np.array_equal(tof_kernels.linear_depth(window, n, f), ref)

    def box_numpy(depth, margin):
        rows, cols = np.flatnonzero(depth.any(axis=1)), np.flatnonzero(depth.any(axis=0))
        if len(rows) == 0:
            return slice(0, 0), slice(0, 0)
        return (slice(max(rows[0] - margin, 0), min(rows[-1] + margin + 1, depth.shape[0])),
                slice(max(cols[0] - margin, 0), min(cols[-1] + margin + 1, depth.shape[1])))

    clean, _ = phantom_rig.render(state, 0)
    one = np.zeros((424, 512), np.float32)
    one[7, 300] = 1.2
    corners = np.zeros((424, 512), np.float32)
    corners[0, 511] = corners[423, 0] = 0.9
    for depth in (clean.depth_m, np.zeros((424, 512), np.float32), one, corners, one[:, ::-1]):
        for margin in (0, 1, 4):
            assert tof_noise.valid_box(depth, margin) == box_numpy(depth, margin)


def test_the_lean_segmentation_pass_draws_what_pyrenders_draws(phantom, state):
    # _Renderer._seg_pass against pyrender's own SEG pass on the same scene, bit for bit, for both
    # units: the phantom with its markers, then with a plate added (a textured primitive, after a
    # FLAT pass of pyrender's that leaves its own GL state), then with the plate removed again.
    from twin.sensors.calibration import ChessboardPlate

    cfg = KinectConfig()
    with KinectRig.from_phantom(cfg, phantom) as rig:
        gl = rig._gl

        def pyrenders(camera):
            gl.scene.set_pose(gl.camera_node, rig.world_from_cam[camera] @ CV_FROM_GL)
            label, depth = gl.renderer.render(gl.scene, flags=gl._pr.RenderFlags.SEG, seg_node_map=gl.seg_map)
            return depth, label

        plate = ChessboardPlate.from_config(cfg, phantom.bed_shift_m).surface()
        scenes = [{}, {"plate": plate}, {}]
        for scene in scenes:
            for camera in (1, 0):
                frame, truth = rig.render_scene(camera, t_s=0.7, skin_vertices_m=state.skin.vertices_m,
                                                marker_centers_m=state.marker_centers_m,
                                                marker_radius_m=state.marker_radius_m, **scene)
                depth, label = pyrenders(camera)
                assert np.array_equal(frame.depth_m, depth) and np.array_equal(truth.label, label)
                assert (label == LABEL_SKIN).any() and (label >= LABEL_MARKER0).any()
                assert (label == LABEL_PLATE).any() == ("plate" in scene)
        assert len(gl._seg_programs) >= 3   # the lean pass drew each primitive (skin, bed, markers, plate)


def test_compiled_shading_is_opencvs(phantom_rig, state):
    # The label pass's color (tof_kernels.shade) against the OpenCV formulation it replaced:
    # OpenCV's saturating multiply with scale 1/255 on all 256 x 256 (albedo, light) pairs, then
    # whole frames (a rendered torso with markers, and random labels and incidences) exactly.
    import cv2

    from twin.sensors import kinect

    def shade_opencv(label, cos):
        albedo = cv2.LUT(cv2.cvtColor(label, cv2.COLOR_GRAY2RGB), kinect._ALBEDO_LUT_U8)
        light = (np.float32(255 * kinect.SHADING_AMBIENT)
                 + np.float32(255 * (1.0 - kinect.SHADING_AMBIENT)) * cos).astype(np.uint8)
        light[label == 0] = 255
        return cv2.multiply(albedo, cv2.cvtColor(light, cv2.COLOR_GRAY2RGB), scale=1.0 / 255.0)

    a, b = np.meshgrid(np.arange(256, dtype=np.float32), np.arange(256, dtype=np.float32), indexing="ij")
    product = cv2.multiply(a.astype(np.uint8), b.astype(np.uint8), scale=1.0 / 255.0)
    assert np.array_equal(np.rint(a * b * np.float32(1.0 / 255.0)).astype(np.uint8), product)
    clean, truth = phantom_rig.render(state, 0)
    assert np.array_equal(clean.color, shade_opencv(truth.label, truth.cos_incidence))
    rng = np.random.default_rng(3)
    label = rng.choice(np.array([LABEL_NONE, LABEL_SKIN, LABEL_BED, LABEL_MARKER0, LABEL_MARKER0 + 5, 7], np.uint8),
                       (424, 512))
    cos = rng.random((424, 512), dtype=np.float32)
    cos[:4] = 1.0
    assert np.array_equal(kinect.shade(label, cos), shade_opencv(label, cos))
def test_lateral_jitter_moves_edges_only_and_the_color_follows():
    rig, (clean, truth) = _step_scene(("lateral",))
    with rig:
        noisy = rig.corrupt(clean, truth, np.random.default_rng(5))
    changed = noisy.depth_m != clean.depth_m
    edge, _ = tof_noise.edges(clean.depth_m)
    near_edge = _dilate(edge, tof_noise.LATERAL_BAND_PX)
    assert changed.any() and not (changed & ~near_edge).any()
    d = noisy.depth_m[changed]
    # a jittered pixel reports one of the two surfaces, never a depth in between
    assert (np.isclose(d, 1.0, atol=0.006) | np.isclose(d, 1.5, atol=0.003)).all()


def test_interference_adds_noise_where_both_units_light_the_surface():
    """A wall seen by two units: where the second unit also lights it, sigma grows by
    sqrt(1 + gain^2) = sqrt(2) (within 10 %); elsewhere it is the single-unit sigma."""
    wall = plane_mesh(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    poses = (world_pose([0.0, 0.0, 1.2], [0.0, 0.0, 0.0]), world_pose([0.9, 0.0, 1.2], [0.9, 0.0, 0.0]))
    cfg = KinectConfig(noise=True, effects=("axial", "interference"), poses=poses, offset_ms=(0.0, 0.0))
    with KinectRig(cfg, skin_faces=wall.faces) as rig:
        (clean, truth), (other, _) = [rig.render(fake_state(wall), c) for c in range(2)]
        noisy = rig.corrupt(clean, truth, np.random.default_rng(6), others=[other])
        lit = tof_noise.overlap_mask(clean.depth_m, rig.rays, rig.world_from_cam[0], K.K,
                                     [tof_noise.Illuminator(rig.world_from_cam[1], other.depth_m)])
    model = tof_noise.axial_sigma_m(clean.depth_m, np.arccos(truth.cos_incidence))
    ratio = (noisy.depth_m - clean.depth_m) / np.where(clean.depth_m > 0, model, 1.0)
    # the second unit sees x > 0.9 - 0.84 = 0.06 m of the wall: the right part of camera 0's image
    assert 0.2 < lit[clean.depth_m > 0].mean() < 0.8
    inner = _dilate(~lit, 3)                         # away from the mask border
    assert np.std(ratio[lit & ~inner]) == pytest.approx(np.sqrt(1 + tof_noise.INTERFERENCE_GAIN ** 2), rel=0.1)
    assert np.std(ratio[~lit & (clean.depth_m > 0)]) == pytest.approx(1.0, rel=0.1)


def test_multipath_biases_a_concave_corner_and_not_a_plane():
    """Floor and wall meeting at 90 deg: single-bounce light makes depths longer (indirect paths
    are longer); the bias is largest a little off the corner (large form factor, path excess
    not yet small) and falls off beyond; a lone plane has no multipath (coplanar patches
    exchange no light)."""
    floor = plane_mesh(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 1.0)
    wall = plane_mesh(np.array([-0.3, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 1.0)
    corner = Mesh(np.concatenate([floor.vertices_m, wall.vertices_m]),
                  np.concatenate([floor.faces, wall.faces + 4]).astype(np.int32))
    cfg = KinectConfig(noise=True, effects=("multipath",), poses=(world_pose([0.5, 0.0, 0.8], [-0.3, 0.0, 0.0],
                                                                           up=(0.0, 0.0, 1.0)),), offset_ms=(0.0,))
    with KinectRig(cfg, skin_faces=corner.faces) as rig:
        clean, truth = rig.render(fake_state(corner), 0)
        bias = rig.corrupt(clean, truth, np.random.default_rng(0)).depth_m - clean.depth_m
        points, vu = depth_to_points(clean.depth_m, K, rig.world_from_cam[0])
    to_corner = np.hypot(points[:, 0] + 0.3, points[:, 2])     # distance to the corner line x = -0.3, z = 0
    b = bias[vu[:, 0], vu[:, 1]] * 1000
    near, far = b[(to_corner > 0.1) & (to_corner < 0.3)], b[to_corner > 0.5]
    assert np.median(near) > 1.0                               # mm
    assert np.median(near) > 1.5 * np.median(far)
    assert b.min() > -0.5 and b.max() < 50.0                   # a corner biases ToF by mm to cm
    rig, (flat, flat_truth) = _plane_frame(1.0, effects=("multipath",))
    with rig:
        assert np.abs(rig.corrupt(flat, flat_truth, np.random.default_rng(0)).depth_m - flat.depth_m).max() < 1e-6


def test_corrupt_is_deterministic_and_leaves_the_clean_frame(phantom_rig, state):
    rendered = [phantom_rig.render(state, c) for c in range(2)]
    clean = [f for f, _ in rendered]
    truth = rendered[0][1]
    before = clean[0].depth_m.copy()
    a = phantom_rig.corrupt(clean[0], truth, np.random.default_rng(9), others=[clean[1]])
    b = phantom_rig.corrupt(clean[0], truth, np.random.default_rng(9), others=[clean[1]])
    assert np.array_equal(a.depth_m, b.depth_m) and np.array_equal(a.color, b.color)
    assert np.array_equal(clean[0].depth_m, before) and a.corrupted and not clean[0].corrupted
    assert not np.array_equal(a.depth_m, clean[0].depth_m)
    assert a.depth_m.dtype == np.float32 and np.isfinite(a.depth_m).all() and (a.depth_m >= 0).all()
    with pytest.raises(ValueError, match="already corrupted"):
        phantom_rig.corrupt(a, truth, np.random.default_rng(0))
    with pytest.raises(ValueError, match="pass the truth that render returned with it"):
        phantom_rig.corrupt(clean[1], truth, np.random.default_rng(0))   # unit 0's truth for unit 1's frame


# --- timing --------------------------------------------------------------------------------------


def test_zero_jitter_gives_identical_regular_timestamps():
    cfg = KinectConfig(jitter_ms=0.0, offset_ms=(0.0, 12.0))
    a = frame_times(cfg, 2.0, np.random.default_rng(1))
    b = frame_times(cfg, 2.0, np.random.default_rng(2))
    assert np.array_equal(a, b)
    k = np.arange(a.shape[1])
    np.testing.assert_array_equal(a[0], k / 30.0)
    np.testing.assert_allclose(a[1], 0.012 + k / 30.0, atol=1e-15)
    assert a.shape == (2, 60) and a[1, -1] <= 2.0


def test_jitter_has_its_rms_and_keeps_order():
    cfg = KinectConfig(jitter_ms=2.0, offset_ms=(0.0, 12.0))
    t = frame_times(cfg, 120.0, np.random.default_rng(3))
    regular = frame_times(cfg.model_copy(update={"jitter_ms": 0.0}), 120.0, np.random.default_rng(0))
    deviation = (t - regular)[:, 1:] * 1000                    # the first frame of unit 0 is clipped at 0
    assert np.std(deviation) == pytest.approx(2.0, rel=0.05)   # clipping at T/4 = 8.3 ms removes nothing
    assert (np.diff(t, axis=1) > 0).all()
    assert not np.array_equal(t[0], t[1] - 0.012)              # the units' clocks jitter independently


def test_schedule_orders_all_sensors_in_time():
    events = schedule([np.array([0.0, 0.5]), np.array([0.25, 0.5, 0.75])])
    assert [(t, s) for t, s, _ in events] == [(0.0, 0), (0.25, 1), (0.5, 0), (0.5, 1), (0.75, 1)]


# --- bad input -----------------------------------------------------------------------------------


def test_a_camera_that_sees_no_skin_is_a_one_line_error(phantom):
    away = LookAt(eye_mm=(0.0, 0.0, 1500.0), target_mm=(0.0, 0.0, 3000.0), up=(0.0, 1.0, 0.0))
    cfg = KinectConfig(poses=(KinectConfig().poses[0], away))
    with pytest.raises(ScenarioError) as error:
        KinectRig.from_phantom(cfg, phantom)
    message = str(error.value)
    assert "kinect.poses[1]" in message and "sees no skin" in message and "\n" not in message


def test_bad_kinect_configs_are_rejected():
    with pytest.raises(ValueError, match="one offset per camera"):
        KinectConfig(offset_ms=(0.0,))
    with pytest.raises(ValueError, match="odd and one even"):
        KinectConfig(plate_inner_corners=(8, 6))
    with pytest.raises(ValueError, match="along the view"):
        LookAt(eye_mm=(0.0, 0.0, 1000.0), target_mm=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    with pytest.raises(ValueError):
        KinectConfig(rate_hz=60.0)
    with pytest.raises(ValueError):
        KinectConfig(effects=("axial", "sparkle"))


def test_a_run_loop_records_each_frame_at_its_own_timestamp():
    """The run's pattern: merged schedule, state at each frame's own time, capture, log."""
    from twin.sensors.kinect import KinectLog

    scenario = parse_scenario({"scenario": {"duration_s": 0.2}, "phantom": {"resolution": "coarse"},
                               "markers": {"landmarks": ["xiphoid"]}})
    phantom = Phantom(scenario, np.random.default_rng(0))
    cfg = KinectConfig(jitter_ms=1.0)
    times = frame_times(cfg, 0.2, np.random.default_rng(1))
    rngs = np.random.default_rng(2).spawn(2)
    with KinectRig.from_phantom(cfg, phantom) as rig:
        log = KinectLog(rig, times, rig.world_from_cam + 0.001)
        for t, camera, k in schedule(times):
            state = phantom.state_at(t)
            frame = rig.capture(state, camera, rngs[camera])
            assert frame.t_s == t == state.t_s and frame.corrupted
            log.append(camera, k, frame)
        with pytest.raises(ValueError, match="is not unit 0's frame 1"):
            log.append(0, 1, frame)
        obs = log.arrays()
    c, n = times.shape
    assert (c, n) == (2, 6) and len(log) == c * n
    assert obs["depth_m"].shape == (2, 6, 424, 512) and obs["depth_m"].dtype == np.float32
    np.testing.assert_array_equal(obs["t_s"], times)
    assert obs["K"].shape == (3, 3) and obs["world_from_cam_true"].shape == obs["world_from_cam_est"].shape == (2, 4, 4)
    assert ((obs["depth_m"] == 0) | (obs["depth_m"] >= 0.5)).all()     # metric, 0 where invalid
