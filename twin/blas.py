"""One BLAS thread for the small products of the hot paths.

Multi-threaded OpenBLAS gains little on products of a few hundred rows or a few channels,
and on a loaded machine (or beside numba's, Open3D's or OpenCV's own threads) its spinning
threads stall for many times the work (experiments/results/notes/tracking_performance.md and
xray_pair_speed.md: the X-ray transmission's 8 x 11 by 11 x 16k blocks).
"""

from __future__ import annotations

import contextlib


def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries (numpy's and scipy's), made once at
    import so that its cost is not charged to the first call; None without threadpoolctl."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return None
    return ThreadpoolController()


_BLAS = _blas_controller()


def one_blas_thread():
    """Context limiting BLAS to one thread (~0.1 ms to enter); no-op without threadpoolctl."""
    return contextlib.nullcontext() if _BLAS is None else _BLAS.limit(limits=1, user_api="blas")
