"""The base of every configuration model, and the error a bad scenario raises.

Kept apart from twin.config so that each component can define its own config beside its
code (twin.sensors.xray.config, twin.sensors.kinect, ...) while twin.config assembles
them into the Scenario, without a circular import.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict


class ScenarioError(ValueError):
    """A scenario that cannot be run, with a one-line message for the user."""


class Frozen(BaseModel):
    """Frozen, keyword-only config: unknown keys are errors, each field documents itself."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


def read_toml(path: Path, what: str, error: type[Exception] = ScenarioError) -> dict[str, Any]:
    """The tables of a TOML file; `error` (one line naming the file) if it is missing or not TOML."""
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except tomllib.TOMLDecodeError as decode_error:
        raise error(f"{path}: not valid TOML: {decode_error}") from None
