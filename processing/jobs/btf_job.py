"""A whole-BTF reconstruction as a resumable streaming job, into an ``exr`` folder or a
``ubo2003`` zip. Every face that writes a whole BTF runs it (reconstruct, export, demo, the
application), on any executor (this process, local workers, Dask, a GPU).

For ``exr`` the output folder is the BTF of docs/design.md (``tlNNN plNNN tvNNN pvNNN.exr`` slices
and ``btf.json``); for ``ubo2003`` the job works in a hidden folder beside the zip
(``.NAME.zip.parts/``, JPEG slices) and packs the zip at the end, durably, then removes the
folder. Either folder holds ``job.jsonl``, the job manifest: JSON lines, each fsync'd before the
next slice counts as done::

    {"kind": "job", "version": 2, "size": 512, "method": "ours", "parallax": true,
     "encoding": "half-rgb-zip", (``srgb-jpeg-q95`` for ubo2003)
     "measured_sha256": "...", "fits_sha256": "..." (``ours``),
     "lights": [[θ, φ], ...], "views": [[θ, φ], ...], "slices": 6561}
    {"kind": "slice", "name": "tl030 pl000 tv060 pv090", "sha256": "...", "bytes": 1048576}
    ...

A slice is written under a temporary name, fsync'd, renamed into place (by the worker that
computed it, when it runs on this machine), and only then journalled, so a slice with a manifest
line is complete on disk. Restarting the same job (same measured set,
sampling, size, method and parallax setting; a manifest without ``parallax`` was written with it
on) verifies every journalled slice against its sha256 and computes only
the slices that are missing or whose file does not match (a corrupt or truncated file, a file
written but not journalled when the run was killed). Another job in the same folder is refused.

Slices arrive in any order from the executor (:mod:`processing.jobs.executors`), but each goes to
its own file and ``btf.json`` lists the pairs in the canonical (view-major) order, so the folder is
byte-identical whatever the executor, the number of workers, or the interruptions.

A full disk (ENOSPC) or an unwritable folder stops the run with a :class:`BtfcapError` naming
the path; the slices and manifest lines written before stay valid, and a rerun resumes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.btf.footprint import FOOTPRINT_META_KEY, footprint_of
from processing.btf.reconstruct import METHODS, Reconstructor, parallax_of, with_parallax
from processing.core.directions import direction_set, slice_name
from processing.core.errors import BtfcapError
from processing.core.progress import CancelToken, Progress, ProgressCallback
from processing.formats.btf_io import (
    SLICE_FORMATS,
    ExrBtfWriter,
    Ubo2003Writer,
    parse_slice_name,
)
from processing.jobs.executors import LocalExecutor
from processing.jobs.tasks import MeasuredFile, SliceTask
from processing.store.durable import (
    remove_stray_temporaries,
    sha256_file,
    write_bytes_durably,
    write_error,
)

MANIFEST_NAME = "job.jsonl"
MANIFEST_VERSION = 2  # 2: slices are ZIP (processing.formats.exr), were PIZ
JOURNAL_SYNC_S = 0.25  # the manifest is fsync'd at most this often while slices come in

FITTING_METHODS = ("ours",)
"""The methods whose engines fit models to the whole measured set before a first slice."""

FIT_THREADS = 4
"""Threads that fit those models side by side in the job's process (at most the cores)."""

Direction = tuple[float, float]


@dataclass
class JobReport:
    """What a run did. ``computed`` + ``reused`` = ``slices``."""

    slices: int = 0
    computed: int = 0
    reused: int = 0
    redone_corrupt: int = 0
    seconds: float = 0.0
    executor: str = ""
    workers: int = 0
    worker_peak_rss_mb: dict[int, float] = field(default_factory=dict)
    restarts: int = 0
    setup_seconds: float = 0.0  # saving the measured set and fitting its models, in this process

    @property
    def slices_per_second(self) -> float:
        """Computed slices per second of wall time."""
        return self.computed / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-able summary."""
        peaks = list(self.worker_peak_rss_mb.values())
        return {
            "slices": self.slices,
            "computed": self.computed,
            "reused": self.reused,
            "redone_corrupt": self.redone_corrupt,
            "seconds": self.seconds,
            "slices_per_second": self.slices_per_second,
            "executor": self.executor,
            "workers": self.workers,
            "worker_restarts": self.restarts,
            "setup_seconds": self.setup_seconds,
            "peak_rss_mb_per_worker_max": max(peaks) if peaks else 0.0,
            "worker_processes": len(peaks),
        }


class BtfJob:
    """The output folder and manifest of one BTF reconstruction.

    Parameters
    ----------
    folder : path
        The ``exr`` output folder (created).
    size : int
        Slice side in texels.
    lights, views : str or (N, 2) array
        The output sampling (e.g. ``"bonn81"``).
    method : str
        The reconstruction method (part of the job's identity).
    parallax : bool
        Whether ``ours`` reproduces parallax (part of the job's identity).
    measured_sha256 : str
        sha256 of the measured set's ``.npz`` (a rerun on other measurements is another job).
    fits_sha256 : str, optional
        sha256 of what the reconstruction fitted to it (:mod:`processing.btf.fitted`), where it
        fits anything: a rerun whose fits differ (another version of the models) is another job.
    provenance : dict, optional
        Stored in ``btf.json``.
    fmt : str
        ``exr`` (``folder`` is the BTF) or ``ubo2003`` (``folder`` is the work folder of the zip
        that :meth:`finish` packs, see :func:`parts_folder`).

    Raises
    ------
    BtfcapError
        When the folder cannot be created or written, or holds another job's manifest.
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        size: int,
        lights: Any,
        views: Any,
        method: str,
        measured_sha256: str,
        provenance: dict[str, Any] | None = None,
        fmt: str = "exr",
        parallax: bool = True,
        fits_sha256: str | None = None,
        replace: bool = False,
    ) -> None:
        if fmt not in SLICE_FORMATS:
            raise ValueError(f"unknown BTF format {fmt!r} (known: {', '.join(SLICE_FORMATS)})")
        self.fmt = fmt
        self.suffix, encoding = SLICE_FORMATS[fmt]
        self.out = Path(folder)
        self.folder = self.out if fmt == "exr" else parts_folder(self.out)
        self.size = int(size)
        self.lights = np.asarray(direction_set(lights), dtype=np.float64)
        self.views = np.asarray(direction_set(views), dtype=np.float64)
        self.method = method
        self.parallax = bool(parallax)
        self.provenance = {**(provenance or {}), "parallax": self.parallax}
        # canonical order: view-major, as processing.btf.reconstruct.output_pairs
        self.pairs: list[tuple[Direction, Direction]] = [
            ((float(lt), float(lp)), (float(vt), float(vp)))
            for vt, vp in self.views
            for lt, lp in self.lights
        ]
        self.names = [slice_name(lt, lp, vt, vp) for (lt, lp), (vt, vp) in self.pairs]
        if len(set(self.names)) != len(self.names):
            raise BtfcapError(f"the sampling gives {len(self.names)} pairs but fewer file names")
        self.header = {
            "kind": "job",
            "version": MANIFEST_VERSION,
            "size": self.size,
            "method": method,
            "parallax": self.parallax,
            "encoding": encoding,
            "measured_sha256": measured_sha256,
            "lights": self.lights.tolist(),
            "views": self.views.tolist(),
            "slices": len(self.pairs),
        }
        if fits_sha256 is not None:
            self.header["fits_sha256"] = fits_sha256
        self.manifest_path = self.folder / MANIFEST_NAME
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise write_error(exc, self.folder) from exc
        if not os.access(self.folder, os.W_OK):
            raise BtfcapError("the output folder is not writable", self.folder)
        self.replace = bool(replace)
        self.recorded: dict[str, str] = self._read_manifest()
        self._fd: int | None = None
        self._synced_at = 0.0  # time.monotonic() of the manifest's last fsync
        self._unsynced = False

    # ------------------------------------------------------------------ manifest

    def _read_manifest(self) -> dict[str, str]:
        if not self.manifest_path.exists():
            return {}
        try:
            lines = self.manifest_path.read_bytes().split(b"\n")
        except OSError as exc:
            raise BtfcapError(
                f"cannot read the job manifest ({exc.strerror})", self.manifest_path
            ) from exc
        records = []
        for k, raw in enumerate(lines):
            if not raw.strip():
                continue
            try:
                records.append(json.loads(raw))
            except ValueError:
                if k >= len(lines) - 2:  # a torn last line (killed or disk full mid-line)
                    break
                raise BtfcapError(
                    f"line {k + 1} of the job manifest is not JSON", self.manifest_path
                ) from None
        if not records:
            return {}
        # a manifest from before the setting was recorded: its job reproduced parallax
        head = {"parallax": True, **records[0]} if isinstance(records[0], dict) else records[0]
        if not isinstance(head, dict) or head.get("kind") != "job" or head != self.header:
            if self.replace:
                self._clear()
                return {}
            mine = {k: v for k, v in self.header.items() if k not in ("lights", "views")}
            raise BtfcapError(
                f"the folder holds another reconstruction job ({MANIFEST_NAME} differs from "
                f"{mine}); choose another --out, or give --force to replace it",
                self.folder,
            )
        return {r["name"]: r["sha256"] for r in records[1:] if r.get("kind") == "slice"}

    def _clear(self) -> None:
        """Remove another job's files from the folder: its slices (files named as slices, of
        this format), its manifest, ``btf.json`` and temporaries; anything else stays."""
        remove_stray_temporaries(self.folder)
        doomed = [self.manifest_path, self.folder / "btf.json"]
        doomed += [
            p
            for p in self.folder.iterdir()
            if p.suffix == self.suffix and p.is_file() and parse_slice_name(p.name) is not None
        ]
        for path in doomed:
            try:
                path.unlink(missing_ok=True)
            except OSError as exc:
                raise write_error(exc, path) from exc

    def _append(self, record: dict[str, Any]) -> None:
        line = (json.dumps(record, sort_keys=True) + "\n").encode()
        try:
            if self._fd is None:
                new = not self.manifest_path.exists() or self.manifest_path.stat().st_size == 0
                self._fd = os.open(
                    self.manifest_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644
                )
                if new:
                    os.write(self._fd, (json.dumps(self.header, sort_keys=True) + "\n").encode())
                else:
                    self._terminate_torn_tail()
            os.write(self._fd, line)
            # Group commit: a line not yet on disk when the machine fails only makes the resume
            # compute that slice again (its file, written durably first, is verified by its
            # checksum anyway); one fsync a slice cost ~6 ms of the parent's time at 128².
            now = time.monotonic()
            if record.get("kind") != "slice" or now - self._synced_at >= JOURNAL_SYNC_S:
                os.fsync(self._fd)
                self._synced_at, self._unsynced = now, False
            else:
                self._unsynced = True
        except OSError as exc:
            raise write_error(exc, self.manifest_path) from exc

    def _terminate_torn_tail(self) -> None:
        assert self._fd is not None
        with open(self.manifest_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return
            f.seek(-1, os.SEEK_END)
            last = f.read(1)
        if last != b"\n":
            os.write(self._fd, b"\n")  # the torn line becomes a line of its own, skipped on read

    def close(self) -> None:
        """Close the manifest (its last lines fsync'd first)."""
        if self._fd is not None:
            try:
                if self._unsynced:
                    os.fsync(self._fd)
                    self._unsynced = False
            except OSError as exc:
                raise write_error(exc, self.manifest_path) from exc
            finally:
                os.close(self._fd)
                self._fd = None

    # ------------------------------------------------------------------ resume

    def verify(self) -> tuple[list[int], int]:
        """Indices of the slices still to compute, and how many journalled ones were corrupt.

        Temporary files of this job's slices left by a killed run are removed.
        """
        remove_stray_temporaries(self.folder)  # one job writes a folder at a time
        todo, corrupt = [], 0
        for k, name in enumerate(self.names):
            path = self.path(k)
            want = self.recorded.get(name)
            if want is not None:
                if sha256_file(path) == want:
                    continue
                corrupt += 1
            todo.append(k)
        return todo, corrupt

    def path(self, index: int) -> Path:
        """The file of slice ``index``."""
        return self.folder / f"{self.names[index]}{self.suffix}"

    def store(self, index: int, data: bytes, sha256: str | None = None) -> Path:
        """Write slice ``index`` (its encoded bytes) and journal it with its sha256 (computed here
        unless given: the worker that encoded the bytes has it)."""
        path = self.path(index)
        write_bytes_durably(path, data)
        self.record(index, sha256 or hashlib.sha256(data).hexdigest(), len(data))
        return path

    def record(self, index: int, sha256: str, nbytes: int) -> None:
        """Journal slice ``index``, already written durably to :meth:`path` (by a worker)."""
        name = self.names[index]
        self._append({"kind": "slice", "name": name, "sha256": sha256, "bytes": int(nbytes)})
        self.recorded[name] = sha256

    def finish(self) -> Path:
        """Write ``btf.json`` (sampling, every pair in canonical order, provenance); for
        ``ubo2003``, pack the slices into the zip (durably) and remove the work folder."""
        if self.fmt == "ubo2003":
            return self._pack_zip()
        writer = ExrBtfWriter(
            self.folder,
            size=self.size,
            lights=self.lights,
            views=self.views,
            provenance=self.provenance,
        )
        writer.pairs = [[lt, lp, vt, vp] for (lt, lp), (vt, vp) in self.pairs]
        try:
            writer.close()
        except BtfcapError:
            raise
        except OSError as exc:  # pragma: no cover - btf_io wraps its own
            raise write_error(exc, self.folder / "btf.json") from exc
        return self.folder / "btf.json"

    def _pack_zip(self) -> Path:
        zipped = Ubo2003Writer(
            self.out, size=self.size, lights=self.lights, views=self.views,
            provenance=self.provenance,
        )  # fmt: skip
        try:
            for k, ((lt, lp), (vt, vp)) in enumerate(self.pairs):
                path = self.path(k)
                try:
                    data = path.read_bytes()
                except OSError as exc:
                    raise BtfcapError(f"cannot read a slice ({exc.strerror})", path) from exc
                zipped.write_encoded(lt, lp, vt, vp, data)
            zipped.close()
        except BaseException:
            zipped.abort()
            raise
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        return self.out


def parts_folder(zip_path: str | Path) -> Path:
    """The hidden folder beside a ``ubo2003`` zip where its job keeps the slices until packed."""
    zip_path = Path(zip_path)
    return zip_path.with_name(f".{zip_path.name}.parts")


def read_job_header(folder: str | Path) -> dict[str, Any]:
    """The first line of the job manifest in ``folder`` (how the job was made: its sampling,
    method, parallax, the measured set's sha256), or an empty dict where there is none."""
    try:
        with open(Path(folder) / MANIFEST_NAME, "rb") as f:
            header = json.loads(f.readline())
    except (OSError, ValueError):
        return {}
    return header if isinstance(header, dict) and header.get("kind") == "job" else {}


def read_slice_records(folder: str | Path) -> dict[str, dict[str, Any]]:
    """Slice file name (``<name>.exr``) -> the last record the job manifest in ``folder`` holds
    for it (its ``sha256`` and ``bytes`` among others); torn or foreign lines left out (the job
    redoes those slices itself)."""
    out: dict[str, dict[str, Any]] = {}
    try:
        with open(Path(folder) / MANIFEST_NAME, "rb") as f:
            for line in f:
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue
                if not (isinstance(rec, dict) and rec.get("kind") == "slice"):
                    continue
                name = f"{rec.get('name')}.exr"
                if parse_slice_name(name) is not None:
                    out[name] = rec
    except OSError:
        return {}
    return out


def _light_major(tasks: list[Any]) -> list[Any]:
    return sorted(tasks, key=lambda t: (t.light, t.view))


def run_btf_job(
    measured: Any,
    folder: str | Path,
    lights: str | np.ndarray | Sequence[Direction] = "bonn81",
    views: str | np.ndarray | Sequence[Direction] = "bonn81",
    *,
    fmt: str = "exr",
    executor: Any = None,
    method: str = "ours",
    parallax: bool | None = None,
    provenance: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    on_stored: Any = None,
    replace: bool = False,
) -> JobReport:
    """Reconstruct every (light, view) pair into an ``exr`` folder or a ``ubo2003`` zip, resumably.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices, at the output size.
    folder : path
        The output folder (``exr``) or zip (``ubo2003``); an interrupted run of the same job
        there is resumed.
    lights, views : str or (N, 2) array
        The output sampling.
    fmt : str
        ``exr`` or ``ubo2003`` (docs/design.md, "Files that leave the program").
    executor : SerialExecutor | LocalExecutor | DaskExecutor, optional
        Where slices are computed (default: local worker processes on all cores).
    method : str
        One of :data:`processing.btf.reconstruct.METHODS`.
    parallax : bool, optional
        Whether ``ours`` reproduces parallax (default: as the measured set says, on unless
        turned off: :func:`processing.btf.reconstruct.with_parallax`). Recorded in the manifest
        and in ``btf.json``'s provenance: a rerun with the other setting is another job.
    provenance : dict, optional
        Stored in ``btf.json``.
    progress, cancel
        Progress (stage ``reconstruct``, counting reused slices as done) and a cancel token.
    on_stored : callable, optional
        ``on_stored(index, result)`` after each slice is stored and journalled (tests, metrics).
    replace : bool
        Another job's output in ``folder`` (another size, sampling, method or measured set) is
        removed and this one starts afresh, instead of refused (``--force``); the same job is
        still resumed.

    Returns
    -------
    JobReport

    Raises
    ------
    BtfcapError
        A full disk, an unwritable folder, another job in the folder, a worker that died on the
        same slice repeatedly. What was written stays valid; rerun to resume.
    Cancelled
        When ``cancel`` is set; rerun to resume.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
    parallax = parallax_of(measured) if parallax is None else bool(parallax)
    # the setting travels in the measured set's file to every worker (and the GPU engine)
    measured = with_parallax(measured, parallax)
    Reconstructor(measured)  # fail early, here, on a set that cannot be reconstructed
    if FOOTPRINT_META_KEY in measured.meta:
        # the camera's footprint goes with the BTF: validating against it corrects for it
        provenance = {**(provenance or {}), FOOTPRINT_META_KEY: footprint_of(measured.meta)}
    executor = executor if executor is not None else LocalExecutor()
    report = progress or (lambda _p: None)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="btfcap-job-") as tmp:
        # what 'ours' fits to the whole set (tone models, relief, each view's remap tables) is
        # fitted here once and loaded by every worker, instead of fitted by each
        source = MeasuredFile.save(
            measured, tmp, fit=method in FITTING_METHODS,
            views=[(float(t), float(p)) for t, p in direction_set(views)],  # type: ignore[arg-type]
            threads=min(FIT_THREADS, os.cpu_count() or 1),
        )  # fmt: skip
        setup_s = time.perf_counter() - t0
        job = BtfJob(
            folder,
            size=measured.size,
            lights=lights,
            views=views,
            method=method,
            measured_sha256=source.digest,
            provenance=provenance,
            fmt=fmt,
            parallax=parallax,
            fits_sha256=source.fits_digest,
            replace=replace,
        )
        rep = JobReport(slices=len(job.pairs), executor=executor.name, workers=executor.workers)
        rep.setup_seconds = setup_s
        try:
            todo, rep.redone_corrupt = job.verify()
            rep.reused = rep.slices - len(todo)
            done = rep.reused
            report(Progress("reconstruct", done, rep.slices, f"{rep.reused} slices already done"))
            # workers on this machine write their slices themselves: only checksums come back
            shares = getattr(executor, "shares_folder", None)
            local = (
                bool(shares(job.folder))
                if callable(shares)
                else bool(getattr(executor, "shares_files", False))
            )
            tasks = _light_major(
                [
                    SliceTask(k, *job.pairs[k], str(job.path(k)) if local else None, fmt)
                    for k in todo
                ]
            )
            for result in executor.run(tasks, source, method, cancel):
                if result.data is None:
                    job.record(result.index, result.sha256, result.nbytes)
                else:
                    job.store(result.index, result.data, result.sha256)
                rep.computed += 1
                prev = rep.worker_peak_rss_mb.get(result.pid, 0.0)
                rep.worker_peak_rss_mb[result.pid] = max(prev, result.peak_rss_mb)
                done += 1
                if on_stored is not None:
                    on_stored(result.index, result)
                report(Progress("reconstruct", done, rep.slices))
            job.finish()
        finally:
            job.close()
    rep.restarts = int(getattr(executor, "restarts", 0))
    rep.seconds = time.perf_counter() - t0
    return rep
