"""What every part of a sweep file shares: SweepError (one line naming the file and the key),
the checks of a table's keys and values, dotted keys written quoted ("a.b" = v) or nested
(a.b = v), and how axis values are compared and printed."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator
from typing import Any


class SweepError(ValueError):
    """A sweep that cannot be run, with a one-line message naming the file and the key."""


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
