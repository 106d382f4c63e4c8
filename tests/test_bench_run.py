"""`twin bench run` on a short default scenario: its wall and CPU figures are consistent with
each other and with the machine (a run cannot take more CPU time than its cores give in its
wall time, nor go faster than its CPU time allows)."""

import json

import pytest
from typer.testing import CliRunner

from twin.cli import app

runner = CliRunner()


def test_bench_run_reports_cpu_time_within_what_the_cores_give(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "run", "--duration", "1.0", "--no-serial", "--no-bare", "--out", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())
    wall_s, cpu_s, cores = figures["wall_s"], figures["cpu_s"], figures["cores"]
    # 1 s holds no breathing turn: the surface estimate refuses it (its status says so); every
    # sensor and the front end ran, which is what the CPU time is taken over
    assert figures["status"].startswith("error: surface:") and figures["simulated_s"] == 1.0
    assert figures["stages"]["simulation"]["calls"] > 0 and figures["stages"]["surface.front_end"]["calls"] > 0
    # CPU time of this process and its waited-for children (the front end's process) over the run:
    # at most every core busy for the whole wall time (os.times ticks at 10 ms: the slack), and at
    # least half the wall time, since the run's own thread computes nearly all of it (no I/O waits).
    assert 0.5 * wall_s < cpu_s <= cores * wall_s + 0.05
    assert figures["realtime_factor_cpu_bound"] == pytest.approx(1.0 * cores / cpu_s)
    assert figures["realtime_factor"] <= figures["realtime_factor_cpu_bound"] * 1.01 + 1e-3
    assert figures["cpu_s_per_simulated_s"] == pytest.approx(cpu_s / 1.0)
