"""Lung anatomy that X-rays see (issue 14): the airway and vessel trees, and parenchyma whose
density follows each tet's volume change, checked against exact truth from the simulation.

References computed here without the code under test: the tets' volumes from the node
positions, the cells' volumes from their own faces (divergence theorem), line integrals by
sampling the ray through the deformed tets, and Weibel's model A diameters.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from twin.config import ScenarioError, parse_scenario
from twin.phantom import Phantom
from twin.phantom.lung_trees import TREES, grow_airways, mediastinum_landmarks, walk, winding_inside
from twin.sensors.xray.attenuation import MU_LUNG_PER_M, PARENT
from twin.sensors.xray.config import XrayConfig
from twin.sensors.xray.pair import XrayPair

LUNGS = ("lung_left", "lung_right")
INHALE_S = 2.0
"""End-inhale of the default Lujan breath (4 s period, inhale first)."""
CYCLE_S = (0.0, 1.0, 2.0, 3.0)
WEIBEL_A_DIAMETER_MM = {2: 8.3, 3: 5.6, 4: 4.5, 5: 3.5, 6: 2.8, 7: 2.3}
"""Weibel 1963, Morphometry of the Human Lung, model A (regular dichotomy), generations 2-7."""


@pytest.fixture(scope="module")
def phantom():
    return Phantom(parse_scenario({"scenario": {"duration_s": 4.0}}), np.random.default_rng(0))


@pytest.fixture(scope="module")
def cycle(phantom):
    """The default phantom's states at CYCLE_S (time only moves forward: taken once, in order)."""
    return {t: phantom.state_at(t) for t in CYCLE_S}


@pytest.fixture(scope="module")
def bare():
    """States of the phantom without trees (the pre-issue anatomy) at 0.5 s (the bit-for-bit
    check's), then 0, 1, 2 s, each with its node positions (N, 3), world."""
    phantom = Phantom(parse_scenario({"scenario": {"duration_s": 1.0}, "phantom": {"lung_trees": False}}),
                      np.random.default_rng(0))
    states = {}
    for t in (0.0, 0.5, 1.0, INHALE_S):
        state = phantom.state_at(t)
        assert abs(phantom._current.t_s - t) < 1e-9  # a simulation step: the state's nodes are these
        states[t] = state, phantom._current.nodes_m - phantom.bed_shift_m
    return phantom, states


def _uniform(state):
    """The same state with every lung cell at rest density (nested organs as they were): the same
    geometry, so an image difference is the density's alone."""
    cells = {n: replace(c, density_ratio=np.ones_like(c.density_ratio)) for n, c in state.lung_cells.items()}
    return replace(state, lung_cells=cells)


def _trees(state):
    return [n for n in state.organs if n.split("_")[0] in TREES]


def _point_to_mesh_m(mesh, points):
    """(P,) distance of points to the closest triangle of mesh, m (brute force)."""
    tri = mesh.vertices_m[mesh.faces]
    n, f = len(points), len(tri)
    closest = trimesh.triangles.closest_point(np.broadcast_to(tri, (n, f, 3, 3)).reshape(-1, 3, 3),
                                              np.repeat(points, f, axis=0))
    return np.linalg.norm(closest - np.repeat(points, f, axis=0), axis=1).reshape(n, f).min(axis=1)


# -- the trees ----------------------------------------------------------------------------------

def test_airway_trees_follow_murray_and_weibel(phantom):
    """Kitaoka's growth in each lung reaches generation >= 6 with Murray's law at every complete
    bifurcation (exact by construction: d_parent^3 = d_1^3 + d_2^3) and the mean diameter per
    generation within 1.5x of Weibel's model A (a symmetric Murray tree from the 12.2 mm main
    bronchus runs 1.2-1.4x above model A's gens 3-7, whose diameters fall faster than Murray's)."""
    anatomy = phantom.anatomy
    landmarks = mediastinum_landmarks({n: anatomy.organs[n] for n in LUNGS}, anatomy.organs["heart"],
                                      anatomy.torso.y_top)
    for lung in LUNGS:
        branches = list(walk(grow_airways(anatomy.organs[lung], landmarks.carina_m)))
        generation = np.array([b.generation for b in branches])
        assert generation.max() >= 6, lung
        for b in branches:
            if len(b.children) == 2:
                assert b.diameter_m ** 3 == pytest.approx(sum(c.diameter_m ** 3 for c in b.children), rel=1e-9)
            ratio = np.linalg.norm(b.end_m - b.start_m) / b.diameter_m
            if b.generation >= 2:
                assert 2.0 - 1e-9 <= ratio <= 4.0 + 1e-9  # Horsfield & Cumming 1967's L/D range
        ends = np.array([b.end_m for b in branches])
        assert winding_inside(anatomy.organs[lung], ends[generation >= 2]).all()
        for g, weibel_mm in WEIBEL_A_DIAMETER_MM.items():
            mean_mm = 1000 * np.mean([b.diameter_m for b in branches if b.generation == g])
            assert weibel_mm / 1.5 < mean_mm < weibel_mm * 1.5, (lung, g, mean_mm)


def test_trees_are_closed_manifolds_within_the_budget(phantom):
    organs = phantom.anatomy.organs
    names = [f"{t}_{w}" for t in TREES for w in (*LUNGS, "mediastinum")]
    assert set(names) <= set(organs)
    total = 0
    for name in names:
        tm = trimesh.Trimesh(organs[name].vertices_m, organs[name].faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, name
        total += len(organs[name].vertices_m)
    assert total < 25_000  # the DRR rasterizes every face: the budget for all trees
    # The blood and air the trees add are of the right order: each lung's vessels and bronchi
    # (to ~3 mm) hold tens of ml (anatomic dead space ~150 ml all told; pulmonary blood ~500 ml).
    for tree in TREES:
        volume_ml = sum(trimesh.Trimesh(organs[f"{tree}_{w}"].vertices_m, organs[f"{tree}_{w}"].faces).volume
                        for w in (*LUNGS, "mediastinum")) * 1e6
        assert 20.0 < volume_ml < 300.0, (tree, volume_ml)


def test_intrapulmonary_trees_stay_in_their_lung_and_clear_of_the_tumor_over_a_cycle(cycle):
    """At every state of a breath each tree part's vertices lie in (or on) its lung as deformed,
    to 0.1 mm: the part's faces on the lung's surface are embedded at their own vertices, the
    lung's at its; both are the same piecewise-affine map, up to its change across one lung face
    (strain varying by ~0.1 over a 5 cm tet, 2 cm faces: 0.1 / 0.05 * 0.02^2 / 8 = 0.1 mm).
    No tree vertex enters the tumor, nor a tumor vertex a tree (TUMOR_MARGIN_M)."""
    for t in CYCLE_S:
        state = cycle[t]
        tumor = state.organs["tumor"]
        for name in _trees(state):
            mesh = state.organs[name]
            parent = PARENT[name]
            if parent in LUNGS:
                out = ~winding_inside(state.organs[parent], mesh.vertices_m)
                if out.any():
                    assert _point_to_mesh_m(state.organs[parent], mesh.vertices_m[out]).max() < 1e-4, (t, name)
            assert not winding_inside(tumor, mesh.vertices_m).any(), (t, name)
            assert not winding_inside(mesh, tumor.vertices_m).any(), (t, name)


# -- the parenchyma's density ---------------------------------------------------------------------

def _cell_volumes_m3(cells) -> np.ndarray:
    """(C,) volume of each cell from its own faces: sum of signed tetrahedra (origin, face),
    a shared face counted + for its inner cell and - for its outer one."""
    tri = cells.mesh.vertices_m[cells.mesh.faces]
    v = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    n = len(cells.density_ratio)
    shared = cells.face_outer >= 0
    return np.bincount(cells.face_inner, v, n) - np.bincount(cells.face_outer[shared], v[shared], n)


def test_lung_mass_is_conserved_cell_by_cell(cycle):
    """rho / rho_rest = V_tet_rest / V_tet_now, so each cell keeps its mass: r_c V_c(t) = V_c(rest)
    with V_c(t) from the cell's deformed faces (an affine map scales a cell's volume as its tet's:
    exact to rounding, 1e-9). At rest the cells tile the lung: their volumes sum to the lung mesh's."""
    rest, inhale = cycle[0.0], cycle[INHALE_S]
    for lung in LUNGS:
        cells = inhale.lung_cells[lung]
        # atol: rounding of a face sum of ~1e-6 m^3 terms, for the slivers (~1e-13 m^3) of tets that graze the lung.
        np.testing.assert_allclose(cells.density_ratio * _cell_volumes_m3(cells), cells.volume_rest_m3,
                                   rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(_cell_volumes_m3(rest.lung_cells[lung]), cells.volume_rest_m3, rtol=1e-9, atol=1e-18)
        lung_volume = trimesh.Trimesh(rest.organs[lung].vertices_m, rest.organs[lung].faces).volume
        assert cells.volume_rest_m3.sum() == pytest.approx(lung_volume, rel=1e-9)
        # The breath changes the density (by 5-15 % here): the test below would see a wrong sign.
        assert np.abs(cells.density_ratio - 1.0).max() > 0.03


def _pixel_rays(view, pixels):
    """Source (3,) and unit directions (K, 3) through pixel centers (row, col), from P alone."""
    uv1 = np.c_[pixels[:, 1] + 0.5, pixels[:, 0] + 0.5, np.ones(len(pixels))]
    d = np.linalg.solve(view.P[:, :3], uv1.T).T  # P (source + d, 1) = P[:, :3] d, as P (source, 1) = 0
    d *= np.sign(d @ view.P[2, :3])[:, None]  # toward the detector (depth > 0)
    return view.source_m, d / np.linalg.norm(d, axis=1, keepdims=True)


def _tet_ratio(phantom, nodes_m):
    """(E,) V_rest / V_now of every tet, from the node positions."""
    def volumes(x):
        a, b, c, d = (x[phantom.tet.tets[:, i]] for i in range(4))
        return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0
    return volumes(phantom.tet.nodes_m) / volumes(nodes_m)


STEP_M = 5e-5
"""Sampling step of the independent line integral. Its error is at most half a step of each jump
of mu_lung (r - 1) a ray crosses: 2 lung walls x 2.5e-5 m x 5/m x 0.15 + ~10 tet faces x 2.5e-5 x
5 x 0.05 ~ 1e-4 in all, at most."""


def test_lung_line_integral_matches_an_independent_integration(bare):
    """The DRR's per-tet lung minus the same cells at rest density is mu_lung times the integral of
    (r - 1) over the lungs: sampled here every STEP_M along rays from P, r from the deformed tet
    that holds each sample, the lung from its deformed mesh (the cells' surface, a piecewise-affine
    image of the rest lung, is within ~0.1 mm of it: < 1e-5 here). To 1 % plus the sampling's 1e-4."""
    phantom, states = bare
    state, nodes = states[INHALE_S]
    ratio = _tet_ratio(phantom, nodes)
    corners = nodes[phantom.tet.tets]
    inverse = np.linalg.inv(np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1)))
    cfg = XrayConfig(size_px=256, include_bed=False)
    per_tet = XrayPair(cfg, 0.8).render_clean(state)
    rest_density = XrayPair(cfg, 0.8).render_clean(_uniform(state))
    diff = per_tet.line_integrals.astype(np.float64) - rest_density.line_integrals
    rng = np.random.default_rng(3)
    lungs = [state.organs[n] for n in LUNGS]
    lo = np.min([m.vertices_m.min(0) for m in lungs], axis=0)
    hi = np.max([m.vertices_m.max(0) for m in lungs], axis=0)
    checked = 0
    for k, view in enumerate(XrayPair(cfg, 0.8).views):
        candidates = np.argwhere((np.abs(diff[k]) > 0.01) & (per_tet.tumor_path_m[k] == 0))
        pixels = candidates[rng.choice(len(candidates), 4, replace=False)]
        source, directions = _pixel_rays(view, pixels)
        for pixel, d in zip(pixels, directions):
            # The ray's stretch inside the lungs' box (slab method), sampled at midpoints.
            with np.errstate(divide="ignore"):
                t0, t1 = (lo - source) / d, (hi - source) / d
            near, far = np.minimum(t0, t1).max(), np.maximum(t0, t1).min()
            s = np.arange(near + STEP_M / 2, far, STEP_M)
            points = source + s[:, None] * d
            inside = np.zeros(len(points), bool)
            for lung in lungs:
                inside |= winding_inside(lung, points)
            points = points[inside]
            lam = np.einsum("pej,eij->pei", points[:, None] - corners[None, :, 0], inverse)
            bary_min = np.minimum(lam.min(-1), 1.0 - lam.sum(-1))
            holder = np.argmax(bary_min, axis=1)
            assert bary_min[np.arange(len(points)), holder].min() > -1e-9  # every lung sample is in a tet
            reference = MU_LUNG_PER_M * np.sum(ratio[holder] - 1.0) * STEP_M
            assert diff[k][tuple(pixel)] == pytest.approx(reference, rel=0.01, abs=1e-4), (view.name, pixel)
            checked += 1
    assert checked == 8


def _cell_moments(cells):
    """(C,) volumes and (C, 3) centroids of the cells from their faces (divergence theorem)."""
    tri = cells.mesh.vertices_m[cells.mesh.faces]
    v = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    first = v[:, None] * tri.sum(1) / 4.0
    n = len(cells.density_ratio)
    shared = cells.face_outer >= 0
    volume = np.bincount(cells.face_inner, v, n) - np.bincount(cells.face_outer[shared], v[shared], n)
    moment = np.stack([np.bincount(cells.face_inner, first[:, i], n)
                       - np.bincount(cells.face_outer[shared], first[shared, i], n) for i in range(3)], 1)
    return volume, moment / volume[:, None]


def test_lungs_darken_at_inhale_as_the_tet_volumes_predict(bare):
    """Summed over the detector with each pixel's solid angle, a line-integral image is the
    integral of mu / |x - source|^2 over the volume (int L dOmega = int mu / R^2 dV). So the change
    the per-tet density makes (against the same cells at rest density) is predicted from the tets
    alone: sum over cells of mu_lung (r_c - 1) V_c / |centroid_c - source|^2 (to (cell size / 1 m)^2
    ~ 0.3 %; 1 % asked). At exhale (rest) r = 1 and nothing changes; at inhale the lungs are less
    dense: darker."""
    _, states = bare
    cfg = XrayConfig(size_px=512, pitch_mm=2.0, include_bed=False)  # a 1 m panel: both lungs whole in both views
    pair = XrayPair(cfg, 0.8)
    sums = {}
    for t in (0.0, 1.0, INHALE_S):
        state = states[t][0]
        per_tet, constant = (pair.render_clean(s).line_integrals.astype(np.float64) for s in (state, _uniform(state)))
        for k, view in enumerate(pair.views):
            H, W = view.size_px
            for lung in LUNGS:
                uv = view.project(state.organs[lung].vertices_m)
                assert uv.min() > 0 and uv[:, 0].max() < W and uv[:, 1].max() < H  # the lungs are on the panel
            rows, cols = np.mgrid[0:H, 0:W]
            _, d = _pixel_rays(view, np.c_[rows.ravel(), cols.ravel()])
            axis = view.P[2, :3] / np.linalg.norm(view.P[2, :3])
            solid_angle = view.pitch_m ** 2 * (d @ axis) ** 3 / view.sdd_m ** 2
            measured = float(np.sum((per_tet[k] - constant[k]).ravel() * solid_angle))
            predicted = 0.0
            for lung in LUNGS:
                cells = state.lung_cells[lung]
                volume, centroid = _cell_moments(cells)
                distance2 = np.sum((centroid - view.source_m) ** 2, axis=1)
                predicted += MU_LUNG_PER_M * np.sum((cells.density_ratio - 1.0) * volume / distance2)
            sums[(t, view.name)] = measured, predicted
    for view in ("ap", "lateral"):
        assert abs(sums[(0.0, view)][0]) < 1e-9
        measured, predicted = sums[(INHALE_S, view)]
        assert measured < 0 and measured == pytest.approx(predicted, rel=0.01)
        assert sums[(1.0, view)][0] == pytest.approx(sums[(1.0, view)][1], rel=0.01)
        assert measured < sums[(1.0, view)][0] < 0  # darker as the breath goes in


OLD_IMAGE = Path(__file__).parent / "data" / "bare_anatomy_0a28762.npz"
"""The image of the check below made by the thorax anatomy's code before the trees (commit 0a28762):
every 4th pixel of each row and column, and every row's and column's sum (float64), of the line
integrals, tumor path lengths and noisy gray levels. Bit for bit equal to today's on the machine
that made it (an AMD EPYC); on an Intel Xeon both differ from it in the last bits (hashes were
first stored here: BLAS's projection of the vertices, and so the rounding, differs by CPU)."""
ULP_ROUNDING = {"line_integrals": 2e-6, "tumor_path_m": 4e-9}
"""Per-pixel tolerance, float rounding across CPUs: 2 float32 ulp at the largest value (9.3, ulp
9.5e-7; 0.028 m, ulp 1.9e-9)."""


def test_energy_bins_1_without_the_new_anatomy_is_the_old_image_to_float_rounding(bare):
    """lung_trees = false and lung_density = "constant" give the image the renderer gave before this
    anatomy (OLD_IMAGE: the same scenario, seed and state; the trees' branch had checked 280dc94's
    ellipsoid anatomy the same way): each pixel to ULP_ROUNDING, the gray levels (after quantum noise
    of the same draws) to one level at 0.1 % of the pixels at most."""
    phantom, states = bare
    state = states[0.5][0]
    pair = XrayPair.from_phantom(XrayConfig(size_px=256, photons=1e4, noise_sigma=0.01, lung_density="constant"),
                                 phantom)
    clean = pair.render_clean(state)
    frame = pair.corrupt(clean, np.random.default_rng(7))
    old = np.load(OLD_IMAGE)
    for name, image in (("line_integrals", clean.line_integrals), ("tumor_path_m", clean.tumor_path_m)):
        tol = ULP_ROUNDING[name]
        np.testing.assert_allclose(image[:, ::4, ::4], old[f"{name}_every4"], rtol=0, atol=tol, err_msg=name)
        for axis, key in ((2, "row_sums"), (1, "col_sums")):
            np.testing.assert_allclose(image.astype(np.float64).sum(axis=axis), old[f"{name}_{key}"], rtol=0,
                                       atol=tol * image.shape[axis], err_msg=f"{name} {key}")
    levels = frame.images[:, ::4, ::4].astype(int) - old["images_every4"]
    assert np.abs(levels).max() <= 1 and np.count_nonzero(levels) <= 1e-3 * levels.size
    assert clean.tumor_path_m.max() > 0.01 and clean.line_integrals.max() > 5.0  # the tumor and the body are there


@pytest.mark.parametrize(("table", "key", "value"), [("xray", "lung_density", "voxel"),
                                                     ("phantom", "lung_trees", "yes please")])
def test_bad_anatomy_keys_are_one_line_errors(table, key, value):
    with pytest.raises(ScenarioError) as error:
        parse_scenario({table: {key: value}})
    message = str(error.value)
    assert f"{table}.{key}" in message and "\n" not in message.strip()


def test_nested_organs_replace_lung_at_their_local_density(bare):
    """The tumor replaces lung at the density of the tet that held its center at rest (1/J there,
    from the node positions): the image minus the image with that ratio at 1 is exactly
    (1 - x) mu_lung times the tumor's path, pixel by pixel (float32 images of p < 10: 2e-6)."""
    phantom, states = bare
    state, nodes = states[INHALE_S]
    cells = state.lung_cells["lung_right"]  # the default tumor's lobe is right_lower
    x = cells.nested_density_ratio["tumor"]
    rest_center = phantom.anatomy.tumor_center_m
    corners = phantom.tet.nodes_m[phantom.tet.tets]
    lam = np.linalg.solve(np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1)), (rest_center - corners[:, 0])[..., None])[..., 0]
    holder = np.flatnonzero((lam.min(1) >= -1e-12) & (lam.sum(1) <= 1 + 1e-12))
    assert x == pytest.approx(float(np.mean(_tet_ratio(phantom, nodes)[holder])), rel=1e-12)
    assert abs(x - 1.0) > 0.01  # the breath changed it
    pair = XrayPair(XrayConfig(size_px=256, include_bed=False), 0.8)
    clean = pair.render_clean(state)
    at_rest = {n: replace(c, nested_density_ratio={**c.nested_density_ratio, "tumor": 1.0})
               for n, c in state.lung_cells.items()}
    moved = pair.render_clean(replace(state, lung_cells=at_rest))
    np.testing.assert_allclose(clean.line_integrals.astype(np.float64) - moved.line_integrals,
                               (1.0 - x) * MU_LUNG_PER_M * clean.tumor_path_m.astype(np.float64), rtol=0, atol=2e-6)
    assert clean.tumor_path_m.max() > 0.01


def test_polyenergetic_per_tet_lungs_at_rest_are_the_constant_lungs(bare):
    """With the spectrum (4 bins) the cells' two extra channels (lung at r, the lungs' parent at -1
    on bounding faces) rebuild, at rest (r = 1), the constant lung's channel: the images agree to
    the fixed-point snapping of the re-triangulated surface (5e-5 in the monoenergetic image;
    1e-4 here). At end-inhale they differ as the density does (darker, by up to ~0.1)."""
    _, states = bare
    cfg = XrayConfig(size_px=256, include_bed=False, energy_bins=4)
    per_tet, constant = XrayPair(cfg, 0.8), XrayPair(cfg.model_copy(update={"lung_density": "constant"}), 0.8)
    rest = states[0.0][0]
    np.testing.assert_allclose(per_tet.render_clean(rest).line_integrals, constant.render_clean(rest).line_integrals,
                               rtol=0, atol=1e-4)
    inhale = states[INHALE_S][0]
    diff = per_tet.render_clean(inhale).line_integrals.astype(np.float64) - constant.render_clean(inhale).line_integrals
    assert diff.min() < -0.05 and diff.mean() < 0
