"""Measured BTF slices: what reconstruction consumes (docs/INTERFACES.md, "Measured slices").

A :class:`MeasuredSlice` is one rectified, radiometrically normalised texture of one board (a view)
under one flash position (a light), with its statistics; a :class:`MeasuredSet` is all of them for a
session (the process pipeline) or for the input views of a dense BTF (validation).

:func:`save_measured` / :func:`load_measured_npz` store a set in one ``.npz`` file without pickle:
a JSON header (directions, ids, size) and, per slice, the arrays of its
:meth:`SliceStats.to_arrays` and optionally its image, or a reference to the image's file
(:class:`ImageRef`: an EXR slice beside the ``.npz``, its sha256 and the factor that gives the
image; what ``btfcap process`` writes for every view but the top one, whose images the
reconstruction reads: the 13 views of a 100-shot capture at 512² are 2.9 GB as float32, the
top view's about a ninth of that).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from processing.core.errors import InputError
from processing.formats.archives import mapped_npz_members, npz_member_headers
from processing.formats.btf_io import decode_exr
from processing.store.durable import DurableFile, write_error
from processing.texture.statistics import SliceStats

if TYPE_CHECKING:
    from processing.texture.statistics import SliceStats

FORMAT = "btfcap-measured-set"
FORMAT_VERSION = 2  # 2: a slice's image may be a reference to its EXR file (ImageRef)


@dataclass
class MeasuredSlice:
    """One measured slice.

    Attributes
    ----------
    theta_i, phi_i : float
        Light direction in degrees, in the board's frame.
    theta_v, phi_v : float
        View direction in degrees, in the board's frame.
    stats : SliceStats
        Its statistics (pyramid subband and pixel inverse CDFs, mean colour).
    image : float32 array (H, W, 3) or None
        The rectified texture in BTF values (linear), when kept.
    view_id : str
        The board (view) it was seen on; slices of one view share a view direction.
    shot_id : str or None
        The photo it came from, when there is one.
    """

    theta_i: float
    phi_i: float
    theta_v: float
    phi_v: float
    stats: SliceStats
    image: np.ndarray | None
    view_id: str
    shot_id: str | None = None

    @property
    def light(self) -> tuple[float, float]:
        return (float(self.theta_i), float(self.phi_i))

    @property
    def view(self) -> tuple[float, float]:
        return (float(self.theta_v), float(self.phi_v))


@dataclass
class MeasuredSet:
    """All measured slices of one material at one texture size (pixels per side)."""

    slices: list[MeasuredSlice]
    size: int
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.slices:
            raise ValueError("a measured set needs at least one slice")
        if int(self.size) <= 0:
            raise ValueError(f"slice size must be positive, got {self.size}")
        self.size = int(self.size)

    def __len__(self) -> int:
        return len(self.slices)

    def __iter__(self) -> Iterator[MeasuredSlice]:
        return iter(self.slices)

    def views(self) -> dict[str, list[MeasuredSlice]]:
        """Slices grouped by ``view_id``, in order of first appearance."""
        out: dict[str, list[MeasuredSlice]] = {}
        for s in self.slices:
            out.setdefault(s.view_id, []).append(s)
        return out

    def view_directions(self) -> dict[str, tuple[float, float]]:
        """Each view's direction (θ, φ) in degrees: the mean of its slices' view vectors."""
        return view_directions([(s.view_id, s.theta_v, s.phi_v) for s in self.slices])

    def top_view_id(self) -> str:
        """The view closest to the board normal (smallest θ): the base textures come from it."""
        return top_view_id(self.view_directions())


def view_directions(views: Sequence[tuple[str, float, float]]) -> dict[str, tuple[float, float]]:
    """Each view's direction (θ, φ) degrees from its slices' ``(view_id, θ_v, φ_v)``, in order
    of first appearance: the mean of their view vectors (:meth:`MeasuredSet.view_directions`)."""
    groups: dict[str, list[tuple[float, float]]] = {}
    for vid, theta_v, phi_v in views:
        groups.setdefault(vid, []).append((theta_v, phi_v))
    out = {}
    for vid, group in groups.items():
        t = np.radians([g[0] for g in group])
        p = np.radians([g[1] for g in group])
        v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).mean(0)
        v /= np.linalg.norm(v)
        theta = float(np.degrees(np.arccos(np.clip(v[2], -1.0, 1.0))))
        phi = float(np.degrees(np.arctan2(v[1], v[0])) % 360.0) if theta > 1e-9 else 0.0
        out[vid] = (theta, phi)
    return out


def top_view_id(directions: dict[str, tuple[float, float]]) -> str:
    """The view of :func:`view_directions` closest to the normal (smallest θ)."""
    return min(directions, key=lambda k: directions[k][0])


@dataclass(frozen=True)
class ImageRef:
    """Where a slice's image lives when the ``.npz`` does not hold it.

    Attributes
    ----------
    exr : str
        The OpenEXR file, relative to the ``.npz``'s folder (``slices/<name>.exr``).
    sha256 : str
        The file's sha256 when the set was written: a file changed since is refused.
    scale_rgb : (3,) floats
        The image is the file's pixels times this (float32), e.g. the BRDF rescale.
    """

    exr: str
    sha256: str
    scale_rgb: tuple[float, float, float]

    def read(self, folder: Path) -> np.ndarray:
        """The image (H, W, 3) float32.

        Raises
        ------
        InputError
            Naming the file when it is missing, unreadable, or not the one the set was written
            with.
        """
        path = folder / self.exr
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InputError(
                f"cannot read a measured slice's image ({exc.strerror}); run 'btfcap process' "
                "again",
                path,
            ) from None
        if hashlib.sha256(data).hexdigest() != self.sha256:
            raise InputError(
                "this slice changed since measured.npz was written; run 'btfcap process' again",
                path,
            )
        return decode_exr(data, path) * np.asarray(self.scale_rgb, np.float32)


def save_measured(
    measured: MeasuredSet,
    path: str | Path,
    *,
    images: bool = True,
    image_refs: Sequence[ImageRef | None] | None = None,
) -> Path:
    """Write a measured set to one ``.npz`` (no pickle), atomically (temp file, fsync, rename).

    Parameters
    ----------
    images : bool
        Store the slices' images too (needed for base textures and the ``direct_interp``
        baseline); the statistics are always stored.
    image_refs : sequence of ImageRef or None, optional
        Per slice: where its image lives, recorded for a slice whose image is not stored
        (:func:`load_measured_npz` reads it from there). Paths relative to ``path``'s folder.
    """
    path = Path(path)
    if image_refs is not None and len(image_refs) != len(measured.slices):
        raise ValueError(f"{len(image_refs)} image references for {len(measured.slices)} slices")
    entries: list[dict[str, Any]] = []
    header = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "size": measured.size,
        "meta": measured.meta,
        "slices": entries,
    }
    arrays: dict[str, np.ndarray] = {}
    for k, s in enumerate(measured.slices):
        entry: dict[str, Any] = {
            "theta_i": float(s.theta_i),
            "phi_i": float(s.phi_i),
            "theta_v": float(s.theta_v),
            "phi_v": float(s.phi_v),
            "view_id": str(s.view_id),
            "shot_id": None if s.shot_id is None else str(s.shot_id),
            "image": bool(images and s.image is not None),
            "stats_keys": [],
        }
        ref = None if image_refs is None else image_refs[k]
        if ref is not None and not entry["image"]:
            entry["image_ref"] = {
                "exr": ref.exr,
                "sha256": ref.sha256,
                "scale_rgb": [float(v) for v in ref.scale_rgb],
            }
        for key, value in s.stats.to_arrays().items():
            arr = np.asarray(value)
            if arr.dtype == object:
                raise ValueError(f"statistics array {key!r} of slice {k} has dtype object")
            arrays[f"s{k}.{key}"] = arr
            entry["stats_keys"].append(key)
        if entry["image"]:
            arrays[f"i{k}"] = np.asarray(s.image, dtype=np.float32)
        entries.append(entry)
    if not any("image_ref" in e for e in entries):
        header["version"] = 1  # what a reader of the first version reads
    arrays["header"] = np.array(json.dumps(header))
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with DurableFile(path) as f:
            np.savez(f.file, **arrays)  # type: ignore[arg-type]
    except OSError as exc:  # a full disk names the file it was writing
        raise write_error(exc, path) from exc
    return path


def _all_finite(image: np.ndarray) -> bool:
    """Whether every value of a float32 image is finite: its float64 sum is (NaN and infinity
    carry through a sum, float32 values cannot overflow a float64 one), checked without a
    temporary array the size of the image (it may be a memory map shared by workers)."""
    return bool(np.isfinite(np.sum(image, dtype=np.float64)))


def load_measured_npz(
    path: str | Path, *, images: bool | str = True, mmap: bool = False
) -> MeasuredSet:
    """Read a set written by :func:`save_measured`.

    Parameters
    ----------
    images : True, "stored" or False
        Every slice's image (those held by reference read from their EXR files), only those the
        file holds (the top view's, for ``btfcap process``'s: what the reconstruction reads),
        or none.
    mmap : bool
        The stored images as read-only arrays over a memory map of the file rather than read
        into memory (:func:`processing.formats.archives.mapped_npz_members`): the worker
        processes of a job share one copy of them (at 512², 3 MB a slice: a 100-shot
        session's ~900 slices would be 2.7 GB in each worker).

    Raises
    ------
    InputError
        Naming the file, when it is missing, not such a file, or damaged (a slice's image or
        statistics that hold NaN or infinite values, among others); or naming a referenced image
        file that is missing, changed since, or not finite.
    """
    if images not in (True, False, "stored"):
        raise ValueError(f"images must be True, False or 'stored', got {images!r}")
    path = Path(path)
    if not path.is_file():
        raise InputError("no measured-slices file here", path)
    declared = npz_member_headers(path)  # shapes from the .npy headers, before any is loaded
    mapped = {}
    if mmap and images:
        wanted = {name for name in declared if name.startswith("i")}
        mapped = {
            name: arr
            for name, arr in mapped_npz_members(path, wanted).items()
            if arr.dtype == np.float32
        }
    try:
        # our own file handle: np.load leaks its own when the zip directory is damaged
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            header = json.loads(str(z["header"][()]))
            if header.get("format") != FORMAT:
                raise InputError(
                    f"not a measured-slices file (format {header.get('format')!r})", path
                )
            if int(header.get("version", 0)) > FORMAT_VERSION:
                raise InputError(
                    f"written by a newer btfcap (version {header['version']}); upgrade", path
                )
            slices = []
            size = int(header["size"])
            if not 1 <= size <= 8192:
                raise InputError(f"header field 'size' must be within 1..8192, got {size}", path)
            for k, e in enumerate(header["slices"]):
                if e["image"] and declared.get(f"i{k}", ((), None))[0] != (size, size, 3):
                    got = declared.get(f"i{k}", ("missing",))[0]
                    raise InputError(
                        f"slice {k}'s image is {got}, not {size}x{size} RGB; run 'btfcap "
                        "process' again to rebuild it",
                        path,
                    )
                try:
                    stats = SliceStats.from_arrays(
                        {key: z[f"s{k}.{key}"] for key in e["stats_keys"]}
                    )
                except ValueError as exc:
                    raise InputError(
                        f"damaged measured-slices file: slice {k}'s statistics: {exc}; run "
                        "'btfcap process' again to rebuild it",
                        path,
                    ) from exc
                image = None
                if images and e["image"]:
                    image = mapped.get(f"i{k}")
                    if image is None:
                        image = z[f"i{k}"].astype(np.float32)
                ref = e.get("image_ref")
                if images is True and image is None and ref is not None:
                    image = ImageRef(ref["exr"], ref["sha256"], tuple(ref["scale_rgb"])).read(
                        path.parent
                    )
                    if image.shape != (size, size, 3):
                        raise InputError(
                            f"is {image.shape}, not {size}x{size} RGB; run 'btfcap process' again",
                            path.parent / ref["exr"],
                        )
                if image is not None and not _all_finite(image):
                    raise InputError(
                        f"slice {k}'s image (view {e['view_id']!r}) holds NaN or infinite "
                        "values; run 'btfcap process' again to rebuild it",
                        path,
                    )
                slices.append(
                    MeasuredSlice(
                        e["theta_i"],
                        e["phi_i"],
                        e["theta_v"],
                        e["phi_v"],
                        stats,
                        image,
                        e["view_id"],
                        e["shot_id"],
                    )
                )
    except InputError:
        raise
    except (
        OSError, ValueError, KeyError, TypeError, AttributeError, zipfile.BadZipFile,
    ) as exc:  # fmt: skip
        raise InputError(
            f"damaged measured-slices file ({type(exc).__name__}: {exc})", path
        ) from exc
    return MeasuredSet(slices, size, dict(header.get("meta") or {}))
