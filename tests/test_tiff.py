"""The TIFF writer, read back by an independent reader (Pillow)."""

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from processing.formats.tiff import (
    ASCII,
    LONG,
    RATIONAL,
    SHORT,
    encode_rgb16_tiff,
    encode_tiff,
    jpeg_with_exif,
)


def test_rgb16_tiff_reads_back_in_pillow_with_its_description():
    rgb = np.arange(5 * 7 * 3, dtype=np.uint16).reshape(5, 7, 3) * 997
    data = encode_rgb16_tiff(rgb, "btfcap linear shot 3")
    with Image.open(io.BytesIO(data)) as im:
        assert im.size == (7, 5)
        assert im.tag_v2[270] == "btfcap linear shot 3"
        assert tuple(im.tag_v2[258]) == (16, 16, 16)
    # Pillow has no 16-bit RGB mode: OpenCV (libtiff) gives the values, in BGR order.
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(back[..., ::-1], rgb)


def test_one_strip_gray_tiff_with_odd_length_values_is_word_aligned():
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    tags = {
        256: (LONG, [4]),
        257: (LONG, [3]),
        258: (SHORT, [8]),
        259: (SHORT, [1]),
        262: (SHORT, [1]),
        271: (ASCII, ["odd"]),  # 4 bytes with the NUL: fits in the entry
        305: (ASCII, ["a maker"]),  # 8 bytes: out of line
        270: (ASCII, ["seven"]),  # 6 bytes: out of line, written before 305 (tag order)
        277: (SHORT, [1]),
        278: (LONG, [3]),
        282: (RATIONAL, [72]),
        283: (RATIONAL, [(300, 4)]),
    }
    data = encode_tiff(tags, gray.tobytes())
    with Image.open(io.BytesIO(data)) as im:
        np.testing.assert_array_equal(np.asarray(im), gray)
        assert im.tag_v2[271] == "odd" and im.tag_v2[305] == "a maker"
        assert float(im.tag_v2[282]) == 72.0 and float(im.tag_v2[283]) == 75.0
    n = int.from_bytes(data[8:10], "little")
    for i in range(n):
        entry = data[10 + 12 * i : 22 + 12 * i]
        if int.from_bytes(entry[4:8], "little") > 4:  # out-of-line values start on a word
            assert int.from_bytes(entry[8:12], "little") % 2 == 0


def test_jpeg_exif_reads_back_and_replaces_an_existing_block():
    ok, buf = cv2.imencode(".jpg", np.full((8, 8, 3), 128, np.uint8))
    assert ok
    ifd0 = {0x010F: (ASCII, ["btfcap"]), 0x0110: (ASCII, ["virtual rig"])}
    first = jpeg_with_exif(buf.tobytes(), ifd0, {0x829A: (RATIONAL, [(1, 200)])})
    exposure = {0x829A: (RATIONAL, [(1, 60)]), 0x829D: (RATIONAL, [5.6]), 0x8827: (SHORT, [400])}
    data = jpeg_with_exif(first, ifd0, exposure)
    assert data.count(b"Exif\x00\x00") == 1
    with Image.open(io.BytesIO(data)) as im:
        exif = im.getexif()
        assert exif[0x010F] == "btfcap" and exif[0x0110] == "virtual rig"
        sub = exif.get_ifd(0x8769)
        assert float(sub[0x829A]) == pytest.approx(1 / 60)
        assert float(sub[0x829D]) == pytest.approx(5.6)
        assert sub[0x8827] == 400
        assert np.asarray(im).shape == (8, 8, 3)
    with pytest.raises(ValueError, match="not a JPEG"):
        jpeg_with_exif(b"\x89PNG", ifd0, {})
