"""Run numerical functions with BLAS and OpenCV limited to one thread.

Detection and matching work on many small arrays: worker threads only add contention (x10 on a
busy machine) and, spinning after each small product, nearly double the CPU time (measured on
detection: 212 ms CPU for 116 ms wall per 1024 x 1024 image with two BLAS and OpenCV threads,
111 / 111 with one). ``--jobs N`` parallelises over processes instead (:mod:`carmcheck.parallel`).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from typing import TypeVar

__all__ = ["single_thread", "single_threaded"]

F = TypeVar("F", bound=Callable)


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """BLAS (threadpoolctl, when installed) and OpenCV on one thread; both restored on exit."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - optional
            yield
        else:
            with threadpool_limits(limits=1, user_api="blas"):
                yield
    finally:
        cv2.setNumThreads(threads)


def single_threaded(fn: F) -> F:
    """Decorator: run ``fn`` inside :func:`single_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_thread():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
