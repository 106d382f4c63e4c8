"""The fast path's per-pixel and per-column passes, compiled (twin.surface.cloud.fuse_segmented,
twin.surface.heightfield).

- `skin_box`: the rows and columns that hold a unit's skin-colored valid pixels, so that the
  bilateral filter runs on that box (plus its half window) only: ~12 % of a default image.
- `skin_points`: stage 1-2a's back-projection (eq. 1-2) and stage 4's rules for one unit's
  filtered depth image, in one pass over the pixels: the skin-colored valid pixels, row-major,
  back-projected and moved to world, kept where they lie in the thoracoabdominal box. The
  same float64 operations in the same order as `twin.camera.depth_to_points`,
  `twin.geometry.transform_points` and the segmentation rules, so the points are those of
  `segment(fuse(...))` bit for bit (tests/test_surface_cloud.py compares the two).
- `column_planes`: the height field's per-column sums (count, the first and second moments
  of the points' offsets from the column center, their heights, the lowest point) summed in
  point order as numpy's `bincount` sums them, then each column's least-squares plane
  z = a + b dx + c dy solved by Gaussian elimination with partial pivoting. The sums are
  numpy's bit for bit; the solve is not LAPACK's, so the heights agree to float64 rounding
  (tests/test_surface_watertight.py keeps the numpy formulation as the reference).
- `spike_columns`: the lower median of each column's seen 8-neighbours (a selection, exact).

Why compiled: numpy's version made ~40 passes over the ~44k points of a default frame set and
over the columns (stacks, batched 3 x 3 solves, sorts), 17 of the fast path's 20 ms a set
beside Open3D's bilateral filter (issue 16); these loops make one.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _skin_colored(color, v, u, min_red_chromaticity, min_red_minus_blue):
    """Stage 4's color rule at pixel (v, u) (twin.surface.cloud.segment's, in int32)."""
    r, g, b = np.int32(color[v, u, 0]), np.int32(color[v, u, 1]), np.int32(color[v, u, 2])
    return r >= min_red_chromaticity * max(r + g + b, np.int32(1)) and r - b >= min_red_minus_blue


@numba.njit(cache=True, nogil=True)
def skin_box(depth, color, min_red_chromaticity, min_red_minus_blue):
    """(v0, v1, u0, u1, valid pixel count) of one unit's raw depth (m, 0 invalid) and RGB: the
    rows [v0, v1) and columns [u0, u1) spanning its valid skin-colored pixels (v0 = v1 = 0 when
    there is none), the only pixels `skin_points` keeps."""
    h, w = depth.shape
    v0, v1, u0, u1, valid = h, 0, w, 0, 0
    for v in range(h):
        for u in range(w):
            if not depth[v, u] > 0:
                continue
            valid += 1
            if _skin_colored(color, v, u, min_red_chromaticity, min_red_minus_blue):
                v0, v1, u0, u1 = min(v0, v), max(v1, v + 1), min(u0, u), max(u1, u + 1)
    if v1 == 0:
        return 0, 0, 0, 0, valid
    return v0, v1, u0, u1, valid


@numba.njit(cache=True, nogil=True)
def skin_points(depth, color, fx, fy, cx, cy, world_from_cam, bed_shift_m, box_min, box_max,
                min_red_chromaticity, min_red_minus_blue):
    """(points (n, 3) world m, colors (n, 3) uint8) of one (H, W) float32
    depth image (m, 0 invalid) and its (H, W, 3) uint8 RGB: pixels with depth > 0 and skin
    color, back-projected with the pinhole (fx, fy, cx, cy), mapped by the (4, 4) float64
    world_from_cam, kept where world + bed_shift_m lies within [box_min, box_max] (3,) (bed
    frame: the box's x is |x|, its lower bound 0)."""
    h, w = depth.shape
    points = np.empty((h * w, 3))
    colors = np.empty((h * w, 3), np.uint8)
    n = 0
    M = world_from_cam
    for v in range(h):
        for u in range(w):
            z32 = depth[v, u]
            if not z32 > 0:
                continue
            if not _skin_colored(color, v, u, min_red_chromaticity, min_red_minus_blue):
                continue
            z = np.float64(z32)
            x = (u - cx) / fx * z
            y = (v - cy) / fy * z
            px = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
            py = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
            pz = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
            bx, by, bz = px + bed_shift_m[0], py + bed_shift_m[1], pz + bed_shift_m[2]
            if not (box_min[2] <= bz <= box_max[2] and abs(bx) <= box_max[0] and box_min[1] <= by <= box_max[1]):
                continue
            points[n, 0], points[n, 1], points[n, 2] = px, py, pz
            colors[n, 0], colors[n, 1], colors[n, 2] = color[v, u, 0], color[v, u, 1], color[v, u, 2]
            n += 1
    return points[:n], colors[:n]


@numba.njit(cache=True, nogil=True)
def _solve3(A, rhs):
    """x of A x = rhs (3 x 3), Gaussian elimination with partial pivoting (A, rhs overwritten)."""
    for col in range(3):
        pivot = col
        for row in range(col + 1, 3):
            if abs(A[row, col]) > abs(A[pivot, col]):
                pivot = row
        if pivot != col:
            for k in range(3):
                A[col, k], A[pivot, k] = A[pivot, k], A[col, k]
            rhs[col], rhs[pivot] = rhs[pivot], rhs[col]
        for row in range(col + 1, 3):
            f = A[row, col] / A[col, col]
            for k in range(col, 3):
                A[row, k] -= f * A[col, k]
            rhs[row] -= f * rhs[col]
    x = np.empty(3)
    for row in range(2, -1, -1):
        s = rhs[row]
        for k in range(row + 1, 3):
            s -= A[row, k] * x[k]
        x[row] = s / A[row, row]
    return x


@numba.njit(cache=True, nogil=True)
def column_planes(points, voxel_m, min_points):
    """(lo (2,) int64, plane height at each column center (nx, ny), NaN with fewer than
    min_points points, lowest point (nx, ny), inf where empty) of (N, 3) world points binned
    into the lattice's (x, y) columns, with an empty 2-column margin (as
    twin.surface.heightfield._column_heights)."""
    n = len(points)
    i0 = np.empty(n, np.int64)
    j0 = np.empty(n, np.int64)
    for p in range(n):
        i0[p] = np.int64(math.floor(points[p, 0] / voxel_m))
        j0[p] = np.int64(math.floor(points[p, 1] / voxel_m))
    lo = np.array([i0.min() - 2, j0.min() - 2])
    nx, ny = i0.max() - lo[0] + 3, j0.max() - lo[1] + 3
    sums = np.zeros((nx, ny, 9))   # n, x, y, xx, xy, yy, z, zx, zy
    low = np.full((nx, ny), np.inf)
    for p in range(n):
        i, j = i0[p] - lo[0], j0[p] - lo[1]
        dx = points[p, 0] - (i0[p] + 0.5) * voxel_m
        dy = points[p, 1] - (j0[p] + 0.5) * voxel_m
        z = points[p, 2]
        sums[i, j, 0] += 1.0
        sums[i, j, 1] += dx
        sums[i, j, 2] += dy
        sums[i, j, 3] += dx * dx
        sums[i, j, 4] += dx * dy
        sums[i, j, 5] += dy * dy
        sums[i, j, 6] += z
        sums[i, j, 7] += z * dx
        sums[i, j, 8] += z * dy
        if z < low[i, j]:
            low[i, j] = z
    height = np.full((nx, ny), np.nan)
    A = np.empty((3, 3))
    rhs = np.empty(3)
    for i in range(nx):
        for j in range(ny):
            if sums[i, j, 0] < min_points:
                continue
            s = sums[i, j]
            A[0, 0], A[0, 1], A[0, 2] = s[0] + 1e-9, s[1], s[2]   # a tiny ridge keeps collinear points solvable
            A[1, 0], A[1, 1], A[1, 2] = s[1], s[3] + 1e-9, s[4]
            A[2, 0], A[2, 1], A[2, 2] = s[2], s[4], s[5] + 1e-9
            rhs[0], rhs[1], rhs[2] = s[6], s[7], s[8]
            height[i, j] = _solve3(A, rhs)[0]
    return lo, height, low


@numba.njit(cache=True, nogil=True)
def spike_columns(height):
    """(count of seen 8-neighbours, their lower median, NaN with none) per column of (nx, ny)
    heights, NaN unseen (outside the array: unseen)."""
    nx, ny = height.shape
    count = np.zeros((nx, ny), np.int64)
    median = np.full((nx, ny), np.nan)
    around = np.empty(8)
    for i in range(nx):
        for j in range(ny):
            k = 0
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    a, b = i + di, j + dj
                    if (di or dj) and 0 <= a < nx and 0 <= b < ny and not math.isnan(height[a, b]):
                        value, m = height[a, b], k   # insertion sort: at most 8 values
                        while m > 0 and around[m - 1] > value:
                            around[m] = around[m - 1]
                            m -= 1
                        around[m] = value
                        k += 1
            count[i, j] = k
            if k:
                median[i, j] = around[(k - 1) // 2]
    return count, median
