"""The full BTF of a processed session, as every face asks for it.

``btfcap reconstruct``, ``btfcap export``, ``btfcap demo`` and the application all end here: one
resumable job (:func:`processing.jobs.btf_job.run_btf_job`) on the executor the options name, into
an ``exr`` folder or a ``ubo2003`` zip.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from processing.acquire.pipeline import load_measured
from processing.btf.measured import MeasuredSet
from processing.btf.reconstruct import resize_measured
from processing.core.directions import direction_set
from processing.core.errors import InputError
from processing.core.progress import CancelToken, ProgressCallback
from processing.jobs.btf_job import JobReport, run_btf_job
from processing.jobs.executors import make_executor
from processing.store.records import Settings

DEFAULT_OUT = {"exr": "btf", "ubo2003": "btf.zip"}
"""Where a session's reconstruction goes by default, inside ``derived/``."""


def session_parallax(session: Any) -> bool:
    """The session's ``parallax`` setting (default on; checked as the other settings are)."""
    return Settings.read(session.settings, Path(session.path) / "session.json").parallax


def reconstruct_measured(
    measured: MeasuredSet,
    out: str | Path,
    *,
    fmt: str = "exr",
    lights: Any = "bonn81",
    views: Any = "bonn81",
    workers: int | None = None,
    scheduler: str | None = None,
    device: str = "cpu",
    method: str = "ours",
    parallax: bool | None = None,
    provenance: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    replace: bool = False,
) -> JobReport:
    """Reconstruct every (light, view) pair of a measured set into ``out``.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices, at the output size.
    out : path
        The ``exr`` folder or ``ubo2003`` zip; an interrupted run of the same job is resumed.
    fmt : str
        ``exr`` or ``ubo2003``.
    lights, views : str or (N, 2) array
        The output sampling (default bonn81 × bonn81).
    workers, scheduler, device
        Where the slices are computed (:func:`processing.jobs.executors.make_executor`): local
        worker processes (default: one per core), a Dask scheduler, or ``cuda``.
    method, parallax, provenance, progress, cancel, replace
        As :func:`processing.jobs.btf_job.run_btf_job`.
    """
    executor = make_executor(workers, scheduler, device)
    return run_btf_job(
        measured, out, lights, views, fmt=fmt, executor=executor, method=method,
        parallax=parallax, provenance=provenance, progress=progress, cancel=cancel,
        replace=replace,
    )  # fmt: skip


def reconstruct(
    session: Any,
    out: str | Path | None = None,
    *,
    fmt: str = "exr",
    sampling: Any = "bonn81",
    size: int | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    device: str = "cpu",
    method: str = "ours",
    parallax: bool | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    replace: bool = False,
) -> tuple[JobReport, Path, int]:
    """Reconstruct a processed session's full BTF (``btfcap reconstruct``).

    Parameters
    ----------
    session : processing.store.session.Session
        A processed session (open read-only or not).
    out : path, optional
        Default ``SESSION/derived/btf`` (exr) or ``SESSION/derived/btf.zip`` (ubo2003).
    sampling : str or (N, 2) array
        The output light and view directions (default bonn81).
    size : int, optional
        The slice size (default: the measured one).
    parallax : bool, optional
        Whether ``ours`` reproduces parallax (default: the session's ``parallax`` setting, on
        unless set false).
    fmt, workers, scheduler, device, method, progress, cancel, replace
        As :func:`reconstruct_measured`.

    Returns
    -------
    (JobReport, Path, int)
        What the job did, where the BTF is, and its slice size.

    Raises
    ------
    SessionError
        When the session has not been processed.
    InputError
        An unknown sampling or format.
    """
    if fmt not in DEFAULT_OUT:
        raise InputError(f"unknown BTF format {fmt!r} (known: {', '.join(DEFAULT_OUT)})")
    try:
        directions = direction_set(sampling)
    except ValueError as exc:
        raise InputError(f"sampling: {exc}") from exc
    if parallax is None:
        parallax = session_parallax(session)
    # 'ours' (parallax on) blends every view's own images into its base textures, as does
    # direct_interp, and resampling to another size needs them all; otherwise the top view's
    # images (the base textures) are all that a reconstruction at the processed size reads
    measured = load_measured(session, images="stored")
    every_view = method == "direct_interp" or (method == "ours" and parallax)
    if every_view or (size is not None and size != measured.size):
        measured = load_measured(session)
    if size is not None:
        measured = resize_measured(measured, size)
    path = Path(out) if out is not None else Path(session.derived_dir) / DEFAULT_OUT[fmt]
    provenance = {
        "session_id": session.id,
        "calibration": session.calibration,
        "software": "btfcap reconstruct",
        "method": method,
        "sampling": sampling if isinstance(sampling, str) else "custom",
    }
    report = reconstruct_measured(
        measured, path, fmt=fmt, lights=directions, views=directions, workers=workers,
        scheduler=scheduler, device=device, method=method, parallax=parallax,
        provenance=provenance, progress=progress, cancel=cancel, replace=replace,
    )  # fmt: skip
    return report, path, measured.size
