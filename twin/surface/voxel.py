"""Solid voxelization of the closed skin mesh, and the template bounding box (Algorithm 1).

Stage 9 and 10 of the surface paper (seed 000, "Watertight Thoracoabdominal Model
Establishment and Voxelization" and Algorithm 1).

Voxel lattice and index order (the one place this is written down):

- One lattice for every frame, anchored at the world origin like Octomap's keys (the paper
  voxelized with Octomap): voxel index (i, j, k) covers
  [i h, (i+1) h) x [j h, (j+1) h) x [k h, (k+1) h) in world metres, h = `voxel_m`
  (5 mm), and its center is ((i, j, k) + 0.5) h.
- An occupancy array `occ[a, b, c]` (shape (nx, ny, nz), bool) of a grid or box whose
  first voxel has lattice index `index_min` holds voxel (i, j, k) = index_min + (a, b, c):
  axis 0 = world x (patient left), axis 1 = world y (superior), axis 2 = world z
  (anterior, up from the bed). No axis is flipped.
- A frame's occupancy vector (Algorithm 2's x_i, "the probability arrangement in a certain
  spatial order") is `occ.ravel()` in C order: z varies fastest, then y, then x, i.e.
  flat = (a * ny + b) * nz + c.

A voxel is occupied when its center is inside the closed mesh (solid, not a shell: the
paper's voxel model "describes the internal properties of the model", its Fig. 5B). The
paper's Octomap stores occupancy probabilities; Algorithm 1 step 2 sets every voxel of
the model to 1, so the grids here are binary from the start.

Bad input raises `SurfaceInputError` (a ValueError) with one line naming what is wrong
and what is allowed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

VOXEL_M = 0.005
"""Voxel edge, m (the paper: "a resolution of 5 mm")."""

_DUPLICATE_HIT_M = 1e-6
"""Two hits of one ray closer than this are one crossing seen twice (the ray passed through
an edge or vertex shared by two triangles), or a graze; such columns are re-decided."""

class SurfaceInputError(ValueError):
    """Input the surface stages cannot use (a mesh, grid, sequence or signal), one line."""


@dataclass(frozen=True)
class VoxelGrid:
    """One frame's solid voxel model: a binary occupancy array on the world-anchored lattice.

    The fast path may build it directly (e.g. from a signed distance or a depth map)
    instead of `voxelize_mesh`; the index order is the module's (axis 0 = x, 1 = y, 2 = z).
    """

    index_min: np.ndarray
    """(3,) int64: lattice index (i, j, k) of occupancy[0, 0, 0]."""
    occupancy: np.ndarray
    """(nx, ny, nz) bool: True where the voxel's center is inside the body."""
    voxel_m: float = VOXEL_M
    """Voxel edge, m."""

    def __post_init__(self) -> None:
        index_min = np.asarray(self.index_min)
        occ = np.asarray(self.occupancy)
        if index_min.shape != (3,) or not np.issubdtype(index_min.dtype, np.integer):
            raise SurfaceInputError(f"VoxelGrid.index_min must be 3 integer lattice indices, got {index_min!r}")
        if occ.ndim != 3 or occ.dtype != bool:
            raise SurfaceInputError(f"VoxelGrid.occupancy must be a 3D bool array (x, y, z), got {occ.dtype} of shape {occ.shape}")
        if not (np.isfinite(self.voxel_m) and self.voxel_m > 0):
            raise SurfaceInputError(f"VoxelGrid.voxel_m must be a positive voxel edge in m, got {self.voxel_m}")
        object.__setattr__(self, "index_min", index_min.astype(np.int64))
        object.__setattr__(self, "occupancy", occ)

    def __getstate__(self) -> dict:
        """Pickled with the occupancy's bits packed, 8 to a byte: a default run's 600 grids come
        back from the front end's process (twin.run.consumer_process) pickled in 32 MB, not 224."""
        state = dict(self.__dict__)
        occupancy = state.pop("occupancy")
        state["occupancy_bits"] = np.packbits(occupancy, axis=None), occupancy.shape
        return state

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        bits, shape = state.pop("occupancy_bits")
        state["occupancy"] = np.unpackbits(bits, count=int(np.prod(shape))).view(bool).reshape(shape)
        for name, value in state.items():
            object.__setattr__(self, name, value)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.occupancy.shape

    @property
    def n_occupied(self) -> int:
        return int(np.count_nonzero(self.occupancy))

    def centers_m(self) -> np.ndarray:
        """(nx * ny * nz, 3) float64 world centers of the grid's voxels, m, in vector (C) order."""
        return lattice_centers_m(self.index_min, self.shape, self.voxel_m)

    def occupied_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lattice indices (lo, hi), hi exclusive, of the occupied voxels' bounding box
        (Algorithm 1 step 3); raises on an empty grid."""
        if self.n_occupied == 0:
            raise SurfaceInputError("voxel grid has no occupied voxel (empty segmentation); a body of at least one voxel is needed")
        lo, hi = [], []
        for axis in range(3):
            other = tuple(a for a in range(3) if a != axis)
            nonzero = np.flatnonzero(self.occupancy.any(axis=other))
            lo.append(nonzero[0])
            hi.append(nonzero[-1] + 1)
        return self.index_min + np.array(lo), self.index_min + np.array(hi)

    def cropped(self) -> VoxelGrid:
        """The same voxels in the grid's tight occupied bounding box."""
        lo, hi = self.occupied_bounds()
        a, b = lo - self.index_min, hi - self.index_min
        return VoxelGrid(index_min=lo, occupancy=self.occupancy[a[0]:b[0], a[1]:b[1], a[2]:b[2]], voxel_m=self.voxel_m)


def lattice_centers_m(index_min: np.ndarray, shape: Sequence[int], voxel_m: float) -> np.ndarray:
    """(prod(shape), 3) float64 world centers, m, of the voxels of a box, in vector (C) order."""
    axes = [(index_min[a] + np.arange(shape[a]) + 0.5) * voxel_m for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


# --- stage 9: solid voxelization -------------------------------------------------------------

def _check_mesh(vertices_m: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices_m, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise SurfaceInputError(f"mesh vertices must be (V >= 4, 3) world m, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
        raise SurfaceInputError(f"mesh has {bad} non-finite (NaN/inf) vertices; all vertex coordinates must be finite m")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4 or not np.issubdtype(f.dtype, np.integer):
        raise SurfaceInputError(f"mesh faces must be (F >= 4, 3) integer vertex indices, got {f.dtype} of shape {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise SurfaceInputError(f"mesh faces index vertices {f.min()}..{f.max()}; allowed 0..{len(v) - 1}")
    return v, f


def open_edges(faces: np.ndarray) -> int:
    """Number of undirected edges used by an odd number of faces (0 for a closed mesh)."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * (int(f.max()) + 1) + e[:, 1], return_counts=True)
    return int(np.count_nonzero(counts % 2))


def _scene(vertices_local: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices_local.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


def _occupancy_points(scene: o3d.t.geometry.RaycastingScene, points_local: np.ndarray, nsamples: int) -> np.ndarray:
    occ = scene.compute_occupancy(o3d.core.Tensor(points_local.astype(np.float32)), nsamples=nsamples)
    return occ.numpy() > 0.5


def _require_closed(faces: np.ndarray) -> None:
    n_open = open_edges(faces)
    if n_open:
        raise SurfaceInputError(
            f"mesh is not closed: {n_open} of its edges border an odd number of faces; "
            "voxelization needs a watertight mesh (the Poisson reconstruction of the watertight model is)")


def _voxelize_columns(scene: o3d.t.geometry.RaycastingScene, shape: tuple[int, int, int], voxel_m: float,
                      faces: np.ndarray) -> np.ndarray:
    """Parity along vertical rays: one ray per (x, y) column through the voxel centers, from
    below the grid upward; a center is inside when an odd number of crossings lies below it.
    Columns whose ray grazed or passed through a shared edge are re-decided point by point
    (Open3D compute_occupancy, 3 rays, majority). The mesh's edges are checked for a hole
    only when some ray crossed it an odd number of times (a hole no ray passes through
    changes no voxel), which keeps the check off the common path."""
    nx, ny, nz = shape
    cx = (np.arange(nx) + 0.5) * voxel_m
    cy = (np.arange(ny) + 0.5) * voxel_m
    n_rays = nx * ny
    rays = np.zeros((n_rays, 6), np.float32)
    rays[:, 0] = np.repeat(cx, ny)
    rays[:, 1] = np.tile(cy, nx)
    z0 = -voxel_m  # start below the grid (local z of the grid's floor is 0)
    rays[:, 2] = z0
    rays[:, 5] = 1.0
    hits = scene.list_intersections(o3d.core.Tensor(rays))
    ray_ids = hits["ray_ids"].numpy().astype(np.int64)
    z_hit = z0 + hits["t_hit"].numpy().astype(np.float64)
    n_hits = np.bincount(ray_ids, minlength=n_rays)
    order = np.lexsort((z_hit, ray_ids))
    ray_ids, z_hit = ray_ids[order], z_hit[order]
    # first voxel center at or above each crossing: crossings below center c toggle it
    first = np.clip(np.ceil(z_hit / voxel_m - 0.5), 0, nz).astype(np.int64)
    toggles = np.zeros((n_rays, nz + 1), np.int32)
    np.add.at(toggles, (ray_ids, first), 1)
    occ = (np.cumsum(toggles[:, :nz], axis=1) & 1).astype(bool)

    # A closed mesh is crossed an even number of times; a ray through an edge or vertex may
    # report that crossing once, twice or not at all: such columns are decided again.
    same_ray = ray_ids[1:] == ray_ids[:-1]
    close = same_ray & (np.diff(z_hit) < _DUPLICATE_HIT_M)
    suspect = (n_hits % 2) == 1
    if suspect.any():
        _require_closed(faces)
    suspect[ray_ids[1:][close]] = True
    if suspect.any():
        cols = np.flatnonzero(suspect)
        pts = np.zeros((len(cols), nz, 3))
        pts[:, :, 0] = rays[cols, 0][:, None]
        pts[:, :, 1] = rays[cols, 1][:, None]
        pts[:, :, 2] = (np.arange(nz) + 0.5) * voxel_m
        occ[cols] = _occupancy_points(scene, pts.reshape(-1, 3), nsamples=3).reshape(len(cols), nz)
    return occ.reshape(nx, ny, nz)


def _voxelize_points(scene: o3d.t.geometry.RaycastingScene, shape: tuple[int, int, int], voxel_m: float,
                     faces: np.ndarray) -> np.ndarray:
    """Open3D `RaycastingScene.compute_occupancy` at every voxel center, majority of 3 rays (the
    reference, slower than `_voxelize_columns`; one ray alone misjudges an occasional voxel:
    experiments/results/notes/surface_front_end.md)."""
    _require_closed(faces)
    centers = lattice_centers_m(np.zeros(3, np.int64), shape, voxel_m)
    return _occupancy_points(scene, centers, nsamples=3).reshape(shape)


VOXELIZERS: dict[str, Callable[[o3d.t.geometry.RaycastingScene, tuple[int, int, int], float, np.ndarray], np.ndarray]] = {
    "columns": _voxelize_columns,
    "points": _voxelize_points,
}
"""Solid voxelizers, same result: "columns" (parity along one vertical ray per column, the
default) and "points" (compute_occupancy at each center)."""


def voxelize_mesh(vertices_m: np.ndarray, faces: np.ndarray, voxel_m: float = VOXEL_M, *,
                  method: str = "columns") -> VoxelGrid:
    """Stage 9: solid voxel model of one frame's closed mesh (the paper used Octomap).

    vertices_m: (V, 3) float, world, m; faces: (F, 3) int, a closed (watertight) mesh, e.g.
    the Poisson reconstruction of the watertight skin model. Returns the occupied voxels
    (center inside the mesh) in their tight bounding box, on the world-anchored lattice of
    this module. Raises SurfaceInputError on NaN vertices, bad faces, an open mesh (one whose
    hole a ray passes through), or a mesh that encloses no voxel center (an empty segmentation).
    """
    v, f = _check_mesh(vertices_m, faces)
    if not (np.isfinite(voxel_m) and voxel_m > 0):
        raise SurfaceInputError(f"voxel_m must be a positive voxel edge in m, got {voxel_m}")
    if method not in VOXELIZERS:
        raise SurfaceInputError(f"voxelizer {method!r} is unknown; allowed: {', '.join(VOXELIZERS)}")
    lo = np.floor(v.min(axis=0) / voxel_m).astype(np.int64)
    hi = np.floor(v.max(axis=0) / voxel_m).astype(np.int64) + 1
    shape = tuple(int(n) for n in hi - lo)
    # Local coordinates (grid corner at 0) keep float32 ray casting at sub-micron precision.
    scene = _scene(v - lo * voxel_m, f)
    occ = VOXELIZERS[method](scene, shape, voxel_m, f)
    grid = VoxelGrid(index_min=lo, occupancy=occ, voxel_m=voxel_m)
    if grid.n_occupied == 0:
        extent_mm = (v.max(axis=0) - v.min(axis=0)) * 1e3
        raise SurfaceInputError(
            f"mesh encloses no voxel center at {voxel_m * 1e3:g} mm (extent {np.round(extent_mm, 1).tolist()} mm): "
            "empty segmentation or a mesh with no volume; a closed body thicker than one voxel is needed")
    return grid.cropped()


# --- stage 10: Algorithm 1, template bounding box --------------------------------------------

@dataclass(frozen=True)
class TemplateBox:
    """Algorithm 1's template bounding box B on the module's lattice (axis 0 = x, 1 = y, 2 = z)."""

    index_min: tuple[int, int, int]
    """Lattice index (i, j, k) of the box's first voxel."""
    shape: tuple[int, int, int]
    """Voxels along x, y, z."""
    voxel_m: float
    """Voxel edge, m."""

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def extent_m(self) -> np.ndarray:
        """(3,) box size along world x (width, left-right), y (length, SI), z (height, AP), m."""
        return np.asarray(self.shape, float) * self.voxel_m

    def centers_m(self) -> np.ndarray:
        """(n_voxels, 3) world centers of the box's voxels, m, in vector order."""
        return lattice_centers_m(self.index_min, self.shape, self.voxel_m)

    def unflatten(self, vector: np.ndarray) -> np.ndarray:
        """(n_voxels,) occupancy vector -> (nx, ny, nz) array."""
        return np.asarray(vector).reshape(self.shape)


def _check_grids(grids: Sequence[VoxelGrid]) -> float:
    if len(grids) == 0:
        raise SurfaceInputError("Algorithm 1 needs at least one frame's voxel grid, got none")
    for n, g in enumerate(grids):
        if not isinstance(g, VoxelGrid):
            raise SurfaceInputError(f"frame {n} is a {type(g).__name__}; Algorithm 1 takes VoxelGrid frames")
    sizes = {g.voxel_m for g in grids}
    if len(sizes) != 1:
        raise SurfaceInputError(f"frames are voxelized at different sizes {sorted(sizes)} m; one voxel size is allowed")
    return sizes.pop()


def template_box(grids: Sequence[VoxelGrid]) -> TemplateBox:
    """Algorithm 1 steps 1-6: the template bounding box B over all n frames.

    The paper takes the maximum length, width and height of the frames' bounding boxes
    but does not say where B sits. It is placed here as the union of the frames' occupied
    bounding boxes (min of the lows, max of the highs) on the fixed world lattice: the only
    placement in which step 8 ("compare B and M_i to obtain their intersections") keeps
    every frame's voxels at their world position. Its extents equal the paper's
    (L_max, W_max, H_max) whenever the frames' boxes share a corner, as they do in the
    paper's set-up (the back plane, the shoulder and abdominal cuts are fixed); otherwise
    they are larger, never smaller.
    """
    voxel_m = _check_grids(grids)
    bounds = [g.occupied_bounds() for g in grids]
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    return TemplateBox(index_min=tuple(int(i) for i in lo), shape=tuple(int(n) for n in hi - lo), voxel_m=voxel_m)


def occupancy_vector(grid: VoxelGrid, box: TemplateBox) -> np.ndarray:
    """Algorithm 1 steps 7-8 for one frame: (box.n_voxels,) bool, 1 where B and M_i intersect."""
    if grid.voxel_m != box.voxel_m:
        raise SurfaceInputError(f"frame voxel {grid.voxel_m} m differs from the box's {box.voxel_m} m")
    out = np.zeros(box.shape, bool)
    g_lo = grid.index_min - np.asarray(box.index_min)
    g_hi = g_lo + np.asarray(grid.shape)
    a, b = np.maximum(g_lo, 0), np.minimum(g_hi, box.shape)
    if np.any(b <= a):
        return out.ravel()
    src = grid.occupancy[a[0] - g_lo[0]:b[0] - g_lo[0], a[1] - g_lo[1]:b[1] - g_lo[1], a[2] - g_lo[2]:b[2] - g_lo[2]]
    out[a[0]:b[0], a[1]:b[1], a[2]:b[2]] = src
    return out.ravel()


def occupancy_vectors(grids: Sequence[VoxelGrid], box: TemplateBox | None = None) -> tuple[TemplateBox, np.ndarray]:
    """Algorithm 1 of the surface paper: the n-frame modified bounding boxes B'(t).

    grids: the frames' voxel models M(t) in time order. box: the template box (default:
    `template_box(grids)`; pass the box of a reference sequence to map new frames into it:
    voxels outside it are dropped). Returns (box, vectors) with vectors (n, box.n_voxels)
    bool, row i = frame i's occupancy in the box in the module's vector order.
    """
    _check_grids(grids)
    if box is None:
        box = template_box(grids)
    vectors = np.empty((len(grids), box.n_voxels), bool)
    for n, g in enumerate(grids):
        vectors[n] = occupancy_vector(g, box)
    return box, vectors
