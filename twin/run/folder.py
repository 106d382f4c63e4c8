"""The run folder (DESIGN.md): what a run writes, and in which order.

scenario.toml (resolved) first; then, as the run goes, the ground truth in the chunked store
gt.zarr and, with --save-obs, each sensor's observations in obs/<sensor>.zarr (twin.store);
at the end gt.npz and obs/<sensor>.npz, estimates.npz and metrics.json as they exist;
`status` last ("ok", or "error: <one line>"). Starting a run removes the folder's old status,
metrics and stores, so a stale "ok" never stands next to new data, and a folder without
`status` is a run that was interrupted.

gt.npz or gt.zarr: a store whose arrays take at most the .npz budget in memory
(twin.store.NPZ_BUDGET_BYTES, 1 GiB: every default-length run) is written as its .npz and
removed, so such a folder looks as it always did; a larger one stays as the run's ground
truth, metrics.json `run.gt` says so, and `twin export-gt RUN` (`export_gt`) writes its gt.npz
when asked. Observations follow the same rule (obs/<sensor>.npz or obs/<sensor>.zarr).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.config import Scenario, scenario_to_toml
from twin.groundtruth import GT_NPZ, GT_STORE, gt_npz_arrays, open_gt_store
from twin.store import StoreError, nbytes, open_store, write_npz


def error_line(error: BaseException) -> str:
    """An error as one line for a status file or a sweep's table: its message's first non-empty
    line (multiprocessing's bootstrap error, for one, starts with a blank line), else its type's name."""
    return next((line.strip() for line in str(error).splitlines() if line.strip()), type(error).__name__)


@dataclass(frozen=True)
class Kept:
    """What `keep_truth_and_observations` left in the folder."""

    gt_note: str | None
    """None when gt.npz was written (or there was no ground truth); else where it is and how to get gt.npz."""


def _gb(n_bytes: int) -> str:
    return f"{n_bytes / 1e9:.2f} GB" if n_bytes >= 1e8 else f"{n_bytes / 1e6:.2f} MB"


class RunFolder:
    """One run's output folder."""

    def __init__(self, out_dir: Path):
        self.path = out_dir
        self._copied: list[Path] = []
        """Stores whose .npz `write_npz_copies` wrote (or that were empty): to remove."""

    def start(self, scenario: Scenario) -> None:
        """Create the folder, drop a previous run's status, metrics and stores, write scenario.toml."""
        self.path.mkdir(parents=True, exist_ok=True)
        for stale in ("status", "metrics.json"):
            (self.path / stale).unlink(missing_ok=True)
        for store in [self.gt_store, *self.obs_dir.glob("*.zarr")]:
            if store.is_dir():
                shutil.rmtree(store)
        (self.path / "scenario.toml").write_text(scenario_to_toml(scenario))

    @property
    def recording(self) -> Path:
        return self.path / "recording.rrd"

    @property
    def gt_store(self) -> Path:
        return self.path / GT_STORE

    @property
    def obs_dir(self) -> Path:
        return self.path / "obs"

    def keep_truth_and_observations(self, npz_budget_bytes: int) -> Kept:
        """Turn the closed stores into gt.npz and obs/<sensor>.npz where they fit the budget
        (and remove them), keep the larger ones; a store without a frame is removed (no file,
        as for a run that failed before its first frame). Also for a failed run: what there is."""
        kept = self.write_npz_copies(npz_budget_bytes)
        self.remove_copied_stores()
        return kept

    def write_npz_copies(self, npz_budget_bytes: int) -> Kept:
        """The first half of `keep_truth_and_observations`: write the .npz of each closed store
        that fits the budget, leaving every store in place (readers of the store, such as the
        pipelines scoring against the truth, may go on meanwhile)."""
        self._copied = []
        gt_note = None
        if self.gt_store.is_dir():
            arrays = open_store(self.gt_store)
            size = nbytes(arrays)
            if "t_s" not in arrays or arrays["t_s"].size == 0:
                self._copied.append(self.gt_store)
            elif size <= npz_budget_bytes:
                write_npz(self.path / GT_NPZ, gt_npz_arrays(arrays))
                self._copied.append(self.gt_store)
            else:
                gt_note = (f"ground truth in {GT_STORE} only ({_gb(size)} of arrays, over the {_gb(npz_budget_bytes)} "
                           f"for {GT_NPZ}): `twin export-gt {self.path}` writes {GT_NPZ}")
        for store in sorted(self.obs_dir.glob("*.zarr")):
            arrays = open_store(store)
            if "t_s" not in arrays or arrays["t_s"].size == 0:
                self._copied.append(store)
            elif nbytes(arrays) <= npz_budget_bytes:
                write_npz(store.with_suffix(".npz"), arrays)
                self._copied.append(store)
        return Kept(gt_note)

    def remove_copied_stores(self) -> None:
        """The second half: remove the stores `write_npz_copies` wrote (and the empty ones)."""
        for store in self._copied:
            shutil.rmtree(store, ignore_errors=True)
        self._copied = []

    def save_results(self, estimates: dict[str, np.ndarray], metrics: dict) -> None:
        np.savez_compressed(self.path / "estimates.npz", **estimates)
        (self.path / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")

    def finish(self, status: str) -> None:
        """Write `status` ("ok" or "error: ..."), the last file of a run."""
        (self.path / "status").write_text(f"{status}\n")


class ExportError(ValueError):
    """`export_gt` cannot write gt.npz (one line naming the folder and why)."""


def export_gt(run_dir: Path, out: Path | None = None) -> Path:
    """Write a run's chunked ground truth (RUN/gt.zarr) as gt.npz (RUN/gt.npz unless `out`),
    a block at a time (bounded memory), the same arrays the run would have written; the store
    stays. Raises ExportError when RUN has no store or the disk has less room than the arrays'
    uncompressed size (the most the .npz can take)."""
    run_dir = Path(run_dir)
    store = run_dir / GT_STORE
    if not store.is_dir():
        has_npz = (run_dir / GT_NPZ).is_file()
        raise ExportError(f"{run_dir}: no chunked ground truth ({GT_STORE})"
                          + (f"; the run wrote {GT_NPZ} already" if has_npz else ": not a run folder, or a run "
                             "that stopped before its first frame"))
    try:
        arrays = open_store(store)
    except StoreError as error:
        raise ExportError(str(error)) from None
    out = Path(out) if out is not None else run_dir / GT_NPZ
    size, free = nbytes(arrays), shutil.disk_usage(out.parent).free
    if size > free:
        raise ExportError(f"{run_dir}: {GT_NPZ} would take up to {_gb(size)}, {out.parent} has {_gb(free)} free")
    write_npz(out, gt_npz_arrays(open_gt_store(store)))
    return out
