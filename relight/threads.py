"""Independent numerical tasks on a few threads, with single-threaded BLAS in each.

numpy's BLAS calls, its large ufunc loops and scipy's sparse products release the GIL, so
threads share the cores without copying the arrays to other processes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from threadpoolctl import threadpool_limits

_R = TypeVar("_R")


def map_threads(fn: Callable[[Any], _R], tasks: Sequence[Any], workers: int) -> list[_R]:
    """``[fn(t) for t in tasks]`` on ``workers`` threads, each with single-threaded BLAS.

    Parameters
    ----------
    fn : callable
        Applied to each task; it must not write what another task reads.
    tasks : sequence
    workers : int
        Threads (``<= 1``: in the calling thread, still with one BLAS thread).

    Returns
    -------
    list
        The results in the order of ``tasks``, whatever ``workers`` is.

    Notes
    -----
    One BLAS thread per task and one task per core beats two BLAS threads per task: the
    1024 x 1024 Cholesky factorisations of the lighting QP scale poorly across threads and
    stall badly when the cores are shared (measured: 0.3 s on one thread against 1.7-8.6 s on
    two, on a loaded machine).
    """
    with threadpool_limits(limits=1, user_api="blas"):
        if workers <= 1 or len(tasks) <= 1:
            return [fn(t) for t in tasks]
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(fn, tasks))
