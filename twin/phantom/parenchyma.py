"""Lung parenchyma whose density follows each tetrahedron's volume change (as on 4DCT).

Each lung is cut into cells lung ∩ tet (manifold3d intersections; a tet wholly inside the
lung is its own cell). A cell's vertices are embedded in its own tet only: the tet's map is
affine, so a cell's flat faces stay flat and neighbouring cells stay gap-free. Mass is
conserved per tet, so a cell's density is rho_rest * V_tet_rest / V_tet_now (= rho_rest / J,
J = det F of the tet's deformation gradient). Faces shared identically by two cells are merged
into one face that carries the difference of their densities (a ray crossing it leaves one cell
and enters the other), which halves the faces inside the lung.

Organs nested in a lung (the tumor, the trees' intrapulmonary parts) replace lung at one
density each (`LungCells.nested_density_ratio`): the tumor at its center's rest tet's (it
moves rigidly, the tet with the tissue around it); a tree part at the mean over the tets its
vertices lie in. The error of one density for a whole nested organ is, per ray, at most
mu_lung * L_nested * max |1/J - ratio| over the tets it crosses.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from twin.phantom import kept
from twin.phantom.lung_trees import to_manifold
from twin.phantom.state import LungCells, Mesh
from twin.phantom.tetmesh import TetMesh

_TET_FACES = np.array([(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)])
"""Outward faces of a tet (a, b, c, d) of positive volume det(b - a, c - a, d - a) > 0."""
WHOLE_TET_TOLERANCE = 1e-9
"""A cell whose volume is within this fraction of its tet's is the whole tet."""
CUTS_KEPT = 100
"""Lung cuts kept on disk (~2 MB each: twin.phantom.kept); beyond it the least recently used go."""
_CUT_CODE = ("parenchyma.py", "lung_trees.py", "state.py")
_CUT_LIBRARIES = ("numpy", "manifold3d")
"""What a cut is, besides its tets and lungs: these modules' source and these versions."""


def tet_volumes_m3(nodes_m: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) signed volumes of tets (E, 4) at node positions (N, 3), m^3."""
    a, b, c, d = (nodes_m[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


@dataclass(frozen=True)
class RestCells:
    """One lung's cells at rest, carried by the tets.

    tet: (C,) the tet of each cell. vertex_tet: (P,) the tet each cell vertex is embedded in;
    vertex_weights: (P, 4) its barycentric weights there. faces: (F, 3) into the vertices,
    outward from face_inner's cell; face_outer: (F,) the cell on the other side of a merged
    face, or -1. volume_rest_m3: (C,) each cell's rest volume."""

    tet: np.ndarray
    vertex_tet: np.ndarray
    vertex_weights: np.ndarray
    faces: np.ndarray
    face_inner: np.ndarray
    face_outer: np.ndarray
    volume_rest_m3: np.ndarray


def _barycentric(nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P, 4) barycentric weights of points (P, 3) in one tet (4, 3)."""
    T = (nodes[1:] - nodes[0]).T
    lam = np.linalg.solve(T, (points - nodes[0]).T).T
    return np.c_[1.0 - lam.sum(1), lam]


MERGE_GRID_M = 1e-9
"""Vertices of two cells' faces closer than this (on a grid of this pitch) are the same point."""


def _merge_shared(faces: np.ndarray, inner: np.ndarray, points_m: np.ndarray):
    """Faces (F, 3), their cells (F,) -> (faces, face_inner, face_outer) with each pair of identical
    triangles of opposite winding in two cells kept once (outward from the first cell; face_outer
    the second) and -1 elsewhere. Both cells' triangulations of a shared tet face come out of
    manifold3d alike, so this finds nearly all of them; one left unpaired stays exact (two faces)."""
    grid = np.round(points_m / MERGE_GRID_M).astype(np.int64)
    tri = points_m[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    first: dict[tuple, int] = {}
    outer = np.full(len(faces), -1, np.int64)
    keep = np.ones(len(faces), bool)
    for f, corners in enumerate(grid[faces]):
        key = tuple(sorted(map(tuple, corners.tolist())))
        g = first.get(key)
        if g is None:
            first[key] = f
        elif outer[g] < 0 and inner[g] != inner[f] and np.dot(normal[g], normal[f]) < 0:
            outer[g] = inner[f]
            keep[f] = False
    return faces[keep], inner[keep], outer[keep]


def cut_lung(tet: TetMesh, lung: Mesh) -> RestCells:
    """The cells lung ∩ tet of one lung at rest (see the module docstring)."""
    nodes, tets = tet.nodes_m, tet.tets
    lo, hi = lung.vertices_m.min(0), lung.vertices_m.max(0)
    corner = nodes[tets]  # (E, 4, 3)
    candidates = np.flatnonzero(np.all(corner.min(1) <= hi, axis=1) & np.all(corner.max(1) >= lo, axis=1))
    solid = to_manifold(lung)
    rest_volume = tet_volumes_m3(nodes, tets)
    whole, clipped = [], []
    for e in candidates:
        piece = solid ^ to_manifold(Mesh(corner[e], _TET_FACES.astype(np.int32)))
        v = piece.volume()
        if v <= 0.0:
            continue
        if v >= rest_volume[e] * (1.0 - WHOLE_TET_TOLERANCE):
            whole.append(e)
        else:
            clipped.append((e, piece.to_mesh64(), v))
    cell_tet = np.array(whole + [e for e, _, _ in clipped], np.int64)
    # Whole tets: their vertices are the nodes (weight 1 on the node), faces merged where shared.
    used = np.unique(tets[whole]) if whole else np.zeros(0, np.int64)
    vertex_of_node = {int(n): k for k, n in enumerate(used)}
    owner_tet_of_node = {}
    for e in whole:
        for n in tets[e]:
            owner_tet_of_node.setdefault(int(n), e)
    vertex_tet = [owner_tet_of_node[int(n)] for n in used]
    vertex_weights = [np.eye(4)[list(tets[owner_tet_of_node[int(n)]]).index(n)] for n in used]
    faces, inner = [], []
    for c, e in enumerate(whole):
        for f in tets[e][_TET_FACES]:
            faces.append([vertex_of_node[int(x)] for x in f])
            inner.append(c)
    rest_points = [nodes[used]]
    offset = len(used)
    for k, (e, mesh, _) in enumerate(clipped):
        points = np.asarray(mesh.vert_properties, np.float64)[:, :3]
        rest_points.append(points)
        vertex_tet += [e] * len(points)
        vertex_weights += list(_barycentric(nodes[tets[e]], points))
        tri = np.asarray(mesh.tri_verts, np.int64)
        faces += (tri + offset).tolist()
        inner += [len(whole) + k] * len(tri)
        offset += len(points)
    faces, inner, outer = _merge_shared(np.asarray(faces, np.int64).reshape(-1, 3), np.asarray(inner, np.int64),
                                        np.concatenate(rest_points))
    volumes = np.r_[rest_volume[whole], [v for _, _, v in clipped]]
    return RestCells(tet=cell_tet, vertex_tet=np.asarray(vertex_tet, np.int64),
                     vertex_weights=np.asarray(vertex_weights, np.float64).reshape(-1, 4),
                     faces=faces.astype(np.int32), face_inner=inner, face_outer=outer, volume_rest_m3=volumes)


def cut_lungs(tet: TetMesh, lungs: dict[str, Mesh]) -> dict[str, RestCells]:
    """`cut_lung` of each lung, kept on disk for later processes (twin.phantom.kept: ~0.9 s and
    ~1.4 CPU-s of manifold3d for a default phantom, at its first X-ray pair) under a key of the
    tets' rest nodes and the lungs' names and meshes."""
    digest = hashlib.sha256(repr(list(lungs)).encode())
    for array in (tet.nodes_m, tet.tets, *(a for mesh in lungs.values() for a in (mesh.vertices_m, mesh.faces))):
        array = np.ascontiguousarray(array)
        digest.update(repr((array.dtype.str, array.shape)).encode())
        digest.update(array.tobytes())
    path = kept.kept_path("lung_cuts", kept.code_digest(_CUT_CODE, _CUT_LIBRARIES), digest.hexdigest())
    cells = kept.load_kept(path)
    if cells is None:
        cells = {name: cut_lung(tet, mesh) for name, mesh in lungs.items()}
        kept.keep(path, cells, CUTS_KEPT)
    return cells


class Parenchyma:
    """Both lungs' cells and the density ratios of the organs nested in them, for one phantom."""

    def __init__(self, tet: TetMesh, lungs: dict[str, Mesh], nested: dict[str, tuple[str, np.ndarray]]):
        """nested: organ name -> (its lung, (K,) tets whose mean 1/J it takes)."""
        self.tet = tet
        self.cells = cut_lungs(tet, lungs)
        self.nested = nested
        self._rest_volume = tet_volumes_m3(tet.nodes_m, tet.tets)

    def at(self, nodes_m: np.ndarray, shift_m: np.ndarray) -> dict[str, LungCells]:
        """The cells at node positions (N, 3) (bed frame), shifted into the world frame."""
        ratio = self._rest_volume / tet_volumes_m3(nodes_m, self.tet.tets)  # rho / rho_rest = 1 / J per tet
        out = {}
        for name, rest in self.cells.items():
            tet_nodes = self.tet.tets[rest.vertex_tet]
            vertices = np.einsum("pk,pkj->pj", rest.vertex_weights, nodes_m[tet_nodes]) + shift_m
            nested = {organ: float(ratio[tets].mean()) for organ, (lung, tets) in self.nested.items() if lung == name}
            out[name] = LungCells(mesh=Mesh(vertices, rest.faces), face_inner=rest.face_inner,
                                  face_outer=rest.face_outer, density_ratio=ratio[rest.tet],
                                  volume_rest_m3=rest.volume_rest_m3, nested_density_ratio=nested)
        return out


class LazyCells(Mapping[str, LungCells]):
    """The lung cells of one state, computed on first access (only per-tet X-rays need them)."""

    def __init__(self, compute: Callable[[], dict[str, LungCells]], names: list[str]):
        self._compute, self._names, self._cells = compute, names, None

    def __getitem__(self, name: str) -> LungCells:
        if self._cells is None:
            self._cells = self._compute()
        return self._cells[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

