"""An ordered map over worker processes of this machine, for per-shot and per-slice work.

:func:`ordered_map` calls ``fn(context, item)`` for every item, in ``spawn`` worker processes
(one OpenCV/BLAS thread each: the processes are the parallelism) or in this process, and
yields the results in the order of the items, so that what the caller stores does not depend
on the number of workers. ``context`` (calibration, geometry: what every item needs) travels
once per worker; items and results travel once each. The BTF job's executors
(:mod:`processing.jobs.executors`) are the same idea for output slices, with retries.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Any, TypeVar

from processing.core.errors import BtfcapError
from processing.core.progress import CancelToken

T = TypeVar("T")
R = TypeVar("R")

_CONTEXT: Any = None


def available_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The environment variables of the numeric libraries' thread pools, set to 1 in workers."""


def one_thread_each() -> None:
    """Make this worker process compute on one thread: OpenCV's, and numpy's BLAS pool.

    Worker processes are the parallelism, one a core. A spawned worker imports numpy (its
    BLAS) before any initializer runs, as it re-imports the parent's main module, so an
    environment variable set now comes too late for BLAS: it is limited here at run time
    (threadpoolctl). Left alone, the BLAS threads of two workers on two cores busy-wait after
    every matrix product (the tone models' per-pixel products, the colour basis) and each
    worker ran at half speed (a 512² ``ours`` slice: 190 ms in a worker against 95 ms in one
    process, measured on this project's 2-core machine). The variables are set too, for the
    processes a worker may start.
    """
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(limits=1)


def workers_died(what: str, finished_any: bool) -> str:
    """The message for ``what`` (e.g. "a worker process died") when a pool of spawned workers
    broke: the usual causes, and, where no worker had finished anything yet, the one that
    stops them at start: a script that runs the work without the main-module guard (each
    spawned worker imports it, and would start the work again)."""
    if finished_any:
        return f"{what} (out of memory, or killed)"
    return (
        f"{what} before finishing any work: out of memory, or the workers could not start "
        '(a script that runs this must do it under `if __name__ == "__main__":`, for each '
        "worker process imports that script)"
    )


def _init(context: Any) -> None:
    global _CONTEXT
    one_thread_each()
    _CONTEXT = context


def _call(fn: Callable[[Any, Any], Any], item: Any) -> Any:
    return fn(_CONTEXT, item)


def ordered_map(
    fn: Callable[[Any, T], R],
    items: Iterable[T],
    context: Any = None,
    *,
    workers: int = 1,
    in_flight_per_worker: int = 2,
    cancel: CancelToken | None = None,
) -> Iterator[R]:
    """``fn(context, item)`` for each item, yielded in the items' order.

    Parameters
    ----------
    fn : callable
        A module-level function (it is sent to the workers by name).
    items : iterable
        Picklable work items.
    context : any
        Picklable data every call needs; sent once to each worker.
    workers : int
        Worker processes; 1 runs everything in this process.
    in_flight_per_worker : int
        Items queued per worker (bounds the memory of results waiting to be yielded).
    cancel : CancelToken, optional
        Polled between results; what is queued is dropped.

    Raises
    ------
    BtfcapError
        When a worker process dies (killed, out of memory).
    ValueError
        ``workers`` below 1.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if workers == 1:
        for item in items:
            if cancel is not None:
                cancel.raise_if_cancelled()
            yield fn(context, item)
        return
    todo = iter(items)
    limit = max(1, int(in_flight_per_worker)) * workers
    running: deque[Future[R]] = deque()
    pool = ProcessPoolExecutor(
        workers, mp_context=get_context("spawn"), initializer=_init, initargs=(context,)
    )
    try:
        exhausted, finished = False, False
        while True:
            while not exhausted and len(running) < limit:
                try:
                    item = next(todo)
                except StopIteration:
                    exhausted = True
                    break
                running.append(pool.submit(_call, fn, item))
            if not running:
                break
            try:
                result = running.popleft().result()
            except BrokenProcessPool as exc:
                died = workers_died("a worker process died", finished)
                raise BtfcapError(f"{died}; run again to resume" if finished else died) from exc
            finished = True
            yield result
            if cancel is not None:
                cancel.raise_if_cancelled()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
