"""The surface pipeline end to end on twin runs, scored against the exact tumor motion,
and its behaviour on bad input (issue 5's thresholds)."""

import json

import numpy as np
import pytest

from twin.config import load_scenario
from twin.run import PipelineError, run_scenario, simulate
from twin.surface import SurfaceParams
from twin.surface.cloud import CloudScene, DepthFrame
from twin.surface.pipeline import FrontEndParams, SurfaceFrontEnd, estimate_tumor, frames_from_obs, resample
from twin.surface.voxel import SurfaceInputError
from conftest import ROOT
from rrd import read_rrd


def _run(tmp_path_factory, scene, seconds, rerun="none", **overrides):
    scenario = load_scenario(ROOT / "scenes" / f"{scene}.toml", {"scenario.duration_s": seconds, **overrides})
    scenario = scenario.model_copy(update={"xray": None, "tracking": None})  # not needed here
    out = tmp_path_factory.mktemp(scene)
    run_scenario(scenario, out, rerun=rerun)
    return out, json.loads((out / "metrics.json").read_text())["surface"], dict(np.load(out / "estimates.npz"))


@pytest.fixture(scope="module")
def regular(tmp_path_factory):
    return _run(tmp_path_factory, "regular", 20.0, rerun="save", **{"surface.check_every_s": 10.0})


@pytest.mark.slow
def test_regular_scene_one_lle_dimension_tracks_the_tumor_as_well_as_the_best_marker(regular):
    _, surface, _ = regular
    dims = np.array(surface["pearson_lle_dims"])
    used = surface["lle_dimension_used"] - 1
    # the paper's Table 1: one dimension above 0.9 (0.905-0.949), the others below 0.5
    assert dims[used] > 0.9 and np.delete(dims, used).max() < 0.5, dims
    # an estimate within a tenth of the 15 mm excursion, on frames the model was not fitted on
    assert surface["rmse_feature_mm"] < 1.5
    # The paper's feature beat its marker (Tables 2-3). On the twin the best of its markers
    # (0.25 mm NDI noise) and the voxel feature (Kinect noise, 5 mm voxels) come out level:
    # at 20 s the feature is ahead, at 60 s the marker (experiments/results/surface). Held
    # here: level within a factor 1.5 in error and 0.01 in |r|.
    assert surface["rmse_feature_mm"] < 1.5 * surface["rmse_marker_mm"], surface
    assert surface["pearson_feature"] > surface["pearson_marker"] - 0.01, surface
    assert surface["frames"] == 600 and surface["frames_failed"] == 0 and surface["frame_sets_dropped"] == 0


@pytest.mark.slow
def test_fast_path_reproduces_the_faithful_voxels_on_the_run(regular):
    _, surface, _ = regular
    assert surface["voxel_iou_checks"] == 2
    assert surface["voxel_iou_fast_vs_faithful"] >= 0.98   # the bound


@pytest.mark.slow
def test_estimates_follow_the_contract(regular):
    out, surface, est = regular
    T = surface["frames"]
    assert est["surface_t_s"].shape == (T,) and np.all(np.diff(est["surface_t_s"]) > 0)
    assert est["surface_features"].shape == (T, 2 + surface["lle_d"])   # eq. 4: V, S, psi_1..psi_d
    for key in ("surface_tumor_center_m", "marker_tumor_center_m"):
        assert est[key].shape == (T, 3)
    assert np.all(np.isfinite(est["surface_tumor_center_m"]))
    assert est["surface_is_test"].dtype == bool and est["surface_is_test"].sum() == surface["frames_test"] == T // 2
    back = read_rrd(out / "recording.rrd")
    assert {"plots/surface/volume_l", "plots/tumor/si_mm_surface", "world/surface/voxels"} <= back.paths()


@pytest.mark.slow
@pytest.mark.xdist_group("surface_hysteresis")  # its own run: may go beside the regular run's tests
def test_two_phase_model_beats_a_single_polynomial_with_hysteresis(tmp_path_factory):
    # At 15 Hz (half the Kinect rate, half the cost): 300 frame sets over five breaths, still
    # 75 per breath for eq. 5's two branches; the comparison needs the loop, not the rate.
    _, surface, _ = _run(tmp_path_factory, "hysteresis", 20.0, **{"surface.check_every_s": 0.0,
                                                                   "kinect.rate_hz": 15.0, "surface.rate_hz": 15.0})
    assert surface["frames"] == 300 and surface["frames_failed"] == 0, surface
    assert surface["rmse_feature_mm"] < surface["rmse_feature_single_mm"], surface


def test_a_run_too_short_for_the_model_keeps_everything_else(tmp_path):
    scenario = load_scenario(ROOT / "scenes" / "regular.toml", {"scenario.duration_s": 1.0, "surface.check_every_s": 0.0})
    scenario = scenario.model_copy(update={"xray": None, "tracking": None})
    with pytest.raises(PipelineError, match="surface: "):
        run_scenario(scenario, tmp_path, rerun="none")
    assert (tmp_path / "status").read_text().startswith("error: surface: ")
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert "error" in metrics["surface"] and metrics["gt"]["tumor_si_mm"] > 0   # nothing else lost
    assert (tmp_path / "gt.npz").is_file()


K = np.array([[365.0, 0.0, 256.0], [0.0, 365.0, 212.0], [0.0, 0.0, 1.0]])


def _scene():
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[:, :3, :3] = np.diag([1.0, -1.0, -1.0])   # looking down from 1 m over the couch
    poses[:, 2, 3] = 1.0
    return CloudScene(world_from_cam=poses, K=K, bed_shift_m=np.zeros(3))


def test_front_end_records_failed_frame_sets_and_goes_on():
    front = SurfaceFrontEnd(_scene(), FrontEndParams())
    empty = np.zeros((424, 512), np.float32)
    couch = np.full((424, 512), 0.95, np.float32)              # the couch 5 cm over z = 0, blue
    blue = np.tile(np.array([40, 62, 112], np.uint8), (424, 512, 1))
    for k, (depth, color) in enumerate([(empty, blue), (couch, blue)]):
        for camera in (0, 1):
            front.push(DepthFrame(t_s=k / 30 + camera * 0.004, camera=camera, depth_m=depth, color=color))
    front.finish()
    assert front.grids == [] and len(front.failed) == 2
    assert "no valid depth" in front.failed[0][1] and "segmentation left no point" in front.failed[1][1]


def test_a_sequence_too_short_for_lle_is_a_clear_error():
    params = SurfaceParams.from_config(load_scenario(ROOT / "scenes" / "regular.toml").surface)
    with pytest.raises(SurfaceInputError, match="LLE with K = 30 neighbours needs at least 32"):
        estimate_tumor(np.arange(10) / 30.0, [None] * 10, np.arange(10) / 30.0, np.zeros((10, 3)), params)


def test_the_pipeline_rerun_offline_from_saved_frames_gives_the_same_voxels():
    # The fast front end is what the run streams and offline reruns (no faithful cross-check).
    scenario = load_scenario(ROOT / "scenes" / "regular.toml", {"scenario.duration_s": 1.0, "surface.check_every_s": 0.0})
    sim = simulate(scenario.model_copy(update={"xray": None, "tracking": None}), keep_kinect_frames=True)
    obs = sim.sensors["kinect"].arrays()
    scene = CloudScene(world_from_cam=obs["world_from_cam_est"], K=obs["K"], bed_shift_m=sim.surface.scene.bed_shift_m)
    offline = SurfaceFrontEnd(scene, sim.surface.params)
    for frame in frames_from_obs(obs):
        offline.push(frame)
    offline.finish()
    assert len(offline.grids) == len(sim.surface.grids) == 30
    assert offline.t_s == sim.surface.t_s
    assert all(np.array_equal(a.index_min, b.index_min) and np.array_equal(a.occupancy, b.occupancy)
               for a, b in zip(offline.grids, sim.surface.grids))


def test_resample_never_extrapolates_and_propagates_gaps():
    t = np.array([0.0, 1.0, 2.0])
    v = np.array([[0.0], [np.nan], [2.0]])
    out = resample(t, v, np.array([0.5, 2.0, 2.5, -0.1]))
    assert np.isnan(out[0, 0]) and out[1, 0] == 2.0 and np.isnan(out[2, 0]) and np.isnan(out[3, 0])
