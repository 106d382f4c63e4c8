"""The README's main job on the default scenario, as a committed result.

Runs `scenes/regular.toml` as the README's main command does (every sensor and pipeline,
Rerun saving on) into OUT/runs/regular (gitignored) and writes OUT/default_run.json: the
run's metrics.json (ground-truth motion, calibration, X-ray tracking, surface pipeline,
wall time) without its machine-specific argv, the recording and gt sizes, and the
provenance (twin.provenance: revision, clean tree, packages, machine). The README quotes
its figures from this file only.

Run: `python experiments/default_run.py [--out DIR] [--seconds S]`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twin.config import load_scenario
from twin.provenance import provenance, relative_path
from twin.run import run_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "regular.toml"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    parser.add_argument("--seconds", type=float, default=None, help="override scenario.duration_s")
    args = parser.parse_args(argv)
    overrides = {} if args.seconds is None else {"scenario.duration_s": args.seconds}
    scenario = load_scenario(SCENE, overrides)
    run_dir = args.out / "runs" / "regular"
    result = run_scenario(scenario, run_dir, rerun="save")
    metrics = dict(result.metrics)
    metrics["run"] = {k: v for k, v in metrics["run"].items() if k not in ("argv", "machine")}
    sizes = {name: (run_dir / name).stat().st_size for name in ("recording.rrd", "gt.npz", "estimates.npz")
             if (run_dir / name).is_file()}
    out = {"scenario": relative_path(SCENE), "overrides": overrides, "metrics": metrics,
           "file_bytes": sizes, "provenance": provenance()}
    path = args.out / "default_run.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"-> {relative_path(path)}")


if __name__ == "__main__":
    main()
