"""Running a scenario: the sensor registry (`sensors`), the Pipeline protocol and its registry
(`pipelines`), and the runner that simulates, scores and writes the run folder (`runner`)."""

from twin.run.pipelines import PIPELINES, Pipeline, register_pipeline, unregister_pipeline
from twin.run.runner import (PipelineError, RerunMode, RunResult, Simulation, default_out_dir, random_streams,
                             run_scenario, simulate)
from twin.run.sensors import SENSORS, sample

__all__ = ["PIPELINES", "Pipeline", "PipelineError", "RerunMode", "RunResult", "SENSORS", "Simulation",
           "default_out_dir", "random_streams", "register_pipeline", "run_scenario", "sample", "simulate",
           "unregister_pipeline"]
