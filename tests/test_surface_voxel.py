"""Stages 9-11 of the surface paper: solid voxelization, Algorithm 1, volume and area."""

import numpy as np
import pytest
import trimesh

from twin.surface import (
    SurfaceInputError,
    VoxelGrid,
    mesh_area_m2,
    mesh_volume_m3,
    occupancy_vectors,
    physical_features,
    template_box,
    voxel_area_m2,
    voxel_volume_m3,
    voxelize_mesh,
)
from twin.surface.features import exposed_faces

H = 0.005
AXES = np.array([0.06, 0.045, 0.035])  # ellipsoid semi-axes a > b > c, m
CENTER = np.array([0.0123, -0.0211, 0.0377])  # off the lattice, negative coordinates included


@pytest.fixture(scope="module")
def ellipsoid():
    ico = trimesh.creation.icosphere(subdivisions=4)  # vertices on the unit sphere
    return ico.vertices * AXES + CENTER, ico.faces


def box_mesh(lo_idx, hi_idx):
    """A closed box whose faces lie on lattice planes: voxel (i, j, k) is inside iff lo <= (i, j, k) < hi."""
    lo, hi = np.asarray(lo_idx) * H, np.asarray(hi_idx) * H
    m = trimesh.creation.box(bounds=np.array([lo, hi]))
    return m.vertices, m.faces


def box_occupancy(box_lo, box_shape, lo_idx, hi_idx):
    idx = [np.arange(box_lo[a], box_lo[a] + box_shape[a]) for a in range(3)]
    I, J, K = np.meshgrid(*idx, indexing="ij")
    return ((I >= lo_idx[0]) & (I < hi_idx[0]) & (J >= lo_idx[1]) & (J < hi_idx[1])
            & (K >= lo_idx[2]) & (K < hi_idx[2])).ravel()


def test_ellipsoid_voxels_match_the_analytic_inside_test(ellipsoid):
    v, f = ellipsoid
    grid = voxelize_mesh(v, f)
    c = grid.centers_m()
    q = np.linalg.norm((c - CENTER) / AXES, axis=1)  # 1 on the ellipsoid
    # The polyhedron is inscribed (vertices on the ellipsoid); in coordinates scaled by 1/AXES
    # it is inscribed in the unit sphere and holds the ball of radius q_in = the smallest
    # distance from the center to a face plane. Centers with q < q_in are inside the mesh,
    # centers with q > 1 outside it; only the thin shell between may go either way.
    u = (v - CENTER) / AXES
    n = np.cross(u[f[:, 1]] - u[f[:, 0]], u[f[:, 2]] - u[f[:, 0]])
    q_in = np.min(np.abs(np.einsum("ij,ij->i", n, u[f[:, 0]])) / np.linalg.norm(n, axis=1))
    occ = grid.occupancy.ravel()
    assert occ[q < q_in].all()
    assert not occ[q > 1.0].any()
    # the grid is the tight box of the occupied voxels
    assert grid.occupancy[[0, -1]].any() and grid.occupancy[:, [0, -1]].any() and grid.occupancy[:, :, [0, -1]].any()
    # both voxelizers give the same voxels
    assert np.array_equal(voxelize_mesh(v, f, method="points").occupancy, grid.occupancy)


def test_ellipsoid_volume_within_the_voxel_bound(ellipsoid):
    v, f = ellipsoid
    grid = voxelize_mesh(v, f)
    v_mesh = mesh_volume_m3(v, f)
    # Counted column by column along x, the voxel set is the mesh's solid with each of a
    # column's two crossings rounded to the nearest voxel boundary: |error| <= h/2 per
    # crossing, i.e. |V_vox - V_mesh| <= h * (projected area on the yz plane) <= h * pi b c
    # (the inscribed mesh's shadow is inside the ellipse's). The brief's h * S / 2 is looser.
    bound = H * np.pi * AXES[1] * AXES[2]
    assert abs(voxel_volume_m3(grid) - v_mesh) <= bound
    assert bound < H * mesh_area_m2(v, f) / 2
    # the mesh volume (signed tetrahedra) is the polyhedron's: below the ellipsoid's, close to it
    v_true = 4 / 3 * np.pi * AXES.prod()
    assert 0.98 * v_true < v_mesh < v_true


def test_exposed_faces_of_a_convex_body_are_twice_its_lattice_shadows(ellipsoid):
    v, f = ellipsoid
    occ = voxelize_mesh(v, f).occupancy
    # a convex solid meets every lattice column in one run: two exposed faces per occupied column
    shadows = [np.count_nonzero(occ.any(axis=a)) for a in range(3)]
    assert exposed_faces(occ) == 2 * sum(shadows)
    # For a convex body, integral |n_a| dA = 2 x its shadow on the plane normal to axis a, so
    # staircase area / true area = the area-weighted mean of |n_x| + |n_y| + |n_z| (3/2 for a
    # sphere), up to each shadow's lattice count, which is off by at most the cells its
    # outline crosses: perimeter / h cells of h^2 (Ramanujan's ellipse perimeter).
    m = trimesh.Trimesh(v, f)
    expected = np.sum(np.abs(m.face_normals).sum(axis=1) * m.area_faces) / m.area
    pairs = [(AXES[1], AXES[2]), (AXES[0], AXES[2]), (AXES[0], AXES[1])]
    perimeter = [np.pi * (3 * (p + q) - np.sqrt((3 * p + q) * (p + 3 * q))) for p, q in pairs]
    rel_bound = sum(P * H for P in perimeter) / sum(np.pi * p * q for p, q in pairs)
    ratio = voxel_area_m2(voxelize_mesh(v, f)) / mesh_area_m2(v, f)
    assert abs(ratio - expected) <= expected * rel_bound
    assert 1.45 < expected < 1.5  # close to the sphere's 3/2 for these axes


def test_algorithm1_on_two_boxes_gives_the_union_box_and_exact_vectors():
    # box A: a square footprint, so some vertical rays run along its top/bottom diagonals
    # (the shared edge of two triangles): those columns take the re-decided path.
    a_lo, a_hi = (-3, 0, 1), (1, 4, 4)
    b_lo, b_hi = (-1, 2, -2), (5, 6, 2)
    grids = [voxelize_mesh(*box_mesh(a_lo, a_hi)), voxelize_mesh(*box_mesh(b_lo, b_hi))]
    assert np.array_equal(grids[0].index_min, a_lo) and grids[0].shape == (4, 4, 3) and grids[0].occupancy.all()
    box = template_box(grids)
    assert np.array_equal(box.index_min, [-3, 0, -2]) and box.shape == (8, 6, 6)
    np.testing.assert_allclose(box.extent_m, [0.04, 0.03, 0.03])
    box2, X = occupancy_vectors(grids)
    assert box2 == box and X.shape == (2, 8 * 6 * 6) and X.dtype == bool
    assert np.array_equal(X[0], box_occupancy(box.index_min, box.shape, a_lo, a_hi))
    assert np.array_equal(X[1], box_occupancy(box.index_min, box.shape, b_lo, b_hi))
    # index order: flat = (a * ny + b) * nz + c, axis 0 = x; voxel (i, j, k) centered at ((i, j, k) + 0.5) h
    flat = np.flatnonzero(X[0])[0]
    a, b, c = np.unravel_index(flat, box.shape)
    np.testing.assert_allclose(box.centers_m()[flat], (np.array(a_lo) + 0.5) * H)
    assert (a, b, c) == tuple(np.array(a_lo) - box.index_min)


def test_grid_aligned_box_area_and_volume_are_exact():
    lo, hi = (2, -5, 0), (9, 1, 4)  # 7 x 6 x 4 voxels
    v, f = box_mesh(lo, hi)
    grid = voxelize_mesh(v, f)
    e = (np.subtract(hi, lo)) * H
    area = 2 * (e[0] * e[1] + e[1] * e[2] + e[0] * e[2])
    assert voxel_area_m2(grid) == pytest.approx(area, rel=1e-12)
    assert mesh_area_m2(v, f) == pytest.approx(area, rel=1e-12)
    assert voxel_volume_m3(grid) == pytest.approx(e.prod(), rel=1e-12)
    assert mesh_volume_m3(v, f) == pytest.approx(e.prod(), rel=1e-12)
    box, X = occupancy_vectors([grid])
    feats = physical_features(X, box)
    assert feats.area_m2[0] == pytest.approx(area, rel=1e-12)
    assert feats.volume_m3[0] == pytest.approx(e.prod(), rel=1e-12)


def test_empty_segmentation_is_a_clear_error():
    # a closed mesh thinner than a voxel between two voxel-center planes: no center inside
    v, f = box_mesh((0, 0, 0), (4, 4, 1))
    v = v.copy()
    v[:, 2] = np.where(v[:, 2] > 0, 0.0012, 0.0004)  # 0.4..1.2 mm: below the center plane at 2.5 mm
    with pytest.raises(SurfaceInputError, match="no voxel center"):
        voxelize_mesh(v, f)
    with pytest.raises(SurfaceInputError, match="empty segmentation"):
        VoxelGrid(index_min=np.zeros(3, np.int64), occupancy=np.zeros((2, 2, 2), bool)).occupied_bounds()


def test_bad_meshes_are_clear_errors(ellipsoid):
    v, f = ellipsoid
    bad = v.copy()
    bad[7, 1] = np.nan
    with pytest.raises(SurfaceInputError, match="non-finite"):
        voxelize_mesh(bad, f)
    with pytest.raises(SurfaceInputError, match="not closed"):
        voxelize_mesh(v, f[v[f[:, 0], 2] < CENTER[2] + 0.02])  # the top cap cut off
    with pytest.raises(SurfaceInputError, match="index vertices"):
        voxelize_mesh(v, f + 1)
    with pytest.raises(SurfaceInputError, match="unknown; allowed"):
        voxelize_mesh(v, f, method="octomap")
    with pytest.raises(SurfaceInputError, match="different sizes"):
        template_box([voxelize_mesh(v, f), voxelize_mesh(v, f, voxel_m=0.004)])


def test_a_pickled_grid_packs_its_bits_and_comes_back_equal():
    # A run's grids come back from the front end's process pickled (twin.run.consumer_process):
    # the occupancy goes as packed bits (1 byte per 8 voxels, plus the pickle's few hundred bytes),
    # and returns equal, bool, with the same lattice place and voxel edge.
    import pickle

    rng = np.random.default_rng(0)
    occupancy = rng.random((67, 107, 50)) < 0.4
    grid = VoxelGrid(index_min=np.array([-3, 5, 2]), occupancy=occupancy[:, ::-1], voxel_m=0.004)
    blob = pickle.dumps(grid, protocol=pickle.HIGHEST_PROTOCOL)
    assert len(blob) < occupancy.size / 8 + 1000
    back = pickle.loads(blob)
    assert back.occupancy.dtype == bool and np.array_equal(back.occupancy, grid.occupancy)
    assert np.array_equal(back.index_min, grid.index_min) and back.voxel_m == grid.voxel_m
