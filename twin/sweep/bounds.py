"""Bounds and expected failures: what a sweep's metrics must keep, and where they may break.

Checks (`check_bounds`, `twin sweep --check`): every bound at every "ok" point (a metric that
is not a number, e.g. a tracker that lost every frame, breaks its bound); a failed point breaks
the pseudo-bound "status". Inside a [[sweep.xfail]] region (conditions on axes) the listed
breaks are expected ("xfail") and a point that keeps them is reported as "xpass", which fails
only a `strict = true` region.

[sweep.bounds] and [[sweep.xfail]] are read from the sweep file (twin.sweep.spec) and read back
from plan.json by `check_sweep_dir` and the report (twin.report).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twin.sweep.fields import SweepError, _flatten_spec, _is_number, _is_spec, _known, _same, _table, _text
from twin.sweep.store import METRICS_PREFIX, read_table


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
