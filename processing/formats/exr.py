"""A fast writer of half-float RGB OpenEXR files with ZIP compression.

Every slice of a BTF is written as one of these (about 6561 of them for ``bonn81`` x ``bonn81``),
and with the OpenEXR library's own writer the encoding was the largest single cost of a slice:
35–55 ms of CPU at 512², against ~80 ms for the whole reconstruction. The format is simple
enough to write directly, and the one costly step, deflate, is available much faster:

- the file is a single-part scanline image (``OpenEXR File Layout``): the magic number and
  version, a header of the required attributes, a table of chunk offsets, then the chunks;
- channels ``B``, ``G``, ``R`` (the file's alphabetical order), pixel type HALF;
- ``ZIP_COMPRESSION``: blocks of 16 scanlines, each scanline stored channel by channel; a block's
  bytes are split into even and odd bytes (the low and high bytes of each half), delta-coded
  (``d[i] = b[i] - b[i-1] + 128`` modulo 256) and deflated into a zlib stream. A block that
  does not shrink is stored as it is, which readers recognise by its size;
- deflate is Intel ISA-L's (``isal``), level 1: ~5 ms per 512² slice instead of ~35 ms, for
  files ~15 % larger than the library's PIZ (1.24 against 1.07 MB on the virtual knit).

A zlib stream is a zlib stream however it was made, so every OpenEXR reader since 1.0 reads
these files (the tests read them with the OpenEXR library and OpenCV's own decoder, bit for
bit). Nothing that varies (a time, a host) is written: equal pixels give equal bytes, for a
given version of ISA-L.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np
from isal import isal_zlib

HALF_MAX = 65504.0
"""The largest finite half float; larger values are clipped to it rather than becoming inf."""

LINES_PER_BLOCK = 16
"""Scanlines per chunk for ZIP_COMPRESSION (fixed by the format)."""

DEFLATE_LEVEL = 1
"""ISA-L level: 1 is within 2 % of level 3's size at two-thirds of its time."""

ENCODING = "half-rgb-zip"
"""What a reconstruction job's manifest records of how its slices are encoded."""

_MAGIC = 20000630
_VERSION = 2  # single-part scanline file, short attribute names
_ZIP_COMPRESSION = 3
_HALF = 1


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _header(width: int, height: int) -> bytes:
    channels = b"".join(
        # name, pixel type, pLinear + 3 reserved bytes, x and y sampling
        c.encode() + b"\0" + struct.pack("<iB3xii", _HALF, 0, 1, 1)
        for c in "BGR"
    )
    window = struct.pack("<iiii", 0, 0, width - 1, height - 1)
    return b"".join(
        (
            _attribute("channels", "chlist", channels + b"\0"),
            _attribute("compression", "compression", bytes([_ZIP_COMPRESSION])),
            _attribute("dataWindow", "box2i", window),
            _attribute("displayWindow", "box2i", window),
            _attribute("lineOrder", "lineOrder", b"\0"),  # INCREASING_Y
            _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            _attribute("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
            _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
            b"\0",
        )
    )


def _predicted(raw: np.ndarray) -> np.ndarray:
    """ZIP's preprocessing of blocks, one per row of ``raw`` (uint8): reorder, then delta-code."""
    split = np.concatenate((raw[:, 0::2], raw[:, 1::2]), axis=1)
    out = np.empty_like(split)
    out[:, 0] = split[:, 0]
    np.subtract(split[:, 1:], split[:, :-1], out=out[:, 1:])
    out[:, 1:] += 128  # uint8 arithmetic wraps: modulo 256, as the format specifies
    return out


def encode_half_rgb(image: np.ndarray) -> bytes:
    """A ZIP-compressed half-float RGB OpenEXR file of an (H, W, 3) linear image, as bytes.

    Values are rounded to the nearest half (ties to even, as numpy's ``astype(np.float16)``);
    magnitudes beyond :data:`HALF_MAX` are clipped to it. A float16 image is written as it is.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    height, width = img.shape[:2]
    half: np.ndarray
    if img.dtype == np.float16:
        half = img.view(np.int16)
    else:
        clipped = np.clip(np.asarray(img, dtype=np.float32), -HALF_MAX, HALF_MAX)
        half = cv2.convertFp16(np.ascontiguousarray(clipped))  # int16 bit patterns of the halves
    # scanline y, channel B G R, pixel x: the bytes of each line in file order
    planar = np.ascontiguousarray(half[:, :, ::-1].transpose(0, 2, 1)).view(np.uint8)
    line_bytes = 3 * width * 2
    planar = planar.reshape(height, line_bytes)

    # the whole blocks as rows of one array (predicted in one go), then a shorter last block
    full = height // LINES_PER_BLOCK
    groups = [planar[: full * LINES_PER_BLOCK].reshape(full, -1)] if full else []
    if height % LINES_PER_BLOCK:
        groups.append(planar[full * LINES_PER_BLOCK :].reshape(1, -1))
    blocks = [row for g in groups for row in g]
    predicted = [row for g in groups for row in _predicted(g)]

    chunks = []
    for k, (raw, pre) in enumerate(zip(blocks, predicted, strict=True)):
        packed = isal_zlib.compress(pre, DEFLATE_LEVEL)
        data = packed if len(packed) < raw.size else raw.tobytes()
        chunks.append(struct.pack("<ii", k * LINES_PER_BLOCK, len(data)) + data)

    head = struct.pack("<iI", _MAGIC, _VERSION) + _header(width, height)
    offsets = np.cumsum([0] + [len(c) for c in chunks[:-1]], dtype=np.uint64)
    offsets += np.uint64(len(head) + 8 * len(chunks))
    return head + offsets.astype("<u8").tobytes() + b"".join(chunks)
