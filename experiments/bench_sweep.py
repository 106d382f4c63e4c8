"""Benchmark of `twin sweep`: points per minute of the CI sweep with 1 and 2 workers.

Runs scenes/sweeps/ci.toml (24 points of 5 s: coarse phantom, 256 px X-ray pair, 2DR + 3DR) from
scratch into a temporary folder with the process executor at 1 and 2 workers, and, with --ray
(needs twin[ray]), with Ray tasks at 2 workers, timing Ray's local start apart. Each result:
wall_s of the whole sweep (pool start included), points_per_min, s_per_point (mean wall time
of one point inside its worker) and speedup against 1 worker (the same-run yardstick on a
noisy machine). Writes experiments/results/bench_sweep.json with its provenance
(twin.provenance: revision, clean tree, packages, machine).

Run: `python experiments/bench_sweep.py [--sweep FILE] [--ray] [--out JSON]`.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from twin.provenance import provenance  # noqa: E402
from twin.sweep import load_sweep, run_sweep  # noqa: E402


def measure(sweep_path: Path, executor: str, workers: int) -> dict:
    sweep = load_sweep(sweep_path)
    with tempfile.TemporaryDirectory() as folder:
        summary = run_sweep(sweep, Path(folder) / "sweep", executor=executor, workers=workers)
    point_s = [r["wall_s"] for r in summary.rows if r["wall_s"] is not None]
    return {"executor": executor, "workers": workers, "points": summary.points, "ok": summary.ok,
            "failed": summary.failed, "wall_s": summary.wall_s, "points_per_min": summary.points_per_min,
            "s_per_point": sum(point_s) / len(point_s) if point_s else None}


def ray_start_s() -> float:
    import ray

    started = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    elapsed = time.perf_counter() - started
    ray.shutdown()
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, default=ROOT / "scenes" / "sweeps" / "ci.toml")
    parser.add_argument("--ray", action="store_true", help="Also time Ray tasks (needs twin[ray]).")
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "bench_sweep.json")
    args = parser.parse_args()

    runs = [measure(args.sweep, "process", 1), measure(args.sweep, "process", 2)]
    result: dict = {"sweep": str(args.sweep.relative_to(ROOT) if args.sweep.is_relative_to(ROOT) else args.sweep),
                    "runs": runs}
    if args.ray:
        import ray

        result["ray_version"] = ray.__version__
        result["ray_start_s"] = ray_start_s()
        runs.append(measure(args.sweep, "ray", 2))
    for run in runs:
        run["speedup_vs_1_worker"] = runs[0]["wall_s"] / run["wall_s"]
    result["provenance"] = provenance()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for run in runs:
        print(f"{run['executor']:>7} x{run['workers']}: {run['points']} points in {run['wall_s']:.1f} s, "
              f"{run['points_per_min']:.1f} points/min, {run['s_per_point']:.2f} s per point, "
              f"speedup {run['speedup_vs_1_worker']:.2f}")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
