import os
import re
from collections import OrderedDict

import mujoco
import numpy as np
import open3d as o3d
import pytest
import trimesh

from twin.config import parse_scenario
from twin.phantom import Phantom, SimulationError
from twin.phantom.sim import DRIVE_STABLE_W_DT
from twin.phantom.anatomy import build_anatomy
from twin.phantom.lung_trees import winding_inside
from twin.config import PhantomConfig, TumorConfig, ScenarioError
from twin.sensors.xray.attenuation import PARENT, TREE_ORGANS

LOBES = ["right_lower", "right_upper", "right_middle", "left_lower", "left_upper"]


@pytest.fixture(scope="module")
def phantom():
    return Phantom(parse_scenario({"scenario": {"duration_s": 6.0}, "markers": {"landmarks": ["xiphoid", "umbilicus"]}}),
                   np.random.default_rng(0))


def _occupancy(mesh, points, tree=False):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices_m.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    inside = scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32)), nsamples=3).numpy() > 0.5
    # Open3D's float32 ray parity misreads a few points far from a lung tree's thin tubes: confirm
    # its (few) inside points by the exact winding number. (Confirming the skin's and lungs' too,
    # nearly all truly inside, took ~165 of this test's 178 s a lobe, measured alone.)
    if tree and inside.sum() < 20_000:
        inside[inside] = winding_inside(mesh, points[inside])
    return inside


def _distance(mesh, points):
    """(N,) distance of points to the mesh's surface, m."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices_m.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize("lobe", LOBES)
def test_organs_are_closed_disjoint_and_the_tumor_is_in_its_lung(lobe):
    anatomy = build_anatomy(PhantomConfig(), TumorConfig(lobe=lobe, shape="polytope"), np.random.default_rng(1))
    for name, mesh in anatomy.organs.items():
        tm = trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False)
        assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0, name
    skin = anatomy.organs["skin"]
    points = np.random.default_rng(2).uniform(skin.vertices_m.min(0), skin.vertices_m.max(0), (200_000, 3))
    inside = {n: _occupancy(m, points, n in TREE_ORGANS) for n, m in anatomy.organs.items()}
    lung = "lung_right" if lobe.startswith("right") else "lung_left"
    organs = [n for n in inside if n not in ("skin", "tumor")]
    for i, a in enumerate(organs):
        assert not np.any(inside[a] & ~inside["skin"]), f"{a} pokes out of the body"
        assert not np.any(inside[a] & ~inside[PARENT[a]]), f"{a} pokes out of its parent {PARENT[a]}"
        for b in organs[i + 1:]:
            if PARENT[a] != b and PARENT[b] != a:  # a tree's part inside a lung lies in that lung
                assert not np.any(inside[a] & inside[b]), f"{a} overlaps {b}"
        assert not np.any(inside[a] & inside["tumor"]) or a == lung, f"{a} overlaps the tumor"
    # Random points miss thin overlaps (a rib through a lung's skin); two closed surfaces that
    # cross put vertices of one inside the other, so every organ's vertices are tested too. A
    # vertex on the other's surface (within 0.05 mm: a tree's mediastinal part is capped by the
    # lung's own surface where a bronchus enters it) touches, it does not reach in.
    for a in organs + ["tumor"]:
        vertices = anatomy.organs[a].vertices_m
        assert _occupancy(skin, vertices).all(), f"{a} pokes out of the body"
        for b in organs:
            nested = a == "tumor" and b == lung or a != "tumor" and b in (PARENT[a],) or PARENT[b] == a
            if b != a and not nested:
                inside_b = _occupancy(anatomy.organs[b], vertices, b in TREE_ORGANS)
                if inside_b.any():
                    inside_b[inside_b] = _distance(anatomy.organs[b], vertices[inside_b]) > 5e-5
                assert not inside_b.any(), f"{a} reaches into {b}"
    assert inside["tumor"].sum() > 0 and not np.any(inside["tumor"] & ~inside[lung])
    assert _occupancy(anatomy.organs[lung], anatomy.organs["tumor"].vertices_m).all()


@pytest.fixture(scope="module")
def anatomy():
    return build_anatomy(PhantomConfig(), TumorConfig(), np.random.default_rng(0))


def _components(mesh):
    return trimesh.Trimesh(mesh.vertices_m, mesh.faces, process=False).split(only_watertight=True)


def test_vertex_budget(anatomy):
    """Every organ vertex is embedded in the tets and every face rasterized in the DRR: the organs
    but the lung trees within 30k vertices (25.3k measured), the trees within their own budget
    (tests/test_lung_anatomy.py)."""
    assert sum(len(m.vertices_m) for n, m in anatomy.organs.items() if n not in TREE_ORGANS) < 30_000


def test_domes_right_higher_and_lungs_follow_them_into_the_recesses(anatomy):
    """The diaphragm's top on each side: right above left by 0.9-2.2 cm (Mishra et al., the range of
    DOME_DIFFERENCE_M's source); each lung's base sits on its dome (within the pleura gaps and the
    mesh's chord error, 1 cm) and reaches down into the costophrenic recesses: posteriorly (its
    lowest point, at least 3 cm below the dome's apex) and laterally (at least 2 cm below it, 4 cm
    lateral of the apex)."""
    d = anatomy.organs["diaphragm"].vertices_m
    top = {side: d[np.sign(d[:, 0]) == side] for side in (-1.0, 1.0)}
    apex = {side: v[np.argmax(v[:, 1])] for side, v in top.items()}
    assert 0.009 <= apex[-1.0][1] - apex[1.0][1] <= 0.022
    for name, side in (("lung_right", -1.0), ("lung_left", 1.0)):
        lung = anatomy.organs[name].vertices_m
        near_apex = np.linalg.norm(lung[:, [0, 2]] - apex[side][[0, 2]], axis=1) < 0.02
        base = lung[near_apex, 1].min()
        assert 0.0 < base - apex[side][1] < 0.01, name
        lowest = lung[np.argmin(lung[:, 1])]
        assert lowest[1] < apex[side][1] - 0.03, name
        assert lowest[2] < apex[side][2], name
        lateral = lung[side * (lung[:, 0] - apex[side][0]) > 0.04]
        assert lateral[:, 1].min() < apex[side][1] - 0.02, name


def test_lungs_are_bounded_by_the_ribs(anatomy):
    """Between the first and the tenth rib's heads, every lung vertex lies inside the (x, z) convex
    hull of the cage's points (ribs, costal cartilage, sternum) within 2 cm of its level: no lung
    reaches beyond the cage."""
    from scipy.spatial import Delaunay

    ribs = np.concatenate([anatomy.organs[n].vertices_m for n in ("ribs", "costal_cartilage", "sternum")])
    heads = sorted(c.vertices[np.argmin(np.abs(c.vertices[:, 0]))][1] for c in _components(anatomy.organs["ribs"]))
    y_lo, y_hi = heads[4], heads[-1]  # the tenth pair's heads (above the 11th and 12th), the first pair's
    for name in ("lung_right", "lung_left"):
        lung = anatomy.organs[name].vertices_m
        band = lung[(lung[:, 1] > y_lo) & (lung[:, 1] < y_hi)]
        assert len(band) > 500
        for y in np.arange(y_lo, y_hi, 0.01):
            level = band[np.abs(band[:, 1] - y) < 0.005]
            cage = ribs[np.abs(ribs[:, 1] - y) < 0.02][:, [0, 2]]
            assert np.all(Delaunay(cage).find_simplex(level[:, [0, 2]]) >= 0), f"{name} leaves the cage at y = {y:.3f}"


def test_twelve_rib_pairs_slope_down_anteriorly_with_cartilage_and_sternum(anatomy):
    """12 pairs of ribs, each anterior end at least two vertebral levels (2 x 2 cm) below its head;
    costal cartilage for ribs 1-10 (20 pieces), one sternum in the anterior midline."""
    ribs = _components(anatomy.organs["ribs"])
    assert len(ribs) == 24
    for rib in ribs:
        v = rib.vertices
        head = v[np.argmin(np.abs(v[:, 0]))]
        end = v[np.argmax(v[:, 2])]
        if end[2] > anatomy.lungs["lung_right"].center_m[2]:  # ribs 1-10 reach the front
            assert head[1] - end[1] > 0.04
    assert len(_components(anatomy.organs["costal_cartilage"])) == 20
    sternum = anatomy.organs["sternum"].vertices_m
    heads = sorted((r.vertices[np.argmin(np.abs(r.vertices[:, 0]))][1] for r in ribs), reverse=True)[::2]
    assert heads[2] < sternum[:, 1].max() < heads[1]  # the jugular notch between T2 and T3 (RIB_DROP_LEVELS)
    assert np.abs(sternum[:, 0]).max() < 0.03 and sternum[:, 2].min() > anatomy.organs["heart"].vertices_m[:, 2].max()
    assert len(_components(anatomy.organs["clavicles"])) == 2 and len(_components(anatomy.organs["scapulae"])) == 2


def test_vertebral_bodies_grow_inferiorly(anatomy):
    """17 bodies (T1-T12, L1-L5) with gaps between them, widths growing from T1 to L5."""
    bodies = sorted(_components(anatomy.organs["spine"]), key=lambda b: -b.vertices[:, 1].max())
    assert len(bodies) == 17
    width = np.array([np.ptp(b.vertices[:, 0]) for b in bodies])
    assert np.all(np.diff(width) > 0)
    gaps = [a.vertices[:, 1].min() - b.vertices[:, 1].max() for a, b in zip(bodies, bodies[1:])]
    assert min(gaps) > 0.002


def test_heart_and_liver_where_the_atlas_puts_them(anatomy):
    """Heart: center left of midline, its left-most point (apex) anterior and inferior of the center,
    its lowest point on the diaphragm (within 1 cm). Liver: its top under the right dome (within 2 cm),
    across the midline to the left."""
    heart = anatomy.organs["heart"].vertices_m
    center = heart.mean(axis=0)
    apex = heart[np.argmax(heart[:, 0])]
    assert center[0] > 0.01 and apex[1] < center[1] and apex[2] > center[2]
    d = anatomy.organs["diaphragm"].vertices_m
    low = heart[np.argmin(heart[:, 1])]
    under = d[np.linalg.norm(d[:, [0, 2]] - low[[0, 2]], axis=1) < 0.01]
    assert 0.0 < low[1] - under[:, 1].max() < 0.01
    liver = anatomy.organs["liver"].vertices_m
    right_dome = d[d[:, 0] < 0, 1].max()
    assert right_dome - 0.02 < liver[liver[:, 0] < 0, 1].max() < right_dome
    assert liver[:, 0].max() > 0.02


def test_tumor_that_does_not_fit_is_a_clear_error():
    with pytest.raises(ScenarioError, match="reaches outside the right lung"):
        build_anatomy(PhantomConfig(), TumorConfig(radius_mm=30.0, offset_mm=(-40.0, 0.0, 0.0)), np.random.default_rng(0))


def test_tumor_fit_is_tested_on_the_lung_mesh():
    """A 10 mm tumor pushed 40 mm medially from the right upper lobe's center lies within the
    ellipsoid inscribed in the lung's bounding box (3 mm margin), but in the mediastinum: the mesh
    test refuses it."""
    anatomy = build_anatomy(PhantomConfig(), TumorConfig(lobe="right_upper"), np.random.default_rng(0))
    lung = anatomy.lungs["lung_right"]
    tumor = TumorConfig(lobe="right_upper", radius_mm=10.0, offset_mm=(40.0, 0.0, 0.0))
    moved = anatomy.tumor_body.vertices_m * (10.0 / 12.0) + anatomy.tumor_center_m + np.array(tumor.offset_mm) / 1000
    assert np.all((((moved - lung.center_m) / (lung.semi_axes_m - 0.003)) ** 2).sum(axis=1) <= 1.0)
    with pytest.raises(ScenarioError, match="reaches outside the right lung"):
        build_anatomy(PhantomConfig(), tumor, np.random.default_rng(0))


def test_tets_and_embedding(phantom):
    tet = phantom.tet
    a, b, c, d = (tet.nodes_m[tet.tets[:, i]] for i in range(4))
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) > 0)
    for name, emb in phantom._embeddings.items():
        assert np.allclose(emb.weights.sum(axis=1), 1.0, atol=1e-12)
        assert emb.weights.min() > -1e-9  # every carried point lies inside its tet
        assert np.allclose(emb.apply(tet.nodes_m), phantom.anatomy.organs[name].vertices_m, atol=1e-12), name
    assert np.all(tet.nodes_m[tet.pinned, 2] == 0.0)  # pinned nodes are those on the bed


def test_state_is_ground_truth(phantom):
    rest = phantom.state_at(0.0)
    assert np.allclose(rest.tumor_center_m, 0.0, atol=1e-12)  # the isocenter is the tumor's rest center
    state = phantom.state_at(2.0)  # end-inhale of the first breath
    tumor = trimesh.Trimesh(state.organs["tumor"].vertices_m, state.organs["tumor"].faces, process=False)
    assert np.allclose(tumor.center_mass, state.tumor_center_m, atol=1e-9)  # center = mass center as moved
    R = state.tumor_world_from_body[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert state.tumor_center_m[1] < -0.010  # inhalation moves the tumor caudally (15 mm SI scenario)
    skin = state.skin.vertices_m
    bed_z = -phantom.bed_shift_m[2]
    bottom = rest.skin.vertices_m[:, 2] <= bed_z + 1e-9
    assert np.allclose(skin[bottom, 2], bed_z, atol=1e-9)  # the back stays on the bed (pinned layer)
    for name, mesh in state.organs.items():
        assert np.all(np.isfinite(mesh.vertices_m)), name
    assert state.marker_centers_m.shape == (2, 3)
    assert not any(w.number for w in phantom.data.warning)
    assert state.phase == 1 and phantom.state_at(2.1).phase == -1  # end-inhale at 2 s, then exhaling


def test_time_only_moves_forward(phantom):
    phantom.state_at(3.0)
    with pytest.raises(ValueError, match="time only moves forward"):
        phantom.state_at(1.0)


def test_interpolated_state_between_steps():
    sc = parse_scenario({"scenario": {"duration_s": 2.0}})
    a, b = (Phantom(sc, np.random.default_rng(0)) for _ in range(2))
    dt = sc.phantom.timestep_s
    lo, hi = a.state_at(50 * dt).tumor_center_m, a.state_at(51 * dt).tumor_center_m
    mid = b.state_at(50.5 * dt).tumor_center_m
    assert np.allclose(mid, (lo + hi) / 2, atol=1e-12)


def test_deterministic_for_its_seed():
    sc = parse_scenario({"scenario": {"duration_s": 2.0}, "breathing": {"model": "irregular", "period_cv": 0.2}})
    first, second, other = (Phantom(sc, np.random.default_rng(seed)).state_at(1.0).tumor_center_m for seed in (3, 3, 4))
    assert np.array_equal(first, second)
    assert not np.allclose(first, other)  # another seed draws another first breath


def test_drive_beyond_its_stable_step_diverges_with_a_clear_error():
    """The drive is explicit (semi-implicit Euler on x'' = -w^2 x - 2w x'), stable only for
    w dt <= 2 (sqrt 2 - 1) = 0.83; 30 Hz at 20 ms is w dt = 3.8, so the first step of the
    calibration's static solve (mode held at 1 from rest) already leaves the 15 cm bound, on
    any MuJoCo: the force is twin's, not MuJoCo's elasticity."""
    sc = parse_scenario({"scenario": {"duration_s": 1.0}, "phantom": {"drive_hz": 30.0, "timestep_s": 0.02}})
    assert 2 * np.pi * 30.0 * 0.02 > 4 * DRIVE_STABLE_W_DT
    with pytest.raises(SimulationError) as info:
        Phantom(sc, np.random.default_rng(0))
    message = str(info.value)
    assert "\n" not in message
    assert re.match(r"simulation diverged at t = 0\.020 s of the drive calibration's static solve "
                    r"\(non-finite or runaway node positions\); likely phantom\.drive_hz = 30\.0 too high for "
                    r"phantom\.timestep_s = 0\.02", message), message


def test_a_nan_in_the_state_is_reported_at_the_step_that_met_it():
    """A NaN velocity put into MuJoCo's live data (Phantom.data) mid-run: MuJoCo warns and resets
    its data, time included; the error names the step's own time and the warning."""
    phantom = Phantom(parse_scenario({"scenario": {"duration_s": 1.0}, "phantom": {"resolution": "coarse"}}),
                      np.random.default_rng(0))
    dt = phantom.scenario.phantom.timestep_s
    phantom.state_at(0.5)
    phantom.data.qvel[phantom._free_dofs[0]] = np.nan
    with pytest.raises(SimulationError) as info:
        phantom.state_at(0.6)
    message = str(info.value)
    assert message.startswith(f"simulation diverged at t = {0.5 + dt:.3f} s (mjWARN_BADQVEL); likely "), message
    assert "phantom.young_kpa = 3.0" in message and "phantom.timestep_s = 0.01" in message


def test_mujoco_model_is_the_configured_flex(phantom):
    m, ph = phantom.model, phantom.scenario.phantom
    assert m.nflex == 1 and m.flex_dim[0] == 3 and m.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    assert m.flex_vertnum[0] == len(phantom.tet.nodes_m) and m.flex_elemnum[0] == len(phantom.tet.tets)
    # Mass: tissue density times the tet volume (equal shares per node), as in the MJCF.
    free_mass = m.body_mass[m.flex_vertbodyid[~phantom.tet.pinned]].sum()
    total = ph.density_kg_m3 * phantom.tet.volume_m3()
    assert free_mass == pytest.approx(total * (~phantom.tet.pinned).mean(), rel=1e-6)


def test_anatomy_is_built_once_per_configs_and_stream():
    """The same configs and rng state give the same (read-only) meshes, once built, and leave the
    rng where the build left it; another stream draws another tumor."""
    cfg, tumor = PhantomConfig(resolution="coarse", lung_trees=False), TumorConfig(shape="polytope")
    first_rng, second_rng = np.random.default_rng(5), np.random.default_rng(5)
    first = build_anatomy(cfg, tumor, first_rng)
    second = build_anatomy(cfg, tumor, second_rng)
    assert second.organs["tumor"].vertices_m is first.organs["tumor"].vertices_m
    assert second_rng.bit_generator.state == first_rng.bit_generator.state != np.random.default_rng(5).bit_generator.state
    assert first_rng.random() == second_rng.random()
    with pytest.raises(ValueError, match="read-only"):
        first.organs["skin"].vertices_m[0, 0] = 1.0
    other = build_anatomy(cfg, tumor, np.random.default_rng(6))
    assert not np.array_equal(other.organs["tumor"].vertices_m, first.organs["tumor"].vertices_m)


def test_anatomy_with_trees_builds_on_the_one_without(monkeypatch):
    """The anatomy with lung trees is the one without them (the same mesh objects: built once, as
    a run's motion check and its phantom ask for both) plus the trees, placed before the tumor,
    and both leave the rng in the same state (the trees draw nothing). Built here, not loaded:
    nothing in the process or on disk."""
    from twin.phantom import anatomy, kept

    monkeypatch.setattr(anatomy, "_BUILT", OrderedDict())
    monkeypatch.setenv(kept.CACHE_DIR_ENV, "off")
    bare_rng, full_rng = np.random.default_rng(0), np.random.default_rng(0)
    bare = build_anatomy(PhantomConfig(lung_trees=False), TumorConfig(), bare_rng)
    full = build_anatomy(PhantomConfig(), TumorConfig(), full_rng)
    trees = [name for name in full.organs if name not in bare.organs]
    assert trees and all(name.split("_")[0] in ("airways", "arteries", "veins") for name in trees), trees
    assert list(full.organs) == [n for n in bare.organs if n != "tumor"] + trees + ["tumor"]
    assert all(full.organs[name] is mesh for name, mesh in bare.organs.items())
    assert full_rng.bit_generator.state == bare_rng.bit_generator.state

def test_anatomy_is_kept_on_disk_for_later_processes(monkeypatch, tmp_path):
    """A build is written to the cache folder and loaded by a later process (here: the same one
    with its in-memory cache emptied and the builder broken) with the same meshes and rng state;
    an unreadable file is rebuilt, and another config is another file."""
    from twin.phantom import anatomy, kept

    cfg, tumor = PhantomConfig(resolution="coarse", lung_trees=False), TumorConfig(shape="polytope")
    monkeypatch.setenv(kept.CACHE_DIR_ENV, str(tmp_path))
    monkeypatch.setattr(anatomy, "_BUILT", OrderedDict())
    built_rng = np.random.default_rng(11)
    built = build_anatomy(cfg, tumor, built_rng)
    kept = list((tmp_path / "anatomy").glob("*.pickle"))
    assert len(kept) == 1

    real_build = anatomy._build_anatomy
    monkeypatch.setattr(anatomy, "_BUILT", OrderedDict())
    monkeypatch.setattr(anatomy, "_build_anatomy", lambda *a: pytest.fail("rebuilt instead of loaded"))
    loaded_rng = np.random.default_rng(11)
    loaded = build_anatomy(cfg, tumor, loaded_rng)
    assert list(loaded.organs) == list(built.organs)
    assert all(np.array_equal(loaded.organs[n].vertices_m, m.vertices_m) and np.array_equal(loaded.organs[n].faces, m.faces)
               for n, m in built.organs.items())
    assert loaded_rng.bit_generator.state == built_rng.bit_generator.state
    with pytest.raises(ValueError, match="read-only"):
        loaded.organs["skin"].vertices_m[0, 0] = 1.0

    kept[0].write_bytes(b"not a pickle")
    monkeypatch.setattr(anatomy, "_BUILT", OrderedDict())
    monkeypatch.setattr(anatomy, "_build_anatomy", real_build)
    rebuilt = build_anatomy(cfg, tumor, np.random.default_rng(11))
    assert np.array_equal(rebuilt.organs["tumor"].vertices_m, built.organs["tumor"].vertices_m)
    build_anatomy(cfg, tumor, np.random.default_rng(12))
    assert len(list((tmp_path / "anatomy").glob("*.pickle"))) == 2
    monkeypatch.setattr(anatomy, "ANATOMIES_KEPT", 2)   # the least recently used go beyond the bound
    os.utime(kept[0], (1.0, 1.0))
    build_anatomy(cfg, tumor, np.random.default_rng(13))
    assert len(list((tmp_path / "anatomy").glob("*.pickle"))) == 2 and not kept[0].exists()


def test_the_drive_calibration_is_kept_on_disk_for_later_processes(monkeypatch, tmp_path):
    """A phantom's drive calibration (360 mj_steps) is written to the cache folder and loaded by a
    later build (here with the calibration broken) with the same field and the same states bit for
    bit; a phantom that differs in anything the calibration reads (the drive's rate here) is
    calibrated again, and with the cache off nothing is kept."""
    from twin.phantom import kept, sim

    monkeypatch.setenv(kept.CACHE_DIR_ENV, str(tmp_path))
    scenario = parse_scenario({"scenario": {"duration_s": 1.0}, "phantom": {"resolution": "coarse", "lung_trees": False}})
    first = Phantom(scenario, np.random.default_rng(3))
    assert len(list((tmp_path / "calibration").glob("*.pickle"))) == 1
    real = sim.Phantom._calibrate
    monkeypatch.setattr(sim.Phantom, "_calibrate", lambda *a: pytest.fail("calibrated instead of loaded"))
    again = Phantom(scenario, np.random.default_rng(3))
    for name in ("per_abdomen_m", "per_chest_m"):
        assert np.array_equal(getattr(again.field.target, name), getattr(first.field.target, name))
    assert (again.field.abdomen_rise_m, again.field.chest_rise_m) == (first.field.abdomen_rise_m, first.field.chest_rise_m)
    for t in (0.3, 0.7):
        a, b = first.state_at(t), again.state_at(t)
        assert np.array_equal(a.skin.vertices_m, b.skin.vertices_m) and np.array_equal(a.tumor_center_m, b.tumor_center_m)

    calls = []
    monkeypatch.setattr(sim.Phantom, "_calibrate", lambda self, field: calls.append(1) or real(self, field))
    other = scenario.model_copy(update={"phantom": scenario.phantom.model_copy(update={"drive_hz": scenario.phantom.drive_hz * 0.9})})
    Phantom(other, np.random.default_rng(3))
    assert calls == [1] and len(list((tmp_path / "calibration").glob("*.pickle"))) == 2
    monkeypatch.setenv(kept.CACHE_DIR_ENV, "off")
    Phantom(scenario, np.random.default_rng(3))
    assert calls == [1, 1] and len(list((tmp_path / "calibration").glob("*.pickle"))) == 2


def test_the_lung_cuts_are_kept_on_disk_for_later_processes(monkeypatch, tmp_path):
    """A phantom's lung cells (manifold3d cuts of each lung by the tets) are written to the cache
    folder and loaded by a later phantom (here with the cut broken) equal field for field, bit for
    bit; lungs that differ (one lung moved by 1 um) are cut again, and with the cache off nothing
    is kept."""
    import dataclasses

    from twin.phantom import kept, parenchyma
    from twin.phantom.state import Mesh

    monkeypatch.setenv(kept.CACHE_DIR_ENV, str(tmp_path))
    scenario = parse_scenario({"scenario": {"duration_s": 1.0}, "phantom": {"resolution": "coarse", "lung_trees": False}})
    phantom = Phantom(scenario, np.random.default_rng(3))
    lungs = {n: phantom.anatomy.organs[n] for n in ("lung_left", "lung_right")}
    first = parenchyma.cut_lungs(phantom.tet, lungs)
    assert len(list((tmp_path / "lung_cuts").glob("*.pickle"))) == 1
    real = parenchyma.cut_lung
    monkeypatch.setattr(parenchyma, "cut_lung", lambda *a: pytest.fail("cut instead of loaded"))
    again = Phantom(scenario, np.random.default_rng(3)).parenchyma.cells
    assert list(again) == list(first)
    for name in first:
        for field in dataclasses.fields(parenchyma.RestCells):
            a, b = getattr(first[name], field.name), getattr(again[name], field.name)
            assert a.dtype == b.dtype and np.array_equal(a, b), (name, field.name)

    calls = []
    monkeypatch.setattr(parenchyma, "cut_lung", lambda tet, lung: calls.append(1) or real(tet, lung))
    moved = {**lungs, "lung_left": Mesh(lungs["lung_left"].vertices_m + 1e-6, lungs["lung_left"].faces)}
    parenchyma.cut_lungs(phantom.tet, moved)
    assert calls == [1, 1] and len(list((tmp_path / "lung_cuts").glob("*.pickle"))) == 2
    monkeypatch.setenv(kept.CACHE_DIR_ENV, "off")
    parenchyma.cut_lungs(phantom.tet, lungs)
    assert calls == [1, 1, 1, 1] and len(list((tmp_path / "lung_cuts").glob("*.pickle"))) == 2


def test_slerp_matrix_is_scipys_slerp():
    # The phantom's tumor rotation between two physics steps: scipy's Slerp is the independent
    # reference (rotation vector of the relative rotation, scaled). Pairs from nearly equal
    # (1e-9) to far apart, with q1 sometimes given as -q1 (the same rotation: the shorter arc
    # must still be taken); float64 rounding of a product of unit quaternions: 1e-14.
    from scipy.spatial.transform import Rotation, Slerp

    from twin.geometry import slerp_matrix

    rng = np.random.default_rng(5)
    for i in range(300):
        q0 = rng.normal(size=4)
        q0 /= np.linalg.norm(q0)
        q1 = q0 + [1e-9, 1e-4, 0.1, 1.0, 3.0][i % 5] * rng.normal(size=4)
        q1 /= np.linalg.norm(q1)
        if i % 3 == 0:
            q1 = -q1
        w = [0.0, 1.0, rng.uniform()][i % 3 if i % 2 else 2]
        expected = Slerp([0.0, 1.0], Rotation.from_quat(np.stack([q0, q1]), scalar_first=True))(w).as_matrix()
        np.testing.assert_allclose(slerp_matrix(q0, q1, w), expected, rtol=0, atol=1e-14)


def test_embedding_apply_is_numpys_einsum_bit_for_bit():
    # The compiled carrier of every organ's vertices: the reference is the numpy formula it
    # replaced; equal to the bit (tolerance 0), so that runs before and after it agree.
    from twin.phantom.tetmesh import Embedding

    rng = np.random.default_rng(8)
    nodes = rng.normal(size=(3000, 3))
    weights = rng.random((5000, 4))
    embedding = Embedding(tet_nodes=rng.integers(0, len(nodes), (5000, 4)), weights=weights / weights.sum(1, keepdims=True))
    expected = np.einsum("pk,pkj->pj", embedding.weights, nodes[embedding.tet_nodes])
    assert np.array_equal(embedding.apply(nodes), expected)
    assert np.array_equal(embedding.apply(nodes.astype(np.float32)),
                          np.einsum("pk,pkj->pj", embedding.weights, nodes.astype(np.float32)[embedding.tet_nodes]))


def test_embedding_finds_each_points_tet_and_reproduces_the_point():
    # twin.phantom.tetmesh.embed on a box's tets: each point's tet is one of its cube's five and
    # holds it (barycentric weights >= 0 up to rounding, summing to 1), and the weights give the
    # point back from the tet's corners (to rounding: 1e-13 m at 0.1 m). Any other of the five
    # tets has a weight below -1e-12 for a point inside the cube but not on a shared face.
    from twin.phantom.tetmesh import build_tetmesh, embed

    bounds = np.array([[-0.1, -0.1, 0.0], [0.1, 0.1, 0.1]])
    mesh = build_tetmesh(lambda p: np.all(np.abs(p[:, :2]) <= 0.1, axis=1) & (p[:, 2] <= 0.1), bounds, 0.05,
                         np.zeros((0, 3)))
    rng = np.random.default_rng(5)
    points = rng.uniform(bounds[0] + 1e-4, bounds[1] - 1e-4, (2000, 3))
    points[:10] = mesh.nodes_m[rng.integers(0, len(mesh.nodes_m), 10)].clip(bounds[0] + 1e-4, bounds[1] - 1e-4)
    e = embed(mesh, points)
    assert e.tet_nodes.shape == (2000, 4) and e.tet_nodes.dtype == np.int64
    assert e.weights.min() >= -1e-12 and np.allclose(e.weights.sum(axis=1), 1.0, atol=1e-12)
    back = np.einsum("nk,nkd->nd", e.weights, mesh.nodes_m[e.tet_nodes])
    assert np.abs(back - points).max() < 1e-13
    cells = np.floor((points - mesh.origin_m) / mesh.spacing_m).astype(int)
    for n in range(0, 2000, 97):  # the tet is among its cube's five
        five = mesh.tets[mesh.tet_of_cell[tuple(cells[n])]]
        assert any(sorted(t) == sorted(e.tet_nodes[n]) for t in five.tolist())
    assert embed(mesh, np.zeros((0, 3))).weights.shape == (0, 4)
