"""A cProfile of the default run, as a short committed table.

Runs `scenes/regular.toml` (every sensor and pipeline, Rerun saving) for `--seconds` with
everything on one thread (`parallel = false`: cProfile sees only the thread it runs on, and
the lanes would hide their work from it), under cProfile, and writes OUT/profile_run.md: the
functions with the most cumulative time among the run's own stages and the most internal
(self) time overall, each as seconds and a share of the profiled wall time, with a same-run
reference (the numpy yardstick of `twin bench kinect`) and the provenance (revision, clean
tree, packages, machine). The stage table of `twin bench run` (bench_run.json) is the
figure to compare across machines; this file says where inside a stage the time goes.

Run: `python experiments/profile_run.py [--seconds S] [--out DIR]`.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import tempfile
import time
from pathlib import Path

from twin.bench.report import reference_numpy_ms
from twin.config import load_scenario
from twin.provenance import provenance, relative_path, revision_label
from twin.run import PipelineError, run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "regular.toml"

CUMULATIVE = (
    # (label, function name as pstats writes it, file suffix): the stages and their heavy inner calls
    ("phantom state_at", "state_at", "twin/phantom/sim.py"),
    ("  mj_step", "<built-in method mujoco._functions.mj_step>", ""),
    ("ground truth take", "take", "twin/run/runner.py"),
    ("Kinect render", "render", "twin/sensors/kinect.py"),
    ("Kinect noise (corrupt)", "corrupt", "twin/sensors/kinect.py"),
    ("  tof_noise.corrupt_depth", "corrupt_depth", "twin/sensors/tof_noise.py"),
    ("  tof_noise.corrupt_color", "corrupt_color", "twin/sensors/tof_noise.py"),
    ("surface front end push", "push", "twin/surface/pipeline.py"),
    ("  fast_grid", "fast_grid", "twin/surface/pipeline.py"),
    ("  faithful_grid", "faithful_grid", "twin/surface/pipeline.py"),
    ("    poisson_mesh", "poisson_mesh", "twin/surface/watertight.py"),
    ("    mls_smooth", "mls_smooth", "twin/surface/cloud.py"),
    ("  icp_correction", "icp_correction", "twin/surface/cloud.py"),
    ("marker tracker capture", "capture", "twin/sensors/marker_tracker.py"),
    ("  segments_blocked", "segments_blocked", "twin/sensors/marker_tracker.py"),
    ("X-ray pair frame", "frame", "twin/sensors/xray/pair.py"),
    ("  detector.corrupt", "corrupt", "twin/sensors/xray/detector.py"),
    ("Kinect-NDI cross-calibration", "cross_calibrate", "twin/sensors/cross_calibration.py"),
    ("sensor metrics (cross-calibration scoring)", "metrics", "twin/run/sensors.py"),
    ("X-ray trackers (pipeline run)", "run", "twin/run/pipelines.py"),
    ("Rerun logging", "log_state", "twin/viz.py"),
)


def _find(stats: pstats.Stats, name: str, suffix: str) -> tuple[float, float, int]:
    """(cumulative s, internal s, primitive calls) summed over the functions that match."""
    cum = tot = 0.0
    calls = 0
    for (path, _, function), (cc, _, tt, ct, _) in stats.stats.items():
        if function == name and path.replace("\\", "/").endswith(suffix):
            cum, tot, calls = cum + ct, tot + tt, calls + cc
    return cum, tot, calls


def _warm_up(out_dir: Path) -> None:
    """A 1 s run first, unprofiled: in a checkout whose numba kernels are not in their cache yet
    (a new clone or worktree: numba keys its cache by the source file's path) they compile on
    their first call, which would be most of a profiled 6 s (25 s warm against 83 s cold at
    e632532); the anatomy, the drive calibration and the lung cuts get kept the same way."""
    warm = load_scenario(SCENE, {"scenario.duration_s": 1.0, "scenario.parallel": False})
    try:
        run_scenario(warm, out_dir, rerun="none")
    except PipelineError:
        pass  # 1 s holds no breathing turn: the surface estimate refuses it, after every sensor ran


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="scenario.duration_s of the profiled run")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = parser.parse_args(argv)
    scenario = load_scenario(SCENE, {"scenario.duration_s": args.seconds, "scenario.parallel": False})
    reference_ms = reference_numpy_ms()
    profile = cProfile.Profile()
    with tempfile.TemporaryDirectory(prefix="twin-profile-") as tmp:
        _warm_up(Path(tmp) / "warm-up")
        started = time.perf_counter()
        profile.enable()
        run_scenario(scenario, Path(tmp) / "run", rerun="save")
        profile.disable()
        wall_s = time.perf_counter() - started
    stats = pstats.Stats(profile)
    prov = provenance()
    lines = [
        f"# cProfile of the default run ({args.seconds:g} s of `scenes/regular.toml`, one thread)",
        "",
        f"Made by `experiments/profile_run.py --seconds {args.seconds:g}`; git {revision_label(prov)}, "
        f"{prov['machine']['processor']} ({prov['machine']['cpus']} cpus). Profiled wall time {wall_s:.1f} s "
        f"({args.seconds / wall_s:.3f}x real time, cProfile's overhead included); same-run reference: "
        f"the numpy yardstick of `twin bench kinect` {reference_ms:.2f} ms, so the run took "
        f"{wall_s / (reference_ms / 1e3):.0f} yardsticks.",
        "",
        "| where | cumulative s | share | calls |",
        "|---|---:|---:|---:|",
    ]
    for label, name, suffix in CUMULATIVE:
        cum, _, calls = _find(stats, name, suffix)
        if calls:
            lines.append(f"| {label} | {cum:.2f} | {cum / wall_s:.0%} | {calls} |")
    lines += ["", "Most internal (self) time:", "", "| function | self s | share |", "|---|---:|---:|"]
    top = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)[:15]
    for (path, line, function), (_, _, tt, _, _) in top:
        where = relative_path(path) if path.startswith("/") else path
        where = where.split("site-packages/")[-1]
        lines.append(f"| `{function}` ({where}:{line}) | {tt:.2f} | {tt / wall_s:.0%} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "profile_run.md").write_text("\n".join(lines) + "\n\n<!-- provenance: "
                                             + json.dumps(prov, sort_keys=True) + " -->\n")
    print(f"-> {relative_path(args.out / 'profile_run.md')}")


if __name__ == "__main__":
    main()
