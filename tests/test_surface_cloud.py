"""Stages 1-5 of the surface pipeline on synthetic input with known answers."""

import numpy as np
import pytest

from twin.surface.cloud import (Cloud, CloudScene, DenoiseParams, DepthFrame, ICPParams, FrameSynchronizer,
                                SegmentParams, bilateral_depth, fuse, fuse_segmented, mls_smooth, register_icp,
                                remove_outliers, segment)
from twin.surface.voxel import SurfaceInputError

K = np.array([[365.0, 0.0, 256.0], [0.0, 365.0, 212.0], [0.0, 0.0, 1.0]])
SKIN = (224, 172, 150)
COUCH = (40, 62, 112)


def frame(t_s, camera, depth=None):
    depth = np.ones((8, 8), np.float32) if depth is None else depth
    return DepthFrame(t_s=t_s, camera=camera, depth_m=depth, color=np.zeros(depth.shape + (3,), np.uint8))


def test_synchronizer_pairs_each_unit0_frame_with_the_nearest_unit1_frame_streaming():
    sync = FrameSynchronizer(2, max_skew_s=0.02)
    t0 = np.arange(10) / 30.0
    t1 = t0 + 0.012
    arrivals = sorted([(t, 0) for t in t0] + [(t, 1) for t in t1])
    sets = []
    for t, c in arrivals:
        sets += sync.push(frame(t, c))
    sets += sync.flush()
    assert [s[0].t_s for s in sets] == list(t0)
    for a, b in sets:  # nearest: 12 ms after, never the one 21 ms before
        assert b.t_s - a.t_s == pytest.approx(0.012)
    assert sync.n_dropped == 0


def test_synchronizer_drops_a_set_whose_partner_frame_is_missing():
    sync = FrameSynchronizer(2, max_skew_s=1 / 60)
    sets = []
    for t, c in [(0.0, 0), (0.005, 1), (0.0333, 0), (0.0667, 0), (0.0717, 1)]:  # unit 1 lost its 2nd frame
        sets += sync.push(frame(t, c))
    sets += sync.flush()
    assert [s[0].t_s for s in sets] == [0.0, 0.0667]
    assert sync.n_dropped == 1


def test_synchronizer_rejects_an_unknown_camera():
    with pytest.raises(SurfaceInputError, match="camera 2"):
        FrameSynchronizer(2).push(frame(0.0, 2))


def test_bilateral_filter_reduces_noise_on_a_plane_and_keeps_the_step_and_the_invalid_pixels():
    rng = np.random.default_rng(0)
    sigma = 0.002
    depth = np.full((64, 64), 1.0, np.float32)
    depth[:, 32:] = 1.1                      # a 10 cm step: an edge
    noisy = (depth + rng.normal(0, sigma, depth.shape)).astype(np.float32)
    noisy[5, 5] = 0.0                        # invalid pixel
    out = bilateral_depth(noisy, DenoiseParams())
    flat = out[8:56, 8:28]
    # a 5x5 window with 2 px spatial sigma averages ~ 10 effective samples: std drops by > 2
    assert flat.std() < sigma / 2
    assert out[5, 5] == 0.0
    assert np.all(np.abs(out[10:50, 30] - 1.0) < 4 * sigma)   # next to the step, still the near side
    assert np.all(np.abs(out[10:50, 33] - 1.1) < 4 * sigma)


def test_fusion_puts_a_fronto_parallel_plane_at_its_world_height():
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])     # looking down -z from 1.5 m
    world_from_cam[:3, 3] = [0.1, 0.2, 1.5]
    scene = CloudScene(world_from_cam=np.stack([world_from_cam]), K=K, bed_shift_m=np.zeros(3))
    depth = np.full((424, 512), 1.2, np.float32)
    cloud = fuse([frame(0.0, 0, depth)], scene)
    np.testing.assert_allclose(cloud.points_m[:, 2], 1.5 - np.float32(1.2), atol=1e-12)   # the float32 depth, exactly
    center = cloud.points_m[(np.abs(cloud.points_m[:, 0] - 0.1) < 1e-3) & (np.abs(cloud.points_m[:, 1] - 0.2) < 1e-3)]
    assert len(center)  # the principal point lands under the camera


def test_fuse_says_which_frame_set_has_no_depth():
    scene = CloudScene(world_from_cam=np.stack([np.eye(4)] * 2), K=K, bed_shift_m=np.zeros(3))
    with pytest.raises(SurfaceInputError, match="no valid depth"):
        fuse([frame(0.0, 0, np.zeros((8, 8), np.float32)), frame(0.0, 1, np.zeros((8, 8), np.float32))], scene)


def test_scene_without_a_calibrated_unit_is_refused():
    poses = np.stack([np.eye(4), np.full((4, 4), np.nan)])
    with pytest.raises(SurfaceInputError, match="camera 1 has no calibrated pose"):
        CloudScene(world_from_cam=poses, K=K, bed_shift_m=np.zeros(3))


def cloud_of(points, colors=SKIN, camera=0):
    n = len(points)
    return Cloud(np.asarray(points, float), np.tile(np.array(colors, np.uint8), (n, 1)), np.full(n, camera))


def test_statistical_outlier_removal_drops_far_points_and_keeps_the_surface():
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(0, 0.3, (3000, 2)), np.zeros(3000)]
    far = np.c_[rng.uniform(0, 0.3, (20, 2)), rng.uniform(0.05, 0.2, 20)]
    out = remove_outliers(cloud_of(np.r_[plane, far]))
    assert np.all(out.points_m[:, 2] < 0.01)
    assert len(out) > 0.95 * 3000


def test_icp_recovers_a_small_known_motion_of_an_asymmetric_scene():
    rng = np.random.default_rng(2)
    # a couch-like plane and a bump: no sliding direction is free
    xy = rng.uniform(-0.2, 0.2, (20000, 2))
    z = 0.05 * np.exp(-((xy[:, 0] - 0.05) ** 2 + (xy[:, 1] + 0.03) ** 2 * 4) / 0.004)
    target = np.c_[xy, z]
    angle = np.deg2rad(0.5)
    truth = np.eye(4)
    truth[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    truth[:3, 3] = [0.002, -0.001, 0.0015]
    source = (target - truth[:3, 3]) @ truth[:3, :3]        # truth maps source onto target
    estimate = register_icp(source, target, ICPParams(downsample_m=0.004))
    moved = source @ estimate[:3, :3].T + estimate[:3, 3]
    # within a tenth of the 4 mm thinning voxel
    assert np.sqrt(np.mean(np.sum((moved - target) ** 2, axis=1))) < 4e-4


def test_segmentation_keeps_skin_in_the_box_and_drops_couch_and_far_points():
    scene = CloudScene(world_from_cam=np.stack([np.eye(4)]), K=K, bed_shift_m=np.zeros(3))
    skin = cloud_of([[0.0, 0.0, 0.1], [0.1, -0.2, 0.2]])
    couch = cloud_of([[0.0, 0.0, 0.1]], COUCH)
    low = cloud_of([[0.0, 0.0, 0.01]])                 # skin colored but on the couch
    outside = cloud_of([[0.5, 0.0, 0.1]])
    points = np.r_[skin.points_m, couch.points_m, low.points_m, outside.points_m]
    colors = np.r_[skin.colors, couch.colors, low.colors, outside.colors]
    out = segment(Cloud(points, colors, np.zeros(len(points), int)), scene, SegmentParams())
    np.testing.assert_array_equal(out.points_m, skin.points_m)
    with pytest.raises(SurfaceInputError, match="segmentation left no point"):
        segment(couch, scene)


def test_mls_pulls_noisy_sphere_samples_onto_the_sphere_with_outward_normals():
    rng = np.random.default_rng(3)
    radius, sigma = 0.15, 0.0015
    d = rng.normal(size=(30000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > 0.2]                                 # the cap a camera above sees
    points = radius * d + rng.normal(0, sigma, d.shape)
    scene = CloudScene(world_from_cam=np.stack([np.eye(4)]), K=K, bed_shift_m=np.zeros(3))
    scene.world_from_cam[0, :3, 3] = [0.0, 0.0, 1.0]     # the unit 1 m above the center
    out = mls_smooth(cloud_of(points), scene)
    residual = np.linalg.norm(out.points_m, axis=1) - radius
    inner = d[:, 2] > 0.35                               # away from the cap's rim
    assert np.sqrt(np.mean(residual[inner] ** 2)) < sigma / 2
    cos = np.einsum("ij,ij->i", out.normals, d)
    assert np.all(cos[inner] > 0.0)                      # outward (facing the unit)
    assert np.percentile(cos[inner], 5) > 0.98           # and within 11 deg of the true normal


def _mls_numpy(points, idx, dist, radius_m, max_slope):
    """The vectorized numpy formulation the compiled fit replaced (the reference)."""
    nb = points[idx]
    w = np.exp(-(dist / radius_m) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    center = np.einsum("nk,nkd->nd", w, nb)
    d = nb - center[:, None]
    _, vecs = np.linalg.eigh(np.einsum("nk,nki,nkj->nij", w, d, d))
    frame = vecs[:, :, [1, 2, 0]]
    u, v, h = (np.einsum("nkd,nd->nk", d, frame[:, :, a]) for a in range(3))
    powers_u, powers_v = [w], [np.ones_like(v)]
    for _ in range(4):
        powers_u.append(powers_u[-1] * u)
        powers_v.append(powers_v[-1] * v)
    moment = {(a, b): np.einsum("nk,nk->n", powers_u[a], powers_v[b]) for a in range(5) for b in range(5 - a)}
    basis = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    AtA = np.stack([np.stack([moment[(a + c, b + e)] for c, e in basis], -1) for a, b in basis], -2)
    Atb = np.stack([np.einsum("nk,nk,nk->n", powers_u[a], powers_v[b], h) for a, b in basis], -1)
    coef = np.linalg.solve(AtA + 1e-12 * np.eye(6), Atb[..., None])[..., 0]
    q = np.einsum("nd,nde->ne", points - center, frame)
    qu, qv = q[:, 0], q[:, 1]
    height = coef[:, 0] + coef[:, 1] * qu + coef[:, 2] * qv + coef[:, 3] * qu ** 2 + coef[:, 4] * qu * qv + coef[:, 5] * qv ** 2
    du = coef[:, 1] + 2 * coef[:, 3] * qu + coef[:, 4] * qv
    dv = coef[:, 2] + coef[:, 4] * qu + 2 * coef[:, 5] * qv
    wild = (np.hypot(du, dv) > max_slope) | (np.abs(height) > radius_m)
    height[wild], du[wild], dv[wild] = 0.0, 0.0, 0.0
    moved = center + frame[:, :, 0] * qu[:, None] + frame[:, :, 1] * qv[:, None] + frame[:, :, 2] * height[:, None]
    normal = frame[:, :, 2] - frame[:, :, 0] * du[:, None] - frame[:, :, 1] * dv[:, None]
    return moved, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def test_compiled_mls_fit_matches_the_numpy_formulation():
    from scipy.spatial import cKDTree

    from twin.surface.mls_kernel import mls_fit

    rng = np.random.default_rng(5)
    # A noisy saddle with a rim (its edge points have the ill-conditioned, clamped fits) and a
    # flat patch (degenerate in-plane eigenvalues: the fit must not depend on LAPACK's choice).
    xy = rng.uniform(-0.1, 0.1, (4000, 2))
    saddle = np.c_[xy, 8.0 * (xy[:, 0] ** 2 - xy[:, 1] ** 2)] + rng.normal(0, 0.0015, (4000, 3))
    flat = np.c_[rng.uniform(0.2, 0.3, (1000, 2)), np.zeros(1000)]
    t = rng.uniform(0.0, 0.1, 300)                       # a thin strip: nearly collinear neighbours
    strip = np.c_[0.4 + t, 0.002 * rng.normal(size=300), 0.003 * rng.normal(size=300)]
    points = np.r_[saddle, flat, strip]
    dist, idx = cKDTree(points).query(points, k=40)
    slope = np.tan(np.deg2rad(30.0))
    moved, normal = mls_fit(points, idx, dist, 0.015, slope)
    unclamped, _ = mls_fit(points, idx, dist, 0.015, np.inf)
    assert np.any(np.linalg.norm(moved - unclamped, axis=1) > 1e-6)  # the strip has fits the clamp keeps flat
    want_moved, want_normal = _mls_numpy(points, idx, dist, 0.015, slope)
    # Same operations summed in another order: float64 rounding of sums over 40 neighbours of
    # ~1e-2 m coordinates, amplified by the 6x6 solve, stays far below a nanometre.
    np.testing.assert_allclose(moved, want_moved, rtol=0, atol=1e-9)
    # Normals up to sign (unoriented here; mls_smooth turns them to the camera).
    np.testing.assert_allclose(np.abs(np.einsum("nd,nd->n", normal, want_normal)), 1.0, rtol=0, atol=1e-9)


def _looking_down(height_m: float, x_m: float) -> np.ndarray:
    """world_from_cam of a unit at (x, 0, height) looking straight down (z_cam = -z_world)."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [x_m, 0.0, height_m]
    return pose


def test_fuse_segmented_is_segment_of_fuse_point_for_point():
    # Two units over a random relief with random colors around the color rule's thresholds:
    # the one-pass form must give exactly segment(fuse(...)) (same points, order, colors,
    # units; tolerance 0: each point is computed from its own pixel either way).
    rng = np.random.default_rng(7)
    scene = CloudScene(world_from_cam=np.stack([_looking_down(0.9, -0.1), _looking_down(1.0, 0.15)]), K=K,
                       bed_shift_m=np.zeros(3))
    frames = []
    for camera in range(2):
        depth = rng.uniform(0.4, 1.0, (424, 512)).astype(np.float32)   # heights 0-0.6 m over z = 0
        depth[rng.random(depth.shape) < 0.2] = 0.0                      # invalid pixels
        palette = np.array([SKIN, COUCH, (120, 100, 90), (200, 150, 170), (90, 80, 70)], np.uint8)
        color = palette[rng.integers(0, len(palette), depth.shape)]
        color = np.clip(color.astype(int) + rng.integers(-30, 31, color.shape), 0, 255).astype(np.uint8)
        frames.append(DepthFrame(t_s=0.0, camera=camera, depth_m=depth, color=color))
    correction = np.stack([np.eye(4), np.eye(4)])
    correction[1, :3, 3] = [0.002, -0.001, 0.0005]
    params = SegmentParams()
    expected = segment(fuse(frames, scene, DenoiseParams(), correction), scene, params)
    got = fuse_segmented(frames, scene, DenoiseParams(), params, correction)
    assert 1000 < len(got) < 0.5 * sum((f.depth_m > 0).sum() for f in frames)  # both rules dropped points
    np.testing.assert_array_equal(got.points_m, expected.points_m)
    np.testing.assert_array_equal(got.colors, expected.colors)
    np.testing.assert_array_equal(got.camera, expected.camera)
    # Skin colors in an inner window over a smooth relief (neighbours within the filter's range
    # sigma, so the filter mixes them): the filter runs on that window plus half its kernel only,
    # and the points must still be those of the whole image's filter.
    v, u = np.mgrid[0:424, 0:512]
    window = [DepthFrame(t_s=0.0, camera=f.camera,
                         depth_m=(0.7 + 0.05 * np.sin(u / 40.0) * np.cos(v / 30.0)
                                  + rng.normal(0.0, 0.002, f.depth_m.shape)).astype(np.float32),
                         color=np.where(((v > 120) & (v < 250) & (u > 150) & (u < 370))[..., None],
                                        np.array(SKIN, np.uint8), np.array(COUCH, np.uint8)).astype(np.uint8))
              for f in frames]
    expected = segment(fuse(window, scene, DenoiseParams(), correction), scene, params)
    got = fuse_segmented(window, scene, DenoiseParams(), params, correction)
    assert len(got) > 10000
    np.testing.assert_array_equal(got.points_m, expected.points_m)
    np.testing.assert_array_equal(got.camera, expected.camera)
    couch = [DepthFrame(t_s=0.0, camera=f.camera, depth_m=f.depth_m, color=np.zeros_like(f.color)) for f in frames]
    with pytest.raises(SurfaceInputError, match="segmentation left no point"):
        fuse_segmented(couch, scene, DenoiseParams(), params)
    empty = [DepthFrame(t_s=0.0, camera=f.camera, depth_m=np.zeros_like(f.depth_m), color=f.color) for f in frames]
    with pytest.raises(SurfaceInputError, match="no valid depth pixel"):
        fuse_segmented(empty, scene, DenoiseParams(), params)
