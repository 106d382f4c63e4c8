"""The import contracts in pyproject.toml ([tool.importlinter]) hold, and would catch a
pipeline that reaches back to the phantom."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--config", str(root / "pyproject.toml"), "--no-cache"], cwd=root,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def copy(tmp_path_factory):
    root = tmp_path_factory.mktemp("arch")
    shutil.copytree(ROOT / "twin", root / "twin", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


def test_the_contracts_hold(copy):
    result = lint(copy)
    assert result.returncode == 0, result.stdout[-3000:]
    assert "Contracts: 4 kept, 0 broken." in result.stdout


def test_a_pipeline_importing_the_phantom_breaks_them(copy):
    voxel = copy / "twin" / "surface" / "voxel.py"
    original = voxel.read_text()
    voxel.write_text(original + "\nfrom twin.phantom import Phantom  # noqa: E402,F401\n")
    try:
        result = lint(copy)
    finally:
        voxel.write_text(original)
    assert result.returncode == 1
    assert "Pipelines see observations only: never the phantom, the scoring or the runner BROKEN" in result.stdout
    assert "twin.surface.voxel -> twin.phantom" in result.stdout
