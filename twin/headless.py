"""Headless OpenGL: render through EGL (Mesa on the CPU, or the GPU's driver) when there is no display.

Both GL users read their platform once, at import: MuJoCo reads MUJOCO_GL at `import
mujoco` (with MUJOCO_GL=egl that import already loads PyOpenGL), and PyOpenGL reads
PYOPENGL_PLATFORM at its first `import OpenGL` (pyrender, for the Kinect renderer). So
the choice must be made before either is imported: `twin/__init__.py` calls
`use_egl_when_headless()` once, which covers the CLI, sweep workers, experiments,
notebooks and tests alike. Values already in the environment are kept (set
PYOPENGL_PLATFORM or MUJOCO_GL yourself, before importing twin, to choose another
platform).
"""

from __future__ import annotations

import os


def use_egl() -> None:
    """Select EGL for MuJoCo and PyOpenGL, unless already chosen in the environment."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def use_egl_when_headless() -> bool:
    """`use_egl()` when there is no X display (DISPLAY unset or empty); True if it did."""
    if os.environ.get("DISPLAY"):
        return False
    use_egl()
    return True


__all__ = ["use_egl", "use_egl_when_headless"]
