"""The fast OpenEXR writer, read back by two independent decoders.

The OpenEXR library (the format's reference implementation) and OpenCV's own EXR decoder must
both read every file bit for bit as numpy's rounding of the image to half floats.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from processing.formats.exr import HALF_MAX, encode_half_rgb

SHAPES = [(1, 1), (5, 7), (15, 4), (16, 16), (17, 33), (40, 3), (512, 512)]


def _image(shape, seed):
    """Signed values over many magnitudes: subnormal halves, ties, beyond the half range."""
    rng = np.random.default_rng(seed)
    scale = rng.choice([1e-7, 1e-5, 1e-3, 1.0, 1e3, 1e5], size=(*shape, 3))
    img = (rng.standard_normal((*shape, 3)) * scale).astype(np.float32)
    img.flat[:4] = [0.0, -0.0, 1.0 + 2.0**-11, 2.0**-24]  # a tie to even, the smallest half
    return img


def _reference(img):
    return np.clip(img, -HALF_MAX, HALF_MAX).astype(np.float16)


def _read_openexr(data):
    f = OpenEXR.File(io.BytesIO(data))
    ch = f.channels()
    px = ch["RGB"].pixels if "RGB" in ch else np.dstack([ch[c].pixels for c in "RGB"])
    return f.header(), px


@pytest.mark.parametrize("shape", SHAPES)
def test_openexr_reads_the_file_bit_for_bit(shape):
    img = _image(shape, seed=shape[0] * 100 + shape[1])
    header, px = _read_openexr(encode_half_rgb(img))
    assert header["compression"] == OpenEXR.ZIP_COMPRESSION
    assert px.dtype == np.float16 and px.shape == (*shape, 3)
    np.testing.assert_array_equal(px.view(np.uint16), _reference(img).view(np.uint16))


def test_incompressible_blocks_are_stored_raw_and_read_back():
    # random bit patterns (finite halves) do not deflate: the format's stored-block path
    rng = np.random.default_rng(3)
    bits = rng.integers(0, 0x7BFF, size=(48, 64, 3), dtype=np.uint16)
    bits |= rng.integers(0, 2, size=bits.shape, dtype=np.uint16) << 15
    img = bits.view(np.float16).astype(np.float32)
    data = encode_half_rgb(img)
    assert len(data) > img.size * 2  # every block stored as it is
    _, px = _read_openexr(data)
    np.testing.assert_array_equal(px.view(np.uint16), bits)


def test_smooth_content_compresses_like_the_library():
    # the library's own ZIP writer on the same pixels: same format, a comparable size
    yy, xx = np.mgrid[0:256, 0:256].astype(np.float32)
    img = np.dstack([np.sin(xx / 17.0) + 1.5, np.cos(yy / 23.0) + 1.5, (xx + yy) / 512.0])
    ours = encode_half_rgb(img)
    buf = io.BytesIO()
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": _reference(img)}).write(buf)
    assert len(ours) < 1.3 * len(buf.getvalue())
    assert len(ours) < 0.5 * img.size * 2


def test_equal_pixels_give_equal_bytes():
    img = _image((33, 20), seed=5)
    assert encode_half_rgb(img) == encode_half_rgb(img.copy())


def test_not_an_rgb_image_is_refused():
    with pytest.raises(ValueError, match="H, W, 3"):
        encode_half_rgb(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match="H, W, 3"):
        encode_half_rgb(np.zeros((0, 4, 3), np.float32))


_OPENCV_READER = """
import sys
import cv2
import numpy as np
data = np.frombuffer(sys.stdin.buffer.read(), np.uint8)
img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
sys.stdout.buffer.write(np.ascontiguousarray(img[:, :, ::-1], np.float32).tobytes())
"""


@pytest.mark.parametrize("shape", [(17, 33), (512, 512)])
def test_opencv_reads_the_file_bit_for_bit(shape):
    # OpenCV bundles its own OpenEXR decoder; it must be enabled before cv2 is first used
    img = _image(shape, seed=7)
    env = {**os.environ, "OPENCV_IO_ENABLE_OPENEXR": "1"}
    out = subprocess.run(
        [sys.executable, "-c", _OPENCV_READER],
        input=encode_half_rgb(img),
        capture_output=True,
        env=env,
        check=True,
        timeout=60,
    ).stdout
    got = np.frombuffer(out, np.float32).reshape(*shape, 3)
    np.testing.assert_array_equal(got, _reference(img).astype(np.float32))


def test_a_half_float_image_is_written_as_it_is():
    # the GPU path rounds on the device and hands over halves: the same file as from float32
    img = _image((21, 18), seed=9)
    assert encode_half_rgb(_reference(img)) == encode_half_rgb(img)


_ENCODE_DIGESTS = """
import hashlib
import sys
import numpy as np
from processing.formats.exr import encode_half_rgb
for seed in range(int(sys.argv[1])):
    rng = np.random.default_rng(seed)  # a 1/f texture: deflate finds matches of every length
    spec = np.fft.rfft2(rng.standard_normal((3, 512, 512)))
    f = np.hypot(np.fft.rfftfreq(512)[None, :], np.fft.fftfreq(512)[:, None])
    spec /= 1.0 + (f / 0.1) ** 1.5
    img = np.exp(np.moveaxis(np.fft.irfft2(spec, s=(512, 512)), 0, -1) * 40.0).astype(np.float32)
    print(hashlib.sha256(encode_half_rgb(img)).hexdigest())
"""


def test_the_same_pixels_give_the_same_bytes_in_every_process():
    # a BTF's files are the same whatever worker wrote them: encoded in two fresh processes
    # (one with the allocator filling new memory with other bytes: the deflate keeps state
    # in a buffer it allocates) and here after other encodes, the bytes agree
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    digests = []
    for perturb in ("", "165"):
        env = {**os.environ, "PYTHONPATH": root, "MALLOC_PERTURB_": perturb}
        out = subprocess.run(
            [sys.executable, "-c", _ENCODE_DIGESTS, "4"], capture_output=True, env=env,
            check=True, timeout=120, text=True, cwd=root,
        ).stdout.split()  # fmt: skip
        digests.append(out)
    for k in range(4):  # other images first: the deflate's buffers are reused, dirty
        encode_half_rgb(_image((64 + 16 * k, 512), seed=k))
    here = io.StringIO()
    sys_argv, sys.argv = sys.argv, ["-c", "4"]
    try:
        with contextlib.redirect_stdout(here):
            exec(_ENCODE_DIGESTS, {})
    finally:
        sys.argv = sys_argv
    assert len(digests[0]) == 4 and digests[0] == digests[1] == here.getvalue().split()


@pytest.mark.parametrize("noise", [0.0, 1e-4, 0.05])
def test_noisy_low_bytes_are_stored_the_rest_deflated_and_all_read_back(noise):
    # a smooth image whose halves' last mantissa bits carry noise (a texture, a photo): their
    # bytes go into the zlib stream as stored blocks, the high bytes deflated after them; a
    # noiseless one deflates whole. Both read back bit for bit, and the noisy file is smaller
    # than one deflated whole (plain zlib, level 6, the same prediction)
    import zlib

    from processing.formats import exr

    rng = np.random.default_rng(11)
    y, x = np.mgrid[0:64, 0:96] / 64.0
    img = (0.3 + 0.2 * np.sin(6 * x)[..., None] * np.array([1.0, 0.8, 0.6]))
    img = (img * (1.0 + noise * rng.standard_normal(img.shape))).astype(np.float32)
    data = encode_half_rgb(img)
    _, px = _read_openexr(data)
    np.testing.assert_array_equal(px.view(np.uint16), _reference(img).view(np.uint16))
    half = _reference(img).view(np.uint16)
    planar = np.ascontiguousarray(half[:, :, ::-1].transpose(0, 2, 1)).view(np.uint8)
    pre = exr._predicted(planar.reshape(64 // 16, -1))
    stored = exr._noisy_low_bytes(pre)
    assert stored.all() == (noise >= 0.05) and stored.any() == (noise >= 0.05)
    whole = sum(len(zlib.compress(row.tobytes(), 6)) for row in pre)
    assert len(data) < whole + 2048  # the header and offsets: under 2 kB here
