"""A minimal little-endian TIFF/DNG writer for tests: one IFD, one strip, tags given explicitly.

Written from the TIFF 6.0 and DNG 1.4 specifications so that tests can make files (a linear DNG)
that no installed library writes.
"""

from __future__ import annotations

import struct
from fractions import Fraction
from pathlib import Path

BYTE, ASCII, SHORT, LONG, RATIONAL, SRATIONAL = 1, 2, 3, 4, 5, 10
_SIZE = {BYTE: 1, ASCII: 1, SHORT: 2, LONG: 4, RATIONAL: 8, SRATIONAL: 8}


def _pack(typ: int, values: list) -> bytes:
    if typ == BYTE:
        return bytes(values)
    if typ == ASCII:
        return values[0].encode("ascii") + b"\x00"
    if typ == SHORT:
        return struct.pack(f"<{len(values)}H", *values)
    if typ == LONG:
        return struct.pack(f"<{len(values)}I", *values)
    out = b""
    for v in values:
        f = Fraction(v).limit_denominator(1_000_000)
        out += struct.pack("<ii" if typ == SRATIONAL else "<II", f.numerator, f.denominator)
    return out


def write_tiff(path: Path, tags: dict[int, tuple[int, list]], image: bytes) -> Path:
    """Write one IFD with ``tags`` {tag: (type, values)} and ``image`` as its single strip.

    StripOffsets (273) and StripByteCounts (279) are filled in here.
    """
    tags = dict(tags)
    tags[273] = (LONG, [0])
    tags[279] = (LONG, [len(image)])
    order = sorted(tags)
    ifd_size = 2 + 12 * len(order) + 4
    extra = bytearray()
    extra_base = 8 + ifd_size
    packed = {t: _pack(tags[t][0], tags[t][1]) for t in order}
    offsets: dict[int, int] = {}
    for t in order:
        if len(packed[t]) > 4:
            offsets[t] = extra_base + len(extra)
            extra += packed[t] + (b"\x00" if len(packed[t]) % 2 else b"")
    data_off = extra_base + len(extra)
    packed[273] = _pack(LONG, [data_off])
    ifd = struct.pack("<H", len(order))
    for t in order:
        typ, values = tags[t]
        count = len(packed[t]) // _SIZE[typ]
        if t in offsets:
            ifd += struct.pack("<HHII", t, typ, count, offsets[t])
        else:
            ifd += struct.pack("<HHI", t, typ, count) + packed[t].ljust(4, b"\x00")
    ifd += struct.pack("<I", 0)
    path.write_bytes(b"II*\x00" + struct.pack("<I", 8) + ifd + bytes(extra) + image)
    return path


def write_linear_dng(path: Path, rgb16, extra_tags: dict | None = None) -> Path:
    """A LinearRaw DNG whose camera space is linear sRGB (ColorMatrix1 = XYZ->linear sRGB, D65).

    ``rgb16`` is an (H, W, 3) uint16 array of linear values (white 65535).
    """
    h, w = rgb16.shape[:2]
    xyz_to_srgb = [3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570]
    tags = {
        254: (LONG, [0]),
        256: (LONG, [w]),
        257: (LONG, [h]),
        258: (SHORT, [16, 16, 16]),
        259: (SHORT, [1]),
        262: (SHORT, [34892]),
        271: (ASCII, ["btfcap"]),
        272: (ASCII, ["btfcap test"]),
        274: (SHORT, [1]),
        277: (SHORT, [3]),
        278: (LONG, [h]),
        284: (SHORT, [1]),
        50706: (BYTE, [1, 4, 0, 0]),
        50707: (BYTE, [1, 1, 0, 0]),
        50708: (ASCII, ["btfcap test"]),
        50717: (LONG, [65535]),
        50721: (SRATIONAL, xyz_to_srgb),
        50728: (RATIONAL, [1, 1, 1]),
        50778: (SHORT, [21]),
    }
    tags.update(extra_tags or {})
    return write_tiff(path, tags, rgb16.astype("<u2").tobytes())


def write_bayer_dng(path: Path, mosaic16, extra_tags: dict | None = None) -> Path:
    """A CFA (RGGB Bayer) DNG whose camera space is linear sRGB; ``mosaic16`` is (H, W) uint16."""
    h, w = mosaic16.shape
    xyz_to_srgb = [3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570]
    tags = {
        254: (LONG, [0]),
        256: (LONG, [w]),
        257: (LONG, [h]),
        258: (SHORT, [16]),
        259: (SHORT, [1]),
        262: (SHORT, [32803]),
        271: (ASCII, ["btfcap"]),
        272: (ASCII, ["bayer test"]),
        274: (SHORT, [1]),
        277: (SHORT, [1]),
        278: (LONG, [h]),
        284: (SHORT, [1]),
        33421: (SHORT, [2, 2]),
        33422: (BYTE, [0, 1, 1, 2]),
        50706: (BYTE, [1, 4, 0, 0]),
        50707: (BYTE, [1, 1, 0, 0]),
        50708: (ASCII, ["btfcap bayer test"]),
        50714: (LONG, [0]),
        50717: (LONG, [65535]),
        50721: (SRATIONAL, xyz_to_srgb),
        50728: (RATIONAL, [1, 1, 1]),
        50778: (SHORT, [21]),
    }
    tags.update(extra_tags or {})
    return write_tiff(path, tags, mosaic16.astype("<u2").tobytes())
