"""Where BTF slices are computed: in this process, in local worker processes, or on Dask.

Every output slice is a pure function of the measured set and its (light, view) pair
(:class:`SliceEngine`), so the executors differ only in *where* that function runs:

* :class:`SerialExecutor`: this process (tests, ``--workers 1``);
* :class:`LocalExecutor`: worker processes of this machine (``spawn``, one FFT thread each).
  A worker that dies mid-run (killed, out of memory) breaks the pool; the pool is rebuilt and
  only the slices that were in flight are computed again;
* :class:`DaskExecutor`: an existing Dask distributed cluster (``--scheduler tcp://HOST:PORT``,
  the ``cluster`` extra). The measured set travels once per worker (scattered as the bytes of
  its ``.npz``), tasks are retried by Dask when a worker dies.

Workers encode each slice themselves (:func:`processing.btf_io.encode_exr`), so the encoding
runs in parallel too. Workers of this machine also write the file (temporary name, fsync,
rename: :func:`deliver`) and send back only its sha256, which this process journals; a Dask
worker, which may be another machine, sends back the bytes (~1.2 MB at 512²). Receiving them
costs ~5 ms of CPU a slice in this process, writing them ~2 ms: serial work that would cap a
fast executor. The encoding holds no timestamp, and every step of the computation is
deterministic (element-wise float32 arithmetic, FFTs with one thread, histogram look-ups),
so the bytes are the same on every executor and in any order: the local and the Dask paths write
byte-identical BTFs.

Hot path (:class:`SliceEngine`): the base texture and its steerable-pyramid decomposition depend
only on the light, so a worker keeps the last few lights' decompositions and the executors hand
out the pairs light-major: each worker decomposes each base texture about once, where
:meth:`processing.reconstruct.Reconstructor.slice` decomposes it for every view. The arithmetic
is the one of :func:`processing.statistics.transfer` step for step, so the slices are
bit-identical to ``Reconstructor.slice`` (tested).
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from processing.errors import BtfcapError, InputError
from processing.progress import CancelToken

Direction = tuple[float, float]

MAX_ATTEMPTS = 3
"""A slice whose worker dies this many times stops the run (it is the slice, not bad luck)."""


@dataclass(frozen=True)
class SliceTask:
    """One output slice: its index in the job's canonical order and its directions (degrees).

    ``dest``, when set, is the file the worker writes the slice to (durably: temporary name,
    fsync, rename) before it answers, so that only the checksum travels back; executors on
    this machine set it. ``None``: the encoded bytes travel back (a Dask worker elsewhere).
    """

    index: int
    light: Direction
    view: Direction
    dest: str | None = None


@dataclass(frozen=True)
class SliceResult:
    """A computed slice: its file's sha256 and size, the bytes unless the worker wrote them to
    the task's ``dest``, and what the worker measured."""

    index: int
    data: bytes | None
    sha256: str
    nbytes: int
    pid: int
    peak_rss_mb: float


def deliver(task: SliceTask, data: bytes) -> SliceResult:
    """The result of ``task`` whose slice encodes as ``data``: written to ``task.dest``, or carried.

    Raises
    ------
    BtfcapError
        Naming the file when it cannot be written (a full disk, an unwritable folder).
    """
    digest = hashlib.sha256(data).hexdigest()
    if task.dest is not None:
        from processing.btf_job import write_bytes_durably

        write_bytes_durably(Path(task.dest), data)
        return SliceResult(task.index, None, digest, len(data), os.getpid(), peak_rss_mb())
    return SliceResult(task.index, data, digest, len(data), os.getpid(), peak_rss_mb())


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (``VmHWM``; ru_maxrss survives exec)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover - not Linux
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def encode_and_deliver(task: SliceTask, image: np.ndarray) -> SliceResult:
    """:func:`deliver` of ``image`` encoded as EXR (the GPU path's encoder processes)."""
    from processing.btf_io import encode_exr

    return deliver(task, encode_exr(image))


# ----------------------------------------------------------------------------- the pure function


class _RowMatcher:
    """:func:`processing.statistics._match_rows` of one source array, its source half done once.

    Histogram matching splits into work that depends only on the source values (their range, the
    cell of every value, the cell counts) and work that depends on the target (the table of the
    map at the cell centres, one look-up per value). A base texture's subbands are matched to a
    different target for every view, so the source half is done once per light. Both halves are
    :func:`processing.statistics._match_binned`'s own functions, so the result is bit-identical;
    small rows are sorted once (``_SortedRows``, exact quantiles, as ``_match_rows`` does).
    """

    def __init__(self, x: np.ndarray) -> None:
        from processing import statistics as st

        self.x = x  # (R, n) float32, read-only
        r, n = x.shape
        self.sorted = st._SortedRows(x) if n <= st.EXACT_MATCH_MAX else None
        self.rows: list[Any] = []
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # row(): the last whole match
        if self.sorted is None:
            cells = st._cells_for(n)
            self.rows = [st._bin_row(np.ascontiguousarray(x[row]), cells) for row in range(r)]

    def row(self, row: int, targets: np.ndarray) -> np.ndarray:
        """Row ``row`` of :meth:`match` (``targets`` (R, Q)): (n,) float32, matched alone when
        the rows are binned (the whole match, once per ``targets``, when they are sorted)."""
        from processing import statistics as st

        if self.sorted is not None:
            if self._last is None or self._last[0] is not targets:
                self._last = (targets, self.match(targets))
            return self._last[1][row]
        t = np.asarray(targets[row], dtype=np.float64)
        return st._apply_binned(self.rows[row], self.x[row : row + 1], t)

    def match(self, targets: np.ndarray) -> np.ndarray:
        """``_match_rows(self.x, targets)`` for targets (R, Q)."""
        from processing import statistics as st

        targets = np.asarray(targets, dtype=np.float64)
        if self.sorted is not None:
            return self.sorted.match(targets)
        out = np.empty(self.x.shape, dtype=np.float32)
        for row, binned in enumerate(self.rows):
            out[row] = st._apply_binned(binned, self.x[row : row + 1], targets[row])
        return out


def _matched_row(m: _RowMatcher, row: int, targets: np.ndarray, shape: tuple[int, ...]) -> Any:
    return m.row(row, targets).reshape(shape)


def _matched_band(
    matchers: list[_RowMatcher], targets: list[np.ndarray], shapes: list[Any], i: int, b: int
) -> Any:
    return matchers[i].row(b, targets[i]).reshape(shapes[i][-2:])


class SliceEngine:
    """Computes slices of one measured set, reusing each light's base decomposition.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices (top-view images needed).
    cache_lights : int
        Lights whose base decomposition and matching plans are kept (about 60 MB each at 512²;
        the executors hand out pairs light-major, so two suffice).
    """

    def __init__(self, measured: Any, cache_lights: int = 2) -> None:
        from processing.reconstruct import Reconstructor

        self.rec = Reconstructor(measured)
        self.size = self.rec.size
        self._cache: OrderedDict[Any, Any] = OrderedDict()
        self._cache_lights = max(1, int(cache_lights))
        self.decompositions = 0  # how many base textures were decomposed (for tests, reports)

    def _decomposed(self, light: Direction, basis: np.ndarray) -> Any:
        from processing.pyramid import SteerablePyramid
        from processing.statistics import ORIENTATIONS, _check_image, _to_channels

        key = (light, basis.tobytes())
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        k = ORIENTATIONS
        pyr = SteerablePyramid((self.size, self.size), k)
        base = _check_image(self.rec.base_texture(light), "base")
        channels = _to_channels(base, basis)
        per_channel = []
        for ch in range(3):
            hi, levels, lo = pyr.decompose_stacked(channels[ch])
            per_channel.append(
                (
                    _RowMatcher(hi.reshape(1, -1)),
                    [_RowMatcher(lv.reshape(k, -1)) for lv in levels],
                    _RowMatcher(lo.reshape(1, -1)),
                    (hi.shape, [lv.shape for lv in levels], lo.shape),
                )
            )
        entry = (pyr, per_channel, channels.dtype, channels.shape)
        self.decompositions += 1
        self._cache[key] = entry
        while len(self._cache) > self._cache_lights:
            self._cache.popitem(last=False)
        return entry

    def slice(self, light: Direction, view: Direction, method: str = "ours") -> np.ndarray:
        """The slice at (light, view): (S, S, 3) float32, equal to ``Reconstructor.slice``."""
        light = (float(light[0]), float(light[1]))
        view = (float(view[0]), float(view[1]))
        if method != "ours":
            return self.rec.slice(light, view, method)
        from processing.statistics import ORIENTATIONS, _from_channels, _match_rows

        stats = self.rec.target_stats(light, view)  # blended once per target
        pyr, per_channel, dtype, shape = self._decomposed(light, stats.basis)
        k = ORIENTATIONS
        targets = stats.bands
        channels = np.empty(shape, dtype=dtype)
        # the arithmetic of processing.statistics.transfer (iterations=1), minus the decompose;
        # each band is matched just before the collapse transforms it (still in the cache)
        for ch in range(3):
            hi_m, lv_m, lo_m, (hi_s, lv_s, lo_s) = per_channel[ch]
            level_targets = [targets[1 + i * k : 1 + (i + 1) * k, ch] for i in range(len(lv_m))]
            channels[ch] = pyr.collapse_on_demand(
                partial(_matched_row, hi_m, 0, targets[0, ch : ch + 1], hi_s[-2:]),
                partial(_matched_band, lv_m, level_targets, lv_s),
                lo_m.match(targets[-1, ch : ch + 1]).reshape(lo_s[-2:]),
            )
        channels = _match_rows(channels.reshape(3, -1), stats.pixel).reshape(channels.shape)
        out = _from_channels(channels, stats.basis)
        return np.maximum(np.asarray(out, dtype=np.float32), 0.0)

    def encoded(self, light: Direction, view: Direction, method: str = "ours") -> bytes:
        """The slice as the bytes of its EXR file (deterministic: no timestamps)."""
        from processing.btf_io import encode_exr

        return encode_exr(self.slice(light, view, method))


# Engines live in the worker processes, one measured set at a time (keyed by its sha256).
_ENGINE: tuple[str, SliceEngine] | None = None


def _engine_for(digest: str, load: Callable[[], Any]) -> SliceEngine:
    global _ENGINE
    if _ENGINE is None or _ENGINE[0] != digest:
        _ENGINE = None  # free the old set before loading the next
        _ENGINE = (digest, SliceEngine(load()))
    return _ENGINE[1]


def _load_npz_bytes(data: bytes) -> Any:
    from processing.slices import load_measured_npz

    with tempfile.TemporaryDirectory(prefix="btfcap-worker-") as tmp:
        path = Path(tmp) / "measured.npz"
        path.write_bytes(data)
        return load_measured_npz(path)


def compute_from_path(
    npz_path: str, digest: str, task: SliceTask, method: str = "ours"
) -> SliceResult:
    """Worker entry point (local processes): the slice of ``task`` from a measured-set file."""
    from processing.slices import load_measured_npz

    engine = _engine_for(digest, lambda: load_measured_npz(npz_path))
    return deliver(task, engine.encoded(task.light, task.view, method))


def compute_from_bytes(
    npz_bytes: bytes, digest: str, task: SliceTask, method: str = "ours"
) -> SliceResult:
    """Worker entry point (Dask): the slice of ``task`` from the measured set's ``.npz`` bytes."""
    if _ENGINE is None:  # first task in this worker: one OpenCV thread, Dask is the parallelism
        import cv2

        cv2.setNumThreads(1)
    engine = _engine_for(digest, lambda: _load_npz_bytes(npz_bytes))
    return deliver(task, engine.encoded(task.light, task.view, method))


# ----------------------------------------------------------------------------- the measured set


@dataclass(frozen=True)
class MeasuredFile:
    """A measured set saved for the workers: its ``.npz`` path and the file's sha256."""

    path: Path
    digest: str

    @classmethod
    def save(cls, measured: Any, folder: str | Path) -> MeasuredFile:
        """Save ``measured`` (with images) into ``folder`` as ``measured.npz``."""
        from processing.slices import save_measured

        path = save_measured(measured, Path(folder) / "measured.npz")
        return cls(Path(path), hashlib.sha256(Path(path).read_bytes()).hexdigest())


# ----------------------------------------------------------------------------- executors


class Executor(Protocol):
    """Runs slice tasks somewhere and yields their results as they finish (any order).

    ``shares_files``: whether the workers see this machine's files, so that a task's ``dest`` can
    be written where it is computed rather than sent back.
    """

    name: str
    shares_files: bool

    def run(
        self,
        tasks: Iterable[SliceTask],
        source: MeasuredFile,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[SliceResult]: ...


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
        from processing.slices import load_measured_npz

        engine = SliceEngine(load_measured_npz(source.path))
        for task in tasks:
            if cancel is not None:
                cancel.raise_if_cancelled()
            yield deliver(task, engine.encoded(task.light, task.view, method))


def _pool_init() -> None:
    # one FFT/BLAS/OpenCV thread per worker: the pool is the parallelism
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)


class LocalExecutor:
    """Worker processes on this machine; a dead worker costs only the slices it had in flight.

    Parameters
    ----------
    workers : int, optional
        Worker processes (default: all cores, ``os.cpu_count()``).
    in_flight_per_worker : int
        Slices queued per worker (bounds memory: each in-flight result is ~1 MB at 512²).
    """

    name = "local"
    shares_files = True

    def __init__(self, workers: int | None = None, in_flight_per_worker: int = 2) -> None:
        n = int(workers or os.cpu_count() or 1)
        if n < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.workers = n
        self.in_flight = max(1, int(in_flight_per_worker)) * n
        self.restarts = 0  # pools rebuilt after a worker died

    def _pool(self) -> ProcessPoolExecutor:
        old = os.environ.get("OMP_NUM_THREADS")
        os.environ["OMP_NUM_THREADS"] = "1"
        try:
            return ProcessPoolExecutor(
                self.workers, mp_context=get_context("spawn"), initializer=_pool_init
            )
        finally:
            if old is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = old

    def run(
        self,
        tasks: Iterable[SliceTask],
        source: MeasuredFile,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[SliceResult]:
        todo: deque[SliceTask] = deque(tasks)
        attempts: dict[int, int] = {}
        pool = self._pool()
        running: dict[Future[SliceResult], SliceTask] = {}
        try:
            while todo or running:
                broken: list[SliceTask] = []
                while todo and len(running) < self.in_flight:
                    task = todo.popleft()
                    try:
                        fut = pool.submit(
                            compute_from_path, str(source.path), source.digest, task, method
                        )
                    except BrokenProcessPool:  # a worker died since the last wait
                        broken.append(task)
                        break
                    running[fut] = task
                if not broken:
                    done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                    for fut in done:
                        task = running.pop(fut)
                        try:
                            result = fut.result()
                        except BrokenProcessPool:
                            broken.append(task)
                            continue
                        yield result
                        if cancel is not None:
                            cancel.raise_if_cancelled()
                if broken:
                    # every slice still in flight died with the pool: compute them again
                    lost = broken + list(running.values())
                    running.clear()
                    for t in lost:
                        attempts[t.index] = attempts.get(t.index, 0) + 1
                        if attempts[t.index] >= MAX_ATTEMPTS:
                            raise BtfcapError(
                                f"slice {t.index} (light {t.light}, view {t.view}): its worker "
                                f"process died {MAX_ATTEMPTS} times (out of memory?)"
                            )
                    pool.shutdown(wait=False, cancel_futures=True)
                    self.restarts += 1
                    pool = self._pool()
                    todo.extendleft(reversed(sorted(lost, key=lambda t: t.index)))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Slices on a Dask distributed cluster (the ``cluster`` extra).

    Parameters
    ----------
    scheduler : str or distributed.Client
        ``tcp://HOST:PORT`` of a running scheduler, or a connected client (tests).
    in_flight_per_thread : int
        Tasks queued per worker thread (bounds the memory of results waiting to be written).
    retries : int
        Extra attempts Dask makes for a task whose worker failed.
    """

    name = "dask"
    shares_files = False  # a worker may be another machine: the bytes come back

    def __init__(self, scheduler: Any, in_flight_per_thread: int = 2, retries: int = 2) -> None:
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

        data = source.path.read_bytes()
        blob = self.client.scatter(data, broadcast=True, hash=False)
        todo: deque[SliceTask] = deque(tasks)

        def submit(task: SliceTask) -> Any:
            return self.client.submit(
                compute_from_bytes,
                blob,
                source.digest,
                task,
                method,
                key=f"btfcap-slice-{source.digest[:12]}-{method}-{task.index}",
                retries=self.retries,
                pure=False,
            )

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
                yield result
                if cancel is not None:
                    cancel.raise_if_cancelled()
        finally:
            for fut in list(getattr(pending, "futures", {})):
                fut.cancel()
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
        from processing.gpu import GpuExecutor

        return GpuExecutor("cuda")
    if scheduler:
        return DaskExecutor(scheduler)
    n = int(workers or os.cpu_count() or 1)
    return SerialExecutor() if n == 1 else LocalExecutor(n)


def sha256_bytes(data: bytes | io.BytesIO) -> str:
    """Hex sha256 of bytes."""
    if isinstance(data, io.BytesIO):
        data = data.getvalue()
    return hashlib.sha256(data).hexdigest()
