"""BTF files that leave the program: the ``exr`` folder and the ``ubo2003`` zip (docs/design.md).

``exr``
    A folder of half-float RGB OpenEXR slices named ``tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.exr``
    (angles rounded to integer degrees, :func:`processing.core.directions.slice_name`) and a
    ``btf.json``: format and version, the sampling (lights, views, the pairs actually written with
    their exact float angles), slice size, colour space "linear Rec.709", units (reflectance
    factor π·L/E, a white Lambertian = 1), and provenance (session id, calibration, software).
``ubo2003``
    A zip of 8-bit sRGB JPEGs with the same names ending in ``.jpg``: the layout of the Bonn
    UBO2003 BTF database, which the public ``btf-extractor`` package (``btf_extractor.Ubo2003``)
    reads. Ours adds a ``btf.json`` member with the same metadata (readers of the Bonn layout
    look only at the ``.jpg`` members). Values above 1 clip in 8-bit sRGB; an ``exposure`` (stored
    in btf.json and undone on reading) trades highlight headroom for shadow precision.

:func:`open_btf` reads both, and a Bonn UBO2003 zip as published (JPEGs named as above, possibly
inside a folder of the zip, no btf.json: values are taken as sRGB-encoded).

Writers stream: each ``write`` encodes one slice and stores it at once, nothing accumulates. An
``exr`` slice is written under a temporary name and renamed into place, so a folder never holds
a half-written slice under a slice name; ``btf.json`` is written the same way at ``close``. The
zip is written as ``NAME.zip.partial`` and renamed to its name at ``close``. A full disk or an
unwritable folder raises :class:`BtfcapError` naming the path.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import zipfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import cv2
import isal
import numpy as np
import OpenEXR

from processing.core.color import linear_to_srgb8, srgb8_to_linear
from processing.core.directions import slice_name
from processing.core.errors import BtfcapError, InputError
from processing.core.version import __version__
from processing.formats.archives import MAX_MEMBER_BYTES, MAX_META_BYTES, check_member_size
from processing.formats.exr import ENCODING as EXR_ENCODING
from processing.formats.exr import encode_half_rgb
from processing.store.durable import DurableFile, write_bytes_durably, write_files_durably

FORMATS: tuple[str, ...] = ("exr", "ubo2003")
META_NAME = "btf.json"
FORMAT_VERSION = 1
JPEG_QUALITY = 95
_NAME_RE = re.compile(r"^tl(\d{3}) pl(\d{3}) tv(\d{3}) pv(\d{3})\.(exr|jpg)$")

Pair = tuple[float, float, float, float]

NEGATIVE_TOLERANCE = 0.01
"""How far below 0 a slice's reflectance factors may go whatever the slice (1 % of a white
Lambertian's); beyond it, down to half the slice's own highest value (:func:`too_negative`)."""


def too_negative(img: np.ndarray) -> float | None:
    """The lowest value of a slice when no noise explains it, else None: below
    :data:`NEGATIVE_TOLERANCE` and below minus half the slice's highest value.

    A dense BTF made elsewhere may carry noise, or ringing around a bright texel, below 0; a
    slice of values mostly negative (or far more negative than it is bright) is not a
    reflectance. Ours hold none: the engine's slices are >= 0, and stay so as half floats.
    """
    if not img.size:
        return None
    low = float(img.min())
    if low >= -NEGATIVE_TOLERANCE:
        return None
    return low if low < -0.5 * float(img.max()) else None


FOOTPRINT_KEY = "footprint_texels"
"""btf.json's ``provenance`` key for the camera pixel's footprint in texels
(:data:`processing.btf.footprint.FOOTPRINT_META_KEY`)."""


def _as_directions(d: Any, what: str) -> list[list[float]]:
    arr = np.asarray(d, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"{what} must be an (N, 2) array of finite (θ, φ) degrees, got {arr.shape}"
        )
    if not np.all((arr[:, 0] >= 0) & (arr[:, 0] <= 90)):
        raise ValueError(f"{what}: θ must be within [0, 90], got {arr[:, 0].tolist()}")
    return [[float(t), float(p)] for t, p in arr]


def _check_image(image: np.ndarray, size: int, name: str) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    if img.shape != (size, size, 3):
        raise ValueError(f"slice {name!r}: expected shape ({size}, {size}, 3), got {img.shape}")
    if not np.all(np.isfinite(img)):
        raise ValueError(f"slice {name!r}: contains NaN or infinite values")
    low = too_negative(img)
    if low is not None:
        raise ValueError(f"slice {name!r}: holds {low:g}; BTF values are >= 0")
    return img


def encode_exr(image: np.ndarray) -> bytes:
    """A half-float RGB OpenEXR file (ZIP compression) of an (H, W, 3) linear image, as bytes.

    Written by :func:`processing.formats.exr.encode_half_rgb` (deterministic, read by every OpenEXR
    reader); values beyond the half range are clipped to it.
    """
    return encode_half_rgb(image)


def decode_exr(data: bytes, path: str | Path) -> np.ndarray:
    """The (H, W, 3) float32 RGB pixels of an OpenEXR file's bytes.

    Raises
    ------
    InputError
        Naming ``path``: not a readable OpenEXR file, no RGB channels, or a pixel that is NaN
        or infinite.
    """
    try:
        f = OpenEXR.File(io.BytesIO(data))
        channels = f.channels()
        if "RGB" in channels:
            px = np.asarray(channels["RGB"].pixels)
        elif all(c in channels for c in "RGB"):
            px = np.stack([np.asarray(channels[c].pixels) for c in "RGB"], axis=-1)
        else:
            raise InputError(f"no RGB channels (found {sorted(channels)})", path)
    except InputError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError for corrupt files
        raise InputError(f"not a readable OpenEXR file ({e})", path) from e
    if px.ndim != 3 or px.shape[2] != 3:
        raise InputError(f"expected an RGB image, got pixels of shape {px.shape}", path)
    img = px.astype(np.float32)
    bad = ~np.isfinite(img)
    if bad.any():
        y, x, c = (int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            f"holds NaN or infinite pixel values ({int(bad.sum())} of them, the first at row "
            f"{y}, column {x}, channel {'RGB'[c]}: {img[y, x, c]})",
            path,
        )
    return img


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """An sRGB 8-bit JPEG (4:4:4) of an (H, W, 3) linear image (clipped to [0, 1]), as bytes."""
    srgb = linear_to_srgb8(image)
    ok, buf = cv2.imencode(
        ".jpg",
        cv2.cvtColor(srgb, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR, 0x111111],
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


SLICE_FORMATS = {"exr": (".exr", EXR_ENCODING), "ubo2003": (".jpg", f"srgb-jpeg-q{JPEG_QUALITY}")}
"""Per BTF format: the suffix of its slice files and the name of their encoding."""


def encode_slice(image: np.ndarray, fmt: str) -> bytes:
    """One slice's file bytes in a BTF format's encoding (``exr``: half RGB EXR, ``ubo2003``:
    sRGB JPEG at :data:`JPEG_QUALITY`); deterministic, so every executor writes the same bytes."""
    if fmt == "exr":
        return encode_exr(image)
    if fmt == "ubo2003":
        return encode_jpeg(np.asarray(image, dtype=np.float32))
    raise ValueError(f"unknown BTF format {fmt!r} (known: {', '.join(SLICE_FORMATS)})")


def decode_jpeg(data: bytes, path: str | Path) -> np.ndarray:
    """The linear float32 (H, W, 3) RGB image of an sRGB JPEG; InputError naming ``path``."""
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise InputError("not a readable JPEG image", path)
    return srgb8_to_linear(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB))


def _software() -> dict[str, str]:
    return {
        "name": "btfcap",
        "version": __version__,
        "openexr": getattr(OpenEXR, "__version__", ""),
        "isal": isal.__version__,
        "opencv": cv2.__version__,
    }


class _BtfWriter:
    """What both writers share: the sampling, the pairs written, btf.json."""

    format = ""

    def __init__(
        self,
        path: str | Path,
        *,
        size: int,
        lights: Any,
        views: Any,
        provenance: dict[str, Any] | None = None,
    ) -> None:
        if int(size) != size or size < 1:
            raise ValueError(f"size must be a positive integer, got {size!r}")
        self.path = Path(path)
        self.size = int(size)
        self.lights = _as_directions(lights, "lights")
        self.views = _as_directions(views, "views")
        self.provenance = dict(provenance or {})
        self.pairs: list[list[float]] = []
        self._names: set[str] = set()
        self.closed = False

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            # Keep what was written readable, but let the original error through.
            try:
                self.close()
            except Exception:
                pass

    def close(self) -> None:  # pragma: no cover - each writer has its own
        raise NotImplementedError

    def _claim(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> str:
        if self.closed:
            raise ValueError(f"{self.path}: the writer is closed")
        for a in (theta_i, phi_i, theta_v, phi_v):
            if not math.isfinite(a):
                raise ValueError(f"angles must be finite, got {(theta_i, phi_i, theta_v, phi_v)}")
        if not (0 <= theta_i <= 90 and 0 <= theta_v <= 90):
            raise ValueError(f"θ must be within [0, 90], got θ_i={theta_i}, θ_v={theta_v}")
        stem = slice_name(theta_i, phi_i, theta_v, phi_v)
        if stem in self._names:
            raise ValueError(f"{self.path}: slice {stem!r} was already written")
        return stem

    def _metadata(self) -> dict[str, Any]:
        expected = len(self.lights) * len(self.views)
        return {
            "format": f"btfcap-{self.format}",
            "format_version": FORMAT_VERSION,
            "size": self.size,
            "channels": "RGB",
            "colour_space": "linear Rec.709",
            "units": "reflectance factor pi*L/E (a white Lambertian surface is 1.0)",
            "angles": "degrees, board frame: theta from the normal, phi from x toward y",
            "file_names": "tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03} (rounded degrees)",
            "sampling": {"lights": self.lights, "views": self.views},
            "pairs": self.pairs,
            "complete": len(self.pairs) >= expected,
            "provenance": {**self.provenance, "software": _software()},
        }


class ExrBtfWriter(_BtfWriter):
    """Stream BTF slices into an ``exr`` folder (created if needed).

    Parameters
    ----------
    folder : path
        The output folder; existing slices of the same names are replaced.
    size : int
        Slice side in texels.
    lights, views : (N, 2) arrays of (θ, φ) degrees
        The sampling written to btf.json.
    provenance : dict, optional
        Session id, calibration, anything that says where the BTF came from.

    Examples
    --------
    >>> with ExrBtfWriter(out, size=64, lights=BONN81, views=BONN81) as w:  # doctest: +SKIP
    ...     w.write(30, 0, 60, 90, image)
    """

    format = "exr"

    GROUP_SLICES = 32
    """Slices written together (each fsync'd and renamed, the folder fsync'd once a group): one
    folder fsync a slice (5 to 12 ms here) was most of a small slice's cost."""

    def __init__(self, folder: str | Path, **kw: Any) -> None:
        super().__init__(folder, **kw)
        self._pending: list[tuple[Path, bytes]] = []
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BtfcapError(f"cannot create the output folder: {e.strerror or e}", folder) from e

    def write(
        self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, image: np.ndarray
    ) -> Path:
        """Store one slice (H×W×3 linear float32) as a half-float EXR; returns its path."""
        stem = self._claim(theta_i, phi_i, theta_v, phi_v)
        img = _check_image(image, self.size, stem)
        return self.write_encoded(theta_i, phi_i, theta_v, phi_v, encode_exr(img), stem)

    def write_encoded(
        self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, data: bytes,
        stem: str | None = None,
    ) -> Path:
        """Store one slice already encoded as EXR (:func:`encode_slice`); returns its path.

        The file is on disk (durably) once :data:`GROUP_SLICES` slices are held, at
        :meth:`flush` or at :meth:`close`.
        """
        stem = stem or self._claim(theta_i, phi_i, theta_v, phi_v)
        path = self.path / f"{stem}.exr"
        self._pending.append((path, data))
        self._names.add(stem)
        self.pairs.append([float(theta_i), float(phi_i), float(theta_v), float(phi_v)])
        if len(self._pending) >= self.GROUP_SLICES:
            self.flush()
        return path

    def flush(self) -> None:
        """Write the slices held so far (durably, the folder fsync'd once)."""
        pending, self._pending = self._pending, []
        if pending:
            write_files_durably(pending)

    def close(self) -> None:
        """Write the slices held, then btf.json (atomically, fsync'd), and finish."""
        if self.closed:
            return
        self.flush()
        data = json.dumps(self._metadata(), indent=1).encode()
        write_bytes_durably(self.path / META_NAME, data)
        self.closed = True


def _member(name: str) -> zipfile.ZipInfo:
    """A zip member with a fixed date (the DOS epoch), so that the same BTF is the same zip."""
    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
    info.compress_type = zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    return info


class Ubo2003Writer(_BtfWriter):
    """Stream BTF slices into a ``ubo2003`` zip of sRGB JPEGs (Bonn UBO2003 layout).

    Parameters
    ----------
    zip_path : path
        The zip to write; it appears under this name only at :meth:`close`.
    size, lights, views, provenance
        As :class:`ExrBtfWriter`.
    quality : int
        JPEG quality (default 95, 4:4:4 chroma).
    exposure : float
        Stored value = linear value × exposure (clipped at 1 by 8-bit sRGB); readers divide it
        back out. 1.0 (default) keeps the values as they are, like the Bonn files.
    """

    format = "ubo2003"

    def __init__(
        self,
        zip_path: str | Path,
        *,
        quality: int = JPEG_QUALITY,
        exposure: float = 1.0,
        **kw: Any,
    ) -> None:
        super().__init__(zip_path, **kw)
        if not 1 <= int(quality) <= 100:
            raise ValueError(f"JPEG quality must be within [1, 100], got {quality!r}")
        if not (math.isfinite(exposure) and exposure > 0):
            raise ValueError(f"exposure must be positive, got {exposure!r}")
        self.quality = int(quality)
        self.exposure = float(exposure)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = DurableFile(self.path)
            self._zip = zipfile.ZipFile(self._file.file, "w", compression=zipfile.ZIP_STORED)
        except OSError as e:
            raise BtfcapError(f"cannot create the zip: {e.strerror or e}", self.path) from e

    def write(
        self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, image: np.ndarray
    ) -> str:
        """Store one slice (H×W×3 linear float32) as an sRGB JPEG member; returns its name."""
        stem = self._claim(theta_i, phi_i, theta_v, phi_v)
        img = _check_image(image, self.size, stem)
        data = encode_jpeg(img * np.float32(self.exposure), self.quality)
        return self.write_encoded(theta_i, phi_i, theta_v, phi_v, data, stem)

    def write_encoded(
        self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, data: bytes,
        stem: str | None = None,
    ) -> str:
        """Store one slice already encoded as this writer's JPEG; returns its member name."""
        stem = stem or self._claim(theta_i, phi_i, theta_v, phi_v)
        name = f"{stem}.jpg"
        try:
            self._zip.writestr(_member(name), data)
        except OSError as e:
            raise BtfcapError(f"cannot write {name!r}: {e.strerror or e}", self.path) from e
        self._names.add(stem)
        self.pairs.append([float(theta_i), float(phi_i), float(theta_v), float(phi_v)])
        return name

    def _metadata(self) -> dict[str, Any]:
        meta = super()._metadata()
        meta["colour_space"] = "sRGB (IEC 61966-2-1) 8-bit JPEG of linear Rec.709 values"
        meta["jpeg_quality"] = self.quality
        meta["exposure"] = self.exposure
        return meta

    def close(self) -> None:
        """Add btf.json, finish the zip, fsync it and rename it to its final name."""
        if self.closed:
            return
        self.closed = True
        try:
            self._zip.writestr(_member(META_NAME), json.dumps(self._metadata(), indent=1))
            self._zip.close()
            self._file.commit()
        except OSError as e:
            self._file.discard()
            raise BtfcapError(f"cannot finish the zip: {e.strerror or e}", self.path) from e

    def abort(self) -> None:
        """Drop what was written: no zip appears, an older file of that name stays."""
        if self.closed:
            return
        self.closed = True
        try:
            self._zip.close()
        except (OSError, ValueError):
            pass
        self._file.discard()


def writer_for(fmt: str, path: str | Path, **kw: Any) -> ExrBtfWriter | Ubo2003Writer:
    """A writer for ``fmt`` in {"exr", "ubo2003"}; keyword arguments go to its constructor."""
    if fmt == "exr":
        return ExrBtfWriter(path, **kw)
    if fmt == "ubo2003":
        return Ubo2003Writer(path, **kw)
    raise ValueError(f"unknown BTF format {fmt!r} (known: {', '.join(FORMATS)})")


def _pair_key(tl: float, pl: float, tv: float, pv: float) -> str:
    return slice_name(tl, pl, tv, pv)


def parse_slice_name(name: str) -> Pair | None:
    """The (θ_l, φ_l, θ_v, φ_v) of a slice's file name (``tlNNN plNNN tvNNN pvNNN.exr`` or
    ``.jpg``), or None for any other name (a path, a hidden file, a manifest)."""
    m = _NAME_RE.match(name)
    if m is None:
        return None
    tl, pl, tv, pv = (float(x) for x in m.groups()[:4])
    return (tl, pl, tv, pv)


def _parse_meta(data: bytes, path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"malformed JSON ({e})", path) from e
    if not isinstance(meta, dict):
        raise InputError("btf.json must hold a JSON object", path)
    _check_meta_fields(meta, path)
    return meta


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_meta_fields(meta: dict[str, Any], path: Path) -> None:
    """btf.json's fields that reading relies on, each checked once here (naming the field)."""
    size = meta.get("size")
    if size is not None and not (
        isinstance(size, int) and not isinstance(size, bool) and 1 <= size <= 8192
    ):
        raise InputError(f"field 'size' must be an integer within 1..8192, got {size!r}", path)
    exposure = meta.get("exposure")
    if exposure is not None and not (_finite(exposure) and exposure > 0):
        raise InputError(f"field 'exposure' must be a number > 0, got {exposure!r}", path)
    pairs = meta.get("pairs")
    if pairs is not None:
        if not isinstance(pairs, list) or len(pairs) > 1_000_000:
            raise InputError("field 'pairs' must be a list of [θ_i, φ_i, θ_v, φ_v]", path)
        for k, p in enumerate(pairs):
            if not (isinstance(p, list) and len(p) == 4 and all(_finite(a) for a in p)):
                raise InputError(f"field 'pairs[{k}]' must be 4 numbers, got {p!r}", path)
            if not (0 <= p[0] <= 90 and 0 <= p[2] <= 90):
                raise InputError(f"field 'pairs[{k}]': θ must be within [0, 90], got {p!r}", path)
    sampling = meta.get("sampling")
    if sampling is not None:
        if not isinstance(sampling, dict):
            raise InputError("field 'sampling' must be an object {lights, views}", path)
        for key in ("lights", "views"):
            dirs = sampling.get(key, [])
            if not isinstance(dirs, list):
                raise InputError(f"field 'sampling.{key}' must be a list of [θ, φ]", path)
            for k, d in enumerate(dirs):
                if not (isinstance(d, list) and len(d) == 2 and all(_finite(a) for a in d)):
                    raise InputError(
                        f"field 'sampling.{key}[{k}]' must be 2 numbers [θ, φ], got {d!r}", path
                    )
                if not 0 <= d[0] <= 90:
                    raise InputError(
                        f"field 'sampling.{key}[{k}]': θ must be within [0, 90], got {d!r}", path
                    )
    for key in ("complete",):
        if key in meta and not isinstance(meta[key], bool):
            raise InputError(f"field {key!r} must be true or false, got {meta[key]!r}", path)
    provenance = meta.get("provenance", {})
    if not isinstance(provenance, dict):
        raise InputError("field 'provenance' must be an object", path)
    footprint = provenance.get(FOOTPRINT_KEY)
    if footprint is not None and not (_finite(footprint) and footprint >= 0):
        raise InputError(
            f"field 'provenance.{FOOTPRINT_KEY}' must be a number >= 0, got {footprint!r}", path
        )


def _meta_pairs(meta: dict[str, Any], path: Path) -> list[Pair] | None:
    raw = meta.get("pairs")
    if raw is None:
        return None
    try:
        pairs = [(float(a), float(b), float(c), float(d)) for a, b, c, d in raw]
    except (TypeError, ValueError) as e:
        raise InputError(f"'pairs' must be a list of [θ_i, φ_i, θ_v, φ_v], ({e})", path) from e
    return pairs


class BtfReader:
    """A BTF opened for reading (see :func:`open_btf`).

    Attributes
    ----------
    path : Path
        The folder or zip.
    format : str
        ``"exr"``, ``"ubo2003"`` (ours, with btf.json) or ``"bonn-ubo2003"`` (as published).
    pairs : list of (θ_i, φ_i, θ_v, φ_v)
        Every slice, angles in degrees (exact floats where btf.json has them).
    size : int
        Slice side in texels.
    meta : dict
        btf.json's content (for a published Bonn zip: what the names and first image tell).
    """

    def __init__(
        self,
        path: Path,
        fmt: str,
        members: dict[str, str],
        pairs: list[Pair],
        meta: dict[str, Any],
        zf: zipfile.ZipFile | None,
    ) -> None:
        self.path = path
        self.format = fmt
        self._members = members  # slice_name -> file name (folder) or member name (zip)
        self.pairs = pairs
        self.meta = meta
        self._zip = zf
        try:
            self._scale = 1.0 / float(meta.get("exposure", 1.0) or 1.0)
        except (TypeError, ValueError):
            raise InputError(f"bad exposure {meta.get('exposure')!r} in btf.json", path) from None
        self.size = 0
        size = meta.get("size")
        if size is None and pairs:
            size = self.read(*pairs[0]).shape[0]
        try:
            self.size = int(size or 0)
        except (TypeError, ValueError):
            raise InputError(f"bad slice size {size!r} in btf.json", path) from None

    def __repr__(self) -> str:
        return f"BtfReader({str(self.path)!r}, format={self.format!r}, {len(self.pairs)} slices)"

    def __enter__(self) -> BtfReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    @property
    def lights(self) -> np.ndarray:
        """The distinct light directions (N, 2) in degrees, in order of first appearance."""
        return _distinct(p[:2] for p in self.pairs)

    @property
    def views(self) -> np.ndarray:
        """The distinct view directions (V, 2) in degrees, in order of first appearance."""
        return _distinct(p[2:] for p in self.pairs)

    def has(self, tl: float, pl: float, tv: float, pv: float) -> bool:
        """Whether the slice (rounded to integer degrees as in its file name) is present."""
        return _pair_key(tl, pl, tv, pv) in self._members

    def read(self, tl: float, pl: float, tv: float, pv: float) -> np.ndarray:
        """The slice (size, size, 3) float32, linear Rec.709 reflectance factors.

        Raises
        ------
        KeyError
            For a pair the BTF does not hold.
        InputError
            For a slice file that cannot be decoded, or holds NaN, infinite or negative values
            that no noise explains (:func:`too_negative`), naming it.
        """
        key = _pair_key(tl, pl, tv, pv)
        member = self._members.get(key)
        if member is None:
            raise KeyError(f"{self.path}: no slice {key!r}")
        if self._zip is None:
            if self.format != "exr":
                raise ValueError(f"{self.path}: the BTF is closed")
            fpath = self.path / member
            try:
                if fpath.stat().st_size > MAX_MEMBER_BYTES:
                    raise InputError(
                        f"is {fpath.stat().st_size / 2**20:.0f} MiB, more than a BTF slice holds",
                        fpath,
                    )
                data = fpath.read_bytes()
            except OSError as e:
                raise InputError(f"cannot read: {e.strerror or e}", fpath) from e
            img = decode_exr(data, fpath)
            low = too_negative(img)
            if low is not None:
                raise InputError(
                    f"holds values down to {low:g}; a BTF slice's reflectance factors are >= 0",
                    fpath,
                )
        else:
            label = f"{self.path}[{member}]"
            try:
                data = self._zip.read(member)
            except (zipfile.BadZipFile, OSError, EOFError) as e:
                raise InputError(f"cannot read member {member!r}: {e}", self.path) from e
            img = decode_jpeg(data, label)
            if self._scale != 1.0:
                img = img * np.float32(self._scale)
        if self.size and img.shape[:2] != (self.size, self.size):
            where = self.path / member if self._zip is None else f"{self.path}[{member}]"
            raise InputError(f"expected {self.size}×{self.size} pixels, got {img.shape[:2]}", where)
        return img


def _distinct(items: Iterable[Sequence[float]]) -> np.ndarray:
    seen: dict[tuple[float, float], None] = {}
    for t, p in items:
        seen.setdefault((float(t), float(p)), None)
    return np.asarray(list(seen), dtype=np.float64).reshape(-1, 2)


def _open_folder(folder: Path) -> BtfReader:
    meta_path = folder / META_NAME
    meta: dict[str, Any] = {}
    if meta_path.exists():
        try:
            if meta_path.stat().st_size > MAX_META_BYTES:
                raise InputError(
                    f"is {meta_path.stat().st_size / 2**20:.0f} MiB, more than a btf.json holds",
                    meta_path,
                )
            meta = _parse_meta(meta_path.read_bytes(), meta_path)
        except OSError as e:
            raise InputError(f"cannot read: {e.strerror or e}", meta_path) from e
    members: dict[str, str] = {}
    found: list[Pair] = []
    for entry in sorted(os.listdir(folder)):
        if not entry.lower().endswith(".exr") or entry.startswith("."):
            continue
        pair = parse_slice_name(entry)
        if pair is None:
            raise InputError(
                "file name is not 'tlNNN plNNN tvNNN pvNNN.exr' (a BTF slice)", folder / entry
            )
        members[_pair_key(*pair)] = entry
        found.append(pair)
    if not members:
        raise InputError("no BTF slices ('tlNNN plNNN tvNNN pvNNN.exr') in this folder", folder)
    pairs = _meta_pairs(meta, meta_path) or found
    missing = [p for p in pairs if _pair_key(*p) not in members]
    if missing:
        raise InputError(
            f"btf.json lists {len(missing)} slices with no file, e.g. {slice_name(*missing[0])!r}",
            meta_path,
        )
    return BtfReader(folder, "exr", members, pairs, meta, None)


def _open_zip(path: Path) -> BtfReader:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise InputError(f"not a readable zip file ({e})", path) from e
    try:
        members: dict[str, str] = {}
        found: list[Pair] = []
        meta: dict[str, Any] = {}
        meta_member = None
        for info in zf.infolist():
            if info.is_dir():
                continue
            base = info.filename.rsplit("/", 1)[-1]
            if base == META_NAME:
                check_member_size(info, path, MAX_META_BYTES)
                meta_member = info.filename
                continue
            if not base.lower().endswith(".jpg"):
                continue  # readme files and the like in published archives
            check_member_size(info, path)  # before anything is read: a bomb costs no memory
            pair = parse_slice_name(base)
            if pair is None:
                raise InputError(
                    f"member {info.filename!r}: name is not 'tlNNN plNNN tvNNN pvNNN.jpg'", path
                )
            key = _pair_key(*pair)
            if key in members:
                raise InputError(f"member {info.filename!r}: slice {key!r} appears twice", path)
            members[key] = info.filename
            found.append(pair)
        if not members:
            raise InputError("no BTF slices ('tlNNN plNNN tvNNN pvNNN.jpg') in this zip", path)
        if meta_member is not None:
            meta = _parse_meta(zf.read(meta_member), Path(f"{path}[{meta_member}]"))
            fmt = "ubo2003"
            pairs = _meta_pairs(meta, path) or found
            missing = [p for p in pairs if _pair_key(*p) not in members]
            if missing:
                raise InputError(
                    f"btf.json lists {len(missing)} slices with no member, "
                    f"e.g. {slice_name(*missing[0])!r}",
                    path,
                )
        else:
            fmt = "bonn-ubo2003"
            pairs = found
            meta = {
                "format": "bonn-ubo2003",
                "colour_space": "sRGB 8-bit JPEG (assumed, as published)",
                "units": "as published (camera values, not calibrated reflectance factors)",
                "pairs": [list(p) for p in pairs],
            }
        return BtfReader(path, fmt, members, pairs, meta, zf)
    except BaseException:
        zf.close()
        raise


def open_btf(path: str | Path) -> BtfReader:
    """Open an ``exr`` folder, one of our ``ubo2003`` zips, or a Bonn UBO2003 zip as published.

    Raises
    ------
    InputError
        Naming the path: missing, neither a folder nor a zip, malformed btf.json, a slice whose
        name is not a BTF slice name, duplicate slices.
    """
    p = Path(path)
    if p.is_dir():
        return _open_folder(p)
    if p.is_file():
        return _open_zip(p)
    raise InputError("no such BTF (expected an exr folder or a ubo2003 zip)", p)
