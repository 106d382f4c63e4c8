"""Package names loaded on first use (PEP 562), so that importing one light module of a package
does not import all of it (twin.run's and twin.surface's `__init__`: the front end's child process
needs two light modules of them, not the runner or stages 10-14). Nothing here imports the rest of twin."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_names(package: str, where: dict[str, str], namespace: dict) -> tuple[Callable, Callable]:
    """(`__getattr__`, `__dir__`) for package `package`: name -> the submodule that holds it
    (`where`), imported at the first access and kept in the package's `namespace`."""
    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{where[name]}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__
