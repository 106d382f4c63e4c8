"""The simulated tissue: a structured tetrahedral mesh around the torso, and the
barycentric embedding that carries fine meshes (skin, organs, markers) with it.

The grid has spacing h in the bed frame, nodes at z = 0, h, 2h, ... so that its bottom
layer lies on the bed (those nodes are pinned). Each cube is split into five tetrahedra,
alternating the split between neighbouring cubes so that faces match (the classic
5-tet decomposition). A cube is kept when any of its corners lies inside the torso or
when it holds a point that must be embedded, so the tet mesh is a blocky hull around the
smooth skin: the rendered surfaces are the embedded fine meshes, never the tets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

# Corner order of a cube: index = 4 * dx + 2 * dy + dz.
_TETS_EVEN = np.array([(0, 4, 2, 1), (6, 2, 4, 7), (5, 4, 1, 7), (3, 1, 2, 7), (4, 2, 1, 7)])
_TETS_ODD = np.array([(4, 0, 6, 5), (2, 6, 0, 3), (1, 0, 5, 3), (7, 3, 5, 6), (0, 6, 5, 3)])
_CORNERS = np.array([(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)])


@dataclass(frozen=True)
class TetMesh:
    """nodes_m: (N, 3) rest positions, bed frame, m. tets: (E, 4) int, positive volume.
    pinned: (N,) bool, nodes on the bed."""

    nodes_m: np.ndarray
    tets: np.ndarray
    pinned: np.ndarray
    spacing_m: float
    origin_m: np.ndarray
    shape: tuple[int, int, int]
    tet_of_cell: dict[tuple[int, int, int], np.ndarray]

    def volume_m3(self) -> float:
        a, b, c, d = (self.nodes_m[self.tets[:, i]] for i in range(4))
        return float(np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a).sum() / 6.0)


@dataclass(frozen=True)
class Embedding:
    """Points carried by the tets: position = sum_k weights[:, k] * nodes[tet_nodes[:, k]]."""

    tet_nodes: np.ndarray
    """(P, 4) int node indices."""
    weights: np.ndarray
    """(P, 4) float64 barycentric weights, each row sums to 1."""

    def apply(self, nodes_m: np.ndarray) -> np.ndarray:
        """(P, 3) positions of the embedded points for node positions (N, 3): numpy's
        `einsum("pk,pkj->pj", weights, nodes_m[tet_nodes])` bit for bit, compiled (every organ
        of every state the sensors see goes through it: 0.5 ms for the skin in numpy)."""
        return _embedded_positions(self.weights, self.tet_nodes, np.asarray(nodes_m, np.float64))


@numba.njit(cache=True, nogil=True)
def _embedded_positions(weights, tet_nodes, nodes_m):
    """sum_k weights[p, k] * nodes_m[tet_nodes[p, k]], summed over k in order as einsum does."""
    out = np.empty((weights.shape[0], 3))
    for p in range(weights.shape[0]):
        for j in range(3):
            total = 0.0
            for k in range(weights.shape[1]):
                total += weights[p, k] * nodes_m[tet_nodes[p, k], j]
            out[p, j] = total
    return out


def _cells_of(points_m: np.ndarray, origin_m: np.ndarray, h: float, shape) -> np.ndarray:
    cells = np.floor((points_m - origin_m) / h).astype(int)
    return np.clip(cells, 0, np.array(shape) - 1)


def build_tetmesh(contains, bounds_m: np.ndarray, spacing_m: float, carry_points_m: np.ndarray) -> TetMesh:
    """Tets of the cubes that touch the shape (`contains`: (N,3) -> (N,) bool) or hold a carried point.

    bounds_m: (2, 3) box around the shape, with bounds_m[0, 2] = 0 (the bed).
    """
    h = spacing_m
    origin = np.array([bounds_m[0, 0] - 1e-6, bounds_m[0, 1] - 1e-6, 0.0])
    shape = tuple(int(n) for n in np.ceil((bounds_m[1] - origin) / h + 1e-9))
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1).reshape(-1, 3)
    corner_inside = contains(origin + (grid[:, None, :] + _CORNERS[None]).reshape(-1, 3) * h).reshape(-1, 8)
    keep = np.zeros(shape, bool)
    keep[tuple(grid[corner_inside.any(axis=1)].T)] = True
    keep[tuple(_cells_of(carry_points_m, origin, h, shape).T)] = True

    node_shape = tuple(n + 1 for n in shape)
    node_id = np.full(node_shape, -1)
    cells = np.argwhere(keep)
    used = np.unique((cells[:, None, :] + _CORNERS[None]).reshape(-1, 3), axis=0)
    node_id[tuple(used.T)] = np.arange(len(used))
    nodes = origin + used * h

    tets, tet_of_cell = [], {}
    for cell in cells:
        corners = node_id[tuple((cell + _CORNERS).T)]
        local = _TETS_EVEN if cell.sum() % 2 == 0 else _TETS_ODD
        start = len(tets)
        for t in corners[local]:
            a, b, c, d = nodes[t]
            tets.append(t if np.dot(np.cross(b - a, c - a), d - a) > 0 else t[[0, 2, 1, 3]])
        tet_of_cell[tuple(cell)] = np.arange(start, start + 5)
    pinned = used[:, 2] == 0
    return TetMesh(nodes_m=nodes, tets=np.array(tets, dtype=np.int32), pinned=pinned, spacing_m=h,
                   origin_m=origin, shape=shape, tet_of_cell=tet_of_cell)


def embed(mesh: TetMesh, points_m: np.ndarray) -> Embedding:
    """Barycentric coordinates of each point in the tet of its cube that contains it (of its
    cube's five, the one where the point is most inside). All points at once: one batched solve
    of 5 systems a point (each solved alone, so the same coordinates as one cube at a time)."""
    points_m = np.asarray(points_m, float)
    if len(points_m) == 0:
        return Embedding(tet_nodes=np.empty((0, 4), np.int64), weights=np.empty((0, 4)))
    cells = _cells_of(points_m, mesh.origin_m, mesh.spacing_m, mesh.shape)
    unique, inverse = np.unique(cells, axis=0, return_inverse=True)
    cell_tets = np.array([mesh.tet_of_cell[tuple(cell)] for cell in unique.tolist()])  # (U, 5)
    candidates = mesh.tets[cell_tets[inverse.ravel()]]  # (N, 5, 4)
    v = mesh.nodes_m[candidates]  # (N, 5, 4, 3)
    T = np.swapaxes(v[:, :, 1:] - v[:, :, :1], -1, -2)  # (N, 5, 3, 3)
    lam = np.linalg.solve(T, (points_m[:, None] - v[:, :, 0])[..., None])[..., 0]  # (N, 5, 3)
    bary = np.concatenate([1.0 - lam.sum(-1, keepdims=True), lam], -1)  # (N, 5, 4)
    best = np.argmax(bary.min(-1), axis=1)
    rows = np.arange(len(points_m))
    return Embedding(tet_nodes=candidates[rows, best].astype(np.int64), weights=bary[rows, best])
