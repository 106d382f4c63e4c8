"""`twin run`: the run folder contract, the recording, and bad input (real runs, real Rerun)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from twin.cli import app
from twin.config import VizConfig
from twin.groundtruth import GT_ARRAYS, load_gt
from conftest import ROOT
from rrd import _vec3, blob, blueprint_view_names, read_rrd

runner = CliRunner()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    # The default scene without its surface pipeline, which needs more than a breath (2 s is
    # half of one; tests/test_surface_pipeline.py runs it).
    folder = tmp_path_factory.mktemp("run")
    scene = folder / "regular.toml"
    text = (ROOT / "scenes" / "regular.toml").read_text()
    scene.write_text(text[:text.index("[surface]")])
    out = folder / "regular"
    result = runner.invoke(app, ["run", str(scene), "--out", str(out), "--duration", "2", "--save-obs"])
    assert result.exit_code == 0, result.output
    assert result.stdout.count("\n") == 1 and "regular: 2.0 s simulated" in result.stdout  # one-line summary (progress lines go to stderr)
    return out


def test_run_folder_contract(run_dir):
    names = {p.name for p in run_dir.iterdir()}
    assert {"scenario.toml", "metrics.json", "gt.npz", "estimates.npz", "recording.rrd", "status"} <= names
    assert (run_dir / "status").read_text() == "ok\n"
    gt = load_gt(run_dir / "gt.npz")
    assert set(GT_ARRAYS) <= set(gt)
    T, V = len(gt["t_s"]), len(gt["skin_region"])
    assert T == 101 and gt["t_s"][1] == pytest.approx(0.02)  # 2 s at gt_rate_hz = 50
    assert gt["tumor_center_m"].shape == (T, 3) and gt["tumor_world_from_body"].shape == (T, 4, 4)
    assert gt["skin_vertices_m"].shape == (T, V, 3) and gt["skin_vertices_m"].dtype == np.float32
    assert gt["marker_centers_m"].shape == (T, 2, 3) and gt["marker_centers_m"].dtype == np.float32
    assert gt["skin_faces"].max() == V - 1 and set(np.unique(gt["phase"])) <= {-1, 1}
    assert np.allclose(gt["tumor_world_from_body"][:, :3, 3], gt["tumor_center_m"])
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert {"tumor_si_mm", "tumor_ap_mm", "tumor_lr_mm", "hysteresis_mm", "chest_rise_mm",
            "abdomen_rise_mm", "period_s"} <= set(metrics["gt"])
    # 2 s is half a breath (end-exhale -> end-inhale): the SI excursion is the full 15 mm.
    assert metrics["gt"]["tumor_si_mm"] == pytest.approx(15.0, rel=0.10)
    assert metrics["run"]["machine"]["cpus"] >= 1


def test_recording_holds_every_frame(run_dir):
    back = read_rrd(run_dir / "recording.rrd")
    assert {"world/phantom/skin", "world/phantom/tumor", "world/tumor/center", "plots/tumor/si_mm"} <= back.paths()
    si = back.per_frame("plots/tumor/si_mm", "Scalars:scalars")
    gt = load_gt(run_dir / "gt.npz")
    expected_mm = (gt["tumor_center_m"][:, 1] - gt["tumor_center_m"][0, 1]) * 1e3
    assert sorted(si) == list(range(len(gt["t_s"])))
    assert np.allclose([si[k].as_py()[0] for k in sorted(si)], expected_mm, atol=1e-9)
    # Every plot of the ground truth holds every frame (they go in batches: 101 frames, the last one alone).
    center_mm = (gt["tumor_center_m"] - gt["tumor_center_m"][0]) * 1e3
    for path, expected in (("plots/tumor/ap_mm", center_mm[:, 2]), ("plots/tumor/lr_mm", center_mm[:, 0]),
                           ("plots/drivers/abdomen", gt["driver_abdomen"]), ("plots/drivers/chest", gt["driver_chest"]),
                           ("plots/phase", gt["phase"])):
        cells = back.per_frame(path, "Scalars:scalars")
        assert sorted(cells) == list(range(len(gt["t_s"]))), path
        assert np.allclose([cells[k].as_py()[0] for k in sorted(cells)], expected, atol=1e-9), path
    sim_time = back.per_frame("plots/tumor/si_mm", "Scalars:scalars", "sim_time")
    assert np.allclose(sorted(sim_time), gt["t_s"] * 1e9, atol=1.0)   # each frame also at its time (ns)
    # The resolved scenario rides along as recording properties (sweeps tell runs apart by them).
    assert back.static_cell("__properties/scenario", "breathing.tumor_si_mm").as_py() == [15.0]
    assert back.static_cell("__properties/scenario", "scenario.duration_s").as_py() == [2.0]


def test_bad_scenario_exits_2_with_one_line_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[breathing]\nperiod_s = 0.1\n")
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(bad), "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    assert "breathing.period_s = 0.1" in result.output
    assert not out.exists()


def test_diverging_run_is_reported_not_finished(tmp_path):
    # The explicit drive at w dt = 3.8, beyond its stable 0.83 (tests/test_phantom.py): diverges
    # at the first step on every MuJoCo.
    scene = tmp_path / "unstable.toml"
    scene.write_text("[scenario]\nduration_s = 1.0\n[phantom]\ndrive_hz = 30.0\ntimestep_s = 0.02\n")
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(scene), "--out", str(out), "--rerun", "none"])
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
    status = (out / "status").read_text()
    assert status.startswith("error: simulation diverged at t = 0.020 s"), status
    assert "phantom.drive_hz = 30.0 too high for phantom.timestep_s = 0.02" in status
    assert "phantom.drive_hz = 30.0" in result.output
    assert not (out / "metrics.json").exists()


def test_rerun_mode_is_checked(tmp_path):
    result = runner.invoke(app, ["run", str(ROOT / "scenes" / "regular.toml"), "--rerun", "maybe"])
    assert result.exit_code == 2 and "allowed save, spawn, connect, none" in result.output


def test_xray_observations_agree_with_ground_truth(run_dir):
    xray = dict(np.load(run_dir / "obs" / "xray.npz"))
    gt = load_gt(run_dir / "gt.npz")
    T = len(xray["t_s"])
    assert T == 11 and xray["images"].shape == (T, 2, 512, 512) and xray["images"].dtype == np.uint8  # 5 Hz, 2 s
    assert xray["P"].shape == (2, 3, 4) and xray["source_m"].shape == (2, 3)
    # The pairs are taken at GT timestamps here (5 Hz divides 50 Hz): the recorded GT
    # center projected through P must be the recorded projected center, to rounding.
    at = np.searchsorted(gt["t_s"], xray["t_s"] - 1e-9)
    assert np.allclose(gt["t_s"][at], xray["t_s"], atol=1e-9)
    homogeneous = np.c_[gt["tumor_center_m"][at], np.ones(T)]
    for view in range(2):
        uvw = homogeneous @ xray["P"][view].T
        assert np.allclose(uvw[:, :2] / uvw[:, 2:], xray["gt_uv_px"][:, view], atol=1e-6)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert {k: metrics["xray"][k] for k in ("frames", "rate_hz", "flags")} == {"frames": T, "rate_hz": 5.0, "flags": []}
    assert np.allclose(xray["gt_center_m"], gt["tumor_center_m"][at])


TRACKING_BOUND_PX = {"2dr-layered": 2.0, "3dr-layered": 2.0, "template": 6.0}
"""Mean 3D error bounds on the 2 s default run, px at the isocenter (0.52 mm at 512). 2DR and
3DR: about twice the paper's means (Table 1: 1.05 and 1.16 px); the geometry is exact on the
twin, so what is left is the regression's own error. The NCC template follows the ribs as well
as the tumor: 6 px, under what standing still scores. A tracker standing still scores over 7 px
here (asserted below), so each bound tells tracking from standing still."""


def test_tracking_estimates_are_scored_against_truth(run_dir):
    estimates = dict(np.load(run_dir / "estimates.npz"))
    xray = dict(np.load(run_dir / "obs" / "xray.npz"))
    gt = load_gt(run_dir / "gt.npz")
    metrics = json.loads((run_dir / "metrics.json").read_text())["xray"]
    T = len(xray["t_s"])
    px_m = 0.4 / 512 * 1000 / 1500  # 400 mm panel, 512 px, SAD/SDD = 2/3 (scenes/regular.toml)
    assert metrics["px_at_isocenter_mm"] == pytest.approx(px_m * 1e3)
    # The truth straight from gt.npz, not the sensor's copy: the pairs fall on GT samples
    # (5 Hz divides 50 Hz).
    at = np.searchsorted(gt["t_s"], xray["t_s"] - 1e-9)
    assert np.allclose(gt["t_s"][at], xray["t_s"], atol=1e-12)
    truth_m = gt["tumor_center_m"][at]
    still_px = np.linalg.norm(truth_m[1:] - truth_m[0], axis=1).mean() / px_m
    assert still_px > 7.0, still_px
    for method, bound_px in TRACKING_BOUND_PX.items():
        center, lost = estimates[f"xray_{method}_center_m"], estimates[f"xray_{method}_lost"]
        assert center.shape == (T, 3) and estimates[f"xray_{method}_uv_px"].shape == (T, 2, 2)
        assert np.allclose(center[0], truth_m[0])  # frame 0: the given position
        scored = ~lost
        scored[0] = False
        err_px = np.linalg.norm(center - truth_m, axis=1)[scored] / px_m
        m = metrics[method]
        assert m["err3d_px_mean"] == pytest.approx(err_px.mean()) and m["failure_rate"] == pytest.approx(lost[1:].mean())
        assert lost[1:].mean() <= 0.2, (method, lost)  # most frames scored, not dropped as lost
        assert err_px.mean() < bound_px < still_px, (method, err_px.mean())


def test_recording_holds_the_xray_views(run_dir):
    back = read_rrd(run_dir / "recording.rrd")
    for view in ("ap", "lateral"):
        assert {f"world/xray/{view}", f"world/xray/{view}/image", f"world/xray/{view}/image/gt_center",
                f"world/xray_rig/{view}/detector"} <= back.paths()
    xray = np.load(run_dir / "obs" / "xray.npz")
    logged = {}
    for batch in back.temporal["world/xray/ap/image/gt_center"]:
        for row, frame in enumerate(batch.column("xray_frame").to_numpy()):
            logged[int(frame)] = batch.column("Points2D:positions")[row].values.flatten().to_numpy()
    assert sorted(logged) == list(range(len(xray["t_s"])))
    assert np.allclose(np.array([logged[k] for k in sorted(logged)]), xray["gt_uv_px"][:, 0], atol=1e-4)


def test_kinect_and_marker_observations(run_dir):
    kinect = dict(np.load(run_dir / "obs" / "kinect.npz"))
    markers = dict(np.load(run_dir / "obs" / "markers.npz"))
    C, T = kinect["t_s"].shape
    assert C == 2 and kinect["depth_m"].shape == (C, T, 424, 512) and kinect["depth_m"].dtype == np.float32
    assert kinect["color"].shape == (C, T, 424, 512, 3) and kinect["color"].dtype == np.uint8
    assert abs(T - 2.0 * 30) <= 2  # 30 Hz for 2 s, each unit on its own clock
    assert np.allclose(kinect["K"], [[365.5, 0, 254.9], [0, 365.5, 205.4], [0, 0, 1]])
    assert np.all(np.diff(kinect["t_s"], axis=1) > 0)
    valid = kinect["depth_m"][kinect["depth_m"] > 0]
    assert valid.min() >= 0.5 and valid.max() <= 4.5  # the device's range
    assert markers["centers_tracker_m"].shape == (len(markers["t_s"]), 2, 3) and abs(len(markers["t_s"]) - 121) <= 1
    calibration = json.loads((run_dir / "metrics.json").read_text())["calibration"]
    # The bounds with noise on: plate calibration < 1 deg and 5 mm, cross-calibration < 4 mm.
    assert calibration["kinect_ok"] == [True, True]
    assert max(calibration["kinect_rot_err_deg"]) < 1.0 and max(calibration["kinect_trans_err_mm"]) < 5.0
    assert calibration["ndi_ok"] and calibration["ndi_err_max_mm"] < 4.0
    back = read_rrd(run_dir / "recording.rrd")
    assert {"world/kinect/0/image/depth", "world/kinect/1/image/color", "world/kinect/0/points"} <= back.paths()


def test_a_bad_trace_file_exits_2_before_any_run_folder(tmp_path):
    secret = "root:x:0:0:root:/root:/bin/bash"
    (tmp_path / "passwd").write_text(secret + "\n" + secret + "\n")
    scene = tmp_path / "trace.toml"
    scene.write_text('[breathing]\nmodel = "trace"\ntrace_file = "passwd"\n')
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(scene), "--out", str(out)])
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "the first line is not the header 'time_s,value'" in result.output and secret not in result.output
    assert not out.exists()


def test_an_infeasible_loop_exits_2_before_any_run_folder(tmp_path):
    """A loop as wide as the AP motion needs breaths symmetric in time; a trace of fast inhales
    and slow exhales gives 10 % less. Known only from the trace, so checked by the runner
    before the run folder is made."""
    t = np.arange(0.0, 40.0, 0.04)
    u = (t % 4.0) / 4.0
    value = np.where(u < 0.15, u / 0.15, (1.0 - u) / 0.85) ** 1.5  # inhale in 0.6 s, exhale in 3.4 s
    (tmp_path / "fast_inhale.csv").write_text("time_s,value\n" + "".join(f"{a:.2f},{b:.4f}\n" for a, b in zip(t, value)))
    scene = tmp_path / "trace.toml"
    scene.write_text('[breathing]\nmodel = "trace"\ntrace_file = "fast_inhale.csv"\ntumor_ap_mm = 3.0\nhysteresis_mm = 3.0\n')
    out = tmp_path / "out"
    result = runner.invoke(app, ["run", str(scene), "--out", str(out)])
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert re.search(r"hysteresis_mm = 3.0 needs tumor_ap_mm >= 3\.[1-9]\d with these breaths \(not symmetric in time\); "
                     r"raise tumor_ap_mm or lower hysteresis_mm$", result.output.strip()), result.output
    assert not out.exists()


def _first_at_each_tick(t_s: np.ndarray, rate_hz: float) -> list[int]:
    """Indices of the samples a bounded-rate stream keeps: the first at or after each multiple
    of 1 / rate_hz (twin.config.VizConfig), written out independently of twin.viz.RateGate."""
    ticks = np.arange(0.0, t_s[-1] + 1e-9, 1.0 / rate_hz)
    return sorted({int(np.flatnonzero(t_s >= tick - 1e-9)[0]) for tick in ticks})


def test_recording_has_every_view_compressed_at_bounded_rates(run_dir, tmp_path):
    """Each view of the default blueprint has its stream, at the [viz] rate, compressed as
    documented, and decodes back to the observation it was logged from."""
    viz = VizConfig()
    rrd = run_dir / "recording.rrd"
    # The default run's budget, 25 MB per 20 s (issue 16), for this run's 2 s, plus what is logged
    # once whatever the length: the meshes' topology and normals (0.92 MB decoded in the 20 s run,
    # experiments/results/recording_size.json, the thorax anatomy's 51k faces) and the first
    # sample of every bounded stream (each is kept at t = 0).
    assert rrd.stat().st_size <= 25e6 * 2.0 / 20.0 + 1.0e6
    # Rerun's own check (the CLI of the venv: the recording loads and its archetypes are valid);
    # the CLI's analytics config and state go to tmp_path, not the user's home.
    env = {**os.environ, **{k: str(tmp_path) for k in ("HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME")}}
    verify = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(rrd)],
                            capture_output=True, text=True, timeout=60, env=env)
    assert verify.returncode == 0, verify.stderr[-2000:]
    back = read_rrd(rrd)
    assert {"Phantom", "X-ray ap", "X-ray lateral", "Kinect 0 depth", "Kinect 1 depth", "Surface features",
            "Tumor displacement (mm): truth and estimates", "Breathing drivers"} <= blueprint_view_names(rrd)
    gt = load_gt(run_dir / "gt.npz")

    skin = back.per_frame("world/phantom/skin", "Mesh3D:vertex_positions")
    assert sorted(skin) == _first_at_each_tick(gt["t_s"], viz.rate_hz)
    for frame, cell in skin.items():  # gt.npz holds the same float32 positions
        np.testing.assert_array_equal(_vec3(cell), gt["skin_vertices_m"][frame])
    assert sorted(back.per_frame("world/phantom/tumor", "Mesh3D:vertex_positions")) == sorted(skin)
    for organ in ("ribs", "lung_left", "heart"):
        frames = back.per_frame(f"world/phantom/{organ}", "Mesh3D:vertex_positions")
        assert sorted(frames) == _first_at_each_tick(gt["t_s"], viz.organ_rate_hz)

    kinect = dict(np.load(run_dir / "obs" / "kinect.npz"))
    for c in range(kinect["t_s"].shape[0]):
        timeline, path = f"kinect_{c}_frame", f"world/kinect/{c}"
        kept = _first_at_each_tick(kinect["t_s"][c], viz.rate_hz)
        depth = back.per_frame(f"{path}/image/depth", "EncodedDepthImage:blob", timeline)
        media = back.per_frame(f"{path}/image/depth", "EncodedDepthImage:media_type", timeline)
        color = back.per_frame(f"{path}/image/color", "EncodedImage:blob", timeline)
        color_media = back.per_frame(f"{path}/image/color", "EncodedImage:media_type", timeline)
        points = back.per_frame(f"{path}/points", "Points3D:positions", timeline)
        assert sorted(depth) == sorted(color) == sorted(points) == kept
        for k in kept:
            assert media[k].as_py() == ["image/png"] and color_media[k].as_py() == ["image/jpeg"]
            mm = cv2.imdecode(np.frombuffer(blob(depth[k]), np.uint8), cv2.IMREAD_UNCHANGED)
            assert mm.dtype == np.uint16
            # Lossless PNG of depth rounded to whole millimetres: within 0.5 mm of the frame
            # (plus float32 rounding of ~1 m, 1e-7 m), 0 exactly where the device gives none.
            valid = kinect["depth_m"][c, k] > 0
            np.testing.assert_array_equal(mm > 0, valid)
            assert np.abs(mm[valid] * 1e-3 - kinect["depth_m"][c, k][valid]).max() <= 0.5e-3 + 1e-7
            rgb = cv2.imdecode(np.frombuffer(blob(color[k]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
            # JPEG at quality 80 on the rendered color: rms 2.8 levels measured (39 dB PSNR);
            # the same camera 1 s later differs from it by rms ~6, swapped channels by ~26.
            assert np.sqrt(np.mean((rgb.astype(float) - kinect["color"][c, k]) ** 2)) <= 4.0
    meter = back.per_frame("world/kinect/0/image/depth", "EncodedDepthImage:meter", "kinect_0_frame")
    assert {m.as_py()[0] for m in meter.values()} == {1000.0}  # native units per metre: mm

    xray = dict(np.load(run_dir / "obs" / "xray.npz"))
    for v, name in enumerate(xray["view_names"]):
        images = back.per_frame(f"world/xray/{name}/image", "EncodedImage:blob", "xray_frame")
        assert sorted(images) == list(range(len(xray["t_s"])))  # every pair
        for k, cell in images.items():
            gray = cv2.imdecode(np.frombuffer(blob(cell), np.uint8), cv2.IMREAD_UNCHANGED)
            # JPEG at quality 80 on the 8-bit images: rms 1.0 (AP) and 1.7 (lateral) levels
            # measured, its 8x8 DCT quantization (the images' own spread: 53-62 levels); which
            # pair it is comes from xray_frame, not from this error.
            assert np.sqrt(np.mean((gray.astype(float) - xray["images"][k, v]) ** 2)) <= 2.5
        assert {f"world/xray/{name}/image/est_{m}" for m in ("2dr-layered", "3dr-layered", "template")} \
            <= back.paths()


def test_a_failed_runs_status_gives_its_errors_first_line_with_text():
    # multiprocessing's error for a script that starts a parallel run without the __main__ guard
    # begins with a blank line: the status (and a sweep's table) shows the line that says something.
    from twin.run.folder import error_line

    bootstrap = RuntimeError("\n        An attempt has been made to start a new process before the\n        current process ...")
    assert error_line(bootstrap) == "An attempt has been made to start a new process before the"
    assert error_line(ValueError("one\ntwo")) == "one"
    assert error_line(RuntimeError("")) == error_line(RuntimeError("\n \n")) == "RuntimeError"
