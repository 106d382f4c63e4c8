"""The parallel lanes (twin.run.sensors.sample) change nothing: a short run of the default scene
with every sensor and pipeline on gives the same gt.npz, estimates.npz and metrics.json
(timings aside) bit for bit with `scenario.parallel` on and off."""

import json
import re
from dataclasses import dataclass

import numpy as np
import pytest

from twin.config import load_scenario
from twin.run import run_scenario
from conftest import ROOT

TIMING = re.compile(r"(^|_)(ms|s)(_|$)|wall|realtime|argv|machine|timing|^parallel$")
"""metrics.json keys that hold wall-clock figures (ms_per_frame, s_lle_fit, wall_s, ...) or the
process's own description (how it ran: `run.parallel`): the only keys allowed to differ between
the two runs."""


def _without_timings(value):
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if not TIMING.search(k)}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    # Two breaths (2 s period) in 4 s: the surface pipeline has turns to find; the coarse phantom
    # and 256^2 X-ray images keep the pair of runs short; one faithful surface check at 2 s.
    scenario = load_scenario(ROOT / "scenes" / "regular.toml", {
        "scenario.duration_s": 4.0, "breathing.period_s": 2.0, "phantom.resolution": "coarse",
        "xray.size_px": 256, "surface.check_every_s": 2.0})
    folders = {}
    for parallel in (True, False):
        folders[parallel] = tmp_path_factory.mktemp("parallel" if parallel else "serial")
        run_scenario(scenario, folders[parallel], rerun="save", parallel=parallel)
    return folders


def _npz(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["gt.npz", "estimates.npz"])
def test_arrays_are_bit_identical(runs, name):
    on, off = _npz(runs[True] / name), _npz(runs[False] / name)
    assert sorted(on) == sorted(off)
    for key in on:
        # exact: the lanes reorder no random draw and no floating-point sum (tolerance 0)
        assert on[key].dtype == off[key].dtype and np.array_equal(on[key], off[key], equal_nan=True), key
    if name == "estimates.npz":  # every pipeline gave estimates: the comparison covers them all
        assert any(k.startswith("surface_") for k in on) and any(k.startswith("xray_2dr") for k in on)


@pytest.mark.slow
def test_metrics_are_identical_timings_aside(runs):
    on, off = (json.loads((runs[p] / "metrics.json").read_text()) for p in (True, False))
    assert (runs[True] / "status").read_text() == (runs[False] / "status").read_text() == "ok\n"
    assert on["surface"]["voxel_iou_checks"] >= 1  # the faithful path ran on the lane too
    assert _without_timings(on) == _without_timings(off)
    assert on["run"]["parallel"] is True and off["run"]["parallel"] is False  # and each says how it ran


def test_a_run_off_a_terminal_prints_a_progress_line_every_period(monkeypatch, capsys):
    import twin.run.sensors as sensors
    from twin.config import parse_scenario
    from twin.run import simulate

    monkeypatch.setattr(sensors, "PROGRESS_EVERY_S", 0.0)  # every event: the lines' content is the test
    scenario = parse_scenario({"scenario": {"name": "tiny", "duration_s": 0.2, "gt_rate_hz": 10.0},
                               "phantom": {"resolution": "coarse"}})
    simulate(scenario, progress=True)
    lines = capsys.readouterr().err.splitlines()  # pytest's stderr is not a terminal
    assert len(lines) == 3  # gt at 0, 0.1, 0.2 s
    assert lines[-1].startswith("tiny: 0.2 of 0.2 s simulated in ") and lines[-1].endswith("x real time)")
    monkeypatch.setattr(sensors, "PROGRESS_EVERY_S", 3600.0)
    simulate(scenario, progress=True)
    assert capsys.readouterr().err == ""  # nothing before a period has passed


class _Failing:
    """A lane sampler that fails at its `fail_at`-th observation (or, with setup=True, a lane
    whose set-up fails): the run must stop with that error, never wait for the lane."""

    stage, lane = "failing", "failing"

    def __init__(self, n: int, fail_at: int):
        self.t_s, self.fail_at, self.taken = np.linspace(0.0, 0.2, n), fail_at, 0

    def take(self, index, state):
        if index == self.fail_at:
            raise ValueError(f"observation {index} failed")
        self.taken += 1


@pytest.mark.parametrize("fail_at", [0, 30])
def test_a_failing_lane_stops_the_run_with_its_error(fail_at):
    from twin.config import parse_scenario
    from twin.phantom import Phantom
    from twin.run.sensors import LANE_DEPTH, sample

    scenario = parse_scenario({"scenario": {"duration_s": 0.2}, "phantom": {"resolution": "coarse"}})
    phantom = Phantom(scenario, np.random.default_rng(0))
    failing = _Failing(n=4 * LANE_DEPTH + 40, fail_at=fail_at)  # more than a full queue after the failure
    with pytest.raises(ValueError, match=f"observation {fail_at} failed"):
        sample(phantom, [failing], parallel=True)
    assert failing.taken == fail_at  # in order up to the failure, nothing after it


class _Summing:
    """A consumer for twin.run.consumer_process: sums its frames; fails on a negative one."""

    def __init__(self, start: int):
        self.total, self.finished = start, False

    def push(self, frame: int) -> None:
        if frame < 0:
            raise ValueError(f"frame {frame} is negative")
        self.total += frame

    def finish(self) -> None:
        self.finished = True


def test_a_consumer_process_returns_its_object_and_its_stage_times():
    from twin.run.consumer_process import QUEUE_FRAMES, ConsumerProcess
    from twin.stages import CLOCK

    before = CLOCK.totals().get("test.consume", {"calls": 0})["calls"]
    child = ConsumerProcess(_Summing, 5, stage_name="test.consume")
    for frame in range(3 * QUEUE_FRAMES):  # more than the queue holds: push waits, loses nothing
        child.push(frame)
    consumer = child.finish()
    n = 3 * QUEUE_FRAMES
    assert consumer.finished and consumer.total == 5 + n * (n - 1) // 2
    assert CLOCK.totals()["test.consume"]["calls"] == before + n  # the child's stage times came back


@dataclass(frozen=True)
class _Frame:
    t_s: float
    depth_m: np.ndarray
    color: np.ndarray


class _Collecting:
    """A consumer for twin.run.consumer_process: keeps every frame it was pushed."""

    def __init__(self):
        self.frames = []

    def push(self, frame) -> None:
        self.frames.append(frame)

    def finish(self) -> None:
        pass


def test_a_consumer_process_gets_array_frames_through_its_shared_ring_unchanged():
    # Three slots for 20 frames: each slot is reused several times, so a slot handed back
    # before the child copied it out, or a frame written into a slot still in use, would
    # show as a frame equal to another one. A frame of another shape goes pickled (exact).
    from twin.run.consumer_process import ConsumerProcess

    rng = np.random.default_rng(3)
    frames = [_Frame(t_s=0.1 * k, depth_m=rng.random((7, 5), np.float32),
                     color=rng.integers(0, 256, (7, 5, 3), np.uint8)) for k in range(20)]
    frames.insert(10, _Frame(t_s=9.0, depth_m=rng.random((3, 3), np.float32), color=np.zeros((3, 3, 3), np.uint8)))
    child = ConsumerProcess(_Collecting, stage_name="test.consume", slots=3)
    for frame in frames:
        child.push(frame)
    assert child.shares_memory
    got = child.finish().frames
    assert [f.t_s for f in got] == [f.t_s for f in frames]
    for sent, came in zip(frames, got):
        assert came.depth_m.dtype == np.float32 and came.color.dtype == np.uint8
        np.testing.assert_array_equal(came.depth_m, sent.depth_m)
        np.testing.assert_array_equal(came.color, sent.color)


def test_a_failing_consumer_process_raises_its_error_in_the_parent():
    from twin.run.consumer_process import ConsumerProcess

    child = ConsumerProcess(_Summing, 0, stage_name="test.consume")
    child.push(1)
    child.push(-2)
    with pytest.raises(ValueError, match="frame -2 is negative"):
        for _ in range(1000):  # the error arrives at a later push or, at the latest, at finish
            child.push(1)
        child.finish()
    child.close()


def test_no_front_end_process_outlives_a_run_that_fails_before_taking_its_result(tmp_path, monkeypatch):
    # The surface front end's process finishes while the pipelines registered before it run
    # (run_scenario holds it); a failure there must still end the process and free its
    # shared-memory ring, not leave them until the interpreter exits.
    import multiprocessing
    from pathlib import Path

    from twin.run import consumer_process
    from twin.run.pipelines import XrayTrackingPipeline

    def fail(self, *args, **kwargs):
        raise RuntimeError("tracking broke")

    monkeypatch.setattr(XrayTrackingPipeline, "run", fail)
    # This run's rings, by name (other runs, such as another worker's tests, make their own meanwhile)
    rings: list[str] = []

    class RecordedRing(consumer_process.shared_memory.SharedMemory):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            rings.append(self.name)

    monkeypatch.setattr(consumer_process.shared_memory, "SharedMemory", RecordedRing)
    scenario = load_scenario(ROOT / "scenes" / "regular.toml", {
        "scenario.duration_s": 1.0, "phantom.resolution": "coarse", "xray.size_px": 256,
        "surface.check_every_s": 0.0})
    with pytest.raises(RuntimeError, match="tracking broke"):
        run_scenario(scenario, tmp_path / "run", rerun="none", parallel=True)
    assert multiprocessing.active_children() == []
    assert rings and not any((Path("/dev/shm") / name.lstrip("/")).exists() for name in rings)
    assert (tmp_path / "run" / "status").read_text().startswith("error: tracking broke")


def test_the_front_end_process_imports_no_runner():
    """The front end's child process starts from twin.run.consumer_process and the front end
    (twin.surface.pipeline): importing them must not pull in the runner, MuJoCo, the trackers or
    stages 10-14's scipy.signal and scikit-learn (twin.run's and twin.surface's names load on
    first use), which cost the child ~2 CPU-s of a run."""
    import subprocess
    import sys

    code = ("import sys, twin.run.consumer_process, twin.surface.pipeline; "
            "print(sorted(m for m in ('twin.run.runner', 'mujoco', 'twin.tracking', 'rerun', 'scipy.signal', 'sklearn') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
