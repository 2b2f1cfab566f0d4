"""Colour: CIEDE2000 against its published test data, the ColorChecker fit on the virtual rig."""

from __future__ import annotations

import numpy as np
import pytest

from processing.acquire import color as col
from processing.acquire import colorchecker as cc
from processing.core.colorimetry import (
    D65_TO_D50,
    WHITE_D50,
    ciede2000,
    lab_d50_to_rec709,
    rec709_to_lab_d50,
    xyz_to_lab,
)
from processing.synth.colorchecker import CAMERA_RGB_FROM_REC709
from processing.synth.rig import VirtualRig, image_size_for_texture

# Sharma, Wu & Dalal (2005), Table 1: the 34 test pairs (L*, a*, b*) and their ΔE00.
SHARMA_2005 = """
50.0000 2.6772 -79.7751 50.0000 0.0000 -82.7485 2.0425
50.0000 3.1571 -77.2803 50.0000 0.0000 -82.7485 2.8615
50.0000 2.8361 -74.0200 50.0000 0.0000 -82.7485 3.4412
50.0000 -1.3802 -84.2814 50.0000 0.0000 -82.7485 1.0000
50.0000 -1.1848 -84.8006 50.0000 0.0000 -82.7485 1.0000
50.0000 -0.9009 -85.5211 50.0000 0.0000 -82.7485 1.0000
50.0000 0.0000 0.0000 50.0000 -1.0000 2.0000 2.3669
50.0000 -1.0000 2.0000 50.0000 0.0000 0.0000 2.3669
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0009 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0010 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0011 7.2195
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0012 7.2195
50.0000 -0.0010 2.4900 50.0000 0.0009 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0010 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0011 -2.4900 4.7461
50.0000 2.5000 0.0000 50.0000 0.0000 -2.5000 4.3065
50.0000 2.5000 0.0000 73.0000 25.0000 -18.0000 27.1492
50.0000 2.5000 0.0000 61.0000 -5.0000 29.0000 22.8977
50.0000 2.5000 0.0000 56.0000 -27.0000 -3.0000 31.9030
50.0000 2.5000 0.0000 58.0000 24.0000 15.0000 19.4535
50.0000 2.5000 0.0000 50.0000 3.1736 0.5854 1.0000
50.0000 2.5000 0.0000 50.0000 3.2972 0.0000 1.0000
50.0000 2.5000 0.0000 50.0000 1.8634 0.5757 1.0000
50.0000 2.5000 0.0000 50.0000 3.2592 0.3350 1.0000
60.2574 -34.0099 36.2677 60.4626 -34.1751 39.4387 1.2644
63.0109 -31.0961 -5.8663 62.8187 -29.7946 -4.0864 1.2630
61.2901 3.7196 -5.3901 61.4292 2.2480 -4.9620 1.8731
35.0831 -44.1164 3.7933 35.0232 -40.0716 1.5901 1.8645
22.7233 20.0904 -46.6940 23.0331 14.9730 -42.5619 2.0373
36.4612 47.8580 18.3852 36.2715 50.5065 21.2231 1.4146
90.8027 -2.0831 1.4410 91.1528 -1.6435 0.0447 1.4441
90.9257 -0.5406 -0.9208 88.6381 -0.8985 -0.7239 1.5381
6.7747 -0.2908 -2.4247 5.8714 -0.0985 -2.2286 0.6377
2.0776 0.0795 -1.1350 0.9033 -0.0636 -0.5514 0.9082
"""


def test_ciede2000_reproduces_the_published_test_pairs():
    rows = np.array([[float(v) for v in line.split()] for line in SHARMA_2005.strip().splitlines()])
    assert rows.shape == (34, 7)
    got = ciede2000(rows[:, :3], rows[:, 3:6])
    np.testing.assert_allclose(got, rows[:, 6], atol=5e-5)
    # symmetric, as the paper notes
    np.testing.assert_allclose(ciede2000(rows[:, 3:6], rows[:, :3]), rows[:, 6], atol=5e-5)


def test_conversions_match_published_constants():
    # Lindbloom's Bradford D65 -> D50 matrix (brucelindbloom.com, "Chromatic Adaptation").
    lindbloom = np.array(
        [
            [1.0478112, 0.0228866, -0.0501270],
            [0.0295424, 0.9904844, -0.0170491],
            [-0.0092345, 0.0150436, 0.7521316],
        ]
    )
    np.testing.assert_allclose(D65_TO_D50, lindbloom, atol=2e-5)
    # Rec.709 white is the D50 white after adaptation: L* 100, no chroma.
    np.testing.assert_allclose(rec709_to_lab_d50(np.ones(3)), [100, 0, 0], atol=2e-3)
    np.testing.assert_allclose(xyz_to_lab(WHITE_D50 * 0.18), [49.4961, 0, 0], atol=1e-3)
    lab = np.array([[52.0, 30.0, -20.0], [20.0, -5.0, 8.0]])
    np.testing.assert_allclose(rec709_to_lab_d50(lab_d50_to_rec709(lab)), lab, atol=1e-9)


def test_chart_reference_is_the_published_lab():
    # X-Rite's L*a*b* (D50) for the post-2014 chart, as its xyY converts: dark skin, white.
    lab = cc.reference_lab_d50()
    np.testing.assert_allclose(lab[0, 0], 116 * 0.1034 ** (1 / 3) - 16, atol=1e-9)
    assert lab[18, 0] == pytest.approx(116 * 0.9129 ** (1 / 3) - 16)
    assert abs(lab[18, 1]) < 1.5 and abs(lab[18, 2]) < 3.5  # the white is near neutral


@pytest.fixture(scope="module")
def chart_rig():
    size = 64
    rig = VirtualRig(
        "knit", seed=3, image_size=image_size_for_texture(size), texture_size=size,
        color_chart=True, path_shots=30,
    )  # fmt: skip
    shots = []
    for k in range(0, 30, 2):
        img, truth = rig.render_linear(k)
        if not truth["misfire"]:
            shots.append((str(k), img, np.asarray(truth["flash_camera_mm"])))
    return rig, shots


def _inputs(rig, shots, corners):
    """What the pipeline hands the colour stage: the chart on the table plane, the flashes,
    the gray cards' flash colour (here its truth: the camera's response to the flash)."""
    t = rig.truth()
    pc = rig.camera.to_camera(rig.chart.grid_corners)
    normal = np.cross(pc[1] - pc[0], pc[3] - pc[0])
    pts = col.patch_points(corners, np.array(t["K"]), np.array(t["dist"]), pc[0], normal)
    lit = [(sid, img, col.patch_irradiance(pts, normal, f)) for sid, img, f in shots]
    colour = CAMERA_RGB_FROM_REC709 @ rig.flash_rgb
    return lit, colour / colour.mean(), rig.sensor._vignetting3()[..., 0]


@pytest.fixture(scope="module")
def fitted(chart_rig):
    """The chart's correction from its clicks and from the detector."""
    rig, shots = chart_rig
    clicked = rig.clicked_target()["color_chart"]["corners_px"]
    lit, colour, vig = _inputs(rig, shots, clicked)
    return {
        source: col.correct_from_chart(
            shots[0][1], lit, colour, clicked if source == "clicked" else None, vignetting=vig
        )
        for source in ("clicked", "detected")
    }


@pytest.mark.parametrize("source", ["clicked", "detected"])
def test_colour_matrix_brings_the_virtual_chart_to_its_published_values(fitted, source):
    res = fitted[source]
    assert res.found and res.source == source
    assert res.delta_e_before is not None and res.delta_e_after is not None
    # Before: the camera's overlapping channels (the gray cards cannot undo them).
    assert np.median(res.delta_e_before) > 4.0
    assert np.median(res.delta_e_after) <= 2.0
    assert np.median(res.delta_e_after) < 0.25 * np.median(res.delta_e_before)
    # The matrix undoes the camera's mixing (up to the white balance the gray cards did).
    white_balanced = CAMERA_RGB_FROM_REC709 / (CAMERA_RGB_FROM_REC709 @ np.ones(3))[:, None]
    np.testing.assert_allclose(res.matrix @ white_balanced, np.eye(3), atol=0.04)
    d = res.to_dict()
    assert len(d["patches"]) == 24 and d["patches"][0]["name"] == "dark skin"
    back = col.ColorCorrection.from_dict(d)
    np.testing.assert_allclose(back.delta_e_after, res.delta_e_after, atol=1e-4)


def test_chart_clicked_from_another_corner_is_turned(chart_rig):
    rig, shots = chart_rig
    clicked = np.roll(np.array(rig.clicked_target()["color_chart"]["corners_px"]), 1, axis=0)
    lit, colour, vig = _inputs(rig, shots[:4], np.roll(clicked, -1, axis=0))
    res = col.correct_from_chart(shots[0][1], lit, colour, clicked, vignetting=vig)
    assert res.found and res.turned == 1 and "turn" in res.note
    assert np.median(res.delta_e_after) <= 2.0


def test_no_chart_gives_identity_and_a_reason():
    size = 64
    rig = VirtualRig("knit", seed=3, image_size=image_size_for_texture(size), texture_size=size,
                     path_shots=4)  # fmt: skip
    img, _ = rig.render_linear(1)
    res = col.correct_from_chart(img, [("1", img, None)], np.ones(3))
    assert not res.found and res.source == "none"
    np.testing.assert_array_equal(res.matrix, np.eye(3))
    assert "no ColorChecker found" in res.note
    # four clicks on something that is not a chart: the layout check refuses it
    h, w = img.shape[:2]
    quad = [[w * 0.1, h * 0.1], [w * 0.3, h * 0.1], [w * 0.3, h * 0.25], [w * 0.1, h * 0.25]]
    res = col.correct_from_chart(img, [("1", img, None)], np.ones(3), quad)
    assert not res.found and "does not read as a ColorChecker" in res.note
    assert col.apply_color_matrix(img, res.matrix) is not None


def test_manifest_colour_chart_mark_is_checked():
    from processing.core.errors import SessionError
    from processing.store.records import Target

    base = {"layout": "x", "boards": [], "spheres": [], "gray_cards": []}
    t = Target.read({**base, "color_chart": {"corners_px": [[0, 0], [60, 0], [60, 40], [0, 40]]}})
    assert t.color_chart is not None and t.color_chart.corners_px[2] == (60.0, 40.0)
    assert Target.read(base).color_chart is None
    with pytest.raises(SessionError, match=r"target.color_chart.corners_px"):
        Target.read({**base, "color_chart": {"corners_px": [[0, 0], [1, 1]]}})


def test_report_lists_every_patch_and_says_when_there_is_no_chart(fitted):
    from processing.outputs.export_report import _colour_rows

    d = fitted["clicked"].to_dict()
    lens = {"source": "flat field", "notes": [], "corner_relative_illumination": 0.93}
    html = _colour_rows(d, lens)
    assert all(name in html for name in cc.PATCH_NAMES)
    after = f"{np.median([p['delta_e2000_after'] for p in d['patches']]):.2f}"
    assert f"<b>{after}</b> after" in html and "flat-field photo" in html and "93 %" in html
    none = col.ColorCorrection.identity("no ColorChecker found in the marking photo").to_dict()
    html = _colour_rows(none, {"source": "none", "notes": ["lens x is not in lensfun"]})
    assert "No colour correction: no ColorChecker found" in html and "not in lensfun" in html
