"""An order-preserving parallel map over processes, for ``--jobs N``.

``simulate`` maps its levels and ``perturb`` its pairs (or serials) through
:func:`parallel_map`. Each task must be a top-level (picklable) function of picklable arguments
whose result depends on its arguments alone -- never on the process it ran in -- so ``jobs=4``
returns exactly what ``jobs=1`` returns. Workers are started with the ``spawn`` method (the same
on Linux, macOS and Windows; no state leaks in from the parent by ``fork``), and each worker's
numerical libraries and the batched Monte Carlo engine run single-threaded so N workers use N
cores, not N times the threads.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TypeVar

__all__ = ["parallel_map", "effective_jobs"]

T = TypeVar("T")
R = TypeVar("R")

#: thread-count variables of the BLAS / OpenMP runtimes numpy and OpenCV may use, and of the
#: batched Monte Carlo engine (carmcheck.study.batched.THREADS_VAR)
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                "CARMCHECK_THREADS")


def effective_jobs(jobs: int, n_items: int) -> int:
    """Processes worth starting for ``n_items`` tasks: ``min(jobs, n_items)``, at least 1."""
    return max(1, min(int(jobs), int(n_items)))


@contextlib.contextmanager
def single_threaded_children() -> Iterator[None]:
    """Set the thread-count variables to 1 (where unset) while workers are being spawned.

    A spawned worker copies the parent's environment when it starts and its numpy reads the
    variables when first imported, so they must be in place before the workers exist.
    """
    saved = {v: os.environ.get(v) for v in _THREAD_VARS}
    for v in _THREAD_VARS:
        os.environ.setdefault(v, "1")
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


def parallel_map(
    fn: Callable[[T], R],
    items: Iterable[T],
    *,
    jobs: int = 1,
    on_result: Callable[[R], None] | None = None,
) -> list[R]:
    """``[fn(x) for x in items]``, computed in up to ``jobs`` worker processes.

    Parameters
    ----------
    fn : callable
        A module-level function (workers import it by name).
    items : iterable
        Its arguments, one task each; they and the results must pickle.
    jobs : int
        Worker processes; 1 (or a single item) runs everything in this process, no pool.
    on_result : callable, optional
        Called in this process with each result, in input order, as soon as it and every
        earlier result are in (progress reporting).

    Returns
    -------
    list
        The results in input order.

    Raises
    ------
    Exception
        The first exception a task raised (in input order); the remaining tasks are cancelled.
    """
    tasks: Sequence[T] = list(items)
    n = effective_jobs(jobs, len(tasks))
    if n == 1:
        out = []
        for x in tasks:
            r = fn(x)
            if on_result is not None:
                on_result(r)
            out.append(r)
        return out

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx)
    try:
        with single_threaded_children():
            futures = [pool.submit(fn, x) for x in tasks]  # workers start here
        out = []
        for fut in futures:
            r = fut.result()
            if on_result is not None:
                on_result(r)
            out.append(r)
        return out
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
