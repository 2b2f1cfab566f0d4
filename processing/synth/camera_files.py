"""The files the virtual rig's camera writes: sRGB JPEG with EXIF, or 16-bit linear TIFF.

The camera is a tripod-mounted DSLR at ISO 100, 1/200 s, f/8 and 30 mm (Ngan & Durand 2006,
Section 2); its JPEG carries that exposure in EXIF, as a real camera's does, so the pipeline reads
it the same way. The bytes are written by :mod:`processing.formats.tiff`.
"""

from __future__ import annotations

import cv2
import numpy as np

from processing.formats.tiff import (
    ASCII,
    LINEAR_DESCRIPTION,
    RATIONAL,
    SHORT,
    Tags,
    encode_rgb16_tiff,
    jpeg_with_exif,
)
from processing.synth.sensor import STRIP_ROWS, quantize16, srgb8_bgr

JPEG_QUALITY = 92
TIFF_DESCRIPTION = LINEAR_DESCRIPTION

# The camera's EXIF: make and model in IFD0; exposure 1/200 s, f/8, ISO 100, 30 mm.
EXIF_IFD0: Tags = {0x010F: (ASCII, ["btfcap"]), 0x0110: (ASCII, ["virtual rig"])}
EXIF_EXPOSURE: Tags = {
    0x829A: (RATIONAL, [(1, 200)]),  # ExposureTime
    0x829D: (RATIONAL, [(8, 1)]),  # FNumber
    0x8827: (SHORT, [100]),  # ISOSpeedRatings
    0x920A: (RATIONAL, [(30, 1)]),  # FocalLength
}


def encode_jpeg(bgr8: np.ndarray) -> bytes:
    """An 8-bit BGR image as the camera's JPEG (quality :data:`JPEG_QUALITY`, with EXIF)."""
    ok, buf = cv2.imencode(".jpg", bgr8, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return jpeg_with_exif(buf.tobytes(), EXIF_IFD0, EXIF_EXPOSURE)


def encode_linear_tiff(rgb16: np.ndarray, description: str = TIFF_DESCRIPTION) -> bytes:
    """An (H, W, 3) 16-bit linear image as the camera's TIFF (tagged linear)."""
    return encode_rgb16_tiff(rgb16, description)


def encode_photo(photo: np.ndarray, fmt: str = "jpeg") -> bytes:
    """Encode a linear (H, W, 3) photo in [0, 1] as the camera would: sRGB JPEG or linear TIFF."""
    if fmt not in ("jpeg", "tiff"):
        raise ValueError(f"fmt must be 'jpeg' or 'tiff', got {fmt!r}")
    h = photo.shape[0]
    out = np.empty(photo.shape, np.uint8 if fmt == "jpeg" else np.uint16)
    for r0 in range(0, h, STRIP_ROWS):
        strip = np.array(photo[r0 : r0 + STRIP_ROWS], np.float32)  # a copy: quantised in place
        out[r0 : r0 + STRIP_ROWS] = srgb8_bgr(strip) if fmt == "jpeg" else quantize16(strip)
    return encode_jpeg(out) if fmt == "jpeg" else encode_linear_tiff(out)
