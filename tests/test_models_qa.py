"""Per-shot quality flags on synthetic photos with known faults."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.models.qa import SessionReference, assess, decode_photo, measure_shot
from processing.core.errors import InputError

H, W = 240, 320
BOARD = [[40, 200], [200, 200], [200, 40], [40, 40]]
TARGET = {
    "boards": [{"id": "top", "size_mm": [100, 100], "corners_px": BOARD}],
    "spheres": [{"id": "s0", "diameter_mm": 57.2, "circle_px": [260, 120, 30]}],
    "gray_cards": [
        {
            "id": "g0",
            "reflectance": 0.18,
            "size_mm": [20, 20],
            "corners_px": [[230, 230], [300, 230], [300, 170], [230, 170]],
        }
    ],
}


def _photo(gain=1.0, highlight=True, blur=0.0, seed=0):
    rng = np.random.default_rng(seed)
    img = np.full((H, W, 3), 10, np.float32)
    texture = rng.uniform(60, 180, (160, 160, 1))
    img[40:200, 40:200] = texture * gain
    cv2.circle(img, (260, 120), 30, (40 * gain,) * 3, -1)
    if highlight:
        cv2.circle(img, (250, 110), 3, (255,) * 3, -1)
    img[170:230, 230:300] = 118 * gain  # sRGB 118 ≈ linear 0.18
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    return np.clip(img, 0, 255).astype(np.uint8)


def _reference(n=4):
    ref = SessionReference()
    for k in range(n):
        assess(_photo(seed=k), TARGET, ref)
    return ref


def test_good_shot_has_no_flags_and_reads_highlight_and_card():
    m, flags = assess(_photo(), TARGET, _reference())
    assert flags == {}
    (h,) = m.highlights
    assert (h.x, h.y) == pytest.approx((250, 110), abs=1.0)
    assert m.card_levels["g0"] == pytest.approx(0.18, abs=0.01)


def test_injected_faults_are_flagged():
    ref = _reference()
    assert set(assess(_photo(gain=0.1, highlight=False), TARGET, ref)[1]) == {"misfire"}
    assert "overexposed" in assess(_photo(gain=3.0), TARGET, ref)[1]
    assert "blurred" in assess(_photo(blur=3.0), TARGET, ref)[1]
    assert set(assess(_photo(highlight=False), TARGET, ref)[1]) == {"highlight_missing"}
    # a misfire does not drag the reference down: the next good shot stays unflagged
    assert assess(_photo(seed=9), TARGET, ref)[1] == {}


def test_first_shots_judged_on_absolute_levels():
    _, flags = assess(_photo(gain=0.05, highlight=False), TARGET, SessionReference())
    assert "misfire" in flags
    _, flags = assess(_photo(gain=0.15), TARGET, SessionReference())
    assert set(flags) == {"underexposed"}


def test_decode_and_bad_input():
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(_photo(), cv2.COLOR_RGB2BGR))
    assert ok
    rgb = decode_photo(buf.tobytes())
    assert rgb.shape == (H, W, 3)
    with pytest.raises(InputError, match="shot_7.jpg.*cannot decode"):
        decode_photo(b"not a jpeg", "shot_7.jpg")
    with pytest.raises(ValueError, match="uint8"):
        measure_shot(np.zeros((4, 4, 3), np.float32), None)


def test_an_empty_cut_short_or_unreadable_photo_file_is_an_input_error_naming_it(tmp_path):
    from app.models.qa import decode_photo_file

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(_photo(), cv2.COLOR_RGB2BGR))
    path = tmp_path / "IMG_0001.JPG"
    path.write_bytes(buf.tobytes())
    assert decode_photo_file(path).shape == (H, W, 3)
    # OpenCV asserts on an empty buffer rather than returning None
    with pytest.raises(InputError, match="shot_7.jpg: the photo file is empty"):
        decode_photo(b"", "shot_7.jpg")
    path.write_bytes(b"")
    with pytest.raises(InputError, match=r"IMG_0001\.JPG: the photo file is empty"):
        decode_photo_file(path)
    path.write_bytes(buf.tobytes()[:40])  # the header alone: cut short
    with pytest.raises(InputError, match=r"IMG_0001\.JPG: cannot decode"):
        decode_photo_file(path)
    with pytest.raises(InputError, match=r"IMG_0002\.JPG: cannot read the photo"):
        decode_photo_file(tmp_path / "IMG_0002.JPG")
