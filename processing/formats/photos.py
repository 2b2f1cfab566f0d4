"""Photos in, linear RGB out: JPEG, PNG, TIFF (8/16-bit, float) and camera RAW.

Every reader returns a :class:`Photo` whose ``pixels`` are linear Rec.709 floats (H, W, 3),
RGB order, float32; 1.0 is the file's white (255, 65535, or RAW white level).

Decoding rules (docs/design.md: "8-bit inputs are sRGB-decoded; RAW files are decoded linearly"):

* JPEG and PNG, any bit depth: sRGB-encoded; the IEC 61966-2-1 curve is undone
  (:mod:`processing.core.color`).  Embedded ICC profiles are not applied.
* TIFF: linear when any of these holds, otherwise sRGB-encoded like a JPEG:

  - samples are floating point (``SampleFormat`` 3);
  - ``PhotometricInterpretation`` is 34892 (``LinearRaw``, DNG);
  - ``ImageDescription`` contains the word ``linear`` (what :func:`write_linear_tiff`, and so
    the virtual rig's 16-bit output, writes);
  - an embedded ICC profile whose red tone curve (``rTRC``) is the identity (gamma 1.0).

  A 16-bit TIFF exported by a raw converter is normally gamma-encoded, hence the default.
* RAW (CR2, NEF, ARW, DNG, and the other formats LibRaw reads: RAF, ORF, RW2, PEF, SRW, CR3, ...)
  through rawpy, with a linear pipeline: ``gamma=(1, 1)``, ``no_auto_bright=True``,
  ``output_bps=16``, ``adjust_maximum_thr=0`` (LibRaw's default would rescale a shot whose
  brightest pixel passes 75% of the white level, so two shots of one scene would disagree), the
  camera's as-shot white balance (``use_camera_wb=True``; the gray cards
  rebalance the slices to the flash's colour later), sRGB/Rec.709 primaries, no rotation.  Without
  rawpy (the ``raw`` extra) an :class:`~processing.core.errors.InputError` says so.
* EXIF orientation is ignored everywhere: pixel coordinates are the sensor's, the ones the
  calibration and the clicked marks use.

Exposure (``Photo.exposure``) comes from EXIF when present: ``exposure_time_s``, ``f_number``,
``iso``.  ``Photo.camera_time`` is EXIF ``DateTimeOriginal`` (or ``DateTime``).

Speed: :func:`read_photo_fast` (``reduce=2, 4, 8``) decodes a JPEG at 1/2, 1/4 or 1/8 size inside
libjpeg's DCT (the live light estimate's path); other formats are decoded, linearised and then
box-averaged.
"""

from __future__ import annotations

import io
import math
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.core.color import srgb8_to_linear, srgb_to_linear
from processing.core.errors import InputError
from processing.formats.tiff import LINEAR_DESCRIPTION, encode_rgb16_tiff

RAW_SUFFIXES = frozenset(
    {".cr2", ".cr3", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".dng", ".raf", ".orf", ".rw2",
     ".pef", ".srw", ".3fr", ".iiq", ".erf", ".kdc", ".mrw", ".x3f"}
)  # fmt: skip
REDUCE_FACTORS = (1, 2, 4, 8)
# The most pixels a photo may declare before it is decoded: the largest single-shot sensors sold
# are ~151 MP (Phase One IQ4 150MP, 14204 x 10652); a decoded 200 MP photo is 2.4 GB of float32
# RGB. A session may raise it (setting ``max_pixels``) for pixel-shift or stitched captures.
DEFAULT_MAX_PIXELS = 200_000_000
_JPEG_SOF = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)  # noqa: E501
_JPEG_REDUCED = {
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*")
_TAG_EXIF_IFD = 0x8769
_TAG_EXPOSURE_TIME = 33434
_TAG_F_NUMBER = 33437
_TAG_ISO = 34855
_TAG_DATETIME_ORIGINAL = 36867
_TAG_DATETIME = 306
_TAG_MAKE, _TAG_MODEL = 271, 272
_TAG_FOCAL_LENGTH, _TAG_LENS_MODEL = 37386, 42036  # EXIF FocalLength (mm), LensModel
_TAG_DESCRIPTION = 270
_TAG_PHOTOMETRIC = 262
_TAG_SAMPLE_FORMAT = 339
_TAG_ICC = 34675
_TAG_DNG_VERSION = 50706
_TAG_STRIP_OFFSETS, _TAG_STRIP_COUNTS = 273, 279
_TAG_TILE_OFFSETS, _TAG_TILE_COUNTS = 324, 325
_PHOTOMETRIC_LINEAR_RAW = 34892


@dataclass(frozen=True)
class Photo:
    """A decoded photo.

    Attributes
    ----------
    pixels : np.ndarray
        (H, W, 3) float32 linear RGB (Rec.709 primaries); 1.0 is the file's white.
    exposure : dict[str, float]
        From EXIF where present: ``exposure_time_s`` (s), ``f_number``, ``iso``.
    bit_depth : int
        Bits per sample in the file (8, 16, 32 for float TIFF; 16 for RAW output).
    source : Path
        The file.
    format : str
        ``"jpeg"``, ``"png"``, ``"tiff"`` or ``"raw"``.
    linear_file : bool
        Whether the file's values were already linear (RAW, linear TIFF) or sRGB-decoded here.
    reduce : int
        Decoding scale divisor (1 = full size, 2, 4, 8).
    full_size : tuple[int, int]
        (width, height) of the full-resolution image in pixels.
    camera_time : str | None
        EXIF ``DateTimeOriginal`` (or ``DateTime``), ``"YYYY:MM:DD HH:MM:SS"``.
    camera : str
        EXIF make and model, when present.
    """

    pixels: np.ndarray
    exposure: dict[str, float]
    bit_depth: int
    source: Path
    format: str
    linear_file: bool
    reduce: int = 1
    full_size: tuple[int, int] = (0, 0)
    camera_time: str | None = None
    camera: str = ""
    exif: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of ``pixels``."""
        return int(self.pixels.shape[1]), int(self.pixels.shape[0])


def read_photo(
    path: str | Path,
    *,
    expected_size: tuple[int, int] | None = None,
    reduce: int = 1,
    max_pixels: int | None = None,
) -> Photo:
    """Decode a photo to linear float32 RGB.

    Parameters
    ----------
    path : str or Path
        JPEG, PNG, TIFF or camera RAW file (the format is told by the file's first bytes; RAW by
        its suffix or, for a TIFF-based DNG, its DNGVersion tag).
    expected_size : (int, int), optional
        (width, height) in pixels the full-resolution photo must have.
    reduce : {1, 2, 4, 8}
        Decode at 1/reduce of the size in each direction (ceil): fast for JPEG.
    max_pixels : int, optional
        The most pixels the file's header may declare (default :data:`DEFAULT_MAX_PIXELS`);
        checked, with ``expected_size``, before anything is decoded, so a decompression bomb
        costs no memory.

    Returns
    -------
    Photo
        ``pixels`` of shape (ceil(H/reduce), ceil(W/reduce), 3), float32, linear.

    Raises
    ------
    InputError
        Naming the file: missing, unreadable, corrupt or truncated, unsupported format, of another
        size than ``expected_size``, more pixels than ``max_pixels``, or a RAW file without the
        ``raw`` extra installed.
    ValueError
        ``reduce`` not in {1, 2, 4, 8}, or a malformed ``expected_size``.
    """
    if reduce not in REDUCE_FACTORS:
        raise ValueError(f"reduce must be one of {REDUCE_FACTORS}, got {reduce!r}")
    if expected_size is not None:
        if len(expected_size) != 2 or any(int(v) <= 0 for v in expected_size):
            raise ValueError(f"expected_size must be (width, height) > 0, got {expected_size!r}")
        expected_size = (int(expected_size[0]), int(expected_size[1]))
    limit = DEFAULT_MAX_PIXELS if max_pixels is None else int(max_pixels)
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 18)  # the header: JPEG SOF, PNG IHDR, TIFF IFD0 sit here
    except FileNotFoundError:
        raise InputError("photo not found", path) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a photo file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read the photo: {exc.strerror}", path) from None
    declared = header_size(head)
    if declared is not None:
        _check_declared(declared, expected_size, limit, path)

    suffix = path.suffix.lower()
    if suffix in RAW_SUFFIXES and not (suffix == ".dng" and not head.startswith(_TIFF_MAGIC)):
        photo = _read_raw(path, reduce, limit)
    elif head.startswith(b"\xff\xd8\xff"):
        photo = _read_jpeg(path, reduce)
    elif head.startswith(_PNG_MAGIC):
        photo = _read_png(path, reduce)
    elif head.startswith(_TIFF_MAGIC):
        photo = _read_tiff(path, reduce)
    elif not head:
        raise InputError("the photo file is empty", path)
    else:
        raise InputError(
            f"unsupported photo format (first bytes {head[:4].hex()}; "
            "expected JPEG, PNG, TIFF or camera RAW)",
            path,
        )
    if expected_size is not None and photo.full_size != expected_size:
        w, h = photo.full_size
        raise InputError(
            f"photo is {w}x{h} px, expected {expected_size[0]}x{expected_size[1]} px "
            "like the session's other photos",
            path,
        )
    return photo


def header_size(head: bytes) -> tuple[int, int] | None:
    """(width, height) a JPEG, PNG or TIFF header declares, read without decoding; None when the
    bytes hold no such header (or it lies past ``head``)."""
    try:
        if head.startswith(_PNG_MAGIC) and head[12:16] == b"IHDR":
            w, h = struct.unpack_from(">II", head, 16)
            return int(w), int(h)
        if head.startswith(b"\xff\xd8"):
            i = 2
            while i + 4 <= len(head):
                if head[i] != 0xFF:
                    return None
                marker = head[i + 1]
                if marker == 0xFF:  # fill byte
                    i += 1
                    continue
                if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:
                    i += 2
                    continue
                if marker == 0xDA:  # start of scan: no frame header before it
                    return None
                (length,) = struct.unpack_from(">H", head, i + 2)
                if marker in _JPEG_SOF:
                    h, w = struct.unpack_from(">HH", head, i + 5)
                    return int(w), int(h)
                i += 2 + length
            return None
        if head[:4] in _TIFF_MAGIC:
            ifd0, _ = _raw_tiff_ifds(head)
            w, h = ifd0.get(256), ifd0.get(257)
            if isinstance(w, int) and isinstance(h, int):
                return w, h
    except struct.error:
        return None
    return None


def _check_declared(
    size: tuple[int, int], expected: tuple[int, int] | None, limit: int, path: Path
) -> None:
    w, h = size
    if w <= 0 or h <= 0:
        raise InputError(f"corrupt photo: its header declares {w}x{h} px", path)
    # The session's own camera size (from its calibration) is trusted whatever its pixel count:
    # the limit guards photos of unknown size.
    if w * h > limit and (w, h) != expected:
        raise InputError(
            f"its header declares {w}x{h} px ({w * h / 1e6:.0f} MP), more than the limit of "
            f"{limit / 1e6:.0f} MP (the session setting max_pixels); not decoded",
            path,
        )
    if expected is not None and (w, h) != expected:
        raise InputError(
            f"photo is {w}x{h} px, expected {expected[0]}x{expected[1]} px "
            "like the session's other photos",
            path,
        )


def read_photo_fast(
    path: str | Path, scale: int = 4, *, expected_size: tuple[int, int] | None = None
) -> Photo:
    """:func:`read_photo` at 1/``scale`` size (2, 4 or 8): the live light estimate's decoder."""
    return read_photo(path, expected_size=expected_size, reduce=scale)


def read_exposure(data: bytes) -> dict[str, float]:
    """The exposure a photo's EXIF names, without decoding its pixels.

    Parameters
    ----------
    data : bytes
        A JPEG, PNG, TIFF or TIFF-based RAW file (CR2, NEF, ARW, DNG), or its first megabyte.

    Returns
    -------
    dict
        ``exposure_time_s``, ``f_number``, ``iso`` where the file names them ({} where it has
        no readable EXIF).
    """
    return dict(read_metadata(data)["exposure"])


def read_metadata(data: bytes) -> dict[str, Any]:
    """The EXIF of a photo without decoding its pixels: ``{"exposure": {...}, "exif": {...}}``
    (as :class:`Photo`'s ``exposure`` and ``exif``: make, model, lens_model, focal_mm, ...;
    empty where the file has no readable EXIF)."""
    head = bytes(data[: 1 << 20])
    tiff = head if head[:4] in _TIFF_MAGIC else _jpeg_exif_tiff(head)
    if tiff is None:
        if head[:2] == b"\xff\xd8":
            return {"exposure": {}, "exif": {}}  # a JPEG without EXIF
        meta = _exif_from_pillow(bytes(data), Path("photo"))
        return {"exposure": dict(meta["exposure"]), "exif": dict(meta["exif"])}
    meta = {"exposure": {}}
    try:
        ifd0, exif_ifd = _raw_tiff_ifds(tiff)
        _exif_fields(ifd0, exif_ifd, meta)
    except (struct.error, ValueError, IndexError):
        return {"exposure": {}, "exif": {}}
    return {"exposure": dict(meta["exposure"]), "exif": dict(meta.get("exif", {}))}


def _jpeg_exif_tiff(data: bytes) -> bytes | None:
    """The TIFF block of a JPEG's EXIF APP1 segment (the markers before the scan), or None."""
    if data[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xDA:  # start of scan: no EXIF after it
            return None
        (length,) = struct.unpack_from(">H", data, pos + 2)
        segment = data[pos + 4 : pos + 2 + length]
        if marker == 0xE1 and segment[:6] == b"Exif\0\0":
            return segment[6:]
        pos += 2 + length
    return None


@dataclass(frozen=True)
class PhotoSamples:
    """A decoded photo whose pixels are linearised on demand, box by box.

    Rectification reads a few boards' boxes of a photo: linearising only those (the sRGB
    table look-up of a 16.7 MP JPEG costs about what decoding it does) gives the same floats
    as :func:`read_photo`'s ``pixels`` cropped, bit for bit.

    Attributes
    ----------
    samples : np.ndarray
        (H, W, 3): uint8 sRGB in the decoder's BGR order (JPEG), or float32 linear RGB (every
        other format, decoded by :func:`read_photo`).
    source : Path
    """

    samples: np.ndarray
    source: Path

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.samples.shape[1]), int(self.samples.shape[0])

    def linear(self, box_px: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """Linear float32 RGB of the box ``(x0, y0, x1, y1)`` (half-open; None: everything)."""
        x0, y0, x1, y1 = box_px if box_px is not None else (0, 0, *self.size)
        crop = self.samples[y0:y1, x0:x1]
        if crop.dtype != np.uint8:
            return np.ascontiguousarray(crop, dtype=np.float32)
        return cv2.cvtColor(cv2.LUT(np.ascontiguousarray(crop), _LUT8), cv2.COLOR_BGR2RGB)

    def linear_within(self, boxes_px: list[tuple[int, int, int, int]]) -> np.ndarray:
        """The whole photo as linear float32 RGB (H, W, 3), computed only inside ``boxes_px``
        (clipped to the photo) and 0 elsewhere: for measurements that read known regions (the
        spheres' and cards' boxes), at the cost of those regions. The zeros cost no memory
        until written (calloc)."""
        w, h = self.size
        out = np.zeros((h, w, 3), np.float32)
        for x0, y0, x1, y1 in boxes_px:
            x0, y0 = max(0, int(x0)), max(0, int(y0))
            x1, y1 = min(w, int(x1)), min(h, int(y1))
            if x1 > x0 and y1 > y0:
                out[y0:y1, x0:x1] = self.linear((x0, y0, x1, y1))
        return out


def read_photo_samples(
    path: str | Path,
    *,
    expected_size: tuple[int, int] | None = None,
    max_pixels: int | None = None,
) -> PhotoSamples:
    """A photo decoded but not yet linearised (JPEG), for :meth:`PhotoSamples.linear`.

    Same checks and errors as :func:`read_photo` (the header's size before decoding; EXIF is
    not read).

    Raises
    ------
    InputError
        Naming the file: missing, unreadable, corrupt or truncated, unsupported, of another
        size than ``expected_size``, or more pixels than ``max_pixels``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 18)
    except FileNotFoundError:
        raise InputError("photo not found", path) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a photo file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read the photo: {exc.strerror}", path) from None
    if not head.startswith(b"\xff\xd8\xff") or path.suffix.lower() in RAW_SUFFIXES:
        pixels = read_photo(path, expected_size=expected_size, max_pixels=max_pixels).pixels
        return PhotoSamples(pixels, path)
    declared = header_size(head)
    limit = DEFAULT_MAX_PIXELS if max_pixels is None else int(max_pixels)
    expected = None if expected_size is None else (int(expected_size[0]), int(expected_size[1]))
    if declared is not None:
        _check_declared(declared, expected, limit, path)
    data = _read_bytes(path)
    if not _jpeg_is_complete(data):
        raise InputError(
            "truncated JPEG (no end-of-image marker): the file was cut short, "
            "e.g. copied while the camera was still writing it",
            path,
        )
    img = cv2.imdecode(
        np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    if img is None:
        raise InputError("corrupt JPEG: it cannot be decoded", path)
    h, w = img.shape[:2]
    if expected is not None and (w, h) != expected:
        raise InputError(
            f"photo is {w}x{h} px, expected {expected[0]}x{expected[1]} px "
            "like the session's other photos",
            path,
        )
    return PhotoSamples(img, path)


# --------------------------------------------------------------------------------------------
# Formats


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the photo: {exc.strerror}", path) from None


def _imdecode(data: bytes, flags: int, path: Path) -> np.ndarray | None:
    """cv2.imdecode, its own failures (a size past OpenCV's limit, a broken stream) as
    InputError naming the file."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise InputError(f"cannot decode the photo ({reason})", path) from None
    except MemoryError:
        raise InputError("cannot decode the photo: not enough memory", path) from None


def _to_rgb3(img: np.ndarray) -> np.ndarray:
    """cv2's gray / BGR / BGRA to RGB (H, W, 3), same dtype."""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] not in (3, 4):
        raise ValueError(f"unexpected channel count {img.shape[2]}")
    code = {2: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
    n = 2 if img.ndim == 2 else img.shape[2]
    if img.dtype in (np.uint8, np.uint16, np.float32):
        return cv2.cvtColor(img, code[n])  # multithreaded; much faster than a numpy flip
    if n == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, 2::-1])


# 8-bit sRGB -> linear table, one column per channel for cv2.LUT (exactly srgb8_to_linear).
_LUT8 = np.ascontiguousarray(
    np.repeat(srgb8_to_linear(np.arange(256, dtype=np.uint8)).reshape(1, 256, 1), 3, axis=2)
)


def _decode_srgb(img: np.ndarray, path: Path) -> tuple[np.ndarray, int]:
    if img.dtype == np.uint8:
        return cv2.LUT(img, _LUT8), 8
    if img.dtype == np.uint16:
        return srgb_to_linear(img.astype(np.float32) * np.float32(1 / 65535)), 16
    raise InputError(f"unsupported sample type {img.dtype} for an sRGB photo", path)


def _box_reduce(pixels: np.ndarray, r: int) -> np.ndarray:
    """Average r×r blocks (partial blocks at the right/bottom edge averaged over what exists)."""
    if r == 1:
        return pixels
    h, w = pixels.shape[:2]
    return cv2.resize(
        pixels, (math.ceil(w / r), math.ceil(h / r)), interpolation=cv2.INTER_AREA
    ).astype(np.float32)


def _jpeg_is_complete(data: bytes) -> bool:
    # A JPEG ends with its EOI marker (FF D9); some writers pad with zeros or 0xFF after it.
    # cv2 decodes a truncated file without failing (the missing part gray), so check the end.
    return data.rstrip(b"\x00\xff").endswith(b"\xff\xd9") or data.endswith(b"\xff\xd9")


def _read_jpeg(path: Path, reduce: int) -> Photo:
    data = _read_bytes(path)
    if not _jpeg_is_complete(data):
        raise InputError(
            "truncated JPEG (no end-of-image marker): the file was cut short, "
            "e.g. copied while the camera was still writing it",
            path,
        )
    meta = _exif_from_pillow(data, path)
    flags = _JPEG_REDUCED.get(reduce, cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    img = _imdecode(data, flags, path)
    if img is None:
        raise InputError("corrupt JPEG: it cannot be decoded", path)
    if meta["full_size"] is None:
        h, w = img.shape[:2]
        meta["full_size"] = (w * reduce, h * reduce)
    pixels, _ = _decode_srgb(_to_rgb3(img), path)
    return _photo(pixels, meta, 8, path, "jpeg", linear=False, reduce=reduce)


def _read_png(path: Path, reduce: int) -> Photo:
    data = _read_bytes(path)
    if _PNG_IEND not in data[-64:]:
        raise InputError("truncated PNG (no IEND chunk at the end)", path)
    img = _imdecode(data, cv2.IMREAD_UNCHANGED, path)
    if img is None:
        raise InputError("corrupt PNG: it cannot be decoded", path)
    meta = _exif_from_pillow(data, path)
    h, w = img.shape[:2]
    meta["full_size"] = (w, h)
    pixels, depth = _decode_srgb(_to_rgb3(img), path)
    return _photo(_box_reduce(pixels, reduce), meta, depth, path, "png", False, reduce)


def _read_tiff(path: Path, reduce: int) -> Photo:
    data = _read_bytes(path)
    tags, meta = _tiff_tags(data, path)
    if tags.get(_TAG_DNG_VERSION) is not None:
        return _read_raw(path, reduce)
    offsets = tags.get(_TAG_STRIP_OFFSETS) or tags.get(_TAG_TILE_OFFSETS)
    counts = tags.get(_TAG_STRIP_COUNTS) or tags.get(_TAG_TILE_COUNTS)
    if offsets is not None and counts is not None:
        offs = offsets if isinstance(offsets, tuple) else (offsets,)
        cnts = counts if isinstance(counts, tuple) else (counts,)
        end = max((int(o) + int(c) for o, c in zip(offs, cnts, strict=False)), default=0)
        if end > len(data):
            raise InputError(
                f"truncated TIFF: image data runs to byte {end}, the file has {len(data)}", path
            )
    img = _imdecode(data, cv2.IMREAD_UNCHANGED, path)
    if img is None:
        raise InputError("corrupt or unsupported TIFF: it cannot be decoded", path)
    h, w = img.shape[:2]
    meta["full_size"] = (w, h)
    rgb = _to_rgb3(img)
    if np.issubdtype(rgb.dtype, np.floating):
        pixels, depth, linear = rgb.astype(np.float32), 8 * rgb.dtype.itemsize, True
    elif _tiff_is_linear(tags):
        if rgb.dtype == np.uint8:
            pixels, depth = rgb.astype(np.float32) * np.float32(1 / 255), 8
        elif rgb.dtype == np.uint16:
            pixels, depth = rgb.astype(np.float32) * np.float32(1 / 65535), 16
        else:
            raise InputError(f"unsupported TIFF sample type {rgb.dtype}", path)
        linear = True
    else:
        pixels, depth = _decode_srgb(rgb, path)
        linear = False
    return _photo(_box_reduce(pixels, reduce), meta, depth, path, "tiff", linear, reduce)


def _read_raw(path: Path, reduce: int, limit: int = DEFAULT_MAX_PIXELS) -> Photo:
    try:
        import rawpy
    except ImportError:
        raise InputError(
            "camera RAW needs the 'raw' extra (rawpy), which is not installed: "
            "pip install 'btfcap[raw]'",
            path,
        ) from None
    try:
        with rawpy.imread(str(path)) as raw:
            # The full size before processing (half_size changes raw.sizes afterwards).
            full = (int(raw.sizes.width), int(raw.sizes.height))
            _check_declared(full, None, limit, path)
            rgb16 = raw.postprocess(
                gamma=(1, 1),
                no_auto_bright=True,
                adjust_maximum_thr=0.0,
                output_bps=16,
                use_camera_wb=True,
                output_color=rawpy.ColorSpace.sRGB,
                user_flip=0,
                half_size=reduce >= 2,
            )
    except InputError:
        raise
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        raise InputError(f"cannot decode the camera RAW file: {exc}", path) from None
    meta: dict[str, Any] = {"exposure": {}, "camera_time": None, "camera": "", "exif": {}}
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 20)  # the IFDs of CR2, NEF, ARW, DNG sit at the start
        if head[:4] in _TIFF_MAGIC:
            ifd0, exif_ifd = _raw_tiff_ifds(head)
            _exif_fields(ifd0, exif_ifd, meta)
    except OSError:
        pass
    meta["full_size"] = full
    pixels: np.ndarray = rgb16.astype(np.float32) * np.float32(1 / 65535)
    if reduce > 1:
        # half_size halves Bayer data inside LibRaw; reach the requested size by area averaging.
        target = (math.ceil(full[0] / reduce), math.ceil(full[1] / reduce))
        if (pixels.shape[1], pixels.shape[0]) != target:
            pixels = cv2.resize(pixels, target, interpolation=cv2.INTER_AREA)
    return _photo(pixels, meta, 16, path, "raw", True, reduce)


def _photo(
    pixels: np.ndarray,
    meta: dict[str, Any],
    depth: int,
    path: Path,
    fmt: str,
    linear: bool,
    reduce: int,
) -> Photo:
    return Photo(
        pixels=np.ascontiguousarray(pixels, dtype=np.float32),
        exposure=meta["exposure"],
        bit_depth=depth,
        source=path,
        format=fmt,
        linear_file=linear,
        reduce=reduce,
        full_size=tuple(meta["full_size"]),  # type: ignore[arg-type]
        camera_time=meta["camera_time"],
        camera=meta["camera"],
        exif=meta["exif"],
    )


# --------------------------------------------------------------------------------------------
# Metadata


def _exif_from_pillow(data: bytes, path: Path) -> dict[str, Any]:
    """EXIF (exposure, time, camera) and the full size from the header, without decoding."""
    from PIL import Image, UnidentifiedImageError

    meta: dict[str, Any] = {
        "exposure": {},
        "camera_time": None,
        "camera": "",
        "exif": {},
        "full_size": None,
    }
    try:
        with warnings.catch_warnings():
            # Pillow warns about corrupt EXIF; that is reported as missing exposure instead.
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as im:
                meta["full_size"] = (int(im.size[0]), int(im.size[1]))
                exif = im.getexif()
                _exif_fields(exif, exif.get_ifd(_TAG_EXIF_IFD), meta)
    except (
        UnidentifiedImageError, OSError, ValueError, SyntaxError, struct.error, KeyError,
        Image.DecompressionBombError,  # its own limit is below ours: the size was checked
    ):  # fmt: skip
        # Broken EXIF must not make a good photo unreadable: keep what was found.
        pass
    return meta


def _exif_fields(ifd0: Any, exif_ifd: Any, meta: dict[str, Any]) -> None:
    def number(v: Any) -> float | None:
        if isinstance(v, tuple | list):
            v = v[0] if v else None
        try:
            f = float(v)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return f if math.isfinite(f) and f > 0 else None

    exposure: dict[str, float] = {}
    for key, tag in (
        ("exposure_time_s", _TAG_EXPOSURE_TIME),
        ("f_number", _TAG_F_NUMBER),
        ("iso", _TAG_ISO),
    ):
        v = number(exif_ifd.get(tag, ifd0.get(tag)))
        if v is not None:
            exposure[key] = v
    meta["exposure"] = exposure
    when = exif_ifd.get(_TAG_DATETIME_ORIGINAL) or ifd0.get(_TAG_DATETIME)
    meta["camera_time"] = str(when).strip("\x00 ") if when else None
    make = str(ifd0.get(_TAG_MAKE, "")).strip("\x00 ")
    model = str(ifd0.get(_TAG_MODEL, "")).strip("\x00 ")
    meta["camera"] = model if model.startswith(make) else f"{make} {model}".strip()
    lens = str(exif_ifd.get(_TAG_LENS_MODEL, "") or "").strip("\x00 ")
    focal = number(exif_ifd.get(_TAG_FOCAL_LENGTH, ifd0.get(_TAG_FOCAL_LENGTH)))
    meta["exif"] = {
        k: v
        for k, v in (
            ("make", make),
            ("model", model),
            ("datetime_original", meta["camera_time"]),
            ("lens_model", lens),
            ("focal_mm", focal),
        )  # fmt: skip
        if v
    }


def _tiff_tags(data: bytes, path: Path) -> tuple[dict[int, Any], dict[str, Any]]:
    """The first IFD's tags and the EXIF metadata of a TIFF, read by our own IFD parser.

    (Pillow cannot open every TIFF that OpenCV decodes, e.g. float RGB, nor most RAW files.)
    """
    meta: dict[str, Any] = {
        "exposure": {},
        "camera_time": None,
        "camera": "",
        "exif": {},
        "full_size": None,
    }
    ifd0, exif_ifd = _raw_tiff_ifds(data)
    if not ifd0:
        endian = "<" if data[:2] == b"II" else ">"
        first = struct.unpack_from(endian + "I", data, 4)[0] if len(data) >= 8 else len(data)
        if first + 2 > len(data):
            raise InputError(
                f"truncated TIFF: its image directory starts at byte {first}, "
                f"the file has {len(data)}",
                path,
            )
        raise InputError("corrupt TIFF: its first image directory cannot be read", path)
    _exif_fields(ifd0, exif_ifd, meta)
    return ifd0, meta


_TIFF_TYPES = {1: "B", 2: "s", 3: "H", 4: "I", 5: "II", 7: "B", 9: "i", 10: "ii", 11: "f", 12: "d"}
_TIFF_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8, 11: 4, 12: 8}
_MAX_TAG_BYTES = 1 << 24


def _parse_ifd(buf: bytes, offset: int, endian: str) -> dict[int, Any]:
    """One TIFF IFD: {tag: value}; a single number or string as such, several as a tuple,
    UNDEFINED (type 7) as bytes.  Unreadable entries are skipped; {} if the IFD is unreadable.
    """
    tags: dict[int, Any] = {}
    try:
        (n,) = struct.unpack_from(endian + "H", buf, offset)
    except struct.error:
        return tags
    for i in range(min(n, 4096)):
        try:
            tag, typ, count, raw = struct.unpack_from(endian + "HHI4s", buf, offset + 2 + 12 * i)
        except struct.error:
            break
        if typ not in _TIFF_TYPES or count == 0:
            continue
        size = _TIFF_TYPE_SIZE[typ] * count
        if size > _MAX_TAG_BYTES:
            continue
        if size <= 4:
            blob = raw[:size]
        else:
            (ptr,) = struct.unpack_from(endian + "I", raw)
            blob = buf[ptr : ptr + size]
            if len(blob) < size:
                continue
        if typ == 2:
            tags[tag] = blob.split(b"\x00", 1)[0].decode("latin-1").strip()
            continue
        if typ == 7:
            tags[tag] = bytes(blob)
            continue
        code = _TIFF_TYPES[typ]
        values = struct.unpack_from(f"{endian}{count * len(code)}{code[0]}", blob)
        if typ in (5, 10):
            pairs = zip(values[0::2], values[1::2], strict=True)
            values = tuple(num / den if den else float("nan") for num, den in pairs)
        tags[tag] = values[0] if count == 1 else tuple(values)
    return tags


def _raw_tiff_ifds(buf: bytes) -> tuple[dict[int, Any], dict[int, Any]]:
    """IFD0 and the EXIF IFD of a TIFF or TIFF-based RAW file ({} where unreadable)."""
    if buf[:4] not in _TIFF_MAGIC or len(buf) < 8:
        return {}, {}
    endian = "<" if buf[:2] == b"II" else ">"
    (first,) = struct.unpack_from(endian + "I", buf, 4)
    ifd0 = _parse_ifd(buf, first, endian)
    ptr = ifd0.get(_TAG_EXIF_IFD)
    exif_ifd = _parse_ifd(buf, int(ptr), endian) if isinstance(ptr, int) else {}
    return ifd0, exif_ifd


def _tiff_is_linear(tags: dict[int, Any]) -> bool:
    fmt = tags.get(_TAG_SAMPLE_FORMAT)
    fmts = fmt if isinstance(fmt, tuple) else (fmt,)
    if 3 in fmts:
        return True
    if tags.get(_TAG_PHOTOMETRIC) == _PHOTOMETRIC_LINEAR_RAW:
        return True
    desc = tags.get(_TAG_DESCRIPTION)
    if isinstance(desc, bytes):
        desc = desc.decode("latin-1")
    if isinstance(desc, str) and "linear" in desc.lower().replace("-", " ").split():
        return True
    icc = tags.get(_TAG_ICC)
    if isinstance(icc, tuple | list) and icc and isinstance(icc[0], bytes):
        icc = icc[0]
    if isinstance(icc, bytes | bytearray):
        return _icc_is_linear(bytes(icc))
    return False


def _icc_is_linear(icc: bytes) -> bool:
    """True when the profile's rTRC tone curve is the identity (``curv`` with 0 points or γ=1)."""
    try:
        (count,) = struct.unpack_from(">I", icc, 128)
        for i in range(min(count, 200)):
            sig, off, size = struct.unpack_from(">4sII", icc, 132 + 12 * i)
            if sig != b"rTRC":
                continue
            kind = icc[off : off + 4]
            if kind == b"curv":
                (n,) = struct.unpack_from(">I", icc, off + 8)
                if n == 0:
                    return True
                if n == 1:
                    (g,) = struct.unpack_from(">H", icc, off + 12)
                    return abs(g / 256.0 - 1.0) < 0.01
                return False
            if kind == b"para":
                (ftype,) = struct.unpack_from(">H", icc, off + 8)
                (g,) = struct.unpack_from(">i", icc, off + 12)
                return ftype == 0 and abs(g / 65536.0 - 1.0) < 0.01
            return False
    except struct.error:
        return False
    return False


# --------------------------------------------------------------------------------------------
# Writing (linear 16-bit TIFF, which read_photo reads back linearly)


def write_linear_tiff(path: str | Path, pixels: np.ndarray, description: str = "") -> Path:
    """Write linear RGB as an uncompressed 16-bit TIFF tagged linear.

    The ``ImageDescription`` reads ``"btfcap linear <description>"``, so :func:`read_photo`
    gives the values back linearly (to 1/65535).

    Parameters
    ----------
    path : str or Path
        Output file (``.tif``).
    pixels : np.ndarray
        (H, W, 3) linear values; clipped to [0, 1] and quantised to 16 bits.
    description : str
        Free ASCII text appended to the description.

    Returns
    -------
    Path
        ``path``.
    """
    arr = np.asarray(pixels)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"pixels must be (H, W, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("pixels contain NaN or infinity")
    q = np.round(np.clip(arr.astype(np.float64), 0.0, 1.0) * 65535.0).astype("<u2")
    path = Path(path)
    path.write_bytes(encode_rgb16_tiff(q, f"{LINEAR_DESCRIPTION} {description}".strip()))
    return path
