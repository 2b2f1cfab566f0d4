"""Measured BTF slices: what reconstruction consumes (docs/INTERFACES.md, "Measured slices").

A :class:`MeasuredSlice` is one rectified, radiometrically normalised texture of one board (a view)
under one flash position (a light), with its statistics; a :class:`MeasuredSet` is all of them for a
session (the process pipeline) or for the input views of a dense BTF (validation).

:func:`save_measured` / :func:`load_measured_npz` store a set in one ``.npz`` file without pickle:
a JSON header (directions, ids, size) and, per slice, the arrays of its
:meth:`SliceStats.to_arrays` and optionally its image.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from processing.core.errors import InputError
from processing.formats.archives import npz_member_headers
from processing.store.durable import DurableFile, write_error
from processing.texture.statistics import SliceStats

if TYPE_CHECKING:
    from processing.texture.statistics import SliceStats

FORMAT = "btfcap-measured-set"
FORMAT_VERSION = 1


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
        out = {}
        for vid, group in self.views().items():
            t = np.radians([s.theta_v for s in group])
            p = np.radians([s.phi_v for s in group])
            v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).mean(0)
            v /= np.linalg.norm(v)
            theta = float(np.degrees(np.arccos(np.clip(v[2], -1.0, 1.0))))
            phi = float(np.degrees(np.arctan2(v[1], v[0])) % 360.0) if theta > 1e-9 else 0.0
            out[vid] = (theta, phi)
        return out

    def top_view_id(self) -> str:
        """The view closest to the board normal (smallest θ): the base textures come from it."""
        dirs = self.view_directions()
        return min(dirs, key=lambda k: dirs[k][0])


def save_measured(measured: MeasuredSet, path: str | Path, *, images: bool = True) -> Path:
    """Write a measured set to one ``.npz`` (no pickle), atomically (temp file, fsync, rename).

    Parameters
    ----------
    images : bool
        Store the slices' images too (needed for base textures and the ``direct_interp``
        baseline); the statistics are always stored.
    """
    path = Path(path)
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
        for key, value in s.stats.to_arrays().items():
            arr = np.asarray(value)
            if arr.dtype == object:
                raise ValueError(f"statistics array {key!r} of slice {k} has dtype object")
            arrays[f"s{k}.{key}"] = arr
            entry["stats_keys"].append(key)
        if entry["image"]:
            arrays[f"i{k}"] = np.asarray(s.image, dtype=np.float32)
        entries.append(entry)
    arrays["header"] = np.array(json.dumps(header))
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with DurableFile(path) as f:
            np.savez(f.file, **arrays)  # type: ignore[arg-type]
    except OSError as exc:  # a full disk names the file it was writing
        raise write_error(exc, path) from exc
    return path


def load_measured_npz(path: str | Path, *, images: bool = True) -> MeasuredSet:
    """Read a set written by :func:`save_measured`.

    Raises
    ------
    InputError
        Naming the file, when it is missing, not such a file, or damaged.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no measured-slices file here", path)
    declared = npz_member_headers(path)  # shapes from the .npy headers, before any is loaded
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
                stats = SliceStats.from_arrays({key: z[f"s{k}.{key}"] for key in e["stats_keys"]})
                image = z[f"i{k}"].astype(np.float32) if (images and e["image"]) else None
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
