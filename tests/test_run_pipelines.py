"""A pipeline is one module plus one registration: a toy pipeline registered from this file
gets its estimates and its metrics section into the run folder, without editing the runner."""

import json

import numpy as np
import pytest

from twin.config import parse_scenario
from twin.run import PIPELINES, PipelineError, register_pipeline, run_scenario, unregister_pipeline

TINY = {"scenario": {"name": "toy", "duration_s": 0.5, "gt_rate_hz": 10.0}, "phantom": {"resolution": "coarse"},
        "markers": {"landmarks": ["xiphoid"]}}


class MarkerMean:
    """Toy: the tracker-frame marker centers' mean over time; 'scored' against the truth the
    runner hands it (the tumor's travel), fails on demand."""

    name, section, consumes, causal = "toy", "toy", ("markers",), False
    input_errors = (ValueError,)

    def __init__(self, fail: bool):
        self.fail = fail

    def attach(self, sim, rng):
        return []

    def run(self, sim, truth, rng, recorder):
        if self.fail:
            raise ValueError("not enough markers for a toy")
        obs = sim.sensors["markers"].arrays()
        center = np.nanmean(obs["centers_tracker_m"], axis=1)
        return ({"toy_t_s": obs["t_s"], "toy_center_m": center},
                {"samples": len(obs["t_s"]), "truth_frames": len(truth["t_s"])})


@pytest.fixture(params=[False, True], ids=["ok", "fails"])
def toy(request):
    register_pipeline("toy")(lambda scenario: MarkerMean(request.param) if scenario.markers is not None else None)
    yield request.param
    unregister_pipeline("toy")
    assert "toy" not in PIPELINES


def test_a_registered_pipeline_writes_its_estimates_and_metrics(toy, tmp_path):
    scenario = parse_scenario(TINY)
    if toy:  # its input error: recorded, the rest of the run kept, the status names it
        with pytest.raises(PipelineError, match="toy: not enough markers"):
            run_scenario(scenario, tmp_path, rerun="none")
        metrics = json.loads((tmp_path / "metrics.json").read_text())
        assert metrics["toy"] == {"error": "not enough markers for a toy"} and metrics["markers"]["samples"] == 31
        assert (tmp_path / "status").read_text() == "error: toy: not enough markers for a toy\n"
        return
    run_scenario(scenario, tmp_path, rerun="none")
    estimates = dict(np.load(tmp_path / "estimates.npz"))
    assert estimates["toy_t_s"].shape == (31,) and estimates["toy_center_m"].shape == (31, 3)  # 60 Hz, 0.5 s
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["toy"] == {"samples": 31, "truth_frames": 6}  # the truth at 10 Hz over 0.5 s
    assert (tmp_path / "status").read_text() == "ok\n"


def test_a_name_is_registered_once():
    with pytest.raises(ValueError, match="'surface' is already registered"):
        register_pipeline("surface")(lambda scenario: None)
