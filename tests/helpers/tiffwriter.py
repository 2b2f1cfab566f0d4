"""TIFF/DNG files for tests that no installed library writes (a linear DNG, a Bayer DNG).

The bytes come from the project's TIFF writer (:mod:`processing.formats.tiff`); the DNG tags are
written from the DNG 1.4 specification.
"""

from __future__ import annotations

from pathlib import Path

from processing.formats.tiff import ASCII, BYTE, LONG, RATIONAL, SHORT, SRATIONAL, write_tiff

__all__ = ["ASCII", "BYTE", "LONG", "RATIONAL", "SHORT", "SRATIONAL", "write_tiff"]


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
