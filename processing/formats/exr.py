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
- deflate is Intel ISA-L's (``isal``), level 1: ~5 ms per 512² slice instead of ~35 ms;
- the low bytes of a block (the halves' last mantissa bits: the image's noise) are nearly
  random after prediction, and deflate spent half its time shrinking them by 4 %: where their
  entropy is 7.5 bits a byte or more they go into the stream as deflate's stored blocks, the
  high bytes deflated after them (the same zlib stream format). On the virtual knit at 512²:
  6.2 -> 5.3 ms a slice, 1.14 -> 1.07 MB, the size of the library's PIZ.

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
    """ZIP's preprocessing of blocks, one per row of ``raw`` (uint8, an even length): reorder,
    then delta-code."""
    n = raw.shape[1] // 2
    # the even bytes, then the odd ones: the low and the high byte of each little-endian
    # 16-bit word (four times faster than strided copies of the bytes)
    words = raw.view("<u2")
    split = np.empty_like(raw)
    np.bitwise_and(words, 0xFF, out=split[:, :n], casting="unsafe")
    np.right_shift(words, 8, out=split[:, n:], casting="unsafe")
    out = np.empty_like(split)
    out[:, 0] = split[:, 0]
    np.subtract(split[:, 1:], split[:, :-1], out=out[:, 1:])
    out[:, 1:] += 128  # uint8 arithmetic wraps: modulo 256, as the format specifies
    return out


STORED_ENTROPY_BITS = 7.5
"""A block whose low bytes (after prediction) carry this many bits of entropy per byte or
more has them stored, not deflated (deflate could save at most 6 % of them)."""

_ZLIB_HEADER = b"\x78\x01"  # deflate, 32 KiB window, no dictionary, fastest (FCHECK valid)
_STORED_MAX = 65535  # bytes a stored deflate block holds


def _noisy_low_bytes(predicted: np.ndarray) -> np.ndarray:
    """Per predicted block (rows of uint8, of one length), whether its first half, the low
    bytes of its halves (their mantissas' last bits: the image's noise), is too close to
    random to deflate.

    The entropy is estimated on every eighth byte (Miller-Madow corrected), a tenth of the
    cost of a histogram of them all.
    """
    rows, n = predicted.shape[0], predicted.shape[1] // 2
    sample = predicted[:, :n:8].astype(np.intp)
    count = sample.shape[1]
    sample += (np.arange(rows) * 256)[:, None]
    hist = np.bincount(sample.ravel(), minlength=256 * rows).reshape(rows, 256)
    p = hist / count
    entropy = -np.sum(p * np.log2(np.where(p > 0, p, 1.0)), axis=1)
    entropy += (np.count_nonzero(hist, axis=1) - 1) / (2.0 * count * np.log(2.0))
    result: np.ndarray = entropy >= STORED_ENTROPY_BITS
    return result


def _zlib_stream(pre: np.ndarray, stored_half: bool) -> bytes:
    """The zlib stream of one predicted block (uint8), its first half stored as it is when
    ``stored_half`` (deflate's stored blocks), the rest deflated.

    Deflate spends half its time on a slice's low bytes and shrinks them by 4 % at most
    (measured on the virtual knit at 512²: 2.2 of 4.8 ms, 786 -> 756 kB); stored, the file is
    smaller still (1.08 against 1.13 MB), since the high bytes deflate better on their own.
    """
    data = pre.tobytes()
    if not stored_half:
        return isal_zlib.compress(data, DEFLATE_LEVEL)
    n = len(data) // 2
    parts = [_ZLIB_HEADER]
    for start in range(0, n, _STORED_MAX):
        size = min(_STORED_MAX, n - start)
        # BFINAL 0, BTYPE 00 (stored), padded to the byte; LEN and its complement
        parts.append(struct.pack("<BHH", 0, size, size ^ 0xFFFF))
        parts.append(data[start : start + size])
    parts.append(isal_zlib.compress(data[n:], DEFLATE_LEVEL, wbits=-15))  # raw, final block
    parts.append(struct.pack(">I", isal_zlib.adler32(data) & 0xFFFFFFFF))
    return b"".join(parts)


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
    done = [_predicted(g) for g in groups]
    predicted = [row for g in done for row in g]
    noisy = np.concatenate([_noisy_low_bytes(g) for g in done])

    chunks = []
    for k, (raw, pre) in enumerate(zip(blocks, predicted, strict=True)):
        packed = _zlib_stream(pre, stored_half=bool(noisy[k]))
        data = packed if len(packed) < raw.size else raw.tobytes()
        chunks.append(struct.pack("<ii", k * LINES_PER_BLOCK, len(data)) + data)

    head = struct.pack("<iI", _MAGIC, _VERSION) + _header(width, height)
    offsets = np.cumsum([0] + [len(c) for c in chunks[:-1]], dtype=np.uint64)
    offsets += np.uint64(len(head) + 8 * len(chunks))
    return head + offsets.astype("<u8").tobytes() + b"".join(chunks)
