"""The lens's vignetting: a flat-field photo fitted to a radial falloff, lensfun profiles."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from processing.acquire import lensprofile
from processing.acquire.flatfield import FlatFieldError, fit_flat_field, vignetting_for
from processing.formats.photos import read_metadata, read_photo
from processing.store.session import Session
from processing.synth.rig import VirtualRig, image_size_for_texture


@pytest.fixture(scope="module")
def rig():
    return VirtualRig("knit", seed=5, image_size=image_size_for_texture(64), texture_size=64,
                      path_shots=4, vignetting=0.2)  # fmt: skip


def test_flat_field_recovers_the_virtual_lens_falloff(rig, tmp_path):
    path = tmp_path / "flat.jpg"
    path.write_bytes(rig.flat_field_photo())  # 8-bit sRGB JPEG, with noise
    prof = fit_flat_field(read_photo(path).pixels, rig.camera.K)
    truth = rig.relative_illumination()
    est = prof.map(rig.camera.K, rig.camera.image_size)
    without = float(np.abs(1 / truth - 1).max())
    with_ff = float(np.abs(est / truth - 1).max())
    assert without > 0.05  # the falloff a typed-in strength of 0 leaves in the corners
    assert with_ff < 0.005
    assert prof.residual < 0.01


def test_a_photo_that_is_not_a_flat_field_is_refused(rig, tmp_path):
    img, _ = rig.render_linear(1)  # the target, not a gray card
    with pytest.raises(FlatFieldError, match="too dark"):
        fit_flat_field(img, rig.camera.K)
    with pytest.raises(FlatFieldError, match="not a flat field"):
        fit_flat_field(np.clip(img * 25, 0, 0.9), rig.camera.K)
    with pytest.raises(FlatFieldError, match="clipped"):
        fit_flat_field(np.ones((200, 300, 3), np.float32), rig.camera.K)


def test_session_flat_field_is_used_and_a_bad_one_is_a_note(rig, tmp_path):
    s = Session.create(tmp_path / "s", camera="sim://", target={}, settings={})
    stored = s.add_flat_field_photo(rig.flat_field_photo(), "flat.jpg")
    assert stored.parent.name == "flatfield" and stored.parent.parent.name == "calibration"
    setting = s.settings["flat_field_photo"]
    assert setting == "calibration/flatfield/flat.jpg"
    assert s.calibration_photos == []  # not taken for a checkerboard
    K, dist, size = rig.camera.K, rig.camera.dist, rig.camera.image_size
    got = vignetting_for(s.path, setting, K, dist, size, 0.0)
    assert got.source == "flat field" and got.map is not None
    assert float(np.abs(got.map / rig.relative_illumination() - 1).max()) < 0.005
    # a flat field that is the target: a note, and the typed strength instead
    bad = s.add_flat_field_photo(rig.capture(1)[0], "not_flat.jpg")
    got = vignetting_for(s.path, f"calibration/flatfield/{bad.name}", K, dist, size, 0.2)
    assert got.source == "strength" and "too dark" in " ".join(got.notes)
    got = vignetting_for(s.path, "calibration/flatfield/missing.jpg", K, dist, size, 0.0)
    assert got.source == "none" and got.map is None and "missing.jpg" in got.notes[0]
    s.close()


def test_lensfun_missing_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "lensfunpy", None)  # import fails as when not installed
    exif = {"make": "Canon", "model": "Canon EOS 5D Mark II",
            "lens_model": "Canon EF 50mm f/1.4 USM", "focal_mm": 50.0}  # fmt: skip
    lens_id = lensprofile.LensId.from_exif(exif, {"f_number": 2.0})
    with pytest.raises(lensprofile.LensProfileUnavailable, match=r"btfcap\[lens\]"):
        lensprofile.lensfun_vignetting(lens_id, (600, 400))
    got = vignetting_for(
        __import__("pathlib").Path("."),
        None,
        np.eye(3),
        np.zeros(5),
        (600, 400),
        0.0,
        exif,
        {"f_number": 2.0},
    )
    assert got.source == "none" and "btfcap[lens]" in got.notes[0]


def test_exif_without_a_lens_says_what_is_missing():
    with pytest.raises(lensprofile.LensProfileUnavailable, match="lens model, focal length"):
        lensprofile.LensId.from_exif({"make": "Canon", "model": "X"}, {"f_number": 4.0})


def test_lensfun_profile_of_a_known_lens_and_an_unknown_one():
    pytest.importorskip("lensfunpy")
    known = lensprofile.LensId("Canon", "Canon EOS 5D Mark II", "Canon EF 50mm f/1.4 USM",
                               50.0, 2.0)  # fmt: skip
    v = lensprofile.lensfun_vignetting(known, (600, 400))
    assert v.shape == (400, 600)
    assert v[200, 300] == pytest.approx(1.0, abs=1e-3)
    # a wide-open fast 50 loses over a stop in the corners; symmetric about the centre
    assert v[0, 0] < 0.6 and v[0, 0] == pytest.approx(v[-1, -1], rel=0.02)
    assert v[200, 0] > v[0, 0]
    unknown = lensprofile.LensId("Canon", "Canon EOS 5D Mark II", "Nonexistent 99mm f/9", 99, 9)
    with pytest.raises(lensprofile.LensProfileUnavailable, match="not in lensfun"):
        lensprofile.lensfun_vignetting(unknown, (600, 400))


def test_exif_names_the_lens_and_focal_length(tmp_path):
    import io

    from PIL import Image

    exif = Image.Exif()
    exif[271], exif[272] = "Canon", "Canon EOS 5D Mark II"
    sub = exif.get_ifd(0x8769)
    sub[42036] = "Canon EF 50mm f/1.4 USM"  # LensModel
    sub[37386] = 50.0  # FocalLength, mm
    sub[33437] = 2.0  # FNumber
    buf = io.BytesIO()
    Image.new("RGB", (64, 48), (120, 120, 120)).save(buf, "JPEG", exif=exif)
    path = tmp_path / "lens.jpg"
    path.write_bytes(buf.getvalue())
    photo = read_photo(path)
    lens_id = lensprofile.LensId.from_exif(photo.exif, photo.exposure)
    assert lens_id == lensprofile.LensId(
        "Canon", "Canon EOS 5D Mark II", "Canon EF 50mm f/1.4 USM", 50.0, 2.0
    )
    meta = read_metadata(path.read_bytes())  # the header alone, as processing reads it
    assert lensprofile.LensId.from_exif(meta["exif"], meta["exposure"]) == lens_id


def test_simulate_command_lays_a_chart_and_takes_a_flat_field(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "s"
    args = ["simulate", "--material", "flat", "--out", str(out), "--shots", "1", "--size", "32",
            "--calibration-photos", "0", "--color-chart", "--flat-field"]  # fmt: skip
    assert main(args) == 0
    with Session.open(out) as s:
        assert s.settings["flat_field_photo"] == "calibration/flatfield/flat_field.jpg"
        assert (out / s.settings["flat_field_photo"]).is_file()
        assert len(s.target["color_chart"]["corners_px"]) == 4
