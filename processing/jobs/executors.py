"""Where BTF slices are computed: in this process, in local worker processes, or on Dask.

Every output slice is a pure function of the measured set and its (light, view) pair
(:class:`processing.btf.engine.SliceEngine`), so the executors differ only in *where* that function
runs:

* :class:`SerialExecutor`: this process (tests, ``--workers 1``);
* :class:`LocalExecutor`: worker processes of this machine (``spawn``, one FFT thread each).
  A worker that dies mid-run (killed, out of memory) breaks the pool; the pool is rebuilt and
  only the slices that were in flight are computed again;
* :class:`DaskExecutor`: an existing Dask distributed cluster (``--scheduler tcp://HOST:PORT``,
  the ``cluster`` extra). Workers that see the measured set's folder (a probe file) load its
  files there, as local workers do; others get their bytes once each (scattered). Tasks are
  retried by Dask when a worker dies.

Every executor's engines load what the job fitted to the measured set once
(:class:`processing.jobs.tasks.MeasuredFile`: the tone models, the relief, each view's remap
tables), memory-mapped where the file is on the worker's machine, instead of fitting it each.

Workers encode each slice themselves (:func:`processing.formats.btf_io.encode_slice`), so the
encoding runs in parallel too. Workers of this machine also write the file (temporary name, fsync,
rename: :func:`deliver`) and send back only its sha256, which this process journals; a Dask
worker, which may be another machine, sends back the bytes (~1.2 MB at 512²). Receiving them
costs ~5 ms of CPU a slice in this process, writing them ~2 ms: serial work that would cap a
fast executor. The encoding holds no timestamp, and every step of the computation is
deterministic (element-wise float32 arithmetic, FFTs with one thread, histogram look-ups),
so the bytes are the same on every executor and in any order: the local and the Dask paths write
byte-identical BTFs.

Hot path (:class:`processing.btf.engine.SliceEngine`): the base texture and its steerable-pyramid
decomposition depend only on the light, so a worker keeps the last few lights' decompositions and
the executors hand out the pairs light-major; :class:`LocalExecutor` hands a light's views to one
worker as one batch (:func:`processing.jobs.tasks.light_batches`), so each base texture is
decomposed once per BTF and a round trip carries a light's slices, where
:meth:`processing.btf.reconstruct.Reconstructor.slice` decomposes it for every view. The arithmetic
is the one of :func:`processing.texture.statistics.transfer` step for step, so the slices are
bit-identical to ``Reconstructor.slice`` (tested).
"""

from __future__ import annotations

import os
import secrets
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from processing.core.errors import BtfcapError, InputError
from processing.core.pool import one_thread_each, workers_died
from processing.core.progress import CancelToken
from processing.jobs.gpu import GpuExecutor
from processing.jobs.tasks import (
    MAX_ATTEMPTS,
    MeasuredFile,
    SliceResult,
    SliceTask,
    compute_batch_from_bytes,
    compute_batch_from_path,
    deliver_stream,
    light_batches,
    read_probe,
)


class SerialExecutor:
    """Computes the slices in this process, in the given order."""

    name = "serial"
    shares_files = True

    def __init__(self) -> None:
        self.workers = 1

    def run(
        self,
        tasks: Iterable[SliceTask],
        source: MeasuredFile,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[SliceResult]:
        engine = source.engine()
        # the files written by a thread, a group at a time, while the next slices are computed
        # (a durable write of each file in turn waited ~4.7 ms a slice for an ext4 disk)
        yield from deliver_stream(
            tasks, lambda t: engine.encoded(t.light, t.view, method, t.fmt), cancel
        )


class LocalExecutor:
    """Worker processes on this machine; a dead worker costs only the slices it had in flight.

    Parameters
    ----------
    workers : int, optional
        Worker processes (default: all cores, ``os.cpu_count()``).
    in_flight_per_worker : int
        Batches queued per worker (a batch is up to ``batch_slices`` views of one light; the
        workers write the slices, so only checksums wait in memory).
    batch_slices : int
        Most slices a batch (one light's views; 81 for bonn81: a light's slices in one task).
    """

    name = "local"
    shares_files = True

    def __init__(
        self, workers: int | None = None, in_flight_per_worker: int = 2, batch_slices: int = 128
    ) -> None:
        n = int(workers or os.cpu_count() or 1)
        if n < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = n
        self.in_flight = max(1, int(in_flight_per_worker)) * n
        self.batch_slices = max(1, int(batch_slices))
        self.restarts = 0  # pools rebuilt after a worker died

    def _pool(self) -> ProcessPoolExecutor:
        # one FFT/BLAS/OpenCV thread per worker: the pool is the parallelism
        return ProcessPoolExecutor(
            self.workers, mp_context=get_context("spawn"), initializer=one_thread_each
        )

    def run(
        self,
        tasks: Iterable[SliceTask],
        source: MeasuredFile,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[SliceResult]:
        # one light's views a batch (tasks come light-major): each light is decomposed by one
        # worker, once, and a round trip carries a batch instead of a slice
        todo: deque[list[SliceTask]] = deque(light_batches(tasks, self.batch_slices, self.workers))
        attempts: dict[int, int] = {}
        pool = self._pool()
        running: dict[Future[list[SliceResult]], list[SliceTask]] = {}
        finished = False  # whether any batch came back (the workers can start)
        try:
            while todo or running:
                broken: list[list[SliceTask]] = []
                while todo and len(running) < self.in_flight:
                    batch = todo.popleft()
                    try:
                        fut = pool.submit(compute_batch_from_path, source, batch, method)
                    except BrokenProcessPool:  # a worker died since the last wait
                        broken.append(batch)
                        break
                    running[fut] = batch
                if not broken:
                    done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                    for fut in sorted(done, key=lambda f: running[f][0].index):
                        batch = running.pop(fut)
                        try:
                            results = fut.result()
                        except BrokenProcessPool:
                            broken.append(batch)
                            continue
                        finished = True
                        yield from results
                        if cancel is not None:
                            cancel.raise_if_cancelled()
                if broken:
                    # every batch still in flight died with the pool: compute them again
                    lost = broken + list(running.values())
                    running.clear()
                    for b in lost:
                        first = b[0]
                        attempts[first.index] = attempts.get(first.index, 0) + 1
                        if attempts[first.index] >= MAX_ATTEMPTS:
                            died = workers_died(
                                f"its worker process died {MAX_ATTEMPTS} times", finished
                            )
                            raise BtfcapError(
                                f"slice {first.index} (light {first.light}, view {first.view}): "
                                + died
                            )
                    pool.shutdown(wait=False, cancel_futures=True)
                    self.restarts += 1
                    pool = self._pool()
                    todo.extendleft(reversed(sorted(lost, key=lambda b: b[0].index)))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Slices on a Dask distributed cluster (the ``cluster`` extra).

    Parameters
    ----------
    scheduler : str or distributed.Client
        ``tcp://HOST:PORT`` of a running scheduler, or a connected client (tests).
    in_flight_per_thread : int
        Batches queued per worker thread (bounds the memory of results waiting to be written).
    retries : int
        Extra attempts Dask makes for a task whose worker failed.
    batch_slices : int
        Most slices a task (one light's views).

    Workers that see the job's folder (:meth:`shares_folder`: the same file, read back by
    every worker) write their slices there and send back checksums; others send the bytes.
    """

    name = "dask"
    shares_files = False  # unless shares_folder finds otherwise: the bytes come back

    def __init__(
        self,
        scheduler: Any,
        in_flight_per_thread: int = 2,
        retries: int = 2,
        batch_slices: int = 128,
    ) -> None:
        try:
            import distributed
        except ImportError as exc:
            raise BtfcapError(
                "--scheduler needs Dask distributed (pip install 'btfcap[cluster]')"
            ) from exc
        if isinstance(scheduler, distributed.Client):
            self.client = scheduler
            self._own = False
        else:
            address = str(scheduler)
            if "://" not in address:
                raise InputError(f"--scheduler expects tcp://HOST:PORT, got {address!r}")
            try:
                self.client = distributed.Client(address, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise BtfcapError(f"cannot reach the Dask scheduler at {address}: {exc}") from exc
            self._own = True
        threads = sum(self.client.nthreads().values()) or 1
        self.workers = threads
        self.in_flight = max(1, int(in_flight_per_thread)) * threads
        self.retries = int(retries)
        self.batch_slices = max(1, int(batch_slices))

    def shares_folder(self, folder: str | Path) -> bool:
        """Whether every worker sees ``folder`` as this process does (a probe file's random
        content read back by each); then they write the slices there themselves."""
        folder = Path(folder)
        token = secrets.token_hex(16)
        probe = folder / f".btfcap-probe-{token[:12]}"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe.write_text(token)
        except OSError:
            return False
        try:
            seen = self.client.run(read_probe, str(probe))
        except Exception:  # a worker that cannot run it: treat as not shared
            return False
        finally:
            probe.unlink(missing_ok=True)
        return bool(seen) and all(v == token for v in seen.values())

    def close(self) -> None:
        """Disconnect (only a client this executor opened)."""
        if self._own:
            self.client.close()

    def run(
        self,
        tasks: Iterable[SliceTask],
        source: MeasuredFile,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[SliceResult]:
        from distributed import as_completed

        # workers that see the measured set's folder load its files there (the large fitted
        # arrays memory-mapped, shared by the workers of a machine); others get the bytes, once
        # each
        blob = None
        if not self.shares_folder(source.path.parent):
            fits = None if source.fits is None else source.fits.read_bytes()
            blob = self.client.scatter((source.path.read_bytes(), fits), broadcast=True, hash=False)
        # one light's views a task: each light decomposed once, a round trip a batch
        todo: deque[list[SliceTask]] = deque(light_batches(tasks, self.batch_slices, self.workers))

        def submit(batch: list[SliceTask]) -> Any:
            key = f"btfcap-slices-{source.digest[:12]}-{method}-{batch[0].index}"
            if blob is None:
                return self.client.submit(
                    compute_batch_from_path, source, batch, method, key=key,
                    retries=self.retries, pure=False,
                )  # fmt: skip
            return self.client.submit(
                compute_batch_from_bytes, blob, source, batch, method, key=key,
                retries=self.retries, pure=False,
            )  # fmt: skip

        first = [submit(todo.popleft()) for _ in range(min(self.in_flight, len(todo)))]
        pending = as_completed(first, loop=self.client.loop)
        try:
            for fut in pending:
                try:
                    result = fut.result()
                except Exception as exc:
                    raise BtfcapError(f"a slice failed on the Dask cluster: {exc}") from exc
                fut.release()
                if todo:
                    pending.add(submit(todo.popleft()))
                yield from result
                if cancel is not None:
                    cancel.raise_if_cancelled()
        finally:
            for fut in list(getattr(pending, "futures", {})):
                fut.cancel()
            if blob is not None:
                blob.release()


def make_executor(
    workers: int | None = None, scheduler: str | None = None, device: str = "cpu"
) -> Any:
    """The executor for the command line's ``--workers`` / ``--scheduler`` / ``--device``."""
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device must be cpu or cuda, got {device!r}")
    if device == "cuda":
        if scheduler:
            raise InputError("--device cuda runs on this machine's GPU; drop --scheduler")
        return GpuExecutor("cuda")
    if scheduler:
        return DaskExecutor(scheduler)
    n = int(workers or os.cpu_count() or 1)
    return SerialExecutor() if n == 1 else LocalExecutor(n)
