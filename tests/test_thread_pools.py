"""A run keeps BLAS and OpenCV to one thread each (twin.blas.one_thread_per_library): their pools'
workers only add CPU time beside the run's own lanes and processes."""

import cv2
import pytest
from threadpoolctl import threadpool_info

import twin.run.runner as runner
from twin.blas import one_thread_per_library
from twin.config import load_scenario
from conftest import ROOT


def _blas_threads() -> set[int]:
    return {lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}


def test_one_thread_per_library_limits_and_restores():
    cv2.setNumThreads(2)
    try:
        with one_thread_per_library():
            assert cv2.getNumThreads() == 1
            assert _blas_threads() == {1}
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(-1)


def test_a_run_works_with_one_thread_per_library(monkeypatch, tmp_path):
    seen = {}

    def record(*args):
        seen["cv2"], seen["blas"] = cv2.getNumThreads(), _blas_threads()
        raise RuntimeError("stop here")

    monkeypatch.setattr(runner, "_run_into_folder", record)
    scenario = load_scenario(ROOT / "scenes" / "regular.toml", {"scenario.duration_s": 1.0})
    with pytest.raises(RuntimeError, match="stop here"):
        runner.run_scenario(scenario, tmp_path / "run")
    assert seen == {"cv2": 1, "blas": {1}}
