"""Parameter sweeps: a sweep file expands to scenario points, runs them, tabulates and checks.

Sweep file (TOML), one `[sweep]` table:

```toml
[sweep]
name = "ci"
base = "../regular.toml"          # relative to the sweep file
replicates = 1                    # each replicate gets its own seed
seed = 0                          # draws of the range axes
drop = ["kinect", "surface"]      # optional tables of the base switched off
[sweep.set]                       # dotted keys set on every point, before the axes
"scenario.duration_s" = 5.0
[sweep.axes]                      # dotted keys of the scenario
"breathing.hysteresis_mm" = [0.0, 2.0, 4.0]                 # grid values
"tumor.contrast" = { low = 0.2, high = 0.8, samples = 4 }   # random, seeded; log = true: log-uniform
[sweep.bounds]                    # metrics.json keys, dotted, and what each must keep
"xray.3dr.err3d_px_mean" = { max = 1.5 }
"gt.hysteresis_mm" = { near = "breathing.hysteresis_mm", tol = 1.0 }
[[sweep.xfail]]                   # a region where the methods are known to break
when = { "tumor.contrast" = { max = 0.1 } }
bounds = ["xray.3dr.err3d_px_mean"]   # default: every bound and the point's status
reason = "..."
```

Points are the product of the grid axes (in file order, the last axis fastest) with the
`samples` joint draws of the range axes (every range axis of a sweep draws the same number of
samples, uniformly, from one generator seeded by `sweep.seed`; two integer ends draw integers;
floats are rounded to 6 significant digits), each times `replicates`. Replicate 0 keeps the
point's seed; replicate r > 0 gets `SeedSequence([seed, r])`'s first word. Every point is
re-validated as a scenario (twin.config), and its id is a hash of its resolved scenario
(`scenario_to_toml`), so it does not depend on the sweep file's axis order or place, and a resumed
sweep recognizes finished points. Two points that resolve to the same scenario are an error.

Sweep folder (`--out DIR`): `sweep.toml` (the file as given), `plan.json` (every point: id,
replicate, axis values; the bounds), `points/<id>/` (the point's run folder, twin.run),
`results.jsonl` (one row per finished point, appended and flushed as it finishes: the record a
killed sweep keeps), and `results.parquet` + `results.csv` (the table of the plan's points in
plan order, rewritten atomically after each point). A row holds `point`, `point_id`,
`replicate`, the axis values under their dotted keys (lists as JSON text), `scenario.seed`,
`status` ("ok" or "failed"), `error` (the status file's line), `run_dir`, `wall_s`, and every
metric of metrics.json under `metrics.<dotted key>` (the prefix keeps metrics apart from
parameters of the same name, e.g. `xray.rate_hz`); numeric lists are expanded to `.0`, `.1`,
... and other lists kept as JSON text. `--resume` keeps the row of every point whose folder
says "ok" (rebuilding it from metrics.json when the kill fell between the status and the row)
and runs the rest again (failed, interrupted, new).

Each point runs with `rerun="none"` (no recording; `twin run` a point's scenario.toml to see it).
A point whose status is not "ok" (a diverging simulation, a pipeline that failed, a crashed
worker) is a row with status "failed" and its error, and the sweep goes on.

Checks (`check_bounds`, `twin sweep --check`): every bound at every "ok" point (a metric that
is not a number, e.g. a tracker that lost every frame, breaks its bound); a failed point breaks
the pseudo-bound "status". Inside a [[sweep.xfail]] region (conditions on axes) the listed
breaks are expected ("xfail") and a point that keeps them is reported as "xpass", which fails
only a `strict = true` region. Ids hold the trace file's resolved path for trace scenarios, so
those ids depend on where the repository lies.

Executors (a small registry, `EXECUTORS`): `serial` in this process; `process`, a local
`ProcessPoolExecutor` (spawned workers, each limited to cpus / workers threads); `ray`, plain
Ray tasks (`ray.init()` honours RAY_ADDRESS: the same command runs on a cluster where twin is
installed and DIR is shared storage), the optional extra `twin[ray]`. Timing columns
(`is_timing_column`) differ between runs; every other column is the same for every executor.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from twin.config import Scenario, ScenarioError, parse_scenario, scenario_to_toml, set_dotted
from twin.schema import read_toml

SWEEP_KEYS = ("name", "base", "replicates", "seed", "drop", "set", "axes", "bounds", "xfail", "description")
DROPPABLE = ("markers", "kinect", "xray", "tracking", "surface")
BOOKKEEPING = ("point", "point_id", "replicate", "status", "error", "run_dir", "wall_s")
METRICS_PREFIX = "metrics."


class SweepError(ValueError):
    """A sweep that cannot be run, with a one-line message naming the file and the key."""


# ----------------------------------------------------------------------------- the sweep file


@dataclass(frozen=True)
class GridAxis:
    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class RangeAxis:
    key: str
    low: float
    high: float
    samples: int
    log: bool = False

    @property
    def integer(self) -> bool:
        return isinstance(self.low, int) and isinstance(self.high, int)

    def draw(self, rng: np.random.Generator) -> list[Any]:
        if self.integer:
            if self.log:
                values = np.exp(rng.uniform(math.log(self.low), math.log(self.high + 1), self.samples))
                return [int(min(self.high, math.floor(v))) for v in values]
            return [int(v) for v in rng.integers(self.low, self.high + 1, self.samples)]
        if self.log:
            values = np.exp(rng.uniform(math.log(self.low), math.log(self.high), self.samples))
        else:
            values = rng.uniform(self.low, self.high, self.samples)
        return [float(f"{v:.6g}") for v in values]


Axis = GridAxis | RangeAxis


@dataclass(frozen=True)
class Bound:
    """What a metric must keep at every point: min <= value <= max, or |value - point[near]| <= tol."""

    metric: str
    """metrics.json key, dotted (e.g. xray.3dr.err3d_px_mean)."""
    min: float | None = None
    max: float | None = None
    near: str | None = None
    """An axis key: the value must be within `tol` of the point's value of that axis."""
    tol: float | None = None

    def describe(self) -> str:
        if self.near is not None:
            return f"|value - {self.near}| <= {self.tol:g}"
        parts = ([f">= {self.min:g}"] if self.min is not None else []) + ([f"<= {self.max:g}"] if self.max is not None else [])
        return " and ".join(parts)

    def violation(self, row: dict[str, Any]) -> str | None:
        """Why the row breaks this bound (None: it keeps it). A missing value breaks it."""
        value = row.get(METRICS_PREFIX + self.metric)
        if not _is_number(value) or not math.isfinite(value):
            return f"{self.metric} = {value!r}: no number (bound {self.describe()})"
        if self.near is not None:
            target = row.get(self.near)
            if abs(value - target) > self.tol:
                return f"{self.metric} = {value:.4g}, {self.near} = {target:g}: differ by more than {self.tol:g}"
        if self.min is not None and value < self.min:
            return f"{self.metric} = {value:.4g} < min {self.min:g}"
        if self.max is not None and value > self.max:
            return f"{self.metric} = {value:.4g} > max {self.max:g}"
        return None


@dataclass(frozen=True)
class Condition:
    """One axis's part of an xfail region: equal to one of `values`, or within [min, max]."""

    key: str
    values: tuple[Any, ...] | None = None
    min: float | None = None
    max: float | None = None

    def holds(self, row: dict[str, Any]) -> bool:
        value = row.get(self.key)
        if self.values is not None:
            return any(_same(value, v) for v in self.values)
        if not _is_number(value):
            return False
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


@dataclass(frozen=True)
class XFail:
    """A known-breaking region: inside it, breaking the listed bounds is expected."""

    when: tuple[Condition, ...]
    reason: str
    bounds: tuple[str, ...] | None = None
    """Metrics whose bounds may break here, and "status" for a failed point; None: all."""
    strict: bool = False
    """A point of the region that keeps its bounds (an unexpected pass) fails the check."""

    def covers(self, row: dict[str, Any], metric: str) -> bool:
        return all(c.holds(row) for c in self.when) and (self.bounds is None or metric in self.bounds)


@dataclass(frozen=True)
class Point:
    index: int
    point_id: str
    replicate: int
    params: dict[str, Any]
    """Axis values, by dotted key."""
    scenario: Scenario

    def label(self) -> str:
        inner = ", ".join(f"{k} = {_text(v)}" for k, v in self.params.items())
        return f"point {self.index} ({self.point_id}{', replicate ' + str(self.replicate) if self.replicate else ''}"\
               f"{': ' + inner if inner else ''})"


@dataclass(frozen=True)
class Sweep:
    path: Path
    name: str
    base: Path
    replicates: int = 1
    seed: int = 0
    drop: tuple[str, ...] = ()
    fixed: dict[str, Any] = field(default_factory=dict)
    """[sweep.set]: dotted keys set on every point."""
    axes: tuple[Axis, ...] = ()
    bounds: tuple[Bound, ...] = ()
    xfail: tuple[XFail, ...] = ()
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    """The [sweep] table as read (plan.json keeps it)."""

    @property
    def axis_keys(self) -> list[str]:
        return [a.key for a in self.axes]

    def points(self) -> list[Point]:
        """Every point of the sweep, validated, in plan order (see the module docstring)."""
        try:
            base_data = tomllib.loads(self.base.read_text())
        except FileNotFoundError:
            raise SweepError(f"{self.path}: sweep.base = {str(self.raw.get('base'))!r}: no such scenario file "
                             f"(resolved to {self.base})") from None
        except tomllib.TOMLDecodeError as error:
            raise SweepError(f"{self.path}: sweep.base {self.base}: not valid TOML: {error}") from None
        for table in self.drop:
            base_data.pop(table, None)
        for dotted, value in self.fixed.items():
            set_dotted(base_data, dotted, value)

        grid = [a for a in self.axes if isinstance(a, GridAxis)]
        ranges = [a for a in self.axes if isinstance(a, RangeAxis)]
        rng = np.random.default_rng(self.seed)
        draws = [a.draw(rng) for a in ranges]
        samples = list(zip(*draws)) if ranges else [()]
        points: list[Point] = []
        seen: dict[str, Point] = {}
        for grid_values in itertools.product(*(a.values for a in grid)):
            for range_values in samples:
                values = dict(zip([a.key for a in grid], grid_values)) | dict(zip([a.key for a in ranges], range_values))
                params = {key: values[key] for key in self.axis_keys}  # file order
                data = copy.deepcopy(base_data)
                for dotted, value in params.items():
                    set_dotted(data, dotted, value)
                scenario = self._validate(data, params)
                for replicate in range(self.replicates):
                    if replicate:
                        seed = replicate_seed(scenario.scenario.seed, replicate)
                        set_dotted(data, "scenario.seed", seed)
                        replica = self._validate(data, params)
                    else:
                        replica = scenario
                    point = Point(len(points), point_id(replica), replicate, params, replica)
                    if point.point_id in seen:
                        raise SweepError(f"{self.path}: {point.label()} and {seen[point.point_id].label()} resolve "
                                         "to the same scenario (repeated axis value?)")
                    seen[point.point_id] = point
                    points.append(point)
        return points

    def _validate(self, data: dict[str, Any], params: dict[str, Any]) -> Scenario:
        try:
            return parse_scenario(data, source=self.base)
        except ScenarioError as error:
            where = ", ".join(f"{k} = {_text(v)}" for k, v in params.items()) or "the base with [sweep.set]"
            raise SweepError(f"{self.path}: sweep point {{{where}}}: {error}") from None


def replicate_seed(seed: int, replicate: int) -> int:
    """The scenario seed of replicate r > 0 of a point whose own seed is `seed`."""
    return int(np.random.SeedSequence([seed, replicate]).generate_state(1)[0])


def point_id(scenario: Scenario) -> str:
    """12 hex digits of the SHA-256 of the resolved scenario's TOML text."""
    return hashlib.sha256(scenario_to_toml(scenario).encode()).hexdigest()[:12]


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file (not yet its points: `Sweep.points()`); raises SweepError."""
    path = Path(path)
    data = read_toml(path, "sweep", SweepError)
    extra = sorted(set(data) - {"sweep"})
    if extra or "sweep" not in data:
        raise SweepError(f"{path}: a sweep file holds one [sweep] table"
                         + (f"; unknown top-level key {extra[0]!r}" if extra else "; none found"))
    raw = data["sweep"]
    where = str(path)
    _known(where, "sweep", raw, SWEEP_KEYS)

    name = raw.get("name")
    if not isinstance(name, str) or not name or not all(c.isalnum() or c in "_.-" for c in name):
        raise SweepError(f"{where}: sweep.name = {name!r}: needs a short identifier (letters, digits, _ . -)")
    base = raw.get("base")
    if not isinstance(base, str) or not base:
        raise SweepError(f"{where}: sweep.base = {base!r}: needs the base scenario file, relative to the sweep file")
    replicates = _int(where, "sweep.replicates", raw.get("replicates", 1), 1, 1000)
    seed = _int(where, "sweep.seed", raw.get("seed", 0), 0, 2**32 - 1)
    drop = raw.get("drop", [])
    if not isinstance(drop, list) or any(d not in DROPPABLE for d in drop):
        raise SweepError(f"{where}: sweep.drop = {drop!r}: a list of tables to switch off, from {', '.join(DROPPABLE)}")
    fixed = _table(where, "sweep.set", raw.get("set", {}))
    fixed = dict(_flatten_spec(fixed, lambda v: False))

    axes_raw = _table(where, "sweep.axes", raw.get("axes", {}))
    axes: list[Axis] = []
    for key, spec in _flatten_spec(axes_raw, _is_spec):
        axes.append(_axis(where, key, spec))
    counts = {a.samples for a in axes if isinstance(a, RangeAxis)}
    if len(counts) > 1:
        first = next(a for a in axes if isinstance(a, RangeAxis))
        other = next(a for a in axes if isinstance(a, RangeAxis) and a.samples != first.samples)
        raise SweepError(f"{where}: sweep.axes.{other.key!r}.samples = {other.samples}: range axes are drawn jointly, "
                         f"so each needs the same samples as {first.key!r} ({first.samples})")
    keys = [a.key for a in axes]
    bounds = parse_bounds(where, raw.get("bounds", {}), keys)
    xfail = parse_xfail(where, raw.get("xfail", []), keys)
    return Sweep(path=path, name=name, base=(path.parent / base).resolve(), replicates=replicates, seed=seed,
                 drop=tuple(drop), fixed=fixed, axes=tuple(axes), bounds=bounds, xfail=xfail, raw=raw)


def parse_bounds(where: str, raw: Any, axis_keys: list[str]) -> tuple[Bound, ...]:
    """[sweep.bounds] (also read back from plan.json by the report)."""
    table = _table(where, "sweep.bounds", raw)
    bounds = []
    for metric, spec in _flatten_spec(table, _is_spec):
        key = f"sweep.bounds.{metric!r}"
        if not isinstance(spec, dict):
            raise SweepError(f"{where}: {key} = {spec!r}: needs a table {{ min = .., max = .. }} or {{ near = AXIS, tol = .. }}")
        _known(where, key, spec, ("min", "max", "near", "tol"))
        for name in ("min", "max", "tol"):
            if name in spec and not _is_number(spec[name]):
                raise SweepError(f"{where}: {key}.{name} = {spec[name]!r}: needs a number")
        if "near" in spec:
            if spec["near"] not in axis_keys:
                raise SweepError(f"{where}: {key}.near = {spec['near']!r}: needs an axis of this sweep "
                                 f"({', '.join(axis_keys) or 'none'})")
            if "tol" not in spec or spec["tol"] < 0:
                raise SweepError(f"{where}: {key}: near needs tol >= 0")
        elif "min" not in spec and "max" not in spec:
            raise SweepError(f"{where}: {key}: needs min, max, or near with tol")
        if "min" in spec and "max" in spec and spec["min"] > spec["max"]:
            raise SweepError(f"{where}: {key}: min = {spec['min']} > max = {spec['max']}")
        bounds.append(Bound(metric=metric, min=spec.get("min"), max=spec.get("max"), near=spec.get("near"),
                            tol=spec.get("tol")))
    return tuple(bounds)


def parse_xfail(where: str, raw: Any, axis_keys: list[str]) -> tuple[XFail, ...]:
    """[[sweep.xfail]] (also read back from plan.json by the report)."""
    if not isinstance(raw, list) or any(not isinstance(x, dict) for x in raw):
        raise SweepError(f"{where}: sweep.xfail: needs an array of tables [[sweep.xfail]] with when, reason, bounds")
    out = []
    for i, entry in enumerate(raw):
        key = f"sweep.xfail[{i}]"
        _known(where, key, entry, ("when", "reason", "bounds", "strict"))
        reason = entry.get("reason")
        if not isinstance(reason, str) or not reason:
            raise SweepError(f"{where}: {key}.reason: needs the reason the methods are known to break there")
        when = _table(where, f"{key}.when", entry.get("when"))
        if not when:
            raise SweepError(f"{where}: {key}.when: needs at least one axis condition")
        conditions = []
        for axis, spec in _flatten_spec(when, _is_spec):
            if axis not in axis_keys and axis not in ("replicate", "scenario.seed"):
                raise SweepError(f"{where}: {key}.when.{axis!r}: needs an axis of this sweep ({', '.join(axis_keys)})")
            if isinstance(spec, dict):
                _known(where, f"{key}.when.{axis!r}", spec, ("min", "max"))
                conditions.append(Condition(axis, min=spec.get("min"), max=spec.get("max")))
            else:
                conditions.append(Condition(axis, values=tuple(spec) if isinstance(spec, list) else (spec,)))
        bounds = entry.get("bounds")
        if bounds is not None and (not isinstance(bounds, list) or not all(isinstance(b, str) for b in bounds)):
            raise SweepError(f"{where}: {key}.bounds = {bounds!r}: needs a list of bounded metrics (or \"status\")")
        strict = entry.get("strict", False)
        if not isinstance(strict, bool):
            raise SweepError(f"{where}: {key}.strict = {strict!r}: needs true or false")
        out.append(XFail(when=tuple(conditions), reason=reason, bounds=tuple(bounds) if bounds is not None else None,
                         strict=strict))
    return tuple(out)


def _axis(where: str, key: str, spec: Any) -> Axis:
    name = f"sweep.axes.{key!r}"
    if isinstance(spec, list):
        if not spec:
            raise SweepError(f"{where}: {name} = []: needs at least one value")
        for a, b in itertools.combinations(spec, 2):
            if _same(a, b):
                raise SweepError(f"{where}: {name} lists {_text(a)} twice")
        return GridAxis(key, tuple(spec))
    if isinstance(spec, dict):
        _known(where, name, spec, ("low", "high", "samples", "log"))
        low, high, samples, log = spec.get("low"), spec.get("high"), spec.get("samples"), spec.get("log", False)
        if not _is_number(low) or not _is_number(high) or low >= high:
            raise SweepError(f"{where}: {name}: needs numbers low < high, got low = {low!r}, high = {high!r}")
        samples = _int(where, f"{name}.samples", samples, 1, 100_000)
        if not isinstance(log, bool) or (log and low <= 0):
            raise SweepError(f"{where}: {name}.log = {log!r}: needs true or false (true needs low > 0)")
        return RangeAxis(key, low, high, samples, log)
    raise SweepError(f"{where}: {name} = {spec!r}: needs a list of values (grid) or "
                     "{ low = .., high = .., samples = N } (random)")


def _is_spec(value: Any) -> bool:
    """A table of settings ({ low = .., high = .. }, { max = .. }), not a level of a dotted key."""
    return isinstance(value, dict) and any(not isinstance(v, dict) for v in value.values())


def _flatten_spec(table: dict[str, Any], is_leaf: Callable[[Any], bool]) -> Iterator[tuple[str, Any]]:
    """Dotted keys of a table written either quoted ("a.b" = v) or nested (a.b = v)."""
    for key, value in table.items():
        if isinstance(value, dict) and not is_leaf(value):
            for inner, leaf in _flatten_spec(value, is_leaf):
                yield f"{key}.{inner}", leaf
        else:
            yield key, value


def _known(where: str, key: str, table: dict[str, Any], allowed: Iterable[str]) -> None:
    for name in table:
        if name not in allowed:
            raise SweepError(f"{where}: unknown key {key}.{name}; allowed here: {', '.join(allowed)}")


def _table(where: str, key: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SweepError(f"{where}: {key} = {value!r}: needs a table of dotted keys")
    return value


def _int(where: str, key: str, value: Any, low: int, high: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise SweepError(f"{where}: {key} = {value!r}: needs an integer in [{low}, {high}]")
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _same(a: Any, b: Any) -> bool:
    if _is_number(a) and _is_number(b):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return a == b


def _text(value: Any) -> str:
    return json.dumps(value) if isinstance(value, (list, dict, str)) else f"{value:g}" if isinstance(value, float) else str(value)


# ------------------------------------------------------------------------------- running points


def run_point(scenario: Scenario, point_dir: str, threads: int | None = None) -> dict[str, Any]:
    """Run one point into its folder (in whatever process the executor chose) and return its
    outcome: status ("ok" / "failed"), error (the status file's line), metrics (metrics.json,
    also for a pipeline that failed after the simulation), wall_s. Never raises for a failed
    run: the sweep goes on."""
    _worker_setup(threads)
    from twin.run import run_scenario

    folder = Path(point_dir)
    started = time.perf_counter()
    raised = None
    try:
        run_scenario(scenario, folder, rerun="none")
    except Exception as error:  # recorded from the status file; the sweep goes on
        raised = str(error).splitlines()[0] if str(error) else type(error).__name__
    wall_s = time.perf_counter() - started
    return outcome_from_folder(folder, wall_s, raised)


def outcome_from_folder(folder: Path, wall_s: float | None = None, raised: str | None = None) -> dict[str, Any]:
    status_file = folder / "status"
    status = status_file.read_text().strip() if status_file.is_file() else None
    metrics_file = folder / "metrics.json"
    metrics = json.loads(metrics_file.read_text()) if metrics_file.is_file() else None
    if status == "ok":
        return {"status": "ok", "error": None, "metrics": metrics, "wall_s": wall_s}
    error = status.removeprefix("error:").strip() if status else (raised or "run ended without a status")
    return {"status": "failed", "error": error, "metrics": metrics, "wall_s": wall_s}


def _worker_setup(threads: int | None) -> None:
    if not os.environ.get("DISPLAY"):  # as twin.cli: headless GL through EGL, before any GL import
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if threads is None:
        return
    # Workers share the cores: each gets cpus / workers threads (numba's DRR, BLAS), not all.
    import sys

    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=threads)
    if "numba" in sys.modules:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    else:
        os.environ["NUMBA_NUM_THREADS"] = str(threads)


@dataclass(frozen=True)
class Task:
    point: Point
    point_dir: Path
    threads: int | None


Outcome = dict[str, Any]


class Executor(Protocol):
    """Runs tasks and yields each with its outcome as it finishes (any order)."""

    name: str
    workers: int

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]: ...


def _crashed(error: BaseException) -> Outcome:
    message = str(error).splitlines()[0] if str(error) else type(error).__name__
    return {"status": "failed", "error": f"worker died: {message}", "metrics": None, "wall_s": None}


class SerialExecutor:
    name = "serial"

    def __init__(self, workers: int | None = None):
        self.workers = 1

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        for task in tasks:
            yield task, run_point(task.point.scenario, str(task.point_dir), task.threads)


class ProcessExecutor:
    """A local pool of spawned processes (not forked: numba's and EGL's state do not survive a fork)."""

    name = "process"

    def __init__(self, workers: int | None = None):
        self.workers = workers or os.cpu_count() or 1

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if not tasks:
            return
        threads = max(1, (os.cpu_count() or 1) // self.workers)
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(tasks)),
                                   mp_context=multiprocessing.get_context("spawn"), initializer=_die_with_parent)
        try:
            futures = {pool.submit(run_point, t.point.scenario, str(t.point_dir), threads): t for t in tasks}
            for future in as_completed(futures):
                try:
                    outcome = future.result()
                except Exception as error:  # the worker process died (BrokenProcessPool): recorded, resumable
                    outcome = _crashed(error)
                yield futures[future], outcome
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _die_with_parent() -> None:
    """A pool worker ends with the sweep (Linux): a killed sweep leaves no orphan still writing
    into a point folder that the resumed sweep runs again."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


class RayExecutor:
    """Plain Ray tasks, one CPU each. `ray.init()` honours RAY_ADDRESS; without it a local Ray
    starts with `workers` CPUs (all, when not given). At most `workers` tasks are in flight."""

    name = "ray"

    def __init__(self, workers: int | None = None):
        self.workers = workers or 0

    def map(self, tasks: list[Task]) -> Iterator[tuple[Task, Outcome]]:
        try:
            import ray
        except ImportError:
            raise SweepError("--executor ray needs Ray: pip install 'twin[ray]'") from None
        if not tasks:
            return
        started_here = not ray.is_initialized()
        if started_here:
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "warning"}
            if not os.environ.get("RAY_ADDRESS") and self.workers:
                options["num_cpus"] = self.workers
            ray.init(**options)
        if not self.workers:
            self.workers = int(ray.cluster_resources().get("CPU", 1))
        remote = ray.remote(num_cpus=1, max_retries=0)(run_point)
        try:
            queue = list(tasks)
            pending: dict[Any, Task] = {}
            while queue or pending:
                while queue and len(pending) < self.workers:
                    task = queue.pop(0)
                    pending[remote.remote(task.point.scenario, str(task.point_dir), 1)] = task
                done, _ = ray.wait(list(pending), num_returns=1)
                task = pending.pop(done[0])
                try:
                    outcome = ray.get(done[0])
                except Exception as error:  # a worker crash (RayError): recorded, resumable
                    outcome = _crashed(error)
                yield task, outcome
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if started_here:
                ray.shutdown()


EXECUTORS: dict[str, Callable[[int | None], Executor]] = {
    "serial": SerialExecutor, "process": ProcessExecutor, "ray": RayExecutor}


# ---------------------------------------------------------------------------------- results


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
                "wall_s": outcome["wall_s"]})
    row.update(flatten_metrics(outcome["metrics"]))
    return row


def is_timing_column(name: str) -> bool:
    """Columns that differ from run to run (wall clock, machine, argv); the rest is deterministic."""
    return (name == "wall_s" or name.endswith(".wall_s") or "realtime_factor" in name or ".ms_" in name
            or name.startswith("metrics.run.argv") or name.startswith("metrics.run.machine"))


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


# ---------------------------------------------------------------------------------- the sweep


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


# ----------------------------------------------------------------------------------- bounds


@dataclass(frozen=True)
class Verdict:
    kind: str
    """"violation" (fails the check), "xfail" (an expected failure), "xpass" (a point of a
    known-breaking region that kept its bounds: fails only if the region is strict), "missing"
    (a planned point without a row: fails)."""
    point: int
    point_id: str
    params: dict[str, Any]
    metric: str
    message: str
    reason: str | None = None
    strict: bool = False

    @property
    def fails(self) -> bool:
        return self.kind in ("violation", "missing") or (self.kind == "xpass" and self.strict)

    def line(self) -> str:
        where = ", ".join(f"{k} = {_text(v)}" for k, v in self.params.items())
        why = f" (expected: {self.reason})" if self.reason else ""
        return f"{self.kind.upper()} point {self.point} ({self.point_id}{': ' + where if where else ''}): {self.message}{why}"


def check_bounds(bounds: Iterable[Bound], xfail: Iterable[XFail], rows: list[dict[str, Any]],
                 plan: list[dict[str, Any]] | None = None, axis_keys: Iterable[str] = ()) -> list[Verdict]:
    """Every bound at every row; a failed point breaks the pseudo-bound "status". `plan` (the
    plan.json points), when given, also reports planned points without a row."""
    bounds, xfail, axis_keys = list(bounds), list(xfail), list(axis_keys)
    verdicts: list[Verdict] = []
    by_id = {row["point_id"]: row for row in rows}
    for entry in plan or []:
        if entry["point_id"] not in by_id:
            verdicts.append(Verdict("missing", entry["point"], entry["point_id"], entry["params"], "status",
                                    "no result (the sweep has not run this point)"))
    for row in rows:
        params = {k: row.get(k) for k in axis_keys}
        checks = {"status": None if row["status"] == "ok" else f"point failed: {row.get('error')}"}
        if row["status"] == "ok":  # a failed point has no metric to bound: its status is the violation
            checks.update({b.metric: b.violation(row) for b in bounds})
        for metric, broken in checks.items():
            if broken is None:
                continue
            region = next((x for x in xfail if x.covers(row, metric)), None)
            if region is None:
                verdicts.append(Verdict("violation", row["point"], row["point_id"], params, metric, broken))
            else:
                verdicts.append(Verdict("xfail", row["point"], row["point_id"], params, metric, broken, region.reason))
        for region in xfail:
            covered = [m for m in checks if region.covers(row, m)]
            if covered and not any(checks[m] for m in covered):
                listed = ", ".join(region.bounds) if region.bounds is not None else "every bound"
                verdicts.append(Verdict("xpass", row["point"], row["point_id"], params, listed,
                                        f"{listed} kept inside a known-breaking region", region.reason, region.strict))
    return verdicts


def check_sweep_dir(sweep_dir: Path) -> list[Verdict]:
    """The bounds of plan.json at the rows of results.parquet."""
    plan = json.loads((Path(sweep_dir) / "plan.json").read_text())
    where = str(Path(sweep_dir) / "plan.json")
    spec = plan["spec"]
    return check_bounds(parse_bounds(where, spec.get("bounds", {}), plan["axes"]),
                        parse_xfail(where, spec.get("xfail", []), plan["axes"]),
                        read_table(sweep_dir), plan["points"], plan["axes"])
