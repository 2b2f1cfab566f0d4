"""What travels between a BTF job and its workers: tasks, results, the measured set's file, and
the workers' entry points.

A task names one output slice; a worker computes it with :class:`processing.btf.engine.SliceEngine`
(one engine per process, per measured set), encodes it, and either writes the file itself
(workers on this machine: temporary name, fsync, rename) and sends back only its sha256, or sends
back the bytes (a Dask worker, which may be another machine).
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from processing.btf.engine import SliceEngine
from processing.btf.fitted import load_fits, save_fits
from processing.btf.measured import load_measured_npz, save_measured
from processing.btf.reconstruct import Reconstructor
from processing.core.errors import BtfcapError
from processing.core.pool import one_thread_each
from processing.core.progress import CancelToken
from processing.formats.btf_io import encode_slice
from processing.store.durable import sha256_file, write_bytes_durably, write_files_durably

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
    fmt: str = "exr"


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
        write_bytes_durably(Path(task.dest), data)
        return SliceResult(task.index, None, digest, len(data), os.getpid(), peak_rss_mb())
    return SliceResult(task.index, data, digest, len(data), os.getpid(), peak_rss_mb())


WRITE_GROUP_SLICES = 16
"""Slices a worker holds encoded before writing them together (one fsync of the folder)."""

WRITES_IN_FLIGHT = 2
"""Groups of slices being written while the next ones are computed (bounds the memory held)."""

# One thread a worker process writes its groups of slices, so that the wait for the disk
# (an fsync a file, one a folder: 3 to 12 ms each, a large share of a 128² slice) overlaps
# the computation of the next slices instead of following it.
_WRITER: ThreadPoolExecutor | None = None


def _writer() -> ThreadPoolExecutor:
    global _WRITER
    if _WRITER is None:
        _WRITER = ThreadPoolExecutor(1, thread_name_prefix="btfcap-writer")
    return _WRITER


def deliver_batch(
    tasks: Sequence[SliceTask], encode: Callable[[SliceTask], bytes]
) -> list[SliceResult]:
    """:func:`deliver` of each task's ``encode(task)``, the files written in groups
    (:func:`deliver_stream`); the results once every file of the batch is on disk.

    Raises
    ------
    BtfcapError
        Naming the file when one cannot be written (after the groups already handed to the
        writer are done: no temporary file is left behind).
    """
    return list(deliver_stream(tasks, encode))


def deliver_stream(
    tasks: Iterable[SliceTask],
    encode: Callable[[SliceTask], bytes],
    cancel: CancelToken | None = None,
) -> Iterator[SliceResult]:
    """:func:`deliver` of each task's ``encode(task)``, the files written in groups, the results
    yielded as their group is on disk (in the tasks' order).

    The slices with a ``dest`` are written :data:`WRITE_GROUP_SLICES` at a time
    (:func:`processing.store.durable.write_files_durably`: each fsync'd and renamed, their
    folder fsync'd once a group), by a thread of this process while the next slices are
    computed. ``cancel`` is polled between slices: once it is set, the slices already computed
    are written and yielded, then :class:`~processing.core.errors.Cancelled` is raised.

    Raises
    ------
    BtfcapError
        Naming the file when one cannot be written (after the groups already handed to the
        writer are done: no temporary file is left behind).
    """
    writing: deque[tuple[Future[None], list[tuple[SliceTask, bytes, str]]]] = deque()

    def collect() -> Iterator[SliceResult]:
        fut, group = writing.popleft()
        fut.result()
        rss = peak_rss_mb()
        for t, d, h in group:
            yield SliceResult(t.index, None if t.dest else d, h, len(d), os.getpid(), rss)

    def flush(group: list[tuple[SliceTask, bytes, str]]) -> Iterator[SliceResult]:
        files = [(Path(t.dest), d) for t, d, _ in group if t.dest is not None]
        writing.append((_writer().submit(write_files_durably, files), group))
        while len(writing) > WRITES_IN_FLIGHT:
            yield from collect()

    group: list[tuple[SliceTask, bytes, str]] = []
    try:
        for task in tasks:
            if cancel is not None and cancel.cancelled:
                break  # what is computed is written and kept, then the stop is raised
            data = encode(task)
            group.append((task, data, hashlib.sha256(data).hexdigest()))
            if len(group) >= WRITE_GROUP_SLICES:
                yield from flush(group)
                group = []
        if group:
            yield from flush(group)
        while writing:
            yield from collect()
        if cancel is not None:
            cancel.raise_if_cancelled()
    finally:
        for fut, _ in writing:  # a failure or a stop: let the writes under way finish
            fut.exception()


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
    """:func:`deliver` of ``image`` encoded in the task's format (the GPU path's encoders)."""
    return deliver(task, encode_slice(image, task.fmt))


# ----------------------------------------------------------------------------- workers


# Engines live in the worker processes, one measured set at a time (keyed by its files' sha256).
_ENGINE: tuple[str, SliceEngine] | None = None


def _engine_for(source: MeasuredFile, load: Callable[[], Any]) -> SliceEngine:
    global _ENGINE
    if _ENGINE is None or _ENGINE[0] != source.key:
        if _ENGINE is None:  # a worker's first set: one OpenCV and BLAS thread, the workers
            one_thread_each()  # are the parallelism (local pools set it at start, Dask does not)
        _ENGINE = None  # free the old set before loading the next
        _ENGINE = (source.key, load())
    return _ENGINE[1]


def compute_batch_from_path(
    source: MeasuredFile, tasks: list[SliceTask], method: str = "ours"
) -> list[SliceResult]:
    """Worker entry point (local processes, Dask workers that see this machine's files): the
    slices of ``tasks``, one light's views, in order.

    One round trip for a light's views instead of one a slice, and the light's base texture
    decomposed once, in this worker (:func:`light_batches`).
    """
    engine = _engine_for(source, source.engine)
    return deliver_batch(tasks, lambda t: engine.encoded(t.light, t.view, method, t.fmt))


def light_batches(
    tasks: Iterable[SliceTask], max_slices: int, workers: int = 1
) -> list[list[SliceTask]]:
    """Consecutive tasks of the same light as batches of at most ``max_slices``.

    Handed to one worker each, so that each light's base texture is decomposed once per BTF (not
    once per worker that happens to get one of its views), and the per-slice round trip is paid
    once a batch.

    With ``workers`` sharing them, the last ``workers - 1`` batches are cut into ``workers``
    pieces each, so that the workers finish together: 81 lights on 2 workers otherwise end with
    one of them computing the last light alone (at 512², 4 s of a 3-minute BTF) while the other
    waits. A light cut so is decomposed by each worker that gets a piece of it (0.5 s at 512²).
    """
    out: list[list[SliceTask]] = []
    for task in tasks:
        if out and out[-1][0].light == task.light and len(out[-1]) < max_slices:
            out[-1].append(task)
        else:
            out.append([task])
    tail = min(max(int(workers) - 1, 0), len(out))
    if tail == 0:
        return out
    pieces = []
    for batch in out[len(out) - tail :]:
        size = -(-len(batch) // int(workers))
        pieces += [batch[i : i + size] for i in range(0, len(batch), size)]
    return out[: len(out) - tail] + pieces


def compute_batch_from_bytes(
    blobs: tuple[bytes, bytes | None],
    source: MeasuredFile,
    tasks: list[SliceTask],
    method: str = "ours",
) -> list[SliceResult]:
    """Worker entry point (Dask workers that do not see this machine's files): the slices of
    ``tasks`` (one light's views) from the bytes of the measured set's file and of its fits,
    written to their ``dest`` where the job's folder is shared."""  # fmt: skip
    engine = _engine_for(source, lambda: _engine_from_bytes(blobs, source))
    return deliver_batch(tasks, lambda t: engine.encoded(t.light, t.view, method, t.fmt))


def _engine_from_bytes(blobs: tuple[bytes, bytes | None], source: MeasuredFile) -> SliceEngine:
    with tempfile.TemporaryDirectory(prefix="btfcap-worker-") as tmp:
        path = Path(tmp) / source.path.name
        path.write_bytes(blobs[0])
        fits = None
        if blobs[1] is not None and source.fits is not None:
            fits = Path(tmp) / source.fits.name
            fits.write_bytes(blobs[1])
        here = MeasuredFile(path, source.digest, fits, source.fits_digest)
        return here.engine(mmap=False)  # the folder goes: every array read into memory


def read_probe(path: str) -> str | None:
    """The content of a probe file as a worker sees it (None where it does not exist)."""
    try:
        return Path(path).read_text()
    except OSError:
        return None


# ----------------------------------------------------------------------------- the measured set


@dataclass(frozen=True)
class MeasuredFile:
    """A measured set saved for the workers: its ``.npz`` path and the file's sha256, and the
    file of what the reconstruction fits to it (:mod:`processing.btf.fitted`) with its sha256,
    or None where the method fits nothing."""

    path: Path
    digest: str
    fits: Path | None = None
    fits_digest: str | None = None

    @property
    def key(self) -> str:
        """Both files' sha256: what identifies the engine built on them."""
        return f"{self.digest}:{self.fits_digest}"

    @classmethod
    def save(
        cls,
        measured: Any,
        folder: str | Path,
        *,
        fit: bool = False,
        views: Sequence[Direction] = (),
        threads: int = 1,
    ) -> MeasuredFile:
        """Save ``measured`` (with images) into ``folder`` as ``measured.npz`` and, with
        ``fit``, what a reconstruction fits to it (the remap tables of ``views`` included) as
        ``fits.npz``, fitted here once for every worker (with ``threads`` threads)."""
        path = save_measured(measured, Path(folder) / "measured.npz")
        digest = _digest(path)
        if not fit:
            return cls(Path(path), digest)
        rec = Reconstructor(measured)
        rec.fit(views, threads=threads)
        fits = save_fits(rec.fitted_state(), Path(folder) / "fits.npz", digest)
        return cls(Path(path), digest, fits, _digest(fits))

    def engine(self, *, mmap: bool = True) -> SliceEngine:
        """The engine of this measured set with its fits loaded (the images and the fits'
        large arrays memory-mapped with ``mmap``, so the workers of a machine share them)."""
        measured = load_measured_npz(self.path, mmap=mmap)
        fits = None
        if self.fits is not None:  # its header names the measured file it was fitted to
            fits = load_fits(self.fits, self.digest, mmap_arrays=mmap)
        return SliceEngine(measured, fits=fits)


def _digest(path: Path) -> str:
    digest = sha256_file(path)
    if digest is None:
        raise BtfcapError("cannot read back the file just written", path)
    return digest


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


def sha256_bytes(data: bytes | io.BytesIO) -> str:
    """Hex sha256 of bytes."""
    if isinstance(data, io.BytesIO):
        data = data.getvalue()
    return hashlib.sha256(data).hexdigest()
