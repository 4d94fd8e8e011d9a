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


_controller = None
_controller_modules = -1


def _blas_controller():
    """A threadpoolctl controller of the BLAS libraries loaded now, or None without threadpoolctl.

    Finding the libraries costs ~1.4 ms (``threadpool_limits`` does it on every call, twice per
    detected image); the controller is kept and found again only when modules were imported since
    (a new extension may have brought another BLAS).
    """
    global _controller, _controller_modules
    import sys

    if _controller is None or len(sys.modules) != _controller_modules:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - optional
            return None
        _controller = ThreadpoolController()
        _controller_modules = len(sys.modules)
    return _controller


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """BLAS (threadpoolctl, when installed) and OpenCV on one thread; both restored on exit."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        controller = _blas_controller()
        if controller is None:  # pragma: no cover - optional
            yield
        else:
            with controller.limit(limits=1, user_api="blas"):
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
