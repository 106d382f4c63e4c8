"""Headless GL: importing twin chooses EGL for MuJoCo and PyOpenGL without a display, before
either is imported, and leaves a display's or the user's own choice alone."""

import os
import subprocess
import sys

from conftest import ROOT

PROBE = ("import sys, os, twin; "
         "print(os.environ.get('MUJOCO_GL'), os.environ.get('PYOPENGL_PLATFORM'), "
         "'mujoco' in sys.modules or 'OpenGL' in sys.modules)")


def probe(**env: str) -> list[str]:
    base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    result = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, cwd=ROOT, capture_output=True,
                            text=True, timeout=60, check=True)
    return result.stdout.split()


def test_without_a_display_twin_chooses_egl_before_any_gl_import():
    assert probe() == ["egl", "egl", "False"]
    assert probe(DISPLAY="") == ["egl", "egl", "False"]


def test_a_display_or_an_explicit_choice_is_kept():
    assert probe(DISPLAY=":0") == ["None", "None", "False"]
    assert probe(PYOPENGL_PLATFORM="osmesa") == ["egl", "osmesa", "False"]
