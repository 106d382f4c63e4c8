"""twin: a digital-twin testbed for respiratory tumor-motion tracking in robotic radiosurgery."""

import os
import sys

from twin.headless import use_egl_when_headless

__version__ = "0.1.0"

# Before any submodule can import mujoco or OpenGL: both read their GL platform at import
# (twin.headless says why this is the one place).
use_egl_when_headless()

# open3d brings a TBB too old for numba (numba warns, then falls back): numba's parallel kernels
# (the DRR, the scatter, the lung trees' winding numbers) try TBB last, whichever imports first.
if "numba" in sys.modules:
    sys.modules["numba"].config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
else:
    os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp workqueue tbb")
