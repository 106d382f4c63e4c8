"""`run_sweep`: a sweep's points into its folder, resumably, and the summary line.

Sweep folder (`--out DIR`): `sweep.toml` (the file as given), `plan.json` (every point: id,
replicate, axis values; the bounds), `points/<id>/` (the point's run folder, twin.run), and the
result store (twin.sweep.store: results.jsonl, results.parquet, results.csv). `--resume` keeps
the row of every point whose folder says "ok" (rebuilding it from metrics.json when the kill
fell between the status and the row) and runs the rest again (failed, interrupted, new).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from twin.sweep.executors import EXECUTORS, Task, outcome_from_folder
from twin.sweep.fields import SweepError
from twin.sweep.spec import Point, Sweep
from twin.sweep.store import ResultStore, _atomic, make_row


@dataclass
class SweepSummary:
    name: str
    out_dir: Path
    executor: str
    workers: int
    points: int
    ran: int
    ok: int
    failed: int
    resumed: int
    wall_s: float
    rows: list[dict[str, Any]] = field(repr=False, default_factory=list)

    @property
    def points_per_min(self) -> float | None:
        return self.ran / self.wall_s * 60.0 if self.ran and self.wall_s > 0 else None

    def line(self) -> str:
        rate = f", {self.points_per_min:.1f} points/min" if self.points_per_min else ""
        return (f"sweep {self.name}: {self.points} points, {self.ok} ok, {self.failed} failed"
                f" ({self.ran} run, {self.resumed} kept from before) in {self.wall_s:.1f} s"
                f"{rate} [{self.executor} x{self.workers}] -> {self.out_dir}")


def _write_plan(sweep: Sweep, points: list[Point], out_dir: Path) -> None:
    plan = {
        "name": sweep.name, "sweep_file": str(sweep.path.resolve()), "base": str(sweep.base),
        "axes": sweep.axis_keys, "replicates": sweep.replicates, "spec": sweep.raw,
        "points": [{"point": p.index, "point_id": p.point_id, "replicate": p.replicate, "params": p.params}
                   for p in points],
    }
    _atomic(out_dir / "plan.json", lambda path: path.write_text(json.dumps(plan, indent=1) + "\n"))
    _atomic(out_dir / "sweep.toml", lambda path: path.write_text(sweep.path.read_text()))


def run_sweep(sweep: Sweep, out_dir: Path, executor: str = "serial", workers: int | None = None,
              resume: bool = False, progress: bool = False,
              on_row: Callable[[dict[str, Any]], None] | None = None) -> SweepSummary:
    """Run every point not yet finished into out_dir/points/<id> (see the module docstring);
    returns the summary with the table's rows. Raises SweepError before running anything for a
    bad sweep, an unknown executor, or an existing sweep folder without `resume`."""
    if executor not in EXECUTORS:
        raise SweepError(f"--executor {executor!r}: allowed {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers {workers}: needs at least 1")
    points = sweep.points()
    out_dir = Path(out_dir)
    store = ResultStore(out_dir)
    if not resume and (store.jsonl.exists() or any((out_dir / "points").glob("*"))):
        raise SweepError(f"{out_dir} already holds a sweep: pass --resume to continue it, or choose another --out")
    if resume and (out_dir / "plan.json").is_file():
        earlier = json.loads((out_dir / "plan.json").read_text())["name"]
        if earlier != sweep.name:
            raise SweepError(f"{out_dir} holds sweep {earlier!r}, not {sweep.name!r}: choose another --out")
    (out_dir / "points").mkdir(parents=True, exist_ok=True)
    _write_plan(sweep, points, out_dir)
    store.load()

    started = time.perf_counter()
    todo: list[Task] = []
    resumed = 0
    for point in points:
        folder = out_dir / "points" / point.point_id
        status = folder / "status"
        if status.is_file() and status.read_text().strip() == "ok":
            resumed += 1
            if store.rows.get(point.point_id, {}).get("status") != "ok":  # killed after the run, before its row
                store.append(make_row(point, outcome_from_folder(folder)))
        else:
            todo.append(Task(point, folder, None))
    store.write_tables(points)

    runner = EXECUTORS[executor](workers)
    counts = {"ok": 0, "failed": 0}
    from tqdm import tqdm

    with tqdm(total=len(points), initial=resumed, desc=f"sweep {sweep.name}", unit="point",
              disable=not progress, leave=False) as bar:
        for task, outcome in runner.map(todo):
            row = make_row(task.point, outcome)
            store.append(row)
            store.write_tables(points)
            counts[outcome["status"]] += 1
            if on_row is not None:
                on_row(row)
            bar.update(1)
            bar.set_postfix(failed=counts["failed"])
    rows = store.write_tables(points)
    return SweepSummary(name=sweep.name, out_dir=out_dir, executor=runner.name, workers=runner.workers,
                        points=len(points), ran=len(todo), ok=sum(r["status"] == "ok" for r in rows),
                        failed=sum(r["status"] != "ok" for r in rows), resumed=resumed,
                        wall_s=time.perf_counter() - started, rows=rows)
