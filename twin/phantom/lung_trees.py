"""Procedural airway, pulmonary-artery and pulmonary-vein trees that fill any lung shape.

Input: the rest organ meshes (the lungs as closed meshes, the heart, the bones) and the
mediastinum's landmarks (`Mediastinum`); output: closed manifold meshes, each with ONE
parent, so that the DRR's mu_organ - mu_parent weights stay exact:

* `<tree>_lung_left`, `<tree>_lung_right`: the tree's part inside that lung (parent: the lung);
* `<tree>_mediastinum`: the part outside both lungs (parent: the body's soft tissue), minus
  the heart and the bones (a vessel's blood inside the blood-filled heart is the heart's).

Trees (`TREES`): "airways" (air lumen), "arteries", "veins" (blood). Each tree is the
manifold3d union of straight tubes, so a junction is counted once; arteries are minus the
airways, veins minus both, so no two trees overlap. A sphere around the tumor is cut out of
all trees (the tumor moves rigidly, the trees with the tissue: the margin keeps them apart).

Growth (Kitaoka, Takaki & Suki 1999, J Appl Physiol 87:2207, "A three-dimensional model of
the human airway tree", the space-filling rules): a branch serves a region of the lung (here
a cloud of sample points); at its end the region is cut in two by a plane that contains the
branch's direction, across the region's longest extent or the parent's branching plane (rule 2,
`_grow`); the flow into each
daughter is its share r of the region's volume, and its diameter follows Murray's law
d_i = d_parent r_i^(1/3), so d_parent^3 = d_1^3 + d_2^3 with the asymmetric split that the
region's shape gives (Horsfield & Cumming 1968's asymmetric tree); its direction turns from the
parent's toward the daughter region's centroid by at most Murray's optimum angle
cos(theta_1) = (1 + r^(4/3) - (1 - r)^(4/3)) / (2 r^(2/3)) (Kitaoka's eq. 4); its length is LENGTH_TO_CENTROID of the distance
to that centroid, clipped to the length-to-diameter range of Horsfield & Cumming 1967
(L/D ~ 2-4 below the lobar bronchi; Weibel 1963's model A: L/D ~ 3). Growth stops at
`max_generation` (Weibel's generation: trachea 0, main bronchi 1), when a region holds fewer
than MIN_REGION_POINTS samples, or below MIN_DIAMETER_M.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import manifold3d
import numba
import numpy as np

from twin.phantom.state import Mesh

TREES = ("airways", "arteries", "veins")
"""The trees, in subtraction order (each is minus the ones before it)."""

TRACHEA_DIAMETER_M = 0.018
"""Trachea, generation 0: 1.8 cm diameter, 12 cm long (Weibel 1963, Morphometry of the Human
Lung, model A, Table X)."""
MAIN_BRONCHUS_DIAMETER_M = 0.0122
"""Main bronchi, generation 1: 1.22 cm (Weibel 1963 model A)."""
PULMONARY_TRUNK_DIAMETER_M = 0.027
"""Pulmonary trunk: ~2.7 cm in adults (upper normal 2.9 cm on CT; Truong et al. 2012, AJR 199:W1)."""
PULMONARY_ARTERY_DIAMETER_M = 0.017
"""Right and left pulmonary arteries: ~1.5-2 cm (Huang et al. 1996, J Appl Physiol 80:1530,
Table 1, their order-15/16 trunk vessels)."""
PULMONARY_VEIN_DIAMETER_M = 0.013
"""Pulmonary vein at its atrial ostium: ~1.2-1.4 cm (Huang et al. 1996's largest venous orders)."""
ARTERY_TO_BRONCHUS_DIAMETER = 1.0
"""An intrapulmonary artery beside its bronchus has about the bronchus's calibre (the normal
artery-to-bronchus ratio on CT is ~0.6-1.0, Kim et al. 1997, AJR 168:751; 1.0 taken)."""
VEIN_TO_BRONCHUS_DIAMETER = 1.0
"""Pulmonary veins of the same order as the arteries have similar diameters (Huang et al. 1996)."""
LENGTH_TO_CENTROID = 0.4
"""A daughter's length as a fraction of the distance to its region's centroid (Kitaoka 1999, rule 7)."""
LENGTH_TO_DIAMETER_RANGE = (2.0, 4.0)
"""Clip of a branch's L/D (Horsfield & Cumming 1967, J Appl Physiol 24:373: L/D ~ 2-4 below the lobar bronchi)."""
MAX_BRANCH_ANGLE_RAD = np.deg2rad(70.0)
"""Largest angle between a daughter and its parent (Kitaoka 1999 rule 8; Horsfield's 20-60 deg typical)."""
ALTERNATION_MIN_COS = 0.3
"""The region's longest extent picks the cut unless its normal is more than acos(0.3) = 73 deg from
the parent plane's normal (an own choice: it keeps branching planes alternating in thin regions)."""
MIN_REGION_POINTS = 12
"""A region with fewer samples is served by its branch alone (no daughters)."""
MIN_DIAMETER_M = 0.001
"""No branch narrower than this (finer ones cost faces and add no DRR contrast at 0.8 mm pixels)."""
SAMPLE_SPACING_M = 0.005
"""Grid spacing of the sample points that stand for a lung's volume."""
WALL_GAP_M = 0.001
"""Clearance between an artery and its bronchus, m."""
TUMOR_MARGIN_M = 0.010
"""Clearance cut around the tumor: more than the tumor's motion relative to the tissue around
it (the connect anchors hold it to the nearest nodes; tests check no overlap over a cycle)."""


@dataclass(frozen=True)
class Mediastinum:
    """Landmarks the trees start from, bed frame, m (each (3,))."""

    trachea_top_m: np.ndarray
    carina_m: np.ndarray
    """The tracheal bifurcation (T4-T5 level)."""
    pulmonary_trunk_m: np.ndarray
    """Where the pulmonary trunk leaves the heart (right ventricular outflow, anterior-superior)."""
    left_atrium_m: np.ndarray
    """Where the pulmonary veins enter the heart (posterior-superior)."""


@dataclass
class Branch:
    """One tube of a tree: from start_m to end_m (bed frame, m), its diameter, its Weibel
    generation, the normal of the branching plane it was made in, and its daughters."""

    start_m: np.ndarray
    end_m: np.ndarray
    diameter_m: float
    generation: int
    plane_normal: np.ndarray
    children: list[Branch] = field(default_factory=list)


def mediastinum_landmarks(lungs: dict[str, Mesh], heart: Mesh, torso_top_y_m: float) -> Mediastinum:
    """Landmarks from the organs: the carina midway between the lungs' medial faces, 62 % up the
    lungs' height (T4-T5 sits a little above the middle of the lungs' height on CT), in the
    heart's posterior third (the trachea lies behind the great vessels); the trachea's top 1 cm
    below the torso's top; the trunk at the heart's superior-anterior pole, the left atrium at
    its superior-posterior one."""
    points = np.concatenate([m.vertices_m for m in lungs.values()])
    lo, hi = points.min(0), points.max(0)
    hv = heart.vertices_m
    h_lo, h_hi = hv.min(0), hv.max(0)
    h_mid = (h_lo + h_hi) / 2
    carina = np.array([0.0, lo[1] + 0.62 * (hi[1] - lo[1]), h_lo[2] - 0.5 * TRACHEA_DIAMETER_M - 0.012])
    return Mediastinum(
        trachea_top_m=np.array([0.0, torso_top_y_m - 0.01, carina[2]]),
        carina_m=carina,
        pulmonary_trunk_m=np.array([h_mid[0], h_hi[1] - 0.015, h_mid[2] + 0.25 * (h_hi[2] - h_lo[2])]),
        left_atrium_m=np.array([h_mid[0], h_mid[1] + 0.2 * (h_hi[1] - h_lo[1]), h_lo[2] + 0.2 * (h_hi[2] - h_lo[2])]))


# -- geometry helpers -------------------------------------------------------------------------

def winding_inside(mesh: Mesh, points_m: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside a closed mesh (generalized winding number > 1/2, van Oosterom &
    Strackee's solid angle of each face). Exact where float32 ray parity (Open3D's occupancy)
    misreads points near thin tubes; O(N x faces), compiled."""
    points = np.ascontiguousarray(points_m, np.float64).reshape(-1, 3)
    inside = np.empty(len(points), np.bool_)
    kernel = _winding_inside_threads if len(points) >= WINDING_THREADS_FROM else _winding_inside_one_thread
    kernel(np.ascontiguousarray(mesh.vertices_m, np.float64), np.ascontiguousarray(mesh.faces, np.int64), points, inside)
    return inside


WINDING_THREADS_FROM = 64
"""Points from which winding_inside runs on numba's threads (below, a thread launch costs more
than the work: the trees' growth asks one point at a time)."""


def _winding_inside(vertices, faces, points, inside):  # pragma: no cover - compiled
    for p in numba.prange(len(points)):
        px, py, pz = points[p, 0], points[p, 1], points[p, 2]
        total = 0.0
        for f in range(len(faces)):
            i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
            ax, ay, az = vertices[i, 0] - px, vertices[i, 1] - py, vertices[i, 2] - pz
            bx, by, bz = vertices[j, 0] - px, vertices[j, 1] - py, vertices[j, 2] - pz
            cx, cy, cz = vertices[k, 0] - px, vertices[k, 1] - py, vertices[k, 2] - pz
            la = np.sqrt(ax * ax + ay * ay + az * az)
            lb = np.sqrt(bx * bx + by * by + bz * bz)
            lc = np.sqrt(cx * cx + cy * cy + cz * cz)
            det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
            den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc + (bx * cx + by * cy + bz * cz) * la
                   + (cx * ax + cy * ay + cz * az) * lb)
            total += np.arctan2(det, den)
        inside[p] = total / (2 * np.pi) > 0.5


_winding_inside_threads = numba.njit(parallel=True, cache=True, nogil=True)(_winding_inside)
_winding_inside_one_thread = numba.njit(cache=True, nogil=True)(_winding_inside)


def _samples(mesh: Mesh) -> np.ndarray:
    """Grid points (SAMPLE_SPACING_M) inside the closed mesh, (N, 3): crossings of each grid
    column (parallel to z) with the faces, inside where an odd number lie below."""
    h = SAMPLE_SPACING_M
    lo, hi = mesh.vertices_m.min(0), mesh.vertices_m.max(0)
    origin = lo + h * np.array([0.5, 0.5 + 1e-3, 0.5 + 2e-3])  # off any symmetry plane of the mesh
    n = np.floor((hi - origin) / h).astype(int) + 1
    parity = np.zeros((n[0], n[1], n[2] + 1), np.int64)
    tri = (mesh.vertices_m[mesh.faces] - origin) / h  # (F, 3, 3) in grid units
    for t in tri:
        (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = t
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if area == 0.0:
            continue
        i = np.arange(max(0, int(np.ceil(t[:, 0].min()))), min(n[0] - 1, int(np.floor(t[:, 0].max()))) + 1)
        j = np.arange(max(0, int(np.ceil(t[:, 1].min()))), min(n[1] - 1, int(np.floor(t[:, 1].max()))) + 1)
        if not len(i) or not len(j):
            continue
        I, J = np.meshgrid(i, j, indexing="ij")
        w1 = ((I - x0) * (y2 - y0) - (J - y0) * (x2 - x0)) / area
        w2 = ((x1 - x0) * (J - y0) - (y1 - y0) * (I - x0)) / area
        w0 = 1.0 - w1 - w2
        hit = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        z = w0[hit] * z0 + w1[hit] * z1 + w2[hit] * z2
        k = np.clip(np.ceil(z), 0, n[2]).astype(np.int64)
        np.add.at(parity, (I[hit], J[hit], k), 1)
    inside = (np.cumsum(parity[..., :-1], axis=2) % 2).astype(bool)
    return origin + np.argwhere(inside) * h


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perpendicular(d: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """The part of hint perpendicular to unit d, normalized (any perpendicular if hint is parallel)."""
    p = hint - np.dot(hint, d) * d
    if np.linalg.norm(p) < 1e-9:
        p = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(p)


def _rotate_toward(d: np.ndarray, target: np.ndarray, max_angle: float) -> np.ndarray:
    """Unit d turned toward unit target by at most max_angle (in their common plane)."""
    angle = np.arccos(np.clip(np.dot(d, target), -1.0, 1.0))
    if angle <= max_angle or angle < 1e-9:
        return target
    ortho = _perpendicular(d, target)
    return np.cos(max_angle) * d + np.sin(max_angle) * ortho


def murray_angle_rad(r: float) -> float:
    """Murray's optimal angle between a daughter carrying flow share r and its parent
    (Kitaoka 1999 eq. 4, from Murray 1926 with d_i = d_parent r^(1/3))."""
    c = (1.0 + r ** (4.0 / 3.0) - (1.0 - r) ** (4.0 / 3.0)) / (2.0 * r ** (2.0 / 3.0))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


# -- growth -----------------------------------------------------------------------------------

def _grow(branch: Branch, region: np.ndarray, lung: Mesh, max_generation: int) -> None:
    """Kitaoka's space-filling bifurcation of `branch` serving the sample points `region`."""
    if branch.generation >= max_generation or len(region) < MIN_REGION_POINTS:
        return
    d = _unit(branch.end_m - branch.start_m)
    # The cut holds d and splits the region across its longest extent perpendicular to d; where
    # that is far from the parent's plane normal, across the parent's plane instead, so that
    # successive branching planes stay near perpendicular (Kitaoka's rule 2).
    parent_normal = _perpendicular(d, branch.plane_normal)
    centered = region - region.mean(0)
    _, _, vt = np.linalg.svd(centered - np.outer(centered @ d, d), full_matrices=False)
    cut_normal = _perpendicular(d, vt[0])
    if abs(np.dot(cut_normal, parent_normal)) < ALTERNATION_MIN_COS:
        cut_normal = parent_normal
    side = (region - branch.end_m) @ cut_normal > 0
    halves = [region[side], region[~side]]
    if min(len(h) for h in halves) == 0:
        return
    plane_normal = _unit(np.cross(d, cut_normal))  # the new branching plane holds d and the cut normal
    for half in halves:
        r = len(half) / len(region)
        diameter = branch.diameter_m * r ** (1.0 / 3.0)  # Murray's law, flow ~ volume served
        if diameter < MIN_DIAMETER_M:
            continue
        centroid = half.mean(0)
        to_centroid = centroid - branch.end_m
        distance = float(np.linalg.norm(to_centroid))
        if distance < 1e-6:
            continue
        direction = _rotate_toward(d, _unit(to_centroid), min(murray_angle_rad(r), MAX_BRANCH_ANGLE_RAD))
        lo, hi = LENGTH_TO_DIAMETER_RANGE
        length = float(np.clip(LENGTH_TO_CENTROID * distance, lo * diameter, hi * diameter))
        end = branch.end_m + length * direction
        if not winding_inside(lung, end[None])[0]:
            continue
        child = Branch(branch.end_m.copy(), end, diameter, branch.generation + 1, plane_normal)
        branch.children.append(child)
        _grow(child, half, lung, max_generation)


def walk(branch: Branch):
    """The branch and all its descendants, depth first."""
    yield branch
    for c in branch.children:
        yield from walk(c)


def _hilum(lung: Mesh, samples: np.ndarray, carina: np.ndarray) -> np.ndarray:
    """The bronchus's entry into a lung: the sample point nearest the carina, 1 cm further in
    toward the lung's centroid (a sample point, so inside)."""
    near = samples[np.argmin(np.linalg.norm(samples - carina, axis=1))]
    inward = near + 0.01 * _unit(samples.mean(0) - near)
    return samples[np.argmin(np.linalg.norm(samples - inward, axis=1))]


def _airways(lung: Mesh, carina_m: np.ndarray, max_generation: int) -> tuple[Branch, np.ndarray]:
    samples = _samples(lung)
    hilum = _hilum(lung, samples, carina_m)
    d = _unit(hilum - carina_m)
    normal0 = _perpendicular(d, np.array([0.0, 0.0, 1.0]))  # the main bronchi branch in the coronal plane
    main = Branch(carina_m.copy(), hilum, MAIN_BRONCHUS_DIAMETER_M, 1, normal0)
    _grow(main, samples, lung, max_generation)
    return main, samples


def grow_airways(lung: Mesh, carina_m: np.ndarray, max_generation: int = 7) -> Branch:
    """One lung's bronchial tree from the carina: its main bronchus (generation 1) and all
    that Kitaoka's growth gives inside the closed lung mesh, bed frame."""
    return _airways(lung, carina_m, max_generation)[0]


# -- meshes -----------------------------------------------------------------------------------

def _segments_for(diameter_m: float) -> int:
    """Facets around a tube: the polygon's area deficit 1 - sin(2 pi/n) n / (2 pi) is 2.6 % at 12,
    8 % at 7 and 17 % at 5; the finest vessels are few pixels wide."""
    return 12 if diameter_m > 0.008 else 7 if diameter_m > 0.003 else 5


def _tube(start: np.ndarray, end: np.ndarray, radius_m: float) -> manifold3d.Manifold:
    """A closed cylinder from start to end (manifold3d); the next branch starts at its end, so the
    union is connected (the outside of a bend keeps a notch of at most radius * sin(angle))."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    n = _segments_for(2 * radius_m)
    cyl = manifold3d.Manifold.cylinder(length, radius_m, radius_m, n)
    z = axis / length
    x = _perpendicular(z, np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]))
    y = np.cross(z, x)
    transform = np.c_[x, y, z, start]  # (3, 4): columns map the cylinder's x, y, z; then translate
    return cyl.transform(transform)


def to_manifold(mesh: Mesh) -> manifold3d.Manifold:
    """A closed Mesh as a manifold3d solid (float64 vertices; copies: manifold3d takes no read-only array)."""
    m = manifold3d.Manifold(manifold3d.Mesh64(np.array(mesh.vertices_m, np.float64), np.array(mesh.faces, np.uint64)))
    if m.status() != manifold3d.Error.NoError:
        raise ValueError(f"mesh is not a closed manifold ({m.status()}); the trees need closed organs")
    return m


def to_mesh(solid: manifold3d.Manifold) -> Mesh:
    """A manifold3d solid as a Mesh (outward normals, as manifold3d keeps them)."""
    m = solid.to_mesh64()
    return Mesh(vertices_m=np.asarray(m.vert_properties, np.float64)[:, :3].copy(),
                faces=np.asarray(m.tri_verts, np.int32).copy())


def _solid(branches: list[tuple[np.ndarray, np.ndarray, float]]) -> manifold3d.Manifold:
    return manifold3d.Manifold.batch_boolean([_tube(a, b, d / 2) for a, b, d in branches], manifold3d.OpType.Add)


# -- the trees ----------------------------------------------------------------------------------

def build_lung_trees(organs: dict[str, Mesh], mediastinum: Mediastinum, tumor_center_m: np.ndarray,
                     tumor_radius_m: float, max_generation: int = 7) -> dict[str, Mesh]:
    """The trees' closed meshes (see the module docstring for names and parents), bed frame.

    organs: the rest organs ("lung_left", "lung_right", "heart", and any others the trees must
    not overlap; "skin" and "tumor" are not cut away). max_generation: Weibel generation of the
    finest branch (trachea 0)."""
    lungs = {n: organs[n] for n in ("lung_left", "lung_right")}
    c = mediastinum.carina_m
    airway_segments = [(mediastinum.trachea_top_m, c, TRACHEA_DIAMETER_M)]
    artery_segments, vein_segments = [], []
    # Pulmonary trunk to its bifurcation, anterior-inferior of the carina.
    bifurcation = c + np.array([0.0, -0.015, TRACHEA_DIAMETER_M + 0.5 * PULMONARY_TRUNK_DIAMETER_M])
    artery_segments.append((mediastinum.pulmonary_trunk_m, bifurcation, PULMONARY_TRUNK_DIAMETER_M))
    for name, lung in lungs.items():
        main, samples = _airways(lung, c, max_generation)
        hilum = main.end_m
        airway_segments += [(b.start_m, b.end_m, b.diameter_m) for b in walk(main)]
        # Arteries: each branch's nodes offset to the anterior-superior side of its bronchus.
        offset = {}
        for b in walk(main):
            side = _perpendicular(_unit(b.end_m - b.start_m), np.array([0.0, 0.5, 1.0]))
            offset[id(b)] = b.end_m + side * (b.diameter_m * (1 + ARTERY_TO_BRONCHUS_DIAMETER) / 2 + WALL_GAP_M)
        artery_segments.append((bifurcation, offset[id(main)], PULMONARY_ARTERY_DIAMETER_M))
        for b in walk(main):
            for child in b.children:
                artery_segments.append((offset[id(b)], offset[id(child)], child.diameter_m * ARTERY_TO_BRONCHUS_DIAMETER))
        # Veins: their own tree, from an inferior-anterior root, cut in the other plane first.
        root = samples[np.argmin(np.linalg.norm(samples - (hilum + np.array([0.0, -0.03, 0.015])), axis=1))]
        dv = _unit(samples.mean(0) - root)
        vein = Branch(mediastinum.left_atrium_m.copy(), root, PULMONARY_VEIN_DIAMETER_M, 1,
                       _perpendicular(dv, np.array([1.0, 0.0, 0.0])))
        first = Branch(root, root + 2.5 * PULMONARY_VEIN_DIAMETER_M * dv,
                        PULMONARY_VEIN_DIAMETER_M * VEIN_TO_BRONCHUS_DIAMETER, 2, vein.plane_normal)
        if winding_inside(lung, first.end_m[None])[0]:
            vein.children.append(first)
            _grow(first, samples, lung, max_generation)
        vein_segments += [(b.start_m, b.end_m, b.diameter_m) for b in walk(vein)]

    keep_out = manifold3d.Manifold.sphere(tumor_radius_m + TUMOR_MARGIN_M, 24).translate(tuple(tumor_center_m))
    solids, taken = {}, None
    for tree, segments in zip(TREES, (airway_segments, artery_segments, vein_segments)):
        solid = _solid(segments) - keep_out
        if taken is not None:
            solid = solid - taken
        taken = solid if taken is None else manifold3d.Manifold.batch_boolean([taken, solid], manifold3d.OpType.Add)
        solids[tree] = solid

    lung_solids = {n: to_manifold(m) for n, m in lungs.items()}
    others = [to_manifold(m) for n, m in organs.items()
              if n not in ("skin", "tumor", *lungs) and n.split("_")[0] not in TREES]
    outside_cut = manifold3d.Manifold.batch_boolean([*lung_solids.values(), *others], manifold3d.OpType.Add)
    skin = to_manifold(organs["skin"]) if "skin" in organs else None
    out: dict[str, Mesh] = {}
    for tree, solid in solids.items():
        for name, lung_solid in lung_solids.items():
            out[f"{tree}_{name}"] = to_mesh(solid ^ lung_solid)
        outside = solid - outside_cut
        if skin is not None:
            outside = outside ^ skin
        out[f"{tree}_mediastinum"] = to_mesh(outside)
    return {n: m for n, m in out.items() if len(m.faces)}
