"""The run folder (DESIGN.md): what a run writes, and in which order.

scenario.toml (resolved) first; gt.npz, obs/<sensor>.npz (with --save-obs), estimates.npz
and metrics.json as they exist; `status` last ("ok", or "error: <one line>"). Starting a
run removes the folder's old status and metrics, so a stale "ok" never stands next to new
data, and a folder without `status` is a run that was interrupted.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from twin.config import Scenario, scenario_to_toml
from twin.groundtruth import save_gt


class RunFolder:
    """One run's output folder."""

    def __init__(self, out_dir: Path):
        self.path = out_dir

    def start(self, scenario: Scenario) -> None:
        """Create the folder, drop a previous run's status and metrics, write scenario.toml."""
        self.path.mkdir(parents=True, exist_ok=True)
        for stale in ("status", "metrics.json"):
            (self.path / stale).unlink(missing_ok=True)
        (self.path / "scenario.toml").write_text(scenario_to_toml(scenario))

    @property
    def recording(self) -> Path:
        return self.path / "recording.rrd"

    def save_truth_and_observations(self, gt: dict[str, np.ndarray] | None, sensors: dict[str, object],
                                    save_obs: bool) -> None:
        """gt.npz (if any frame was logged), and with save_obs each sensor's obs/<name>.npz
        (also for a failed run: what there is)."""
        if gt is not None and len(gt["t_s"]):
            save_gt(self.path / "gt.npz", gt)
        if save_obs:
            (self.path / "obs").mkdir(exist_ok=True)
            for name, sampler in sensors.items():
                if len(sampler.log):
                    np.savez_compressed(self.path / "obs" / f"{name}.npz", **sampler.arrays())

    def save_results(self, estimates: dict[str, np.ndarray], metrics: dict) -> None:
        np.savez_compressed(self.path / "estimates.npz", **estimates)
        (self.path / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")

    def finish(self, status: str) -> None:
        """Write `status` ("ok" or "error: ..."), the last file of a run."""
        (self.path / "status").write_text(f"{status}\n")
