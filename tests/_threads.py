"""The numeric libraries' thread pools in the test processes.

Under pytest-xdist each worker process is the parallelism, one a core, as the project's own
worker processes are (:func:`processing.core.pool.one_thread_each`): left alone, each xdist
worker's BLAS and OpenCV pools span every core and their threads busy-wait against the other
worker's: tests/test_reconstruct.py and tests/test_stats_btf.py with two workers on the 2-core
machine took 106-110 CPU-s (91-105 s) against 56-58 CPU-s (57-69 s) on one thread each. The
variables are set too, so that the processes a test starts (the command line, worker pools)
compute on one thread as well.

A test that compares what one process computes with what worker processes compute (the bytes do
not depend on how many there are) runs its in-process side under :func:`user_threads`, with the
pools a user's process has, as it did before.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from processing.core.pool import THREAD_VARIABLES, one_thread_each

_USER: dict[str, Any] | None = None
"""The pools and variables of this process before :func:`one_thread_per_worker` (None: never
called, the process computes as a user's)."""


def one_thread_per_worker() -> None:
    """Make this test process (an xdist worker) compute on one thread; remember the pools it
    had for :func:`user_threads`."""
    global _USER
    import cv2
    from threadpoolctl import threadpool_info

    _USER = {
        "pools": {p["prefix"]: p["num_threads"] for p in threadpool_info()},
        "cv2": cv2.getNumThreads(),
        "env": {name: os.environ.get(name) for name in THREAD_VARIABLES},
    }
    one_thread_each()


@contextmanager
def user_threads() -> Iterator[None]:
    """Within the block, this process's thread pools and variables are those it had before
    :func:`one_thread_per_worker` (a user's process); one thread again after."""
    if _USER is None:
        yield
        return
    import cv2
    from threadpoolctl import threadpool_limits

    limited = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    _set_env(_USER["env"])
    cv2.setNumThreads(_USER["cv2"])
    try:
        with threadpool_limits(limits=_USER["pools"]):
            yield
    finally:
        cv2.setNumThreads(1)
        _set_env(limited)


def _set_env(values: dict[str, str | None]) -> None:
    for name, value in values.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value
