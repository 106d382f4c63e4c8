"""`twin bench long-run`: a 10-minute run of the default phantom in bounded memory.

The run is `twin run` itself, in a child process, on the default scenario (scenes/regular.toml)
with the sensors that no pipeline of such a run needs switched off (Kinect, X-ray and their
pipelines) and the marker tracker on, with --save-obs and no recording (a recording holds
the skin of every frame: it is a file of its own size, not the run's memory). The figure is
the child's peak resident set (ru_maxrss from wait4: the whole process, its children
included), against 4 GB; as same-run references, the same scenario run for 20 s the same way
(its peak RSS: what does not grow with the length) and the numpy yardstick of `twin bench
kinect`. The ground truth is then read back (open_gt) and a slice of the skin checked.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from twin.bench.report import reference_numpy_ms
from twin.config import load_scenario, scenario_to_toml
from twin.groundtruth import GT_NPZ, GT_STORE, open_gt
from twin.provenance import relative_path
from twin.store import nbytes, open_store

MEMORY_LIMIT_BYTES = 4e9
"""The bound a 10-minute run must fit in (issue 13, item 4)."""


def _du_bytes(path: Path) -> int:
    """Bytes on disk of a file or a folder's files."""
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


_MEASURE = ("import os, sys; pid = os.posix_spawn(sys.executable, [sys.executable, *sys.argv[2:]], os.environ); "
            "_, status, usage = os.wait4(pid, 0); open(sys.argv[1], 'w').write(str(usage.ru_maxrss)); "
            "sys.exit(os.waitstatus_to_exitcode(status))")
"""A small Python that starts the command and writes its ru_maxrss (KiB) to a file. Linux starts a
process's ru_maxrss at the resident set of the process it was spawned from (exec keeps the old
image's high-water mark): spawned straight from a large parent (a test worker of 6 GB), the child
reads 6 GB. Spawned from this ~10 MB one, it reads its own."""


def _run_child(scene: Path, out_dir: Path, seconds: float) -> dict:
    """`twin run` in a child process: its wall time, peak RSS (wait4's, of that child and its
    children, through _MEASURE) and its one-line output."""
    command = ["-c", "from twin.cli import app; app()", "run", str(scene), "--out", str(out_dir),
               "--duration", repr(seconds), "--rerun", "none", "--save-obs"]
    with tempfile.TemporaryFile("w+") as stdout, tempfile.TemporaryFile("w+") as stderr, \
            tempfile.TemporaryDirectory() as tmp:
        rss_file = Path(tmp) / "maxrss_kib"
        started = time.perf_counter()
        code = subprocess.run([sys.executable, "-c", _MEASURE, str(rss_file), *command], stdout=stdout,
                              stderr=stderr, text=True).returncode
        wall_s = time.perf_counter() - started
        stdout.seek(0)
        stderr.seek(0)
        output, errors = stdout.read().strip(), stderr.read().strip()
        peak_kib = int(rss_file.read_text()) if rss_file.is_file() else 0
    if code != 0:
        raise RuntimeError(f"twin run exited {code}: {(errors or output).splitlines()[-1:]}")
    return {"wall_s": wall_s, "peak_rss_bytes": peak_kib * 1024, "output": output}


def _read_back(run_dir: Path) -> dict:
    """Open the run's ground truth and read a one-second slice of the skin from its middle."""
    started = time.perf_counter()
    gt = open_gt(run_dir)
    skin, skin_t_s, t_s = gt["skin_vertices_m"], gt["skin_t_s"], gt["t_s"]
    middle = len(skin_t_s) // 2
    rate = 1.0 / float(skin_t_s[1] - skin_t_s[0]) if len(skin_t_s) > 1 else 1.0
    rows = slice(middle, min(middle + max(1, round(rate)), len(skin_t_s)))
    block = np.asarray(skin[rows])
    read_s = time.perf_counter() - started
    every = round(len(t_s) / len(skin_t_s)) if len(skin_t_s) else 1
    return {
        "gt_frames": int(len(t_s)), "gt_skin_frames": int(skin.shape[0]), "skin_vertices": int(skin.shape[1]),
        "gt_slice_frames": int(block.shape[0]), "gt_slice_finite": bool(np.isfinite(block).all()),
        "gt_skin_times_on_tumor_times": bool(np.array_equal(np.asarray(t_s)[::every][:len(skin_t_s)], skin_t_s)),
        "gt_tumor_finite": bool(np.isfinite(gt["tumor_center_m"]).all()),
        "gt_open_and_slice_s": read_s,
    }


def bench_long_run(scenario_path: Path = Path("scenes/regular.toml"), seconds: float = 600.0,
                   reference_seconds: float = 20.0, work_dir: Path | None = None) -> dict:
    """Run the scenario (markers on, Kinect and X-ray off) for `seconds` and `reference_seconds`
    in child processes; peak RSS, wall time, store size and the read-back check (module docstring)."""
    sc = load_scenario(scenario_path, {"scenario.duration_s": seconds})
    if sc.markers is None:
        raise ValueError(f"{scenario_path}: the long-run benchmark needs [markers]")
    sc = sc.model_copy(update={"kinect": None, "xray": None, "tracking": None, "surface": None})
    reference_ms = reference_numpy_ms()
    with tempfile.TemporaryDirectory(prefix="twin-long-run-", dir=work_dir) as tmp:
        scene = Path(tmp) / f"{sc.scenario.name}.toml"
        scene.write_text(scenario_to_toml(sc))
        short = _run_child(scene, Path(tmp) / "reference", reference_seconds)
        shutil.rmtree(Path(tmp) / "reference")
        run_dir = Path(tmp) / "long"
        long = _run_child(scene, run_dir, seconds)
        store = run_dir / GT_STORE
        gt_file = GT_STORE if store.is_dir() else GT_NPZ
        read_back = _read_back(run_dir)
        obs = sorted(p.name for p in (run_dir / "obs").iterdir()) if (run_dir / "obs").is_dir() else []
        metrics_gt = json.loads((run_dir / "metrics.json").read_text())["gt"]
        status = (run_dir / "status").read_text().strip()
        gt_disk = _du_bytes(run_dir / gt_file)
        gt_array_bytes = nbytes(open_store(store)) if store.is_dir() else None
    return {
        "benchmark": "long_run",
        "scenario": relative_path(scenario_path),
        "sensors": [name for name in ("markers", "kinect", "xray") if getattr(sc, name) is not None],
        "simulated_s": seconds,
        "gt_rate_hz": sc.scenario.gt_rate_hz,
        "gt_skin_rate_hz": sc.scenario.gt_skin_rate_hz or sc.scenario.gt_rate_hz,
        "status": status,
        "wall_s": long["wall_s"],
        "realtime_factor": seconds / long["wall_s"],
        "peak_rss_bytes": long["peak_rss_bytes"],
        "peak_rss_gb": long["peak_rss_bytes"] / 1e9,
        "memory_limit_gb": MEMORY_LIMIT_BYTES / 1e9,
        "under_memory_limit": bool(long["peak_rss_bytes"] < MEMORY_LIMIT_BYTES),
        "gt_file": gt_file,
        "gt_disk_bytes": gt_disk,
        "gt_array_bytes": gt_array_bytes,
        "obs_files": obs,
        **read_back,
        "gt_metrics": metrics_gt,
        "run_output": long["output"].replace(str(run_dir), "RUN"),
        "reference_simulated_s": reference_seconds,
        "reference_wall_s": short["wall_s"],
        "reference_peak_rss_bytes": short["peak_rss_bytes"],
        "peak_rss_over_reference": long["peak_rss_bytes"] / short["peak_rss_bytes"],
        "reference_numpy_ms": reference_ms,
        "wall_s_over_reference_numpy": long["wall_s"] / (reference_ms / 1e3),
        "load_average_1min": os.getloadavg()[0],
    }
