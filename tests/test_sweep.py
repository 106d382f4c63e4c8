"""`twin sweep` and `twin report`: expansion, ids, executors, resume, failures and bounds (real runs, short)."""

import dataclasses
import json
import multiprocessing
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from twin.cli import app
from twin.sweep import (SweepError, check_bounds, check_sweep_dir, is_timing_column, load_sweep, parse_bounds,
                        parse_xfail, point_id, read_table, replicate_seed, run_sweep)
from conftest import ROOT

runner = CliRunner()
CI_SWEEP = ROOT / "scenes" / "sweeps" / "ci.toml"

# A point of about 1.5 s: 1 s of the coarse phantom, a 256 px X-ray pair at 5 Hz (6 pairs), 3DR.
# A 2 s breath, so the second is a whole inhale: the tumor moves 15 mm (14.9 px at the
# isocenter, 1.04 mm px), and a tracker that stood still scores ~8 px (checked below).
BASE = """\
[scenario]
name = "tiny"
duration_s = 1.0
seed = 5
gt_rate_hz = 25.0
[breathing]
period_s = 2.0
chest_lag_s = 0.2
[phantom]
resolution = "coarse"
[xray]
size_px = 256
rate_hz = 5.0
[tracking]
methods = ["3dr-layered"]
n_hypotheses = 300
"""

SMALL = """\
[sweep]
name = "small"
base = "base.toml"
[sweep.axes]
"tumor.contrast" = [0.4, 0.8]
"xray.photons" = [1e5, 1e4]
[sweep.bounds]
"xray.3dr-layered.err3d_px_mean" = { max = 3.0 }
"""
SMALL_BOUND_PX = 3.0
"""3DR's bound in SMALL, px at the isocenter: about twice the paper's 1.63 px mean at 256x256
(section 3); the real tracker scores 0.9-1.7 px on these points, one standing still ~8 px."""


GT_ONLY_BASE = """\
[scenario]
name = "gt_only"
duration_s = 0.4
seed = 3
gt_rate_hz = 10.0
[breathing]
period_s = 2.0
[phantom]
resolution = "coarse"
"""
GT_ONLY_SWEEP = """\
[sweep]
name = "gt_only"
base = "base.toml"
[sweep.axes]
"breathing.tumor_si_mm" = [10.0, 20.0]
"""
"""Points of the coarse phantom alone, ~3 s each, for what does not depend on the sensors: what
crosses Ray (a point's scenario out, its row and files back), a killed sweep's resume. The
process executor's test shows a sensor run's table bit for bit."""


def write_sweep(folder: Path, sweep: str = SMALL, base: str = BASE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(base)
    (folder / "sweep.toml").write_text(sweep)
    return folder / "sweep.toml"


def deterministic(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if not is_timing_column(k)} for row in rows]


@pytest.fixture(scope="module")
def serial_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("small")
    sweep = load_sweep(write_sweep(folder))
    summary = run_sweep(sweep, folder / "serial", executor="serial")
    return sweep, summary


# ------------------------------------------------------------------------------ expansion


def test_grid_expands_in_file_order_with_stable_ids(tmp_path):
    sweep = load_sweep(CI_SWEEP)
    points = sweep.points()
    assert len(points) == 3 * 2 * 2 * 2
    # The last axis runs fastest; each point carries its axis values and a validated scenario.
    assert [p.params["xray.photons"] for p in points[:4]] == [1e5, 1e4, 1e5, 1e4]
    assert [p.params["tumor.contrast"] for p in points[::8]] == [0.05, 0.4, 0.8]
    assert all(p.scenario.tumor.contrast == p.params["tumor.contrast"] for p in points)
    assert all(p.scenario.kinect is None and p.scenario.xray.size_px == 256 for p in points)  # drop and set
    ids = [p.point_id for p in points]
    assert len(set(ids)) == len(ids) and all(len(i) == 12 and int(i, 16) >= 0 for i in ids)
    assert ids == [p.point_id for p in load_sweep(CI_SWEEP).points()]  # same file, same ids
    assert ids[0] == point_id(points[0].scenario)

    # Another place and another axis order: the same scenarios, so the same ids.
    text = CI_SWEEP.read_text().replace('base = "../regular.toml"', f'base = "{ROOT / "scenes" / "regular.toml"}"')
    axes = text[text.index("[sweep.axes]"):text.index("[sweep.bounds]")]
    lines = axes.strip().splitlines()
    text = text.replace(axes, "\n".join([lines[0], *reversed(lines[1:])]) + "\n\n")
    moved = tmp_path / "elsewhere" / "ci.toml"
    moved.parent.mkdir()
    moved.write_text(text)
    other = load_sweep(moved).points()
    assert list(other[0].params) == list(reversed(list(points[0].params)))
    assert sorted(p.point_id for p in other) == sorted(ids)


@pytest.mark.parametrize("path", sorted((ROOT / "scenes" / "sweeps").glob("*.toml")), ids=lambda p: p.stem)
def test_every_sweep_file_expands(path):
    sweep = load_sweep(path)
    points = sweep.points()  # every point validates as a scenario
    assert points and sweep.bounds, f"{path.name}: a sweep in scenes/ is a CI check and needs bounds"


def test_replicates_get_their_own_deterministic_seeds(tmp_path):
    path = write_sweep(tmp_path, SMALL.replace('name = "small"', 'name = "small"\nreplicates = 3'))
    points = load_sweep(path).points()
    assert len(points) == 4 * 3 and [p.replicate for p in points[:3]] == [0, 1, 2]
    seeds = [p.scenario.scenario.seed for p in points[:3]]
    assert seeds[0] == 5 and len(set(seeds)) == 3  # replicate 0 keeps the base's seed
    assert seeds[1:] == [replicate_seed(5, 1), replicate_seed(5, 2)]
    assert [p.point_id for p in points] == [p.point_id for p in load_sweep(path).points()]


def test_range_axes_draw_jointly_and_seeded(tmp_path):
    sweep = SMALL.replace('"tumor.contrast" = [0.4, 0.8]\n"xray.photons" = [1e5, 1e4]',
                          '"tumor.contrast" = { low = 0.2, high = 0.9, samples = 5 }\n'
                          '"xray.photons" = { low = 1e3, high = 1e6, samples = 5, log = true }\n'
                          '"tracking.n_hypotheses" = { low = 50, high = 200, samples = 5 }\n'
                          '"tumor.radius_mm" = [8.0, 12.0]')
    first = load_sweep(write_sweep(tmp_path / "a", sweep)).points()
    assert len(first) == 2 * 5
    contrast = [p.params["tumor.contrast"] for p in first]
    photons = [p.params["xray.photons"] for p in first]
    hypotheses = [p.params["tracking.n_hypotheses"] for p in first]
    assert all(0.2 <= c <= 0.9 for c in contrast) and all(1e3 <= n <= 1e6 for n in photons)
    assert all(isinstance(n, int) and 50 <= n <= 200 for n in hypotheses)
    assert contrast[:5] == contrast[5:]  # the same draws for each grid value
    assert max(photons) / min(photons) > 10  # log-uniform spreads over decades
    again = load_sweep(write_sweep(tmp_path / "b", sweep)).points()
    assert [p.point_id for p in again] == [p.point_id for p in first]
    reseeded = load_sweep(write_sweep(tmp_path / "c", sweep.replace('name = "small"', 'name = "small"\nseed = 7')))
    assert [p.params["tumor.contrast"] for p in reseeded.points()] != contrast


BAD = [
    ('[sweep]\nname = "x"\nbase = "base.toml"\nreplicate = 2\n', "unknown key sweep.replicate; allowed here: name, base"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\nreplicates = 0\n', "sweep.replicates = 0: needs an integer in [1, 1000]"),
    ('[sweep]\nname = "x"\nbase = "nope.toml"\n', "sweep.base = 'nope.toml': no such scenario file"),
    ('[sweep]\nbase = "base.toml"\n', "sweep.name = None: needs a short identifier"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = []\n',
     "sweep.axes.'tumor.contrast' = []: needs at least one value"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = 0.5\n',
     "sweep.axes.'tumor.contrast' = 0.5: needs a list of values (grid) or { low = .., high = .., samples = N }"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = { low = 0.8, high = 0.2, samples = 3 }\n',
     "sweep.axes.'tumor.contrast': needs numbers low < high"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = { low = 0.1, high = 0.2, samples = 3 }\n'
     '"tumor.radius_mm" = { low = 5.0, high = 9.0, samples = 4 }\n', "range axes are drawn jointly"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = [0.5, 1.5]\n',
     "sweep point {tumor.contrast = 1.5}: "),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrst" = [0.5]\n',
     "unknown key 'tumor.contrst'; allowed here: contrast"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.axes]\n"tumor.contrast" = [0.5, 0.5]\n', "lists 0.5 twice"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\ndrop = ["xray", "lungs"]\n', "sweep.drop = ['xray', 'lungs']: a list of tables"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.bounds]\n"xray.3dr.err3d_px_mean" = { below = 2 }\n',
     "unknown key sweep.bounds.'xray.3dr.err3d_px_mean'.below; allowed here: min, max, near, tol"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[sweep.bounds]\n"gt.hysteresis_mm" = { near = "breathing.hysteresis_mm", tol = 1 }\n',
     "near = 'breathing.hysteresis_mm': needs an axis of this sweep"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[[sweep.xfail]]\nwhen = { "tumor.contrast" = 0.1 }\n',
     "sweep.xfail[0].reason: needs the reason"),
    ('[sweep]\nname = "x"\nbase = "base.toml"\n[extra]\n', "unknown top-level key 'extra'"),
]


@pytest.mark.parametrize("text, expected", BAD, ids=range(len(BAD)))
def test_bad_sweep_file_is_one_line_naming_the_key(tmp_path, text, expected):
    path = write_sweep(tmp_path, text)
    with pytest.raises(SweepError) as info:
        load_sweep(path).points()
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)) and expected in message, message


def test_cli_bad_sweep_exits_2_with_one_line(tmp_path):
    path = write_sweep(tmp_path, BAD[1][0])
    result = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and "sweep.replicates = 0" in result.output
    result = runner.invoke(app, ["sweep", str(write_sweep(tmp_path)), "--out", str(tmp_path / "o"), "--executor", "dask"])
    assert result.exit_code == 2 and "--executor 'dask': allowed serial, process, ray" in result.output


# ------------------------------------------------------------------------------- running


def test_serial_sweep_writes_one_row_per_point(serial_sweep):
    sweep, summary = serial_sweep
    out = summary.out_dir
    assert (summary.points, summary.ran, summary.ok, summary.failed, summary.resumed) == (4, 4, 4, 0, 0)
    assert "sweep small: 4 points, 4 ok, 0 failed" in summary.line() and "points/min" in summary.line()
    rows = read_table(out)
    assert [r["point"] for r in rows] == [0, 1, 2, 3]
    for row, point in zip(rows, sweep.points()):
        assert row["point_id"] == point.point_id and row["run_dir"] == f"points/{point.point_id}"
        assert row["tumor.contrast"] == point.params["tumor.contrast"] and row["scenario.seed"] == 5
        assert row["status"] == "ok" and row["error"] is None
        folder = out / row["run_dir"]
        assert (folder / "status").read_text() == "ok\n" and not (folder / "recording.rrd").exists()
        metrics = json.loads((folder / "metrics.json").read_text())
        assert row["metrics.xray.3dr-layered.err3d_px_mean"] == metrics["xray"]["3dr-layered"]["err3d_px_mean"]
        assert row["metrics.xray.3dr-layered.err2d_px_mean.1"] == metrics["xray"]["3dr-layered"]["err2d_px_mean"][1]  # lists expanded
        assert json.loads(row["metrics.xray.flags"]) == metrics["xray"]["flags"]  # non-numeric lists as JSON
        assert row["metrics.gt.tumor_si_mm"] == metrics["gt"]["tumor_si_mm"]
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 5 and csv_lines[0].startswith("point,point_id,replicate,tumor.contrast,xray.photons")
    assert len((out / "results.jsonl").read_text().splitlines()) == 4
    assert json.loads((out / "plan.json").read_text())["axes"] == ["tumor.contrast", "xray.photons"]


@pytest.mark.slow
def test_process_executor_gives_the_serial_table(serial_sweep, tmp_path):
    sweep, serial = serial_sweep
    summary = run_sweep(sweep, tmp_path / "process", executor="process", workers=2)
    assert (summary.ok, summary.workers) == (4, 2)
    serial_rows, process_rows = read_table(serial.out_dir), read_table(tmp_path / "process")
    assert list(serial_rows[0]) == list(process_rows[0])  # same columns, same order
    assert deterministic(process_rows) == deterministic(serial_rows)  # bit-identical numbers
    assert any(is_timing_column(c) for c in serial_rows[0])


@pytest.fixture(scope="module")
def ray_installed():
    # Module scope and listed first: the skip comes before the serial sweep is run for nothing.
    return pytest.importorskip("ray", reason="Ray is the optional extra twin[ray]: pip install 'twin[ray]'")


@pytest.mark.slow
def test_ray_executor_gives_the_serial_table(ray_installed, tmp_path, monkeypatch):
    sweep = load_sweep(write_sweep(tmp_path / "gt_only", GT_ONLY_SWEEP, GT_ONLY_BASE))
    serial = run_sweep(sweep, tmp_path / "serial", executor="serial")
    # Without RAY_ADDRESS the sweep starts a Ray of its own, also where a `ray start` cluster was
    # never stopped: its address, left in Ray's temp folder (RAY_TMPDIR/ray), is not joined.
    temp = Path(tempfile.mkdtemp(prefix="rl", dir="/tmp"))  # short: Ray's socket paths have a length limit
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(temp))
    (temp / "ray").mkdir()
    with socket.socket() as probe:  # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        (temp / "ray" / "ray_current_cluster").write_text(f"127.0.0.1:{probe.getsockname()[1]}")
    try:
        summary = run_sweep(sweep, tmp_path / "ray", executor="ray", workers=2)
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    assert (summary.ok, summary.executor) == (2, "ray")
    assert deterministic(read_table(tmp_path / "ray")) == deterministic(read_table(serial.out_dir))


def test_failed_point_is_recorded_and_the_sweep_goes_on(tmp_path):
    # Ground truth only; at a 20 ms step the default 12 Hz drive is at w dt = 1.5, beyond the
    # explicit drive's stable 0.83 (twin.phantom.sim.DRIVE_STABLE_W_DT): it diverges on any MuJoCo.
    base = "[scenario]\nduration_s = 0.5\ngt_rate_hz = 10.0\n"
    sweep = '[sweep]\nname = "fails"\nbase = "base.toml"\n[sweep.axes]\n"phantom.timestep_s" = [0.01, 0.02, 0.008]\n'
    path = write_sweep(tmp_path, sweep, base)
    summary = run_sweep(load_sweep(path), tmp_path / "out", executor="serial")
    assert (summary.ok, summary.failed, summary.ran) == (2, 1, 3)
    rows = read_table(tmp_path / "out")
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]  # the point after the failure ran
    assert rows[1]["error"].startswith("simulation diverged") and "timestep_s = 0.02" in rows[1]["error"]
    assert rows[1]["metrics.gt.tumor_si_mm"] is None and rows[2]["metrics.gt.tumor_si_mm"] is not None
    assert (tmp_path / "out" / rows[1]["run_dir"] / "status").read_text().startswith("error: simulation diverged")
    failing = [v for v in check_sweep_dir(tmp_path / "out") if v.fails]
    assert [(v.point, v.metric) for v in failing] == [(1, "status")]

    # A resume runs the failed point again (it may have been transient) and keeps the others.
    again = run_sweep(load_sweep(path), tmp_path / "out", executor="serial", resume=True)
    assert (again.resumed, again.ran, again.failed) == (2, 1, 1)


def test_existing_sweep_folder_needs_resume(serial_sweep):
    sweep, summary = serial_sweep
    with pytest.raises(SweepError, match="already holds a sweep: pass --resume"):
        run_sweep(sweep, summary.out_dir, executor="serial")


def _finished(out: Path) -> dict[str, int]:
    """metrics.json mtime of every point folder that says ok."""
    return {p.name: (p / "metrics.json").stat().st_mtime_ns for p in (out / "points").iterdir()
            if (p / "status").is_file() and (p / "status").read_text() == "ok\n"}


@pytest.mark.slow
def test_killed_sweep_resumes_losing_nothing_repeating_nothing(tmp_path):
    path = write_sweep(tmp_path, GT_ONLY_SWEEP.replace("[10.0, 20.0]", "[10.0, 12.0, 14.0, 16.0, 18.0, 20.0]"),
                       GT_ONLY_BASE)  # 6 points
    out = tmp_path / "out"
    command = [sys.executable, "-c", "from twin.cli import app; app()", "sweep", str(path), "--out", str(out),
               "--executor", "serial"]
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    jsonl = out / "results.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and child.poll() is None:
        if jsonl.is_file() and len(jsonl.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL, "the sweep ended before it was killed"
    before = _finished(out)
    rows_before = len(jsonl.read_text().splitlines())
    assert 2 <= len(before) < 6 and rows_before <= len(before)

    summary = run_sweep(load_sweep(path), out, executor="serial", resume=True)
    assert (summary.resumed, summary.ran, summary.ok) == (len(before), 6 - len(before), 6)
    after = _finished(out)
    assert {k: after[k] for k in before} == before  # no finished point ran again
    ids = [json.loads(line)["point_id"] for line in jsonl.read_text().splitlines()]
    assert sorted(ids) == sorted(p.point_id for p in load_sweep(path).points())  # one row per point, none twice
    assert [r["point"] for r in read_table(out)] == list(range(6))

    # Killed between a point's status and its row: the row is rebuilt from the folder, nothing runs.
    lines = jsonl.read_text().splitlines()
    jsonl.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])  # the last row lost, a torn line left
    again = run_sweep(load_sweep(path), out, executor="serial", resume=True)
    assert (again.ran, again.resumed, again.ok) == (0, 6, 6)
    assert _finished(out) == after
    assert deterministic(again.rows) == deterministic(summary.rows)


# -------------------------------------------------------------------------------- bounds


def _rows(values: list[float | None], status: list[str] | None = None) -> list[dict]:
    status = status or ["ok"] * len(values)
    return [{"point": i, "point_id": f"id{i}", "tumor.contrast": c, "status": s, "error": None if s == "ok" else "boom",
             "metrics.xray.3dr-layered.err3d_px_mean": v, "metrics.gt.hysteresis_mm": 0.5}
            for i, (c, v, s) in enumerate(zip([0.05, 0.4, 0.8], values, status))]


def test_bounds_xfail_and_near_logic():
    axes = ["tumor.contrast"]
    bounds = parse_bounds("f", {"xray.3dr-layered.err3d_px_mean": {"max": 2.0}, "gt.hysteresis_mm": {"near": "tumor.contrast", "tol": 0.2}}, axes)
    xfail = parse_xfail("f", [{"when": {"tumor.contrast": {"max": 0.1}}, "reason": "too faint",
                               "bounds": ["xray.3dr-layered.err3d_px_mean"]}], axes)
    verdicts = check_bounds(bounds, xfail, _rows([5.0, 1.0, 3.0]), axis_keys=axes)
    kinds = sorted((v.point, v.kind, v.metric) for v in verdicts)
    # point 0: expected failure; its hysteresis 0.5 is 0.45 from 0.05 (near breaks, not covered);
    # point 1: keeps both (|0.5 - 0.4| <= 0.2); point 2: err 3 > 2 and 0.5 far from 0.8.
    assert kinds == [(0, "violation", "gt.hysteresis_mm"), (0, "xfail", "xray.3dr-layered.err3d_px_mean"),
                     (2, "violation", "gt.hysteresis_mm"), (2, "violation", "xray.3dr-layered.err3d_px_mean")]
    assert "xray.3dr-layered.err3d_px_mean = 3 > max 2" in next(v.line() for v in verdicts if v.point == 2 and v.kind == "violation"
                                                        and v.metric.startswith("xray"))
    # A missing number (a lost track) breaks a bound; a failed point breaks "status".
    verdicts = check_bounds(bounds[:1], (), _rows([1.0, None, 1.0], ["ok", "ok", "failed"]), axis_keys=axes)
    assert sorted((v.point, v.metric) for v in verdicts if v.fails) == [(1, "xray.3dr-layered.err3d_px_mean"), (2, "status")]
    # A strict region that keeps its bounds is an unexpected pass that fails; a planned point without a row fails.
    strict = (dataclasses.replace(xfail[0], strict=True),)
    plan = [{"point": i, "point_id": f"id{i}", "params": {}} for i in range(4)]
    verdicts = check_bounds(bounds[:1], strict, _rows([1.0, 1.0, 1.0]), plan, axes)
    assert sorted((v.point, v.kind) for v in verdicts if v.fails) == [(0, "xpass"), (3, "missing")]


def test_bounds_catch_a_broken_tracker(serial_sweep, tmp_path, monkeypatch):
    import twin.tracking

    sweep, summary = serial_sweep
    assert not [v for v in check_sweep_dir(summary.out_dir) if v.fails]  # the real tracker keeps its bound
    real = twin.tracking.run_method

    def biased(method, *args, **kwargs):  # a regression: 3DR off by 8 mm (7.7 px at the isocenter) in SI
        result = real(method, *args, **kwargs)
        return dataclasses.replace(result, center_m=result.center_m + np.array([0.0, 0.008, 0.0]))

    monkeypatch.setattr(twin.tracking, "run_method", biased)
    path = write_sweep(tmp_path, SMALL.replace('"xray.photons" = [1e5, 1e4]\n', ""))  # 2 points
    out = tmp_path / "broken"
    result = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--executor", "serial", "--check"])
    assert result.exit_code == 1, result.output
    assert "sweep small: 2 points, 2 ok" in result.output and "bounds: FAIL: 2 failing" in result.output
    failing = [v for v in check_sweep_dir(out) if v.fails]
    assert [(v.point, v.metric) for v in failing] == [(0, "xray.3dr-layered.err3d_px_mean"), (1, "xray.3dr-layered.err3d_px_mean")]
    assert "VIOLATION point 0" in result.output and "xray.3dr-layered.err3d_px_mean = " in result.output


def test_bounds_catch_a_tracker_that_stands_still(tmp_path, monkeypatch):
    import twin.tracking

    real = twin.tracking.run_method

    def motionless(method, *args, **kwargs):  # every frame at the given frame-0 position
        result = real(method, *args, **kwargs)
        still = np.repeat(result.center_m[:1], len(result.center_m), axis=0)
        return dataclasses.replace(result, center_m=still, lost=np.zeros_like(result.lost))

    monkeypatch.setattr(twin.tracking, "run_method", motionless)
    path = write_sweep(tmp_path, SMALL.replace('"xray.photons" = [1e5, 1e4]\n', ""))  # 2 points
    out = tmp_path / "still"
    result = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--executor", "serial", "--check"])
    assert result.exit_code == 1 and "bounds: FAIL: 2 failing" in result.output, result.output
    for row in read_table(out):
        # Independently of the scorer: the mean distance of the true center from its frame-0
        # position over the X-ray frames 1.. (what standing still scores), px at the isocenter.
        run = out / row["run_dir"]
        gt, xray = dict(np.load(run / "gt.npz")), json.loads((run / "metrics.json").read_text())["xray"]
        at = np.searchsorted(gt["t_s"], np.arange(1, 6) / 5.0 - 1e-9)  # 5 Hz pairs at 25 Hz GT
        still_px = np.linalg.norm(gt["tumor_center_m"][at] - gt["tumor_center_m"][0], axis=1).mean() \
            * 1e3 / xray["px_at_isocenter_mm"]
        assert still_px > 2 * SMALL_BOUND_PX, still_px
        assert row["metrics.xray.3dr-layered.err3d_px_mean"] == pytest.approx(still_px, rel=1e-6)


def test_report_writes_markdown_and_plots(serial_sweep, tmp_path):
    _, summary = serial_sweep
    folder = tmp_path / "copy"
    shutil.copytree(summary.out_dir, folder)
    result = runner.invoke(app, ["report", str(folder)])
    assert result.exit_code == 0, result.output
    text = (folder / "report.md").read_text()
    assert "# Sweep `small`" in text and "**PASS**" in text and "### `xray.3dr-layered.err3d_px_mean`" in text
    assert "![xray.3dr-layered.err3d_px_mean](report/xray.3dr-layered.err3d_px_mean.png)" in text
    png = folder / "report" / "xray.3dr-layered.err3d_px_mean.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = runner.invoke(app, ["report", str(folder), "--metric", "gt.tumor_si_mm"])
    assert result.exit_code == 0 and (folder / "report" / "gt.tumor_si_mm.png").is_file()
    result = runner.invoke(app, ["report", str(tmp_path)])
    assert result.exit_code == 2 and "not a sweep folder" in result.output


@pytest.mark.slow
@pytest.mark.xdist_group("ci_sweep")  # shares no fixture: may run beside the module's other tests
def test_ci_sweep_keeps_its_bounds(tmp_path):
    """The CI sweep itself (scenes/sweeps/ci.toml, 24 points, 4.3 min on 2 busy cores)."""
    out = tmp_path / "ci"
    result = runner.invoke(app, ["sweep", str(CI_SWEEP), "--out", str(out), "--workers", "2", "--check"])
    assert result.exit_code == 0, result.output
    assert "sweep ci: 24 points, 24 ok, 0 failed" in result.output and "bounds: PASS" in result.output
    assert "expected failures at 8 points" in result.output  # contrast 0.05: the known-breaking region
    assert runner.invoke(app, ["report", str(out)]).exit_code == 0


@pytest.mark.parametrize("threads, parallel", [(1, False), (None, True)])
def test_a_one_thread_worker_runs_its_point_on_one_thread(tmp_path, threads, parallel):
    # A worker given one core runs its point serially (its lanes and front-end process would
    # only take turns on that core); without a limit the scenario's own `parallel` holds.
    from twin.config import parse_scenario
    from twin.sweep import run_point

    scenario = parse_scenario({"scenario": {"duration_s": 0.2}, "phantom": {"resolution": "coarse"}})
    assert scenario.scenario.parallel
    # In a spawned worker, as the process executor runs it (run_point limits its process's pools).
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        outcome = pool.submit(run_point, scenario, str(tmp_path / "point"), threads).result()
    assert outcome["status"] == "ok"
    assert outcome["metrics"]["run"]["parallel"] is parallel
