"""What each lever that changes what is simulated buys in speed, and what it costs in the results.

Issue 16 asks for 1x real time on two cores for `scenes/regular.toml`; the default run needs
more CPU time for 20 s simulated than two cores give in 20 s (40 CPU-s; `cpu_s` in
experiments/results/bench_run.json).
What is left to cut changes what the twin simulates or measures, which is the user's choice;
this experiment gives that choice its numbers. Each variant is the default scenario with a few
keys overridden, run once as `twin run` runs it (parallel lanes, Rerun saving) in this process
(twin.bench.run.timed_run), with the numpy yardstick timed before each run as the same-run
reference; each variant runs `--repeats` times in interleaved rounds and its times are the
medians. For each: wall time, realtime factor, CPU time and the bound it sets on two cores,
and the figures a user reads off a run (surface pipeline, X-ray trackers, Kinect-NDI
calibration) with the ground truth's own tumor trajectory compared with the default's.

The physics timestep is not a lever at the default drive: its explicit critically damped
spring (twin.phantom.sim) is stable only for 2 pi drive_hz timestep_s <= 0.83, and the default
(12 Hz, 10 ms) is at 0.75.

Run: `python experiments/realtime_levers.py [--seconds S] [--repeats N] [--out DIR]` (about 7 minutes a round on a
2-core machine); writes OUT/realtime_levers.json and OUT/realtime_levers.md.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from twin.bench.report import reference_numpy_ms
from twin.bench.run import timed_run
from twin.config import load_scenario
from twin.provenance import provenance, relative_path

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "regular.toml"

VARIANTS: dict[str, dict[str, float]] = {
    "default": {},
    "kinect 15 Hz": {"kinect.rate_hz": 15.0},
    "surface 15 Hz": {"surface.rate_hz": 15.0},
    "no faithful checks": {"surface.check_every_s": 0.0},
    "X-ray 2.5 Hz": {"xray.rate_hz": 2.5},
    "kinect 15 Hz, no checks": {"kinect.rate_hz": 15.0, "surface.check_every_s": 0.0},
    "kinect 10 Hz, no checks": {"kinect.rate_hz": 10.0, "surface.check_every_s": 0.0},
    "kinect 15 Hz, no checks, X-ray 2.5 Hz": {"kinect.rate_hz": 15.0, "surface.check_every_s": 0.0,
                                              "xray.rate_hz": 2.5},
    "kinect 10 Hz, no checks, X-ray 2.5 Hz": {"kinect.rate_hz": 10.0, "surface.check_every_s": 0.0,
                                              "xray.rate_hz": 2.5},
}
"""Name -> the scenario keys it overrides."""

READ = {
    # column -> the metrics.json path it reads
    "surface RMSE mm": ("surface", "rmse_feature_mm"),
    "surface Pearson": ("surface", "pearson_feature"),
    "marker RMSE mm": ("surface", "rmse_marker_mm"),
    "fast/faithful IoU": ("surface", "voxel_iou_fast_vs_faithful"),
    "2DR mm": ("xray", "2dr-layered", "err3d_mm_mean"),
    "2DR failures": ("xray", "2dr-layered", "failure_rate"),
    "3DR mm": ("xray", "3dr-layered", "err3d_mm_mean"),
    "template mm": ("xray", "template", "err3d_mm_mean"),
    "NDI err RMS mm": ("calibration", "ndi_err_rms_mm"),
}


def _read(metrics: dict, path: tuple[str, ...]):
    for key in path:
        if not isinstance(metrics, dict) or key not in metrics:
            return None
        metrics = metrics[key]
    return metrics


def _tumor_vs_default_mm(gt: Path, default_gt: Path) -> float:
    """Largest distance between this run's ground-truth tumor center and the default run's at
    the same ground-truth times, mm (0 when the levers leave the physics as it was)."""
    with np.load(gt) as a, np.load(default_gt) as b:
        if not np.array_equal(a["t_s"], b["t_s"]):
            raise ValueError(f"{gt} samples the ground truth at other times than {default_gt}")
        return float(np.linalg.norm(a["tumor_center_m"] - b["tumor_center_m"], axis=1).max() * 1e3)


def _variant_run(overrides: dict, seconds: float | None, run_dir: Path, default_gt: Path | None) -> dict:
    """One timed run of a variant: its times, the yardstick just before it, and what it reads off."""
    keys = dict(overrides)
    if seconds is not None:
        keys["scenario.duration_s"] = seconds
    scenario = load_scenario(SCENE, keys)
    duration_s = scenario.scenario.duration_s
    yardstick_ms = reference_numpy_ms()
    run = timed_run(scenario, run_dir, parallel=True)
    return {"simulated_s": duration_s, "wall_s": run["wall_s"], "cpu_s": run["cpu_s"],
            "reference_numpy_ms": yardstick_ms, "wall_s_over_reference_numpy": run["wall_s"] / (yardstick_ms / 1e3),
            "status": (run_dir / "status").read_text().strip(),
            "tumor_gt_max_diff_vs_default_mm": _tumor_vs_default_mm(run_dir / "gt.npz", default_gt or run_dir / "gt.npz"),
            "read": {column: _read(run["metrics"], path) for column, path in READ.items()}}


def _row(name: str, overrides: dict, runs: list[dict]) -> dict:
    """A variant's row: the median of its runs' times (each run's kept), its results (the same in
    every run: a run's results do not depend on its timing; checked)."""
    if any(r["read"] != runs[0]["read"] or r["status"] != runs[0]["status"] for r in runs):
        raise RuntimeError(f"variant {name!r}: its runs gave different results")
    wall_s, cpu_s = float(np.median([r["wall_s"] for r in runs])), float(np.median([r["cpu_s"] for r in runs]))
    duration_s = runs[0]["simulated_s"]
    return {"variant": name, "overrides": overrides, "runs": len(runs), "wall_s": wall_s,
            "realtime_factor": duration_s / wall_s, "realtime_factor_runs": [duration_s / r["wall_s"] for r in runs],
            "cpu_s": cpu_s, "realtime_factor_cpu_bound": duration_s * os.cpu_count() / cpu_s,
            "reference_numpy_ms": [r["reference_numpy_ms"] for r in runs],
            "wall_s_over_reference_numpy": float(np.median([r["wall_s_over_reference_numpy"] for r in runs])),
            "status": runs[0]["status"], "tumor_gt_max_diff_vs_default_mm": runs[0]["tumor_gt_max_diff_vs_default_mm"],
            **runs[0]["read"]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--seconds", type=float, default=None, help="override scenario.duration_s")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each variant, in interleaved rounds")
    args = parser.parse_args(argv)
    runs: dict[str, list[dict]] = {name: [] for name in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="twin-levers-") as tmp:
        # Unmeasured: the first run in a process pays its imports and numba's cache loads.
        timed_run(load_scenario(SCENE, {"scenario.duration_s": 1.0}), Path(tmp) / "warm-up", parallel=True)
        default_gt = None
        for round_ in range(args.repeats):  # rounds, so that a machine's drift falls on every variant alike
            for k, (name, overrides) in enumerate(VARIANTS.items()):
                run_dir = Path(tmp) / f"round{round_}-{k}"
                runs[name].append(_variant_run(overrides, args.seconds, run_dir, default_gt))
                default_gt = default_gt or run_dir / "gt.npz"
                print(f"{name}: {runs[name][-1]['simulated_s'] / runs[name][-1]['wall_s']:.2f}x", flush=True)
        rows = [_row(name, VARIANTS[name], runs[name]) for name in VARIANTS]
    out = {"experiment": "realtime_levers", "scenario": relative_path(SCENE), "simulated_s": runs["default"][0]["simulated_s"],
           "cores": os.cpu_count(), "repeats": args.repeats, "rows": rows,
           "provenance": provenance()}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "realtime_levers.json").write_text(json.dumps(out, indent=2) + "\n")
    (args.out / "realtime_levers.md").write_text(_table(out))
    print(f"-> {relative_path(args.out / 'realtime_levers.json')}")


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, list):
        return ", ".join(_cell(v) for v in value)
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _table(out: dict) -> str:
    prov = out["provenance"]
    columns = ["realtime_factor", "realtime_factor_runs", "cpu_s", "realtime_factor_cpu_bound", "wall_s_over_reference_numpy",
               "tumor_gt_max_diff_vs_default_mm", *READ]
    lines = [f"# Realtime levers: `{out['scenario']}`, {out['simulated_s']:g} s simulated, {out['cores']} cores",
             "",
             f"Made by `experiments/realtime_levers.py` at git {prov['git_revision'][:7]} "
             f"(clean: {prov['git_clean']}), {prov['machine']['processor']}. Each variant ran {out['repeats']} "
             "times with the parallel lanes, in interleaved rounds; the times are medians (`realtime_factor_runs` "
             "gives each run's), `wall_s_over_reference_numpy` a run's wall time in numpy yardsticks timed "
             "just before it. The results are each variant's (the same in every run).",
             "",
             "| variant | " + " | ".join(columns) + " |",
             "|---|" + "---:|" * len(columns)]
    for row in out["rows"]:
        lines.append(f"| {row['variant']} | " + " | ".join(_cell(row[c]) for c in columns) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
