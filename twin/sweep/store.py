"""The result store of a sweep folder: results.jsonl, results.parquet, results.csv; read_table.

`results.jsonl` holds one row per finished point, appended and flushed as it finishes (the
record a killed sweep keeps); `results.parquet` + `results.csv` are the table of the plan's
points in plan order, rewritten atomically after each point. A row holds `point`, `point_id`,
`replicate`, the axis values under their dotted keys (lists as JSON text), `scenario.seed`,
`status` ("ok" or "failed"), `error` (the status file's line), `run_dir`, `wall_s`, `node` (the
Ray node id that ran the point with the ray executor, else empty), and every
metric of metrics.json under `metrics.<dotted key>` (the prefix keeps metrics apart from
parameters of the same name, e.g. `xray.rate_hz`); numeric lists are expanded to `.0`, `.1`,
... and other lists kept as JSON text.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from twin.sweep.fields import SweepError, _is_number

if TYPE_CHECKING:
    from twin.sweep.executors import Outcome
    from twin.sweep.spec import Point

BOOKKEEPING = ("point", "point_id", "replicate", "status", "error", "run_dir", "wall_s", "node")
METRICS_PREFIX = "metrics."


def flatten_metrics(metrics: dict[str, Any] | None, prefix: str = METRICS_PREFIX) -> dict[str, Any]:
    """metrics.json as dotted columns: numeric lists expanded to .0, .1, ...; other lists as JSON."""
    flat: dict[str, Any] = {}

    def walk(key: str, value: Any) -> None:
        if isinstance(value, dict):
            for inner, leaf in value.items():
                walk(f"{key}.{inner}" if key else inner, leaf)
        elif isinstance(value, list) and value and all(v is None or _is_number(v) for v in value):
            for i, leaf in enumerate(value):
                flat[f"{prefix}{key}.{i}"] = leaf
        elif isinstance(value, list):
            flat[prefix + key] = json.dumps(value)
        else:
            flat[prefix + key] = value

    walk("", metrics or {})
    return flat


def make_row(point: Point, outcome: Outcome) -> dict[str, Any]:
    row: dict[str, Any] = {"point": point.index, "point_id": point.point_id, "replicate": point.replicate}
    row.update({k: json.dumps(v) if isinstance(v, (list, dict)) else v for k, v in point.params.items()})
    row["scenario.seed"] = point.scenario.scenario.seed
    row.update({"status": outcome["status"], "error": outcome["error"], "run_dir": f"points/{point.point_id}",
                "wall_s": outcome["wall_s"], "node": outcome.get("node")})
    row.update(flatten_metrics(outcome["metrics"]))
    return row


def is_timing_column(name: str) -> bool:
    """Columns that differ from run to run (wall clock, machine, argv, Ray node, whether the point
    ran on one thread: `metrics.run.parallel`, the executor's choice); the rest is deterministic."""
    return (name in ("wall_s", "node", "metrics.run.parallel") or name.endswith(".wall_s") or "realtime_factor" in name
            or ".ms_" in name or name.startswith("metrics.run.argv") or name.startswith("metrics.run.machine"))


class ResultStore:
    """results.jsonl (append-only, flushed per row) and the tables rebuilt from it."""

    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.jsonl = out_dir / "results.jsonl"
        self.rows: dict[str, dict[str, Any]] = {}

    def load(self) -> None:
        """Rows of an earlier run (the latest row per point wins); a line cut by a kill is dropped."""
        if not self.jsonl.is_file():
            return
        text = self.jsonl.read_text()
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
            self.jsonl.write_text(text)
        for line in text.splitlines():
            row = json.loads(line)
            self.rows[row["point_id"]] = row

    def append(self, row: dict[str, Any]) -> None:
        with self.jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.rows[row["point_id"]] = row

    def write_tables(self, points: list[Point]) -> list[dict[str, Any]]:
        """results.csv and results.parquet of the plan's points that have a row, in plan order."""
        rows = [self.rows[p.point_id] for p in points if p.point_id in self.rows]
        columns = table_columns(rows)
        _atomic(self.out_dir / "results.csv", lambda path: _write_csv(path, rows, columns))
        _atomic(self.out_dir / "results.parquet", lambda path: _write_parquet(path, rows, columns))
        return rows


def table_columns(rows: list[dict[str, Any]]) -> list[str]:
    """Bookkeeping first, then every other key in order of first appearance."""
    seen: dict[str, None] = {}
    for row in rows:
        seen.update(dict.fromkeys(row))
    ordered = [c for c in ("point", "point_id", "replicate") if c in seen]
    rest = [c for c in seen if c not in BOOKKEEPING and not c.startswith(METRICS_PREFIX)]
    tail = [c for c in BOOKKEEPING[3:] if c in seen]
    return ordered + rest + tail + [c for c in seen if c.startswith(METRICS_PREFIX)]


def _column_kind(values: list[Any]) -> str:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return "bool"
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "int"
    if present and all(_is_number(v) for v in present):
        return "float"
    return "string"


def _write_parquet(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64(), "string": pa.string()}
    arrays = {}
    for column in columns:
        values = [row.get(column) for row in rows]
        kind = _column_kind(values)
        if kind == "float":
            values = [float(v) if v is not None else None for v in values]
        elif kind == "string":
            values = [v if v is None or isinstance(v, str) else json.dumps(v) for v in values]
        arrays[column] = pa.array(values, type=types[kind])
    pq.write_table(pa.table(arrays), path)


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: "" if row.get(c) is None else row[c] for c in columns})


def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def read_table(sweep_dir: Path) -> list[dict[str, Any]]:
    """The rows of results.parquet, as dicts."""
    import pyarrow.parquet as pq

    path = Path(sweep_dir) / "results.parquet"
    if not path.is_file():
        raise SweepError(f"{sweep_dir}: no results.parquet (not a sweep folder, or no point finished yet)")
    return pq.read_table(path).to_pylist()
