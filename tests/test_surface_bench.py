"""`twin bench surface` writes the issue's keys with the machine named; bad options are one line."""

import json

import pytest
from typer.testing import CliRunner

from twin.cli import app

runner = CliRunner()


@pytest.mark.slow
def test_bench_surface_writes_every_figure(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "surface", "--out", str(out), "--frames", "2", "--lle-frames", "200"])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    assert {"ms_per_frame_faithful", "ms_per_frame_fast", "s_lle_fit_200", "voxel_iou_fast_vs_faithful",
            "reference_ms", "provenance"} <= set(figures)
    assert figures["provenance"]["machine"]["cpus"] >= 1 and not figures["scenario"].startswith("/")
    assert {"faithful_mls", "faithful_poisson", "fast_heightfield"} <= set(figures["ms_per_stage"])
    assert figures["voxel_iou_fast_vs_faithful"] >= 0.98
    assert figures["ms_per_frame_fast"] < figures["ms_per_frame_faithful"]


def test_bench_surface_rejects_too_few_frames():
    result = runner.invoke(app, ["bench", "surface", "--frames", "1"])
    assert result.exit_code == 2 and result.output.count("\n") == 1 and "frames >= 2" in result.output
