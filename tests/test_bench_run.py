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
    # A stage's CPU time is its thread's within its wall time (twin.stages); the simulation's and
    # the surface front end's (which came back from its process with its wall times) are there.
    for name, v in figures["stages"].items():
        assert 0.0 <= v["cpu_s"] <= v["s"] + 0.01 * v["calls"] + 0.01, name  # a thread clock tick of slack per call
    for name in ("simulation", "surface.front_end"):
        assert figures["stages"][name]["cpu_s"] > 0.0, name
    assert 0.0 < figures["children_cpu_s"] < cpu_s
    # This process's CPU time by thread adds up to its own (the unread rest is what ended between
    # two readings: a few tenths of a second at most), and the simulation's thread and both lanes
    # computed.
    threads = figures["thread_cpu_s"]
    assert sum(threads.values()) == pytest.approx(cpu_s - figures["children_cpu_s"], abs=0.03)  # os.times read apart
    assert -0.05 <= threads["unread"] < 0.1 * cpu_s + 0.5, threads  # os.times and /proc tick at 10 ms
    for name in ("MainThread", "twin-lane-kinect", "twin-lane-xray"):
        assert threads[name] > 0.0, name
    assert threads["MainThread"] >= figures["stages"]["simulation"]["cpu_s"] - 0.05


def test_a_stage_counts_its_threads_cpu_time_not_its_waits():
    # The stage clock's CPU time is the block's own thread's: a block that sleeps has its wall time
    # and next to no CPU time; one that computes until its thread has used 0.2 CPU-s has those
    # (however long the machine's other work made it wait for a core).
    import time

    from twin.stages import StageClock, stage
    import twin.stages as stages

    clock, stages.CLOCK = stages.CLOCK, StageClock()
    try:
        with stage("test.sleep"):
            time.sleep(0.3)
        with stage("test.compute"):
            end = time.thread_time() + 0.2
            while time.thread_time() < end:
                pass
        totals = stages.CLOCK.totals()
    finally:
        stages.CLOCK = clock
    sleep, compute = totals["test.sleep"], totals["test.compute"]
    assert sleep["s"] >= 0.3 and sleep["cpu_s"] < 0.05   # waking up costs microseconds, not 50 ms
    assert 0.2 <= compute["cpu_s"] < 0.21 and compute["cpu_s"] <= compute["s"] + 1e-3
