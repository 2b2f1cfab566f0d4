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


def _init(context: Any) -> None:
    global _CONTEXT
    os.environ["OMP_NUM_THREADS"] = "1"
    import cv2

    cv2.setNumThreads(1)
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
    old = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # read by numpy's BLAS as the workers import it
    try:
        pool = ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_init, initargs=(context,)
        )
    finally:
        if old is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = old
    try:
        exhausted = False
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
                raise BtfcapError(
                    "a worker process died (out of memory, or killed); run again to resume"
                ) from exc
            yield result
            if cancel is not None:
                cancel.raise_if_cancelled()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
