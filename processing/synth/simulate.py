"""A whole simulated capture session, written exactly as a real capture would leave it.

:func:`simulate_session` runs the virtual rig (:class:`processing.synth.rig.VirtualRig`) and
stores through :class:`processing.session.Session`: the photos in ``shots/`` (sRGB JPEG as the
camera delivers them), the checkerboard photos in ``calibration/``, the target as an operator
clicks it (board corners, sphere circles, gray-card quads, about ±1 px off) in the manifest, and
the ground truth in ``sim_truth.json`` beside ``session.json`` (never in the manifest: the
pipeline must not see it).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from processing.errors import InputError
from processing.progress import CancelToken, Progress, ProgressCallback, no_progress
from processing.synth.checkerboard import N_DEFAULT_PHOTOS, PATTERN, SQUARE_MM
from processing.synth.rig import VirtualRig, image_size_for_texture

TRUTH_FILE = "sim_truth.json"
PREFETCH_SHOTS = 24  # shots whose board textures are rendered together (memory: 13·24 textures)
SECONDS_BETWEEN_SHOTS = 8.0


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

    Returns
    -------
    Path
        The session folder.

    Raises
    ------
    InputError
        An unknown material, bad counts or sizes, or an ``out`` folder that is not empty.
    """
    from processing.session import Session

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
    report = progress or no_progress
    img_size = tuple(image_size) if image_size is not None else image_size_for_texture(int(size))
    try:
        rig = VirtualRig(
            material,
            seed=int(seed),
            image_size=(int(img_size[0]), int(img_size[1])),
            texture_size=int(size),
            path_shots=int(shots),
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None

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
    # Two photos render side by side (numpy and OpenCV release the GIL); they are stored in order.
    pool = ThreadPoolExecutor(max_workers=2)
    try:
        photos = pool.map(rig.calibration_photo, range(int(calibration_photos)))
        for j, data in enumerate(photos):
            if cancel is not None:
                cancel.raise_if_cancelled()
            name = f"checker_{j + 1:02d}.jpg"
            stored = session.add_calibration_photo(data, name)
            entry = rig.calibration_truth(j)
            entry["file"] = Path(stored).name
            truth["calibration_photos"].append(entry)
            done += 1
            report(Progress("simulate", done, total, f"checkerboard {j + 1}"))
        start = _dt.datetime(2026, 1, 1, 10, 0, 0)
        ext = "JPG" if fmt == "jpeg" else "TIF"
        for k0 in range(0, int(shots), PREFETCH_SHOTS):
            ks = list(range(k0, min(int(shots), k0 + PREFETCH_SHOTS)))
            if cancel is not None:
                cancel.raise_if_cancelled()
            report(Progress("simulate", done, total, f"rendering boards of shots {ks[0] + 1}-"))
            rig.prefetch_textures(ks)
            captured = pool.map(lambda k: rig.capture(k, fmt=fmt), ks)
            for k, (data, shot_truth) in zip(ks, captured, strict=True):
                if cancel is not None:
                    cancel.raise_if_cancelled()
                when = start + _dt.timedelta(seconds=SECONDS_BETWEEN_SHOTS * k)
                shot = session.add_shot(
                    data,
                    f"IMG_{k + 1:04d}.{ext}",
                    camera_time=when.strftime("%Y:%m:%d %H:%M:%S"),
                    source_id=f"sim:{material}:{int(seed)}:{k}",
                )
                shot_truth["shot_id"] = shot.id
                shot_truth["file"] = shot.filename
                truth["shots"].append(shot_truth)
                done += 1
                report(Progress("simulate", done, total, f"shot {k + 1}/{shots}"))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        _write_json_atomic(truth_path, truth)
        session.close()
    return Path(session.path)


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
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
