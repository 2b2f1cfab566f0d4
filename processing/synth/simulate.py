"""A whole simulated capture session, written exactly as a real capture would leave it.

:func:`simulate_session` runs the virtual rig (:class:`processing.synth.rig.VirtualRig`) and
stores through :class:`processing.store.session.Session`: the photos in ``shots/`` (sRGB JPEG as the
camera delivers them), the checkerboard photos in ``calibration/``, the target as an operator
clicks it (board corners, sphere circles, gray-card quads, about ±1 px off) in the manifest, and
the ground truth in ``sim_truth.json`` beside ``session.json`` (never in the manifest: the
pipeline must not see it).

The photos render in worker processes (one per core by default), each with its own
:class:`VirtualRig` built from the same arguments; the parent stores them strictly in order, so
the session (and its journal) is the same as a serial run's, file for file: every photo depends
only on the seed and its index.
"""

from __future__ import annotations

import datetime as _dt
import json
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from processing.core.errors import InputError
from processing.core.pool import one_thread_each
from processing.core.progress import CancelToken, Progress, ProgressCallback, no_progress
from processing.store.durable import write_bytes_durably
from processing.store.session import Session
from processing.synth.checkerboard import N_DEFAULT_PHOTOS, PATTERN, SQUARE_MM
from processing.synth.rig import VirtualRig, image_size_for_texture

TRUTH_FILE = "sim_truth.json"
SECONDS_BETWEEN_SHOTS = 8.0
_SMALL_JOB_PIXELS = 40e6  # photos × pixels below which worker processes do not pay off


def simulate_session(
    out: str | Path,
    material: str = "knit",
    shots: int = 100,
    size: int = 512,
    seed: int = 1,
    progress: ProgressCallback | None = None,
    *,
    calibration_photos: int = N_DEFAULT_PHOTOS,
    image_size: tuple[int, int] | None = None,
    fmt: str = "jpeg",
    click_noise_px: float = 1.0,
    cancel: CancelToken | None = None,
    workers: int | None = None,
    bump_at_shot: int | None = None,
    color_chart: bool = False,
    flat_field: bool = False,
    bump_deg: float | None = None,
    bump_mm: float | None = None,
) -> Path:
    """Write a simulated session to the folder ``out``.

    Parameters
    ----------
    out : str or Path
        The session folder; must not exist or be empty.
    material : str
        A name in ``processing.synth.materials.MATERIALS``.
    shots : int
        Photos along the operator's flash path (which covers the hemisphere once over them).
    size : int
        Texture size per board, texels; the photo is sized so that the top board is about this
        many pixels across (:func:`processing.synth.rig.image_size_for_texture`) unless
        ``image_size`` is given.
    seed : int
        Everything random follows from it.
    progress : callable, optional
        Receives :class:`Progress` snapshots (stage ``"simulate"``).
    calibration_photos : int
        Checkerboard photos to take.
    image_size : (int, int), optional
        Photo size (w, h) in pixels.
    fmt : {"jpeg", "tiff"}
        Shot file format.
    click_noise_px : float
        Click noise of the target marks, pixels.
    cancel : CancelToken, optional
        Honoured between photos; what was stored stays stored.
    bump_at_shot : int, optional
        The tripod is knocked just before this shot (:class:`VirtualRig`'s ``bump_at_shot``).
    color_chart : bool
        A ColorChecker Classic on the table, clicked like the cards, and a camera that sees
        colour through its own response (:class:`VirtualRig`'s ``color_chart``).
    flat_field : bool
        Also take a flat-field photo (a gray card filling the frame) for the lens's vignetting,
        stored with :meth:`Session.add_flat_field_photo`.
    bump_deg, bump_mm : float, optional
        How far the knock turns and moves the camera (the rig's defaults otherwise).
    workers : int, optional
        Processes that render photos side by side (1: all in this process). Default: one per
        available core, or 1 for a session so small that starting processes would not pay.
        The session is the same whatever the number.

    Returns
    -------
    Path
        The session folder.

    Raises
    ------
    InputError
        An unknown material, bad counts or sizes, or an ``out`` folder that is not empty.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("the output folder exists and is not empty; choose a new one", out)
    if int(shots) != shots or shots < 1:
        raise InputError(f"shots must be a positive integer, got {shots!r}")
    if int(calibration_photos) != calibration_photos or calibration_photos < 0:
        raise InputError(f"calibration photos must be ≥ 0, got {calibration_photos!r}")
    if int(size) != size or not 8 <= size <= 4096:
        raise InputError(f"size must be an integer in [8, 4096] texels, got {size!r}")
    if fmt not in ("jpeg", "tiff"):
        raise InputError(f"fmt must be 'jpeg' or 'tiff', got {fmt!r}")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    report = progress or no_progress
    img_size = tuple(image_size) if image_size is not None else image_size_for_texture(int(size))
    rig_args: dict[str, Any] = {
        "material": material,
        "seed": int(seed),
        "image_size": (int(img_size[0]), int(img_size[1])),
        "texture_size": int(size),
        "path_shots": int(shots),
    }
    if bump_at_shot is not None:
        rig_args["bump_at_shot"] = int(bump_at_shot)
        if bump_deg is not None:
            rig_args["bump_deg"] = float(bump_deg)
        if bump_mm is not None:
            rig_args["bump_mm"] = float(bump_mm)
    if color_chart:
        rig_args["color_chart"] = True
    try:
        rig = VirtualRig(**rig_args)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    n_photos = int(shots) + int(calibration_photos)
    if workers is None:
        workers = available_cores()
        if n_photos * img_size[0] * img_size[1] < _SMALL_JOB_PIXELS:
            workers = 1
    workers = max(1, min(int(workers), n_photos))

    total = int(shots) + int(calibration_photos)
    done = 0
    report(Progress("simulate", done, total, "setting up the rig"))
    camera_uri = f"sim://?material={material}&seed={int(seed)}"
    settings = {
        "simulated": True,
        "material": material,
        "seed": int(seed),
        "texture_size": int(size),
        # The checkerboard printed for calibration, as the operator would record it.
        "calibration_pattern": {"inner_corners": list(PATTERN), "square_mm": SQUARE_MM},
    }
    session = Session.create(
        out, camera=camera_uri, target=rig.clicked_target(click_noise_px), settings=settings
    )
    truth: dict[str, Any] = {
        "schema": "btfcap sim_truth 1",
        "note": "ground truth of a simulated session; never read by the pipeline",
        "rig": rig.truth(),
        "calibration_photos": [],
        "shots": [],
    }
    truth_path = Path(session.path) / TRUTH_FILE
    if flat_field:
        session.add_flat_field_photo(rig.flat_field_photo(), "flat_field.jpg")
        truth["flat_field"] = {"file": "calibration/flatfield/flat_field.jpg",
                               "vignetting": rig.truth()["vignetting"]}  # fmt: skip
    jobs = [("checkerboard", j, "jpeg") for j in range(int(calibration_photos))]
    jobs += [("shot", k, fmt) for k in range(int(shots))]
    start = _dt.datetime(2026, 1, 1, 10, 0, 0)
    ext = "JPG" if fmt == "jpeg" else "TIF"
    photos, close = _rendered(jobs, rig, rig_args, workers)
    try:
        for (kind, i, _), (data, shot_truth) in zip(jobs, photos, strict=True):
            if cancel is not None:
                cancel.raise_if_cancelled()
            if kind == "checkerboard":
                stored = session.add_calibration_photo(data, f"checker_{i + 1:02d}.jpg")
                entry = rig.calibration_truth(i)
                entry["file"] = Path(stored).name
                truth["calibration_photos"].append(entry)
                message = f"checkerboard {i + 1}"
            else:
                assert shot_truth is not None
                when = start + _dt.timedelta(seconds=SECONDS_BETWEEN_SHOTS * i)
                shot = session.add_shot(
                    data,
                    f"IMG_{i + 1:04d}.{ext}",
                    camera_time=when.strftime("%Y:%m:%d %H:%M:%S"),
                    source_id=f"sim:{material}:{int(seed)}:{i}",
                )
                shot_truth["shot_id"] = shot.id
                shot_truth["file"] = shot.filename
                truth["shots"].append(shot_truth)
                message = f"shot {i + 1}/{shots}"
            done += 1
            report(Progress("simulate", done, total, message))
    finally:
        close()
        _write_json_atomic(truth_path, truth)
        session.close()
    return Path(session.path)


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


_Job = tuple[str, int, str]  # ("checkerboard" | "shot", index, "jpeg" | "tiff")
_Photo = tuple[bytes, dict[str, Any] | None]


def _render_job(rig: VirtualRig, job: _Job) -> _Photo:
    kind, i, fmt = job
    if kind == "checkerboard":
        return rig.calibration_photo(i), None
    return rig.capture(i, fmt=fmt)


_WORKER_RIG: VirtualRig | None = None  # the rig of a worker process


def _init_worker(rig_args: dict[str, Any]) -> None:
    global _WORKER_RIG
    one_thread_each()  # the processes share the cores; no threads on top
    _WORKER_RIG = VirtualRig(**rig_args)


def _worker_render(job: _Job) -> _Photo:
    assert _WORKER_RIG is not None, "worker not initialised"
    return _render_job(_WORKER_RIG, job)


def _rendered(
    jobs: list[_Job], rig: VirtualRig, rig_args: dict[str, Any], workers: int
) -> tuple[Iterator[_Photo], Callable[[], None]]:
    """The photos of ``jobs``, in order, and a function that stops what is still running.

    With one worker they render here, one when it is asked for; otherwise in ``workers``
    processes (started fresh, "spawn": a script that calls this needs the usual
    ``if __name__ == "__main__":`` guard), at most two per process ahead of the one stored. If
    the pool breaks (a worker killed, or one that could not start), the rest render here.
    """
    if workers <= 1:
        return (_render_job(rig, job) for job in jobs), lambda: None
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(rig_args,),
    )

    def ordered() -> Iterator[_Photo]:
        pending: deque[tuple[_Job, Future[_Photo]]] = deque()
        todo = iter(jobs)
        try:
            for job in todo:
                pending.append((job, pool.submit(_worker_render, job)))
                if len(pending) >= 2 * workers:
                    break
            while pending:
                photo = pending[0][1].result()
                pending.popleft()
                for job in todo:
                    pending.append((job, pool.submit(_worker_render, job)))
                    break
                yield photo
        except BrokenProcessPool:
            pass
        else:
            return
        # The pool broke: render what is left in this process (the same photos, slower).
        for job, _ in pending:
            yield _render_job(rig, job)
        for job in todo:
            yield _render_job(rig, job)

    return ordered(), lambda: pool.shutdown(wait=True, cancel_futures=True)


def load_truth(session_path: str | Path) -> dict[str, Any]:
    """The ``sim_truth.json`` of a simulated session (for tests and validation)."""
    path = Path(session_path) / TRUTH_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("not a simulated session (no sim_truth.json)", path) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc})", path) from None


def _write_json_atomic(path: Path, obj: Any) -> None:
    write_bytes_durably(path, json.dumps(obj, indent=1).encode())
