"""twin: a digital-twin testbed for respiratory tumor-motion tracking in robotic radiosurgery."""

from twin.headless import use_egl_when_headless

__version__ = "0.1.0"

# Before any submodule can import mujoco or OpenGL: both read their GL platform at import
# (twin.headless says why this is the one place).
use_egl_when_headless()
