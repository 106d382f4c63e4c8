"""Stages 6-8 and the fast path on analytic shapes with known volumes."""

import numpy as np
import pytest

from twin.surface.cloud import Cloud
from twin.surface.features import voxel_volume_m3
from twin.surface.heightfield import heightfield_grid, heightfield_plane_z
from twin.surface.pipeline import voxel_iou
from twin.surface.voxel import VOXEL_M, SurfaceInputError, voxelize_mesh
from twin.surface.watertight import (WatertightParams, boundary_points, poisson_mesh, projection_plane_z,
                                     split_boundary, watertight_cloud)

H = VOXEL_M


def ellipsoid_samples(axes, n, rng):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d * axes
    normals = points / np.asarray(axes) ** 2
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_poisson_and_voxelization_of_an_ellipsoid_give_its_volume_within_the_voxel_bound():
    axes = np.array([0.15, 0.25, 0.1])
    points, normals = ellipsoid_samples(axes, 60000, np.random.default_rng(0))
    vertices, faces = poisson_mesh(points, normals, WatertightParams(poisson_depth=7))
    grid = voxelize_mesh(vertices, faces)
    true_volume = 4.0 / 3.0 * np.pi * axes.prod()
    p = 1.6075  # Knud Thomsen's surface-area approximation, < 1.1 % error
    area = 4 * np.pi * (((axes[0] * axes[1]) ** p + (axes[0] * axes[2]) ** p + (axes[1] * axes[2]) ** p) / 3) ** (1 / p)
    # a voxel is misjudged only if the surface passes within half a voxel of its center:
    # |error| <= area x h / 2 (the depth-7 Poisson cell, 3.9 mm, is finer than the voxel)
    assert abs(voxel_volume_m3(grid) - true_volume) <= area * H / 2
    assert abs(voxel_volume_m3(grid) - true_volume) / true_volume < 0.02


def torso_cloud(rng, half_width=0.16, height=0.2, half_length=0.25, cut=0.03, spacing=0.003):
    """The visible skin of an elliptic half-cylinder torso on a couch at z = 0: its arc
    z = height sqrt(1 - (x / half_width)^2) above the cut, two units' view (top and flanks)."""
    # a jittered grid, as a depth camera samples (uniform random draws leave holes)
    top = np.pi / 2 - np.arcsin(cut / height)
    theta, y = np.meshgrid(np.arange(-top, top, spacing / half_width), np.arange(-half_length, half_length, spacing))
    theta = np.clip(theta.ravel() + rng.uniform(-0.3, 0.3, theta.size) * spacing / half_width, -top, top)
    y = np.clip(y.ravel() + rng.uniform(-0.3, 0.3, y.size) * spacing, -half_length, half_length)
    n = len(y)
    x, z = half_width * np.sin(theta), height * np.cos(theta)
    normals = np.c_[np.sin(theta) / half_width, np.zeros(n), np.cos(theta) / height]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = np.c_[x, y, z]
    return Cloud(points, np.zeros((n, 3), np.uint8), (x > 0).astype(int), normals)


def test_boundaries_split_into_shoulder_waist_and_abdominal_end():
    cloud = torso_cloud(np.random.default_rng(1))
    b = split_boundary(cloud, boundary_points(cloud))
    p = cloud.points_m
    assert np.all(p[b.shoulder, 1] >= p[:, 1].max() - 0.02) and np.all(p[b.end, 1] <= p[:, 1].min() + 0.02)
    # the waist runs along both flanks at the cut height (within the 12 mm search radius)
    assert np.all(np.abs(p[b.waist, 2] - 0.03) < 0.012)
    assert (p[b.waist, 0] > 0).sum() > 50 and (p[b.waist, 0] < 0).sum() > 50
    assert projection_plane_z(cloud, b) == pytest.approx(0.03 - 0.05, abs=0.003)


def test_watertight_model_of_the_torso_has_the_volume_from_the_plane_up_and_the_fast_path_agrees():
    cloud = torso_cloud(np.random.default_rng(2))
    b = split_boundary(cloud, boundary_points(cloud))
    z_plane = projection_plane_z(cloud, b)
    points, normals = watertight_cloud(cloud, b, WatertightParams(), z_plane)
    faithful = voxelize_mesh(*poisson_mesh(points, normals))
    fast = heightfield_grid(cloud.points_m, z_plane_m=z_plane)
    # analytic: the half-ellipse area above the plane's level times the length, with the
    # part below the cut a box as wide as the flanks at the cut (vertical walls)
    w, hgt, half_len, cut = 0.16, 0.2, 0.25, 0.03
    zs = np.linspace(cut, hgt, 20001)
    above_cut = np.trapezoid(2 * w * np.sqrt(1 - (zs / hgt) ** 2), zs)
    below_cut = 2 * w * np.sqrt(1 - (cut / hgt) ** 2) * (cut - z_plane)
    true_volume = (above_cut + below_cut) * 2 * half_len
    area = 2 * half_len * (np.pi * (w + hgt) / 2 + 2 * w) + 2 * (above_cut + below_cut)
    for grid in (faithful, fast):
        assert abs(voxel_volume_m3(grid) - true_volume) <= area * H / 2
    assert voxel_iou(fast, faithful) >= 0.98   # the bound for the fast path


def test_fast_path_estimates_the_same_plane_and_ignores_a_flying_pixel():
    rng = np.random.default_rng(3)
    cloud = torso_cloud(rng)
    assert heightfield_plane_z(cloud.points_m) == pytest.approx(0.03 - 0.05, abs=0.004)
    spike = np.r_[cloud.points_m, [[0.0, 0.0, 0.45], [0.5, 0.5, 0.1]]]   # above the skin, and far off
    clean = heightfield_grid(cloud.points_m, z_plane_m=-0.02)
    noisy = heightfield_grid(spike, z_plane_m=-0.02)
    assert voxel_iou(clean, noisy) == 1.0


def test_fast_path_rejects_an_empty_cloud():
    with pytest.raises(SurfaceInputError, match="segmented skin cloud"):
        heightfield_grid(np.zeros((3, 3)))
