"""Every scenario file in scenes/ loads, runs a few seconds, is deterministic for its seed,
finite, and raises no MuJoCo warning (the MuJoCo Menagerie / dm_control suite habit)."""

import numpy as np
import pytest

from twin.config import load_scenario
from twin.run import simulate
from conftest import SCENES


SECONDS = 1.0
"""A quarter of a breath: every sensor and pipeline front end runs; the suite stays short."""


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_scene_runs_briefly_and_deterministically(path):
    scenario = load_scenario(path, {"scenario.duration_s": SECONDS})
    if scenario.surface is not None:  # the faithful cross-check is compared nowhere here (its
        # IoU is tests/test_surface_pipeline.py's): the fast front end alone, as the run streams it
        scenario = scenario.model_copy(update={"surface": scenario.surface.model_copy(update={"check_every_s": 0.0})})
    runs = [simulate(scenario, keep_kinect_frames=True) for _ in range(2)]
    first, second = (run.gt.arrays() for run in runs)
    for key, value in first.items():
        assert np.array_equal(value, second[key]), key  # same file and seed, same numbers
        if value.dtype.kind == "f":
            assert np.all(np.isfinite(value)), key
    for name, sensor in runs[0].sensors.items():  # sensor noise is seeded too
        one, two = sensor.arrays(), runs[1].sensors[name].arrays()
        for key, value in one.items():
            # NaN is an observation here (an occluded marker, a failed calibration), never a crash.
            assert np.array_equal(value, two[key], equal_nan=value.dtype.kind == "f"), f"{name}.{key}"
    if "kinect" in runs[0].sensors:
        kinect = runs[0].sensors["kinect"].arrays()
        assert np.all(np.isfinite(kinect["t_s"])) and np.all(np.isfinite(kinect["depth_m"]))
        assert (kinect["depth_m"] > 0).mean() > 0.1  # the units see the torso and the couch
    assert len(first["t_s"]) == int(SECONDS * scenario.scenario.gt_rate_hz) + 1
    # The tumor moves (every scene breathes), and by less than the physiological bound.
    travel_mm = np.ptp(first["tumor_center_m"], axis=0) * 1e3
    assert 0.5 < travel_mm.max() < 60.0
    if runs[0].surface is not None:  # the surface front end's voxel models are seeded too
        a, b = runs[0].surface, runs[1].surface
        assert a.grids and not a.failed, a.failed
        assert a.t_s == b.t_s
        assert all(np.array_equal(x.index_min, y.index_min) and np.array_equal(x.occupancy, y.occupancy)
                   for x, y in zip(a.grids, b.grids))
