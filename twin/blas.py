"""One thread for the libraries' own pools: BLAS for the small products of the hot paths, and
BLAS and OpenCV for a whole run.

Multi-threaded OpenBLAS gains little on products of a few hundred rows or a few channels,
and on a loaded machine (or beside numba's, Open3D's or OpenCV's own threads) its spinning
threads stall for many times the work (experiments/results/notes/tracking_performance.md and
xray_pair_speed.md: the X-ray transmission's 8 x 11 by 11 x 16k blocks). A run keeps its cores
busy with its own lanes and processes (twin.run.sensors, twin.run.consumer_process), so there
the pools' workers only add CPU time: in a default parallel run, numpy's and scipy's OpenBLAS
servers and an OpenCV worker spinning in sched_yield took ~3 CPU-s between them
(experiments/results/notes/run_speed.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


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


@contextlib.contextmanager
def one_thread_per_library() -> Iterator[None]:
    """Context limiting BLAS (numpy's and scipy's) and OpenCV to one thread each, as a run wants;
    the previous counts are restored at exit. A BLAS result can change in its last bits with the
    thread count (the surface pipeline's LLE coordinates by ~6e-15 between one thread and two):
    with one, a run's results no longer depend on the machine's cores, and its parallel and serial
    modes, both under this context, stay the same bit for bit."""
    import cv2

    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with one_blas_thread():
            yield
    finally:
        cv2.setNumThreads(cv_threads)
