"""Photo decoding against outside numbers: the IEC 61966-2-1 formula, EXIF written by Pillow,
a linear DNG written from the DNG specification and decoded by LibRaw."""

from __future__ import annotations

import io
import struct
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import ExifTags, Image, TiffImagePlugin

from processing.core.errors import InputError
from processing.formats.photos import read_photo, read_photo_fast, write_linear_tiff

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
import tiffwriter  # noqa: E402

CODES = np.array([0, 1, 10, 11, 50, 118, 128, 200, 254, 255])


def iec_decode(code: np.ndarray, white: float) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding, written out here independently of processing.core.color."""
    v = np.asarray(code, np.float64) / white
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def patches(codes: np.ndarray, dtype=np.uint8, block: int = 16) -> np.ndarray:
    """One row of flat block×block gray patches, then a red, green and blue patch (RGB order)."""
    top = np.repeat(np.repeat(codes.astype(dtype)[None, :], block, 0), block, 1)
    img = np.repeat(top[:, :, None], 3, axis=2)
    full = np.iinfo(dtype).max
    colour = np.zeros((block, 3 * block, 3), dtype)
    for c in range(3):
        colour[:, c * block : (c + 1) * block, c] = full
    pad = np.zeros((block, img.shape[1] - 3 * block, 3), dtype)
    return np.concatenate([img, np.concatenate([colour, pad], axis=1)], axis=0)


def patch_means(pixels: np.ndarray, n: int, block: int = 16) -> np.ndarray:
    inner = pixels[4 : block - 4, : n * block].reshape(block - 8, n, block, 3)[:, :, 4:-4]
    return inner.mean(axis=(0, 2))  # (n, 3)


def check_rgb_order(pixels: np.ndarray, block: int = 16) -> None:
    for c in range(3):
        p = pixels[block + block // 2, c * block + block // 2]
        assert p[c] > 0.9 and np.delete(p, c).max() < 0.05, (c, p)


def test_png_8bit_decodes_to_the_iec_formula_exactly(tmp_path):
    f = tmp_path / "p.png"
    Image.fromarray(patches(CODES)).save(f)
    photo = read_photo(f)
    assert photo.pixels.dtype == np.float32 and photo.pixels.shape == (32, 160, 3)
    assert photo.format == "png" and photo.bit_depth == 8 and not photo.linear_file
    np.testing.assert_allclose(
        patch_means(photo.pixels, len(CODES))[:, 0], iec_decode(CODES, 255), rtol=1e-6, atol=1e-7
    )
    # Published anchors: sRGB 0.5 -> 0.214041 linear; code 118 is 18% gray (0.1812).
    assert abs(iec_decode(np.array([127.5]), 255)[0] - 0.214041) < 1e-6
    check_rgb_order(photo.pixels)


def test_png_16bit_decodes_to_the_iec_formula(tmp_path):
    codes = (CODES.astype(np.int64) * 257).clip(0, 65535)
    f = tmp_path / "p16.png"
    cv2.imwrite(str(f), patches(codes, np.uint16)[:, :, ::-1])
    photo = read_photo(f)
    assert photo.bit_depth == 16
    np.testing.assert_allclose(
        patch_means(photo.pixels, len(CODES))[:, 0], iec_decode(codes, 65535), rtol=1e-5, atol=1e-7
    )
    check_rgb_order(photo.pixels)


def _jpeg_with_exif(pixels: np.ndarray, **save) -> bytes:
    exif = Image.Exif()
    exif[ExifTags.Base.Make] = "Canon"
    exif[ExifTags.Base.Model] = "Canon EOS 5D"
    ifd = exif.get_ifd(ExifTags.IFD.Exif)
    ifd[ExifTags.Base.ExposureTime] = TiffImagePlugin.IFDRational(1, 200)
    ifd[ExifTags.Base.FNumber] = TiffImagePlugin.IFDRational(56, 10)
    ifd[ExifTags.Base.ISOSpeedRatings] = 400
    ifd[ExifTags.Base.DateTimeOriginal] = "2026:01:02 03:04:05"
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG", exif=exif, quality=100, subsampling=0, **save)
    return buf.getvalue()


def test_jpeg_decodes_to_the_iec_formula_and_reads_exif(tmp_path):
    f = tmp_path / "a.jpg"
    f.write_bytes(_jpeg_with_exif(patches(CODES)))
    photo = read_photo(f)
    assert photo.format == "jpeg" and photo.bit_depth == 8 and photo.full_size == (160, 32)
    got = patch_means(photo.pixels, len(CODES))[:, 0]
    # Flat 16×16 patches survive JPEG at quality 100 to within one code value.
    lo, hi = iec_decode(np.maximum(CODES - 1, 0), 255), iec_decode(np.minimum(CODES + 1, 255), 255)
    assert np.all((got >= lo - 1e-6) & (got <= hi + 1e-6)), (got, iec_decode(CODES, 255))
    check_rgb_order(photo.pixels)
    assert photo.exposure == {"exposure_time_s": 0.005, "f_number": 5.6, "iso": 400.0}
    assert photo.camera_time == "2026:01:02 03:04:05"
    assert photo.camera == "Canon EOS 5D"


def test_jpeg_without_exif_has_empty_exposure(tmp_path):
    f = tmp_path / "b.jpg"
    cv2.imwrite(str(f), np.full((8, 8, 3), 118, np.uint8))
    photo = read_photo(f)
    assert photo.exposure == {} and photo.camera_time is None
    np.testing.assert_allclose(photo.pixels, iec_decode(np.array(118), 255), atol=2e-3)


def test_reduced_jpeg_decoding_matches_the_full_image(tmp_path):
    rng = np.random.default_rng(3)
    # A smooth image (so DCT-domain scaling and box averaging agree) of an odd size.
    y, x = np.mgrid[0:601, 0:803]
    smooth = 128 + 90 * np.sin(x / 60.0)[..., None] * np.cos(y / 45.0)[..., None] * [1, 0.6, 0.3]
    img = np.clip(smooth + rng.normal(0, 1, smooth.shape), 0, 255).astype(np.uint8)
    f = tmp_path / "big.jpg"
    f.write_bytes(_jpeg_with_exif(img))
    full = read_photo(f).pixels
    for r in (2, 4, 8):
        photo = read_photo_fast(f, r)
        h, w = -(-601 // r), -(-803 // r)
        assert photo.pixels.shape == (h, w, 3) and photo.reduce == r
        assert photo.full_size == (803, 601)
        assert photo.exposure["iso"] == 400.0
        ref = cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
        err = np.abs(photo.pixels[:-1, :-1] - ref[:-1, :-1])
        assert np.median(err) < 0.01, (r, np.median(err))
    with pytest.raises(ValueError, match="reduce"):
        read_photo(f, reduce=3)


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.999])
def test_truncated_jpeg_is_an_input_error(tmp_path, keep):
    data = _jpeg_with_exif(np.random.default_rng(0).integers(0, 255, (256, 256, 3), np.uint8))
    f = tmp_path / "cut.jpg"
    f.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(InputError, match="truncated JPEG") as err:
        read_photo(f)
    assert str(f) in str(err.value)


def test_jpeg_with_padding_after_the_end_marker_is_fine(tmp_path):
    data = _jpeg_with_exif(np.full((16, 16, 3), 50, np.uint8))
    f = tmp_path / "pad.jpg"
    f.write_bytes(data + b"\x00" * 100)
    assert read_photo(f).pixels.shape == (16, 16, 3)


def test_corrupt_unsupported_empty_missing(tmp_path):
    cases = {
        "corrupt.jpg": b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4 + b"\xff\xd9",
        "text.jpg": b"hello, this is not a photo",
        "empty.png": b"",
        "cut.png": b"",
        "cut.tif": b"",
        "bad.tif": b"II*\x00\xff\xff\xff\xff garbage",
    }
    png = io.BytesIO()
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(png, "PNG")
    cases["cut.png"] = png.getvalue()[:-20]
    tif = tmp_path / "good.tif"
    cv2.imwrite(str(tif), np.zeros((64, 64, 3), np.uint16))
    cases["cut.tif"] = tif.read_bytes()[: len(tif.read_bytes()) // 2]
    expected = {
        "corrupt.jpg": "corrupt JPEG",
        "text.jpg": "unsupported photo format",
        "empty.png": "empty",
        "cut.png": "truncated PNG",
        "cut.tif": "truncated TIFF",
        "bad.tif": "TIFF",
    }
    for name, data in cases.items():
        f = tmp_path / name
        f.write_bytes(data)
        with pytest.raises(InputError, match=expected[name]) as err:
            read_photo(f)
        assert err.value.path == f
    with pytest.raises(InputError, match="not found"):
        read_photo(tmp_path / "nope.jpg")


def test_photo_of_another_size_is_an_input_error(tmp_path):
    f = tmp_path / "a.jpg"
    cv2.imwrite(str(f), np.zeros((40, 60, 3), np.uint8))
    assert read_photo(f, expected_size=(60, 40)).size == (60, 40)
    assert read_photo(f, expected_size=(60, 40), reduce=2).size == (30, 20)
    with pytest.raises(InputError, match="60x40 px, expected 40x60") as err:
        read_photo(f, expected_size=(40, 60))
    assert err.value.path == f


def test_tiff_rule_untagged_16bit_is_srgb(tmp_path):
    codes = (CODES.astype(np.int64) * 257).clip(0, 65535)
    f = tmp_path / "srgb16.tif"
    cv2.imwrite(str(f), patches(codes, np.uint16)[:, :, ::-1])
    photo = read_photo(f)
    assert photo.format == "tiff" and photo.bit_depth == 16 and not photo.linear_file
    np.testing.assert_allclose(
        patch_means(photo.pixels, len(CODES))[:, 0], iec_decode(codes, 65535), rtol=1e-5, atol=1e-7
    )
    check_rgb_order(photo.pixels)
    f8 = tmp_path / "srgb8.tif"
    Image.fromarray(patches(CODES)).save(f8)
    np.testing.assert_allclose(
        patch_means(read_photo(f8).pixels, len(CODES))[:, 0],
        iec_decode(CODES, 255),
        rtol=1e-6,
        atol=1e-7,
    )


def test_tiff_rule_linear_description_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    lin = rng.random((24, 36, 3)).astype(np.float32)
    lin[0, 0] = [1.0, 0.0, 0.5]
    f = write_linear_tiff(tmp_path / "lin.tif", lin, "virtual rig shot 7")
    photo = read_photo(f)
    assert photo.linear_file and photo.bit_depth == 16 and photo.format == "tiff"
    np.testing.assert_allclose(photo.pixels, lin, atol=0.5 / 65535 + 1e-7)
    # Pillow reads our file as a standard TIFF with the description.
    with Image.open(f) as im:
        assert im.size == (36, 24) and "linear" in im.tag_v2[270]
    # Reduction averages linear values.
    red = read_photo(f, reduce=2).pixels
    np.testing.assert_allclose(red, lin.reshape(12, 2, 18, 2, 3).mean(axis=(1, 3)), atol=1e-4)


def test_tiff_rule_float_samples_are_linear(tmp_path):
    lin = np.linspace(0, 2, 24 * 3, dtype=np.float32).reshape(4, 6, 3)
    f = tmp_path / "f.tif"
    cv2.imwrite(str(f), lin[:, :, ::-1])
    photo = read_photo(f)
    assert photo.linear_file and photo.bit_depth == 32
    np.testing.assert_array_equal(photo.pixels, lin)


def _icc_with_trc(curve: bytes) -> bytes:
    """A minimal ICC profile holding only an rTRC tag (enough for the tone-curve rule)."""
    tag_data = curve
    header = bytearray(128)
    struct.pack_into(">I", header, 0, 128 + 4 + 12 + len(tag_data))
    header[36:40] = b"acsp"
    table = struct.pack(">I", 1) + struct.pack(">4sII", b"rTRC", 128 + 4 + 12, len(tag_data))
    return bytes(header) + table + tag_data


@pytest.mark.parametrize(
    ("curve", "linear"),
    [
        (b"curv" + bytes(4) + struct.pack(">I", 0), True),  # identity
        (b"curv" + bytes(4) + struct.pack(">IH", 1, 256), True),  # gamma 1.0
        (b"curv" + bytes(4) + struct.pack(">IH", 1, 563), False),  # gamma 2.2
    ],
)
def test_tiff_rule_icc_tone_curve(tmp_path, curve, linear):
    f = tmp_path / "icc.tif"
    Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(f, icc_profile=_icc_with_trc(curve))
    photo = read_photo(f)
    assert photo.linear_file is linear
    want = 128 / 255 if linear else iec_decode(np.array(128), 255)
    np.testing.assert_allclose(photo.pixels, want, rtol=1e-6)


def test_linear_dng_decodes_linearly_through_rawpy(tmp_path):
    pytest.importorskip("rawpy")
    ramp = np.linspace(0.05, 0.8, 16)
    img = np.zeros((32, 64, 3), np.uint16)
    for i, v in enumerate(ramp):
        img[:, 4 * i : 4 * i + 4, :] = round(v * 65535)
    img[:16, :, 1] //= 2  # a coloured half: green at half the red and blue
    f = tiffwriter.write_linear_dng(
        tmp_path / "lin.dng",
        img,
        {
            33434: (tiffwriter.RATIONAL, [0.008]),
            33437: (tiffwriter.RATIONAL, [8]),
            34855: (tiffwriter.SHORT, [100]),
        },
    )
    photo = read_photo(f)
    assert photo.format == "raw" and photo.linear_file and photo.full_size == (64, 32)
    got = photo.pixels[24, 2::4]
    # Linear and unscaled: LibRaw's default maximum adjustment would make 0.8 read as 1.0.
    np.testing.assert_allclose(got, np.repeat(ramp[:, None], 3, 1), atol=2e-4)
    np.testing.assert_allclose(photo.pixels[8, 2::4, 1] / photo.pixels[8, 2::4, 0], 0.5, atol=2e-3)
    assert photo.exposure == {"exposure_time_s": 0.008, "f_number": 8.0, "iso": 100.0}
    assert photo.camera == "btfcap test"  # the model already starts with the make
    assert read_photo(f, reduce=4).pixels.shape == (8, 16, 3)


def test_bayer_dng_demosaics_linearly_at_every_reduction(tmp_path):
    pytest.importorskip("rawpy")
    # Four flat colour fields, RGGB-mosaicked by hand; LibRaw must give them back linearly.
    h, w = 64, 96
    rgb = np.zeros((h, w, 3))
    rgb[:, :48] = [0.4, 0.2, 0.1]
    rgb[:, 48:] = [0.1, 0.3, 0.6]
    rgb[32:] *= 0.5
    mosaic = np.empty((h, w))
    mosaic[0::2, 0::2] = rgb[0::2, 0::2, 0]
    mosaic[0::2, 1::2] = rgb[0::2, 1::2, 1]
    mosaic[1::2, 0::2] = rgb[1::2, 0::2, 1]
    mosaic[1::2, 1::2] = rgb[1::2, 1::2, 2]
    f = tiffwriter.write_bayer_dng(
        tmp_path / "bayer.dng", np.round(mosaic * 65535).astype(np.uint16)
    )
    for r in (1, 2, 4, 8):
        photo = read_photo(f, reduce=r, expected_size=(96, 64))
        px = photo.pixels
        assert px.shape == (64 // r, 96 // r, 3) and photo.full_size == (96, 64)
        hh, ww = px.shape[:2]
        for y, x in ((hh // 4, ww // 4), (hh // 4, 3 * ww // 4), (3 * hh // 4, ww // 4)):
            want = rgb[y * r + r // 2, x * r + r // 2]
            np.testing.assert_allclose(px[y, x], want, atol=2e-3, err_msg=f"reduce {r}")
    with pytest.raises(InputError, match="96x64 px, expected"):
        read_photo(f, expected_size=(100, 64))


def test_raw_without_the_extra_says_so(tmp_path, monkeypatch):
    f = tmp_path / "x.nef"
    f.write_bytes(b"II*\x00" + bytes(100))
    monkeypatch.setitem(sys.modules, "rawpy", None)  # import rawpy -> ImportError
    with pytest.raises(InputError, match="'raw' extra") as err:
        read_photo(f)
    assert err.value.path == f


def test_corrupt_raw_is_an_input_error(tmp_path):
    pytest.importorskip("rawpy")
    f = tmp_path / "x.cr2"
    f.write_bytes(b"II*\x00" + bytes(range(256)) * 8)
    with pytest.raises(InputError, match="camera RAW") as err:
        read_photo(f)
    assert err.value.path == f


@settings(max_examples=80, deadline=None)
@given(
    magic=st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b""]),
    body=st.binary(max_size=600),
    suffix=st.sampled_from([".jpg", ".png", ".tif", ".dng", ".nef"]),
)
def test_random_bytes_give_only_input_errors(tmp_path_factory, magic, body, suffix):
    f = tmp_path_factory.mktemp("fuzz") / f"x{suffix}"
    f.write_bytes(magic + body)
    try:
        photo = read_photo(f)
    except InputError as exc:
        assert exc.path == f
    else:
        assert photo.pixels.ndim == 3 and photo.pixels.shape[2] == 3
