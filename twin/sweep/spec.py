"""The sweep file and its points: parsing and validation, grid and random axes, replicates, ids.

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
Ids hold the trace file's resolved path for trace scenarios, so those ids depend on where the
repository lies. The bounds and xfail tables are read by twin.sweep.bounds.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from twin.config import Scenario, ScenarioError, parse_scenario, scenario_to_toml, set_dotted
from twin.schema import read_toml
from twin.sweep.bounds import Bound, XFail, parse_bounds, parse_xfail
from twin.sweep.fields import SweepError, _flatten_spec, _int, _is_number, _is_spec, _known, _same, _table, _text

SWEEP_KEYS = ("name", "base", "replicates", "seed", "drop", "set", "axes", "bounds", "xfail", "description")
DROPPABLE = ("markers", "kinect", "xray", "tracking", "surface")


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
