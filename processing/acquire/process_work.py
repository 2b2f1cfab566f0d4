"""The per-shot and per-slice work of :func:`processing.acquire.pipeline.process`.

Each function here is one stage's work on one item, ``fn(context, item)``, run by
:func:`processing.core.pool.ordered_map` in worker processes (or in the calling process with one
worker); the context carries what every item needs and travels once per worker. The results
come back in the items' order and the calling process writes the session-wide files, so
``derived/`` is byte-identical whatever the number of workers.

Stages:

* ``lights`` (:func:`measure_shot`): a photo's sphere highlights and gray-card samples;
* ``maps`` (:func:`build_map_file`): one board's :class:`~processing.acquire.board_maps.BoardMap`
  into ``derived/maps/<board>.npz``, once per calibration, pose and slice size;
* ``slices`` (:func:`rectify_shot`): a photo decoded once, each of its lit boards rectified
  through its map and written as an EXR slice;
* ``statistics`` (:func:`analyze_slice`): a slice rescaled and analysed, its statistics
  written (or read back when up to date).
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.acquire.board_maps import BoardMap, build_board_map, rectify_mapped
from processing.acquire.bump import register_to_reference, structure_tiles
from processing.acquire.color import apply_color_matrix
from processing.acquire.graycards import CardGeometry, card_samples
from processing.acquire.lights import SphereGeometry, find_highlight
from processing.acquire.rectify import project_points
from processing.core.errors import InputError, SessionError
from processing.formats.btf_io import decode_exr, encode_exr
from processing.formats.photos import read_photo_samples
from processing.store.durable import write_bytes_durably, write_files_durably
from processing.texture.statistics import SliceStats, analyze

MAPS_DIR = "maps"

# ------------------------------------------------------------------------------------ lights


@dataclass(frozen=True)
class RegistrationContext:
    """The marking photo as the bump guard compares shots with it: the boards' tiles and
    its structure image inside each (:func:`processing.acquire.bump.structure_tiles`)."""

    tiles: list[tuple[int, int, int, int]]
    reference: list[np.ndarray]


@dataclass(frozen=True)
class LightsContext:
    """What measuring a shot's lights needs: intrinsics, photo size, vignetting, geometry,
    and (optionally) the marking photo to register the shot against."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    vignetting: np.ndarray | None
    spheres: list[SphereGeometry]
    cards: list[CardGeometry]
    registration: RegistrationContext | None = None


def measure_shot(ctx: LightsContext, shot: Any) -> dict[str, Any]:
    """What one photo says: its highlights, its gray cards' radiance samples and, with a
    registration context, its image motion against the marking photo (``registration``: a
    :meth:`processing.acquire.bump.Registration.to_dict`, or None when too few boards align).

    ``shot`` has ``id``, ``filename`` and ``path`` (a :class:`processing.store.session.Shot`).
    An unreadable photo gives a record flagged ``unreadable`` with the reason.
    """
    rec: dict[str, Any] = {"shot_id": shot.id, "file": shot.filename, "flags": {}}
    try:
        photo = read_photo_samples(shot.path, expected_size=ctx.image_size)
    except InputError as exc:
        rec["flags"]["unreadable"] = str(exc)
        return rec
    if ctx.registration is not None:  # on the photo decoded once, its boards' tiles only
        reg_ctx = ctx.registration
        here = structure_tiles(photo.linear, reg_ctx.tiles, ctx.image_size)
        reg = register_to_reference(reg_ctx.reference, here, reg_ctx.tiles)
        rec["registration"] = None if reg is None else reg.to_dict()
    # only the spheres' and cards' regions are read: linearise those (a 16.7 MP photo's table
    # look-up costs more than its decoding)
    img = photo.linear_within(measured_boxes_px(ctx))
    hls: dict[str, Any] = {}
    for sp in ctx.spheres:
        try:
            hl = find_highlight(img, sp.circle_px)
        except InputError as exc:
            hls[sp.id] = {"xy_px": None, "reason": str(exc)}
            continue
        hls[sp.id] = {
            "xy_px": None if hl.xy_px is None else hl.xy_px.tolist(),
            "saturated": hl.saturated,
            "reason": hl.reason,
        }
    rec["highlights"] = hls
    samples = {}
    for c in ctx.cards:
        try:
            samples[c.id] = card_samples(img, c, ctx.K, ctx.dist, ctx.vignetting).tolist()
        except InputError as exc:
            samples[c.id] = None
            rec.setdefault("card_problems", {})[c.id] = str(exc)
    rec["card_samples"] = samples
    return rec


def measured_boxes_px(ctx: LightsContext) -> list[tuple[int, int, int, int]]:
    """Photo boxes (x0, y0, x1, y1) holding every pixel :func:`measure_shot` reads: each
    sphere's circle and each card's sample points, with a wide margin."""
    boxes = []
    for sp in ctx.spheres:
        cx, cy, r = (float(v) for v in sp.circle_px)
        m = 1.5 * r + 8  # find_highlight reads the circle's square (r around the centre)
        boxes.append((int(cx - m), int(cy - m), int(cx + m) + 2, int(cy + m) + 2))
    for c in ctx.cards:
        px = project_points(c.sample_points(), ctx.K, ctx.dist)
        lo, hi = np.floor(px.min(axis=0)) - 8, np.ceil(px.max(axis=0)) + 10
        boxes.append((int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])))
    return boxes


# ------------------------------------------------------------------------------------ maps


@dataclass(frozen=True)
class MapsContext:
    """What building the boards' maps needs."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    size: int
    vignetting: np.ndarray | None
    folder: str


@dataclass(frozen=True)
class MapItem:
    """One board to map: its id, pose and size (from ``geometry.json``), and the map's key."""

    board_id: str
    R: list[list[float]]
    t_mm: list[float]
    size_mm: tuple[float, float]
    key: str


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    # np.savez stamps its members with a fixed time: the same arrays give the same bytes
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def map_path(folder: str | Path, board_id: str) -> Path:
    """Where a board's map file lives."""
    return Path(folder) / f"{board_id}.npz"


def build_map_file(ctx: MapsContext, item: MapItem) -> dict[str, Any]:
    """Build one board's map and write it (durably); its summary, or why the board is unusable."""
    try:
        bmap = build_board_map(
            item.board_id, np.asarray(item.R), np.asarray(item.t_mm), item.size_mm,
            ctx.K, ctx.dist, ctx.image_size, size=ctx.size, vignetting=ctx.vignetting,
        )  # fmt: skip
    except InputError as exc:
        return {"board": item.board_id, "key": item.key, "ok": False, "reason": str(exc)}
    arrays: dict[str, np.ndarray] = {
        "key": np.array(item.key),
        "board_id": np.array(bmap.board_id),
        "size": np.array(bmap.size),
        "supersample": np.array(bmap.supersample),
        "R": bmap.R,
        "t": bmap.t,
        "box_px": np.array(bmap.box_px, np.int64),
        "map_xy": bmap.map_xy,
        "map_frac": bmap.map_frac,
        "x_mm": bmap.x_mm,
        "y_mm": bmap.y_mm,
    }
    if bmap.vignetting is not None:
        arrays["vignetting"] = bmap.vignetting
    write_bytes_durably(map_path(ctx.folder, item.board_id), _npz_bytes(arrays))
    return {
        "board": item.board_id,
        "key": item.key,
        "ok": True,
        "supersample": bmap.supersample,
        "box_px": list(bmap.box_px),
        "nbytes": bmap.nbytes,
    }


def map_file_key(path: Path) -> str | None:
    """The key a map file was written with (its tables are not read); None if unreadable."""
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            return str(z["key"][()])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


def load_map_file(path: Path, key: str) -> BoardMap | None:
    """A map written by :func:`build_map_file` whose key is ``key``; None if absent or stale."""
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            if str(z["key"][()]) != key:
                return None
            return BoardMap(
                str(z["board_id"][()]),
                int(z["size"]),
                int(z["supersample"]),
                z["R"],
                z["t"],
                tuple(int(v) for v in z["box_px"]),  # type: ignore[arg-type]
                z["map_xy"],
                z["map_frac"],
                z["x_mm"],
                z["y_mm"],
                z["vignetting"] if "vignetting" in z.files else None,
            )
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None


# ------------------------------------------------------------------------------------ slices


@dataclass(frozen=True)
class SlicesContext:
    """What rectifying shots needs: the photo size and where the maps and slices live."""

    image_size: tuple[int, int]
    maps_folder: str
    map_keys: dict[str, str]  # by :func:`pose_map_key`
    slice_folder: str
    color_matrix: tuple[float, ...] | None = None  # 9 values, row-major; None: identity


@dataclass(frozen=True)
class BoardTodo:
    """A board of a shot to rectify: ids, the slice's name and its entry's key."""

    board_id: str
    name: str
    key: str


@dataclass(frozen=True)
class ShotSlices:
    """One shot's slices to make: its photo, flash position (camera, mm), intensity, boards."""

    shot_id: str
    path: Path
    flash_mm: tuple[float, float, float]
    intensity_rgb: tuple[float, float, float]
    boards: list[BoardTodo] = field(default_factory=list)
    pose: str = ""  # the camera position's maps (a re-posed group's subfolder); "": as marked


# Maps loaded by this process, kept for the next shots (bounded: one set of boards).
_MAPS: dict[tuple[str, str], tuple[str, BoardMap]] = {}


def pose_map_key(pose: str, board_id: str) -> str:
    """The name of a board's map in :attr:`SlicesContext.map_keys` for a camera position."""
    return f"{pose}/{board_id}" if pose else board_id


def _board_map(ctx: SlicesContext, board_id: str, pose: str = "") -> BoardMap:
    key = ctx.map_keys[pose_map_key(pose, board_id)]
    folder = str(Path(ctx.maps_folder) / pose) if pose else ctx.maps_folder
    held = _MAPS.get((folder, board_id))
    if held is not None and held[0] == key:
        return held[1]
    path = map_path(folder, board_id)
    bmap = load_map_file(path, key)
    if bmap is None:
        raise InputError("the board's map is missing or stale: run process again", path)
    if len(_MAPS) > 64:  # another session's maps: forget them
        _MAPS.clear()
    _MAPS[(folder, board_id)] = (key, bmap)
    return bmap


def rectify_shot(ctx: SlicesContext, item: ShotSlices) -> dict[str, Any]:
    """Decode a shot once and write each of its boards' slices; their index entries.

    Returns
    -------
    dict
        ``{"shot_id", "entries": [...]}`` in the order of ``item.boards`` (boards whose slice
        cannot be made are left out), or ``{"shot_id", "unreadable": reason}``.
    """
    try:
        photo = read_photo_samples(item.path, expected_size=ctx.image_size)
    except InputError as exc:
        return {"shot_id": item.shot_id, "unreadable": str(exc), "entries": []}
    entries = []
    files = []
    flash = np.asarray(item.flash_mm, np.float64)
    intensity = np.asarray(item.intensity_rgb, np.float64)
    for b in item.boards:
        bmap = _board_map(ctx, b.board_id, item.pose)  # a missing map stops, naming its file
        try:
            sl = rectify_mapped(photo.linear, bmap, flash, intensity)
        except InputError:
            continue
        image = sl.image
        if ctx.color_matrix is not None:
            # linear Rec.709 (processing.acquire.color); a colour the camera saw outside it
            # (a negative channel) is clipped to the gamut's edge
            m = np.asarray(ctx.color_matrix, np.float64).reshape(3, 3)
            image = np.maximum(apply_color_matrix(image, m), 0.0).astype(np.float32)
        data = encode_exr(image)
        files.append((Path(ctx.slice_folder) / f"{b.name}.exr", data))
        entries.append(
            {
                "sha256": hashlib.sha256(data).hexdigest(),
                "name": b.name,
                "shot_id": item.shot_id,
                "board": b.board_id,
                "theta_i": sl.light[0],
                "phi_i": sl.light[1],
                "theta_v": sl.view[0],
                "phi_v": sl.view[1],
                "mean_rgb": image.reshape(-1, 3).mean(0).tolist(),
                "hash": b.key,
            }
        )
    write_files_durably(files)  # the shot's slices together: one fsync of the folder
    return {"shot_id": item.shot_id, "entries": entries}


# ------------------------------------------------------------------------------------ statistics


@dataclass(frozen=True)
class StatsContext:
    """Where the slices are and where their statistics go."""

    slice_folder: str
    stats_folder: str
    size: int
    force: bool = False  # analyse again even when the stored statistics are up to date


@dataclass(frozen=True)
class SliceItem:
    """One slice to analyse: its name, BRDF rescale (RGB) and the statistics' key; whether its
    image comes back (only the top view's are kept in ``measured.npz``)."""

    name: str
    scale_rgb: tuple[float, float, float]
    key: str
    keep_image: bool = True


def analyze_slice(ctx: StatsContext, item: SliceItem) -> tuple[SliceStats, np.ndarray | None]:
    """A slice's statistics (read back when up to date, else written) and its rescaled image
    (None unless ``item.keep_image``: an image is 3 MB at 512² to carry back from a worker).

    Raises
    ------
    InputError
        Naming the slice file when it cannot be read.
    """
    return analyze_slices(ctx, [item])[0]


def analyze_slices(
    ctx: StatsContext, items: list[SliceItem]
) -> list[tuple[SliceStats, np.ndarray | None]]:
    """:func:`analyze_slice` of each item, their new statistics files written together (one
    fsync of the folder for the group)."""
    out: list[tuple[SliceStats, np.ndarray | None]] = []
    files: list[tuple[Path, bytes]] = []
    for item in items:
        stats, image, data = _analyzed(ctx, item)
        if data is not None:
            files.append((Path(ctx.stats_folder) / f"{item.name}.npz", data))
        out.append((stats, image if item.keep_image else None))
    write_files_durably(files)
    return out


def _stored_stats(path: Path, key: str) -> SliceStats | None:
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["__key__"]) == key:
                return SliceStats.from_arrays({k: z[k] for k in z.files if k != "__key__"})
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        pass
    return None


def _analyzed(
    ctx: StatsContext, item: SliceItem
) -> tuple[SliceStats, np.ndarray | None, bytes | None]:
    """A slice's statistics, its rescaled image (None when neither needs it: statistics up to
    date and the image not kept) and the bytes of a new statistics file (None: up to date)."""
    spath = Path(ctx.stats_folder) / f"{item.name}.npz"
    stored = None if ctx.force else _stored_stats(spath, item.key)
    if stored is not None and not item.keep_image:
        return stored, None, None  # the slices stage checked the file against its sha256
    exr = Path(ctx.slice_folder) / f"{item.name}.exr"
    try:
        data = exr.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the slice: {exc.strerror}", exr) from None
    image = decode_exr(data, exr)
    if image.shape != (ctx.size, ctx.size, 3):  # checked when reused; changed since by someone
        raise SessionError(
            f"derived slice is {image.shape}, not {ctx.size}x{ctx.size} RGB; run the same "
            "command again to recompute it",
            exr,
        )
    image = image * np.asarray(item.scale_rgb, np.float32)
    if stored is not None:
        return stored, image, None
    stats = analyze(image)
    arrays_out: dict[str, np.ndarray] = dict(stats.to_arrays())
    arrays_out["__key__"] = np.array(item.key)
    return stats, image, _npz_bytes(arrays_out)
