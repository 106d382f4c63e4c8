"""Running a scenario: the sensor registry (`sensors`), the Pipeline protocol and its registry
(`pipelines`), and the runner that simulates, scores and writes the run folder (`runner`).

The names below are imported on first use (PEP 562): a process that needs only a light module of
this package, such as the front end's child (`consumer_process`), does not import the runner and
everything it needs (~1.5 CPU-s)."""

from __future__ import annotations

from twin.lazy import lazy_names

_WHERE = {"PIPELINES": "pipelines", "Pipeline": "pipelines", "register_pipeline": "pipelines",
          "unregister_pipeline": "pipelines", "PipelineError": "runner", "RerunMode": "runner",
          "RunResult": "runner", "Simulation": "runner", "default_out_dir": "runner", "random_streams": "runner",
          "run_scenario": "runner", "simulate": "runner", "SENSORS": "sensors", "sample": "sensors"}

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())
