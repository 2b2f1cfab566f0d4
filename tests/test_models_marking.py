"""Target marking state machine, driven without a window: clicks, snap, drag, undo, warnings."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.models.marking import (
    TargetMarking,
    circle_from_3_points,
    is_convex,
    rectangle_fit_error,
    signed_area,
    snap_to_corner,
)

W, H = 640, 480
K = np.array([[800.0, 0, W / 2], [0, 800.0, H / 2], [0, 0, 1]])


def _project_board(size_mm, tilt_deg, centre_mm):
    """Image corners 0..3 of a w×h board tilted about its x axis, seen from a camera at origin."""
    w, h = size_mm
    obj = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]])
    # board frame: x right, y up in the image (camera -y), z toward the camera (camera -z)
    t = np.radians(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    base = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])  # board axes in camera coords
    R = base @ Rx
    rvec, _ = cv2.Rodrigues(R)
    img, _ = cv2.projectPoints(obj, rvec, np.asarray(centre_mm, float), K, None)
    return img.reshape(4, 2)


def _photo(quads):
    img = np.full((H, W), 30, np.uint8)
    for q in quads:
        cv2.fillConvexPoly(img, np.round(q * 16).astype(np.int32), 200, cv2.LINE_AA, 4)
    return cv2.GaussianBlur(img, (3, 3), 0.8)


def _target(n_boards=2):
    return {
        "layout": "test",
        "boards": [
            {"id": f"b{i}", "size_mm": [100, 100], "corners_px": None} for i in range(n_boards)
        ],
        "spheres": [{"id": "s0", "diameter_mm": 57.2, "circle_px": None}],
        "gray_cards": [{"id": "g0", "reflectance": 0.18, "size_mm": [50, 50], "corners_px": None}],
    }


def test_geometry_helpers():
    ccw_on_screen = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)  # y down
    assert signed_area(ccw_on_screen) < 0
    assert is_convex(ccw_on_screen)
    assert not is_convex(np.array([[0, 0], [1, 1], [1, 0], [0, 1]], float))  # bow tie
    cx, cy, r = circle_from_3_points((10 + 5, 20), (10, 20 + 5), (10 - 5, 20))
    assert (cx, cy, r) == pytest.approx((10, 20, 5))
    with pytest.raises(ValueError, match="one line"):
        circle_from_3_points((0, 0), (1, 1), (2, 2))
    q = _project_board((100, 100), 40, (0, 0, 900))
    rel, dist, normal = rectangle_fit_error(q, (100, 100), K)
    assert rel < 1e-3 and dist == pytest.approx(900, rel=1e-3)
    assert np.degrees(np.arccos(-normal[2])) == pytest.approx(40, abs=0.1)
    rel, _, _ = rectangle_fit_error(q[[0, 2, 1, 3]], (100, 100), K)  # not a rectangle at all
    assert rel > 0.04


def test_snap_finds_the_true_corner():
    q = _project_board((100, 100), 0, (0, 0, 900))
    gray = _photo([q])
    for cx, cy in q:
        sx, sy = snap_to_corner(gray, cx + 4, cy - 3, radius_px=10)
        assert np.hypot(sx - cx, sy - cy) < 1.0
    # no corner in a flat region: the click is kept
    assert snap_to_corner(gray, 20, 20, 10) == (20.0, 20.0)


def test_snap_keeps_the_click_where_boards_meet():
    # On the virtual rig's photo, clicks at the true corners of all 13 boards: where three
    # boards and the background meet (thin dark gaps between the boards), the strongest corner
    # is the gaps' crossing, up to 2.4 px from each board's own corner; those clicks must stay,
    # and every other corner snap within 1 px of the truth.
    from processing.synth.rig import VirtualRig

    rig = VirtualRig("flat", seed=2, image_size=(900, 600), texture_size=32)
    data, _ = rig.capture(0, fmt="jpeg")
    gray = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    errors = [
        np.hypot(*(np.array(snap_to_corner(gray, x, y)) - (x, y)))
        for board in rig.truth()["boards"]
        for x, y in board["corners_px"]
    ]
    assert len(errors) == 52 and max(errors) < 1.0


def test_click_four_corners_in_order_then_the_next_board():
    qa = _project_board((100, 100), 0, (-80, 0, 900))
    qb = _project_board((100, 100), 30, (80, 0, 900))
    m = TargetMarking(_target(), gray=_photo([qa, qb]), K=K)
    events = []
    m.subscribe(lambda: events.append(1))
    assert m.current.id == "b0"
    for x, y in qa:
        m.click(x + 2, y + 2, snap_px=8)
    got = np.asarray(m.marks(m.element("b0")))
    assert np.abs(got - qa).max() < 1.0
    assert m.current.id == "b1"  # advanced to the next unmarked
    for x, y in qb:
        m.click(x, y)
    assert m.warnings() == []
    assert events
    # undo the last corner, redo it
    m.undo()
    assert m.marks(m.element("b1")) is None and len(m.pending) == 3
    m.redo()
    assert m.marks(m.element("b1")) is not None


def test_warnings_wrong_order_not_convex_and_size():
    q = _project_board((100, 100), 0, (0, 0, 900))
    m = TargetMarking(_target(1), image_size=(W, H), K=K)
    for x, y in q[::-1]:  # clockwise on screen
        m.click(x, y)
    assert [w.code for w in m.warnings()] == ["clockwise"]
    m.clear("b0")
    for i in (0, 2, 1, 3):  # bow tie
        m.click(*q[i])
    assert [w.code for w in m.warnings()] == ["not_convex"]

    # a board 30° from the top board, marked on a 100×40 mm outline seen face-on
    m = TargetMarking(_target(2), image_size=(W, H), K=K, nominal_tilt_deg={"b0": 0, "b1": 30})
    for x, y in _project_board((100, 100), 0, (-80, 0, 900)):
        m.click(x, y)
    for x, y in _project_board((100, 40), 0, (80, 0, 900)):
        m.click(x, y)
    ws = m.warnings()
    assert [w.code for w in ws] == ["size"] and "100×100 mm" in ws[0].message
    assert ws[0].element == "board:b1"
    # the right board at its nominal tilt: no warning
    m.clear("b1")
    for x, y in _project_board((100, 100), 30, (80, 0, 900)):
        m.click(x, y)
    assert m.warnings() == []


def test_drag_a_corner_and_undo_the_drag():
    q = _project_board((100, 100), 0, (0, 0, 900))
    m = TargetMarking(_target(1), image_size=(W, H), K=K)
    for x, y in q:
        m.click(x, y)
    before = m.marks(m.element("b0"))
    m.select("b0")
    m.press(q[2][0] + 1, q[2][1] + 1, grab_px=5)
    m.move(q[2][0] + 20, q[2][1])
    m.release(q[2][0] + 20, q[2][1])
    after = m.marks(m.element("b0"))
    assert after[2][0] == pytest.approx(q[2][0] + 20)
    assert after[0] == before[0]
    m.undo()
    assert m.marks(m.element("b0")) == before


def test_sphere_by_three_rim_clicks_and_by_centre_drag():
    m = TargetMarking(_target(1), image_size=(W, H))
    m.select("s0")
    for a in (0, 100, 220):
        t = np.radians(a)
        m.click(300 + 40 * np.cos(t), 200 + 40 * np.sin(t))
    assert m.marks(m.element("s0")) == pytest.approx([300, 200, 40])
    m.clear("s0")
    m.select("s0")
    m.sphere_mode = "centre"
    m.press(100, 100)
    m.move(120, 100)
    m.release(130, 100)
    assert m.marks(m.element("s0")) == pytest.approx([100, 100, 30])
    m.undo()
    assert m.marks(m.element("s0")) is None


def test_gray_card_quad_and_copy_from_earlier_session():
    q = _project_board((50, 50), 0, (0, 0, 900))
    m = TargetMarking(_target(1), image_size=(W, H), K=K)
    m.select("g0")
    for x, y in q:
        m.click(x, y)
    assert m.warnings() == []
    earlier = m.target
    fresh = TargetMarking(_target(1), image_size=(W, H), K=K)
    copied = fresh.copy_from(earlier)
    assert copied == ["card:g0"]
    assert fresh.marks(fresh.element("g0")) == earlier["gray_cards"][0]["corners_px"]
    fresh.undo()
    assert fresh.marks(fresh.element("g0")) is None
    with pytest.raises(ValueError, match="outside"):
        fresh.click(-50, 10)


def _geometry_with_fits(path, boards):
    """A derived/geometry.json as processing writes it, with these boards' fits."""
    import json

    entries = []
    for bid, fit in boards.items():
        if fit is None:
            entries.append({"id": bid, "ok": False, "problems": ["clicked clockwise"]})
            continue
        entries.append({"id": bid, "ok": True, "R": np.eye(3).tolist(), "t_mm": [0, 0, 500],
                        "size_mm": [100, 100], "fit": fit})  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"settings": {}, "boards": entries, "gray_cards": [],
                                "spheres": []}))  # fmt: skip


def test_board_fit_notes_from_the_last_processing(tmp_path):
    from app.models.marking import board_fit_notes
    from processing.acquire.derived_records import read_board_fits

    geo = tmp_path / "derived" / "geometry.json"
    held = {"held_by_layout": True, "residual_px": [0.2, 0.41, 0.1, 0.3],
            "deviation_mm": 0.31, "deviation_deg": 0.22, "off_layout": ""}  # fmt: skip
    off = {**held, "held_by_layout": False, "residual_px": [0.1, 0.1, 0.1, 0.1],
           "off_layout": "12.0 mm and 6.0° from its place in the layout"}  # fmt: skip
    _geometry_with_fits(geo, {"top": held, "t30p000": off, "t60p000": None, "t30p090": held})
    fits = read_board_fits(geo)
    assert fits["top"].worst_residual_px == pytest.approx(0.41) and fits["top"].held_by_layout
    quad = [[0, 0], [1, 0], [1, 1], [0, 1]]
    saved = {"boards": [{"id": b, "corners_px": quad} for b in fits]}
    now = {"boards": [{"id": b, "corners_px": quad} for b in ("top", "t30p000", "t60p000")]
           + [{"id": "t30p090", "corners_px": [[5, 5], [6, 5], [6, 6], [5, 6]]}]}  # fmt: skip
    notes = board_fit_notes(fits, saved, now)
    assert notes["top"].short == "0.41 px" and not notes["top"].bad
    assert "0.31 mm, 0.22° off its place in the layout (held by it)" in notes["top"].detail
    assert notes["t30p000"].bad and "named off the layout: 12.0 mm" in notes["t30p000"].detail
    assert notes["t60p000"].bad and "clicked clockwise" in notes["t60p000"].detail
    # marked again since: the old residual no longer applies
    assert notes["t30p090"].short == "marks changed" and not notes["t30p090"].bad
    # nothing processed, or a damaged file: no notes, no error
    assert read_board_fits(tmp_path / "missing.json") == {}
    geo.write_text("{not json")
    assert board_fit_notes(read_board_fits(geo), saved, now) == {}


def test_colour_chart_is_an_optional_quad_in_patch_order():
    target = {**_target(1), "color_chart": {"corners_px": None}}
    m = TargetMarking(target, image_size=(W, H), K=K)
    chart = m.element("color_chart")
    assert chart.kind == "chart" and chart in m.elements
    for el in m.elements:  # everything but the chart marked: complete
        m.select(el.key)
        if el.kind == "sphere":
            for x, y in ((300, 200), (340, 240), (300, 280)):
                m.click(x, y)
        elif el.kind != "chart":
            for x, y in _project_board((100, 100), 0, (0, 0, 1500)):
                m.click(x, y)
    assert m.complete and not m.is_marked(chart)
    # dark skin, bluish green, black, white: clockwise on screen, and no warning for it
    m.select("chart:color_chart")
    for x, y in ((100, 300), (220, 300), (220, 380), (100, 380)):
        m.click(x, y)
    assert m.marks(chart) == [[100, 300], [220, 300], [220, 380], [100, 380]]
    assert m.target["color_chart"]["corners_px"][2] == [220, 380]
    assert m.warnings_for(chart) == []
    assert "chart:color_chart" not in m.copy_from(m.target)
