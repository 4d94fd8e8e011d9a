"""carmcheck.threads: one BLAS and one OpenCV thread inside, the caller's settings restored after."""

from __future__ import annotations

import cv2
import pytest

from carmcheck.threads import single_thread, single_threaded


def test_inside_one_thread_and_restored_after():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    before_cv = cv2.getNumThreads()
    before_blas = [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
    with single_thread():
        assert cv2.getNumThreads() == 1
        inside = [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
        assert all(n == 1 for n in inside)
    assert cv2.getNumThreads() == before_cv
    assert [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"] == before_blas


def test_decorator_restores_after_an_exception():
    before = cv2.getNumThreads()

    @single_threaded
    def boom():
        assert cv2.getNumThreads() == 1
        raise ValueError("x")

    with pytest.raises(ValueError):
        boom()
    assert cv2.getNumThreads() == before
    assert boom.__name__ == "boom"
