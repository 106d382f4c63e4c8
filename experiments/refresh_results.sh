#!/usr/bin/env bash
# Re-make every committed result under experiments/results/ from the checked-out revision.
# Run it on a clean tree (each file records the revision and whether the tree was clean) and
# leave the tree alone while it runs; then commit experiments/results/. About 45 minutes on
# two cores, plus about 40 for the cohort's surface tables and 10 for the long run. Usage: bash experiments/refresh_results.sh [python]
set -euo pipefail
cd "$(dirname "$0")/.."
py=${1:-.venv/bin/python}
twin() { "$py" -c "from twin.cli import app; app()" "$@"; }
results=experiments/results
[ -z "$(git status --porcelain --untracked-files=no)" ] || echo "warning: the tree is dirty: these results will say so" >&2

"$py" experiments/default_run.py --out "$results"
"$py" experiments/readme_figure.py
twin bench sim --out "$results/bench_sim.json"
twin bench xray --out "$results/bench_xray.json"
twin bench kinect --out "$results/bench_kinect.json"
twin bench tracking --out "$results/bench_tracking.json"
twin bench surface --out "$results/bench_surface.json"
"$py" experiments/bench_sweep.py --ray --out "$results/bench_sweep.json"
"$py" experiments/table1_xray.py --frames 90 --rate-hz 15 --workers 2 --patterns regular --exposure-ms 0 --out "$results/table1_baselines"
# The 900-pair Table 1 is not re-made here (about 5 h on two cores, two sequences at a time): each part-table
# (experiments/table1_full.py PARTS) records its command in its provenance.json; re-run those,
# then `"$py" experiments/table1_full.py`.
"$py" experiments/surface_tables.py --seconds 60 --out "$results/surface"
"$py" experiments/cohort_motion.py --out "$results/cohort"
"$py" experiments/surface_tables.py --cohort scenes/cohort --seconds 60 --out "$results/surface_cohort"
twin bench long-run --out "$results/bench_long_run.json"
twin bench run --out "$results/bench_run.json"
"$py" experiments/profile_run.py --seconds 6 --out "$results"
"$py" experiments/realtime_levers.py --out "$results"
