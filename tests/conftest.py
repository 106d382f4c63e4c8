import os
from pathlib import Path

import pytest

from twin.headless import use_egl

# Tests render through EGL (Mesa on the CPU) even where there is a display; before any GL import.
use_egl()
if os.environ.get("PYTEST_XDIST_WORKER"):
    # Each xdist worker has a core: no BLAS, OpenMP (Open3D) or llvmpipe (Mesa's renderer)
    # thread pools fighting over both. numba keeps its threads (tests compare 1 against many).
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS"):
        os.environ.setdefault(name, "1")

ROOT = Path(__file__).resolve().parents[1]
# Anatomies built by the tests are kept between test processes here, not in the user's cache
# (twin.phantom.anatomy; the key holds the anatomy code, so a changed build is never loaded).
os.environ.setdefault("TWIN_CACHE_DIR", str(ROOT / ".pytest_cache" / "twin"))
SCENES = sorted((ROOT / "scenes").glob("*.toml"))


@pytest.fixture
def write_toml(tmp_path):
    """Write a scenario file from text and return its path."""
    def write(text: str, name: str = "scenario.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path
    return write


SPREAD_MODULES = {"test_scenes", "test_fidelity", "test_tumor_motion"}
"""Modules whose tests share no fixture: each test may go to either xdist worker."""


LONG_FIRST = ("test_surface_pipeline", "test_sweep", "test_fidelity", "test_tumor_motion", "test_scenes")
"""Modules whose groups take minutes: handed out first, so that no worker is left alone with
one of them at the end."""


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's loadgroup: a module's tests stay on one worker (its module-scoped
    fixtures, often a whole run, are built once), except in SPREAD_MODULES and tests that name
    their own `xdist_group` (an expensive test that shares nothing, so it can run beside them).
    The long modules go first (LONG_FIRST)."""
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__, len(rank)))
    for item in items:
        if item.get_closest_marker("xdist_group") is None and item.module.__name__ not in SPREAD_MODULES:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
