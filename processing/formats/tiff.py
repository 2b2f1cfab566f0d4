"""Writing TIFF: image file directories (IFDs), one-strip TIFF files and JPEG EXIF blocks.

The project's one TIFF writer. A file is the 8-byte header, one IFD and the values that do not
fit in an entry (each padded to an even offset, as TIFF 6.0 asks), then the image as a single
strip. An EXIF block is the same structure (IFD0 pointing to an Exif IFD) inside a JPEG APP1
segment. Tags are given as ``{tag: (type, values)}`` and written in ascending tag order.

Reading stays in :mod:`processing.formats.photos`, which decodes what is written here.

References
----------
Adobe, "TIFF Revision 6.0", 1992, Section 2 (Image File Directory); JEITA CP-3451, "Exif 2.3",
Section 4.6 (the Exif IFD in APP1).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

# Field types (TIFF 6.0, Section 2)
BYTE, ASCII, SHORT, LONG, RATIONAL, SRATIONAL = 1, 2, 3, 4, 5, 10
_SIZE = {BYTE: 1, ASCII: 1, SHORT: 2, LONG: 4, RATIONAL: 8, SRATIONAL: 8}

LINEAR_DESCRIPTION = "btfcap linear"  # the ImageDescription that marks a TIFF as linear

EXIF_IFD_POINTER = 0x8769
STRIP_OFFSETS, STRIP_BYTE_COUNTS = 273, 279

Tags = Mapping[int, tuple[int, Sequence[Any]]]


def _rational(value: Any) -> tuple[int, int]:
    """A (numerator, denominator) pair from a pair as given or a number (to 1/1e6)."""
    if isinstance(value, tuple):
        return int(value[0]), int(value[1])
    f = Fraction(value).limit_denominator(1_000_000)
    return f.numerator, f.denominator


def pack_values(typ: int, values: Sequence[Any], byteorder: str = "<") -> bytes:
    """The bytes of a field's values.

    Parameters
    ----------
    typ : int
        Field type (:data:`BYTE`, :data:`ASCII`, :data:`SHORT`, :data:`LONG`, :data:`RATIONAL`,
        :data:`SRATIONAL`).
    values : sequence
        The values; for ASCII one ``str`` or ``bytes`` (a NUL is appended to a ``str``; non-ASCII
        characters become ``?``); for rationals numbers or ``(numerator, denominator)`` pairs.
    byteorder : str
        ``"<"`` (``II``, little endian) or ``">"`` (``MM``, big endian).

    Returns
    -------
    bytes
    """
    if typ == BYTE:
        return bytes(int(v) for v in values)
    if typ == ASCII:
        text = values[0]
        return text if isinstance(text, bytes) else text.encode("ascii", "replace") + b"\x00"
    if typ == SHORT:
        return struct.pack(f"{byteorder}{len(values)}H", *(int(v) for v in values))
    if typ == LONG:
        return struct.pack(f"{byteorder}{len(values)}I", *(int(v) for v in values))
    if typ in (RATIONAL, SRATIONAL):
        fmt = f"{byteorder}ii" if typ == SRATIONAL else f"{byteorder}II"
        return b"".join(struct.pack(fmt, *_rational(v)) for v in values)
    raise ValueError(f"unsupported TIFF field type {typ}")


def encode_ifd(tags: Tags, offset: int, byteorder: str = "<", next_ifd: int = 0) -> bytes:
    """One IFD followed by the values that do not fit in its entries.

    Parameters
    ----------
    tags : mapping
        ``{tag: (type, values)}``; written in ascending tag order.
    offset : int
        Where in the file the IFD starts (offsets of out-of-line values are counted from the
        file's first byte).
    byteorder : str
        ``"<"`` or ``">"``.
    next_ifd : int
        Offset of the next IFD (0: none).

    Returns
    -------
    bytes
        The IFD and its values; the length does not depend on ``offset`` or on the values of
        LONG and SHORT fields of a fixed count, so a caller can size it before filling pointers.
    """
    if offset % 2:
        raise ValueError(f"an IFD must start at an even offset, got {offset}")
    order = sorted(tags)
    packed = {t: pack_values(tags[t][0], tags[t][1], byteorder) for t in order}
    extra = bytearray()
    extra_base = offset + 2 + 12 * len(order) + 4
    entries = struct.pack(f"{byteorder}H", len(order))
    for t in order:
        typ = tags[t][0]
        data = packed[t]
        count = len(data) // _SIZE[typ]
        if len(data) > 4:
            entries += struct.pack(f"{byteorder}HHII", t, typ, count, extra_base + len(extra))
            extra += data + (b"\x00" if len(data) % 2 else b"")
        else:
            entries += struct.pack(f"{byteorder}HHI", t, typ, count) + data.ljust(4, b"\x00")
    entries += struct.pack(f"{byteorder}I", next_ifd)
    return entries + bytes(extra)


def encode_tiff(tags: Tags, image: bytes, byteorder: str = "<") -> bytes:
    """A TIFF file: header, one IFD with ``tags`` and ``image`` as its single strip.

    StripOffsets (273) and StripByteCounts (279) are filled in here.

    Parameters
    ----------
    tags : mapping
        ``{tag: (type, values)}``, without the strip tags.
    image : bytes
        The strip, as the tags describe it.
    byteorder : str
        ``"<"`` or ``">"``.

    Returns
    -------
    bytes
    """
    full = dict(tags)
    full[STRIP_OFFSETS] = (LONG, [0])
    full[STRIP_BYTE_COUNTS] = (LONG, [len(image)])
    data_off = 8 + len(encode_ifd(full, 8, byteorder))
    full[STRIP_OFFSETS] = (LONG, [data_off])
    head = (b"II*\x00" if byteorder == "<" else b"MM\x00*") + struct.pack(f"{byteorder}I", 8)
    return head + encode_ifd(full, 8, byteorder) + image


def write_tiff(path: str | Path, tags: Tags, image: bytes, byteorder: str = "<") -> Path:
    """Write :func:`encode_tiff` of ``tags`` and ``image`` to ``path``; returns ``path``."""
    path = Path(path)
    path.write_bytes(encode_tiff(tags, image, byteorder))
    return path


def encode_rgb16_tiff(rgb16: np.ndarray, description: str = LINEAR_DESCRIPTION) -> bytes:
    """An uncompressed 16-bit RGB TIFF (little endian, chunky) with an ImageDescription.

    Parameters
    ----------
    rgb16 : np.ndarray
        (H, W, 3) 16-bit values.
    description : str
        The ImageDescription; one containing ``linear`` makes
        :func:`processing.formats.photos.read_photo` read the values linearly.

    Returns
    -------
    bytes
    """
    a = np.ascontiguousarray(rgb16, dtype="<u2")
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"expected an (H, W, 3) image, got shape {a.shape}")
    h, w = a.shape[:2]
    tags = {
        256: (LONG, [w]),  # ImageWidth
        257: (LONG, [h]),  # ImageLength
        258: (SHORT, [16, 16, 16]),  # BitsPerSample
        259: (SHORT, [1]),  # Compression: none
        262: (SHORT, [2]),  # PhotometricInterpretation: RGB
        270: (ASCII, [description]),  # ImageDescription
        277: (SHORT, [3]),  # SamplesPerPixel
        278: (LONG, [h]),  # RowsPerStrip
        284: (SHORT, [1]),  # PlanarConfiguration: chunky
    }
    return encode_tiff(tags, a.tobytes())


def exif_block(ifd0: Tags, exif: Tags) -> bytes:
    """An EXIF TIFF structure (big endian): IFD0 with ``ifd0``, pointing to an Exif IFD.

    Parameters
    ----------
    ifd0 : mapping
        IFD0's tags (Make, Model, ...) without the Exif IFD pointer (0x8769), added here.
    exif : mapping
        The Exif IFD's tags (ExposureTime, FNumber, ISOSpeedRatings, ...).

    Returns
    -------
    bytes
        ``MM\\0*`` and the two IFDs, as an APP1 segment carries it after ``Exif\\0\\0``.
    """
    first = dict(ifd0)
    first[EXIF_IFD_POINTER] = (LONG, [0])
    exif_off = 8 + len(encode_ifd(first, 8, ">"))
    first[EXIF_IFD_POINTER] = (LONG, [exif_off])
    return (
        b"MM\x00*"
        + struct.pack(">I", 8)
        + encode_ifd(first, 8, ">")
        + encode_ifd(exif, exif_off, ">")
    )


def jpeg_with_exif(jpeg: bytes, ifd0: Tags, exif: Tags) -> bytes:
    """The JPEG with an EXIF APP1 segment (:func:`exif_block`) right after its SOI marker.

    An EXIF APP1 segment already there is replaced.

    Parameters
    ----------
    jpeg : bytes
        A JPEG file.
    ifd0, exif : mapping
        As :func:`exif_block`.

    Returns
    -------
    bytes
    """
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    body = jpeg[2:]
    if body[:2] == b"\xff\xe1" and body[4:10] == b"Exif\x00\x00":
        (seg_len,) = struct.unpack(">H", body[2:4])
        body = body[2 + seg_len :]
    payload = b"Exif\x00\x00" + exif_block(ifd0, exif)
    return b"\xff\xd8\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + body
