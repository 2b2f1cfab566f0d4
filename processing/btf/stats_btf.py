"""The compact statistical BTF (the ``stats`` format of docs/design.md): write and read.

A ``stats`` file holds what reconstruction (:mod:`processing.btf.reconstruct`) needs and nothing
more: the top view's rectified slices (the base textures), every measured slice's statistics (pixel
and subband inverse CDFs, mean colour, colour basis) with its light and view directions, the output
sampling, and provenance. From it alone any slice, or the whole BTF, is rebuilt *bit for bit* as
from the session: the arrays are stored losslessly (float32 / float64 exactly as computed) and the
slices keep their order, so the interpolators see the same inputs.

Layout (documented in ``docs/stats_format.md``): one ``.npz`` (a zip of ``.npy`` members,
deflate-compressed) that ``np.load(path, allow_pickle=False)`` reads with numpy alone:

``header``            0-d unicode array: a JSON object (format, version, size, slices, ...)
``base_images``       (T, S, S, 3) float32: the top view's slices, in the order of ``base_index``
``base_index``        (T,) int64: the index (into the slice arrays) of each base image
``directions``        (N, 4) float64: θ_i, φ_i, θ_v, φ_v in degrees, board frame
``pixel``             (N, 3, Q) float32: pixel inverse CDFs per channel
``bands``             (N, B, 3, Q) float32: subband inverse CDFs (pyramid order)
``mean_rgb``          (N, 3) float64: each slice's mean (its average-BRDF sample)
``basis``             (N, 3, 3) float64: each slice's colour basis
``sampling_lights``   (L, 2) float64, ``sampling_views`` (V, 2) float64: the output sampling

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 3.2, 4.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.btf.measured import MeasuredSet, MeasuredSlice
from processing.btf.reconstruct import with_relief_scale
from processing.core.directions import direction_set
from processing.core.errors import BtfcapError, InputError
from processing.core.version import __version__
from processing.formats.archives import declared_bytes, npz_member_headers
from processing.store.durable import DurableFile
from processing.texture.pyramid import SteerablePyramid, pyramid_height
from processing.texture.statistics import SliceStats

FORMAT = "btfcap-stats"
FORMAT_VERSION = 1
SUFFIX = ".btfstats.npz"
_MEMBERS = ("header", "base_images", "base_index", "directions", "pixel", "bands", "mean_rgb",
            "basis", "sampling_lights", "sampling_views")  # fmt: skip


MAX_HEADER_BYTES = 256 << 20  # the JSON header (a dense sampling's slice list is a few MB)
MAX_STATS_BYTES = 16 << 30  # arrays loaded: a 1024 px bonn81 capture is ~1 GiB


@dataclass(frozen=True)
class _StatsEntry:
    view_id: str
    shot_id: str | None


@dataclass(frozen=True)
class _StatsHeader:
    """The stats file's JSON header, checked field by field where it is read."""

    version: int
    stats_format_version: int
    size: int
    n_quantiles: int
    n_bands: int
    stats_shape: tuple[int, int]
    slices: list[_StatsEntry]
    meta: dict[str, Any]
    provenance: dict[str, Any]

    @classmethod
    def read(cls, header: dict[str, Any], path: Path) -> _StatsHeader:
        def integer(key: str, lo: int, hi: int, default: int | None = None) -> int:
            v = header.get(key, default)
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise InputError(
                    f"damaged stats BTF: header field {key!r} must be an integer within "
                    f"{lo}..{hi}, got {v!r}",
                    path,
                )
            return v

        shape = header.get("stats_shape")
        if not (
            isinstance(shape, list)
            and len(shape) == 2
            and all(isinstance(d, int) and not isinstance(d, bool) and 1 <= d <= 8192
                    for d in shape)
        ):  # fmt: skip
            raise InputError(
                f"damaged stats BTF: header field 'stats_shape' must be [rows, cols], "
                f"got {shape!r}",
                path,
            )
        raw = header.get("slices")
        if not isinstance(raw, list):
            raise InputError("damaged stats BTF: header field 'slices' must be a list", path)
        slices = []
        for k, e in enumerate(raw):
            if not isinstance(e, dict) or not isinstance(e.get("view_id"), str | int):
                raise InputError(
                    f"damaged stats BTF: header field 'slices[{k}]' needs a view_id", path
                )
            sid = e.get("shot_id")
            slices.append(_StatsEntry(str(e["view_id"]), None if sid is None else str(sid)))
        for key in ("meta", "provenance"):
            if not isinstance(header.get(key) or {}, dict):
                raise InputError(f"damaged stats BTF: header field {key!r} must be an object", path)
        return cls(
            version=integer("version", 0, 1 << 30, 0),
            stats_format_version=integer("stats_format_version", 1, 1 << 30, 1),
            size=integer("size", 1, 8192),
            n_quantiles=integer("n_quantiles", 2, 1 << 16),
            n_bands=integer("n_bands", 1, 1024),
            stats_shape=(shape[0], shape[1]),
            slices=slices,
            meta=dict(header.get("meta") or {}),
            provenance=dict(header.get("provenance") or {}),
        )


@dataclass(eq=False)
class StatsBtf(MeasuredSet):
    """A measured set read from a ``stats`` file: usable wherever a :class:`MeasuredSet` is.

    Only the top view's slices carry images (the base textures); the others carry statistics.
    So the methods ``ours``, ``top_view`` and ``brdf_modulated`` of
    :mod:`processing.btf.reconstruct` work from it, ``direct_interp`` does not.

    Attributes
    ----------
    sampling_lights, sampling_views : (L, 2), (V, 2) float64
        The output sampling the file was written for (θ, φ degrees).
    provenance : dict
        Where it came from (session id, calibration summary, software).
    path : Path or None
        The file it was read from.
    """

    sampling_lights: np.ndarray = field(default_factory=lambda: direction_set("bonn81"))
    sampling_views: np.ndarray = field(default_factory=lambda: direction_set("bonn81"))
    provenance: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None


def stats_arrays(
    measured: MeasuredSet,
    provenance: dict[str, Any] | None = None,
    lights: Any = "bonn81",
    views: Any = "bonn81",
) -> dict[str, np.ndarray]:
    """The members of a ``stats`` file for ``measured`` (see the module docstring).

    Raises
    ------
    InputError
        When the top view's slices have no images (they are the base textures), or the slices'
        statistics differ in shape or quantile count.
    """
    top = measured.top_view_id()
    n = len(measured.slices)
    first = measured.slices[0].stats
    base_index = [k for k, s in enumerate(measured.slices) if s.view_id == top]
    missing = [k for k in base_index if measured.slices[k].image is None]
    if missing:
        raise InputError(
            f"the top view {top!r} has {len(missing)} slices without images; the stats BTF keeps "
            "the top view's textures as base textures"
        )
    for k, s in enumerate(measured.slices):
        if s.stats.shape != first.shape or s.stats.n_quantiles != first.n_quantiles:
            raise InputError(
                f"slice {k} has statistics of a {s.stats.shape} slice with "
                f"{s.stats.n_quantiles} quantiles, slice 0 of {first.shape} with "
                f"{first.n_quantiles}"
            )
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "size": int(measured.size),
        "stats_shape": [int(first.shape[0]), int(first.shape[1])],
        "n_quantiles": int(first.n_quantiles),
        "n_bands": int(first.bands.shape[0]),
        "stats_format_version": int(first.to_arrays()["format_version"]),
        "top_view": top,
        "slices": [
            {"view_id": str(s.view_id), "shot_id": None if s.shot_id is None else str(s.shot_id)}
            for s in measured.slices
        ],
        "meta": measured.meta,
        "provenance": {
            **dict(provenance or {}),
            "software": {"name": "btfcap", "version": __version__},
        },
        "colour_space": "linear Rec.709",
        "units": "reflectance factor pi*L/E (a white Lambertian surface is 1.0)",
        "angles": "degrees, board frame: theta from the normal, phi from x toward y",
    }
    return {
        "header": np.array(json.dumps(header, default=_json_default)),
        "base_images": np.stack(
            [np.asarray(measured.slices[k].image, dtype=np.float32) for k in base_index]
        ),
        "base_index": np.asarray(base_index, dtype=np.int64),
        "directions": np.array(
            [[s.theta_i, s.phi_i, s.theta_v, s.phi_v] for s in measured.slices], dtype=np.float64
        ).reshape(n, 4),
        "pixel": np.stack([s.stats.pixel for s in measured.slices]).astype(np.float32),
        "bands": np.stack([s.stats.bands for s in measured.slices]).astype(np.float32),
        "mean_rgb": np.stack([s.stats.mean_rgb for s in measured.slices]).astype(np.float64),
        "basis": np.stack([s.stats.basis for s in measured.slices]).astype(np.float64),
        "sampling_lights": direction_set(lights),
        "sampling_views": direction_set(views),
    }


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in the stats header")


def write_stats_btf(
    measured: MeasuredSet,
    path: str | Path,
    provenance: dict[str, Any] | None = None,
    *,
    lights: Any = "bonn81",
    views: Any = "bonn81",
) -> Path:
    """Write the compact statistical BTF of ``measured`` to ``path`` (atomically).

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices; the top view's must carry images.
    path : path
        The file to write (conventionally ``*.btfstats.npz``); replaced if it exists.
    provenance : dict, optional
        Session id, calibration summary, anything JSON-serialisable.
    lights, views : str or (N, 2) array
        The output sampling recorded in the file (default ``bonn81`` for both).

    Returns
    -------
    Path
        ``path``. The file is a temp file, fsync'd and renamed, so it is never half written.

    Raises
    ------
    InputError
        For a set that cannot be stored (see :func:`stats_arrays`).
    BtfcapError
        When the file cannot be written (naming it).
    """
    path = Path(path)
    # the file keeps the top view's images only: the relief's calibration, which reads a few
    # oblique views' images too, travels in it (meta), so its slices are the set's
    arrays = stats_arrays(with_relief_scale(measured), provenance, lights, views)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with DurableFile(path) as f:
            np.savez_compressed(f.file, **arrays)  # type: ignore[arg-type]
    except OSError as e:
        raise BtfcapError(f"cannot write: {e.strerror or e}", path) from e
    return path


def read_stats_btf(path: str | Path) -> StatsBtf:
    """Read a ``stats`` file into a measured set that :mod:`processing.btf.reconstruct` consumes.

    Returns
    -------
    StatsBtf
        The slices in their stored order (statistics for all, images for the top view), the
        output sampling and the provenance.

    Raises
    ------
    InputError
        Naming the file: missing, not a stats BTF, written by a newer btfcap, or damaged.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no stats BTF file here", path)
    declared = npz_member_headers(path)  # shapes from the .npy headers: nothing decompressed
    if "header" not in declared:
        raise InputError("not a stats BTF (no header member)", path)
    hshape, hdtype = declared["header"]
    if hshape != () or hdtype.kind != "U" or hdtype.itemsize > MAX_HEADER_BYTES:
        raise InputError(f"damaged stats BTF: header is {hdtype} {hshape}, not a JSON text", path)
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            text = str(z["header"][()])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"damaged stats BTF ({type(exc).__name__}: {exc})", path) from exc
    try:
        header = json.loads(text)
    except ValueError as exc:
        raise InputError(f"damaged stats BTF: header is not JSON ({exc})", path) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        fmt = header.get("format") if isinstance(header, dict) else None
        raise InputError(f"not a stats BTF (format {fmt!r})", path)
    h = _StatsHeader.read(header, path)
    if h.stats_shape != (h.size, h.size) or h.n_bands != 2 + 4 * pyramid_height(h.stats_shape):
        raise InputError(
            f"damaged stats BTF: header fields stats_shape {list(h.stats_shape)} and n_bands "
            f"{h.n_bands} do not fit slices of {h.size} px",
            path,
        )
    if h.version > FORMAT_VERSION:
        raise InputError(f"written by a newer btfcap (stats version {h.version}); upgrade", path)
    absent = [m for m in _MEMBERS if m not in declared]
    if absent:
        raise InputError(f"damaged stats BTF: members {absent} are missing", path)
    n, q = len(h.slices), h.n_quantiles
    n_base = declared["base_index"][0][0] if len(declared["base_index"][0]) == 1 else -1
    expect: dict[str, tuple[int, ...]] = {
        "directions": (n, 4),
        "pixel": (n, 3, q),
        "bands": (n, h.n_bands, 3, q),
        "mean_rgb": (n, 3),
        "basis": (n, 3, 3),
        "base_index": (max(n_base, 0),),
        "base_images": (max(n_base, 0), h.size, h.size, 3),
    }
    total = 0
    for name in _MEMBERS[1:]:
        shp, dtype = declared[name]
        if dtype.kind not in "fiu":
            raise InputError(f"damaged stats BTF: {name} is {dtype}, not numbers", path)
        want = expect.get(name)
        if name.startswith("sampling_"):
            if len(shp) != 2 or shp[1] != 2 or shp[0] > 100_000:
                raise InputError(f"damaged stats BTF: {name} is {shp}, expected (N, 2)", path)
        elif shp != want:
            raise InputError(f"damaged stats BTF: {name} is {shp}, expected {want}", path)
        total += declared_bytes(shp, dtype)
    if total > MAX_STATS_BYTES:
        raise InputError(
            f"damaged stats BTF: its arrays declare {total / 2**30:.1f} GiB, more than "
            f"{MAX_STATS_BYTES / 2**30:.0f} GiB; not loaded",
            path,
        )
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            a = {m: z[m] for m in _MEMBERS[1:]}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"damaged stats BTF ({type(exc).__name__}: {exc})", path) from exc
    for name in ("directions", "pixel", "bands", "mean_rgb", "basis", "base_images"):
        if a[name].dtype.kind == "f" and not np.all(np.isfinite(a[name])):
            raise InputError(f"damaged stats BTF: {name} holds NaN or infinite values", path)
    entries = h.slices
    shape = h.stats_shape
    base_index = a["base_index"].astype(np.int64)
    size = h.size
    if not np.all((base_index >= 0) & (base_index < n)):
        raise InputError(f"damaged stats BTF: base_index points outside the {n} slices", path)
    images: dict[int, np.ndarray] = {int(k): a["base_images"][j] for j, k in enumerate(base_index)}
    version = h.stats_format_version
    slices = []
    try:
        for k, e in enumerate(entries):
            stats = SliceStats.from_arrays(
                {
                    "format_version": np.array(version),
                    "pixel": a["pixel"][k],
                    "bands": a["bands"][k],
                    "shape": np.array(shape),
                    "mean_rgb": a["mean_rgb"][k],
                    "basis": a["basis"][k],
                }
            )
            tl, pl, tv, pv = (float(x) for x in a["directions"][k])
            if not (0 <= tl <= 90 and 0 <= tv <= 90):
                raise ValueError(f"slice {k}: θ_i {tl:g}, θ_v {tv:g} outside [0, 90] degrees")
            slices.append(MeasuredSlice(tl, pl, tv, pv, stats, images.get(k), e.view_id, e.shot_id))
        return StatsBtf(
            slices,
            size,
            h.meta,
            sampling_lights=np.asarray(a["sampling_lights"], dtype=np.float64),
            sampling_views=np.asarray(a["sampling_views"], dtype=np.float64),
            provenance=h.provenance,
            path=path,
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"damaged stats BTF ({type(exc).__name__}: {exc})", path) from exc


def stats_size_estimate(n_slices: int, n_base: int, size: int, n_quantiles: int = 256) -> int:
    """Uncompressed bytes of a stats BTF: base images plus inverse CDFs (for size reports).

    A slice's statistics are ``(1 + B) * 3 * Q`` float32 with ``B = 2 + 4 * n_scales`` bands.
    """
    bands = 2 + 4 * SteerablePyramid((size, size)).n_scales
    return int(n_base * size * size * 3 * 4 + n_slices * (1 + bands) * 3 * n_quantiles * 4)
