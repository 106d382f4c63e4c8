"""`twin bench long-run` writes its figures with the machine named, from real child runs; a
scenario without markers is one line."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from twin.cli import app

runner = CliRunner()
BALLAST_BYTES = 2_000_000_000


@pytest.mark.slow
def test_bench_long_run_measures_child_runs_and_reads_the_gt_back(tmp_path):
    out = tmp_path / "bench.json"
    # 2 GB resident here: a child spawned straight from this process would start its ru_maxrss there
    # (twin.bench.long_run._MEASURE); the run itself peaks at ~0.8 GB
    ballast = np.ones(BALLAST_BYTES // 8)
    result = runner.invoke(app, ["bench", "long-run", "--out", str(out), "--seconds", "1.5",
                                 "--reference-seconds", "0.5", "--work", str(tmp_path)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert figures["status"] == "ok" and figures["sensors"] == ["markers"]
    # a process that imported numpy, MuJoCo and Open3D holds more than 100 MB; both runs are measured
    assert 1e8 < figures["peak_rss_bytes"] < BALLAST_BYTES and figures["reference_peak_rss_bytes"] > 1e8
    assert ballast[-1] == 1.0
    assert figures["gt_file"] == "gt.npz" and figures["gt_frames"] == 76  # 1.5 s at 50 Hz, both ends
    assert figures["gt_slice_finite"] and figures["gt_skin_times_on_tumor_times"]
    assert figures["gt_slice_frames"] == 38  # a second (50 frames) from the middle (38), cut at the end (76)
    assert figures["obs_files"] == ["markers.npz"] and "RUN" in figures["run_output"]
    assert figures["provenance"]["machine"]["cpus"] >= 1 and not figures["scenario"].startswith("/")
    assert not list(tmp_path.glob("twin-long-run-*"))  # the runs are removed


def test_bench_long_run_needs_markers(write_toml):
    scene = write_toml("[scenario]\nduration_s = 1.0\n")
    result = runner.invoke(app, ["bench", "long-run", "--scenario", str(scene), "--seconds", "1"])
    assert result.exit_code == 2 and result.output.count("\n") == 1
    assert "the long-run benchmark needs [markers]" in result.output
