"""Qt-free application state: pace and time estimate, deleting a shot, levelling the top board."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from app.models.app_state import (
    AppEvent,
    AppState,
    Events,
    level_top_board,
    load_layout,
    nominal_tilts,
    pace_s,
    target_from_layout,
)
from processing.core.directions import to_vector


def test_pace_ignores_breaks_and_needs_two_gaps():
    assert pace_s([0.0, 10.0]) is None
    assert pace_s([0.0, 10.0, 22.0, 30.0]) == pytest.approx(10.0)
    # a 20-minute coffee break does not make the estimate 20 minutes a shot
    assert pace_s([0.0, 8.0, 16.0, 1216.0, 1224.0]) == pytest.approx(8.0)


def test_events_deliver_and_unsubscribe():
    ev = Events()
    got = []
    unsub = ev.subscribe(AppEvent.SHOT, got.append)
    ev.emit(AppEvent.SHOT, 1)
    ev.emit(AppEvent.SESSION, 2)
    ev.emit("shot", 3)  # the value names the same event
    unsub()
    ev.emit(AppEvent.SHOT, 4)
    assert got == [1, 3]


def test_a_misspelt_event_is_refused_where_it_is_written():
    ev = Events()
    with pytest.raises(ValueError, match="shots"):
        ev.subscribe("shots", print)
    with pytest.raises(ValueError, match="procesed"):
        ev.emit("procesed", None)


def test_layout_gives_an_unmarked_target_and_tilts():
    layout = load_layout()
    target = target_from_layout(layout)
    assert len(target["boards"]) == 13 and target["boards"][0]["corners_px"] is None
    tilts = nominal_tilts(layout)
    assert sorted(set(tilts.values())) == [0.0, 30.0, 60.0]


def test_counters_delete_and_time_left(tmp_path):
    state = AppState()
    s = state.new_session(tmp_path / "s")
    cap = state.capture
    cap.target_count = 10
    ok, jpg = cv2.imencode(".jpg", np.full((40, 60, 3), 128, np.uint8))
    for k in range(4):
        shot = s.add_shot(jpg.tobytes(), f"IMG_{k}.JPG")
        rec = SimpleNamespace(shot_id=shot.id, path=str(shot.path), flags={}, estimate={})
        if k == 2:
            rec.flags = {"blurred": "sharpness 20%"}
        cap.on_run_event(SimpleNamespace(kind="shot", shot=rec))
    cap._times = [0.0, 6.0, 12.0, 18.0]
    c = cap.counters()
    assert (c["stored"], c["flagged"], c["left"]) == (4, 1, 6)
    assert c["eta_s"] == pytest.approx(36.0)
    cap.delete_shot("000001")
    assert s.shot("000001").rejected and s.shot("000001").path.is_file()
    assert cap.counters()["stored"] == 3 and cap.counters()["rejected"] == 1
    state.close_session()


def _pose(normal, t=(0, 0, 900.0)):
    z = np.asarray(normal, float) / np.linalg.norm(normal)
    x = np.cross([0, 1.0, 0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return SimpleNamespace(R=R, t=np.asarray(t, float))


def test_the_top_board_is_levelled_on_the_rings_only_when_it_disagrees():
    up = np.array([0, 0, -1.0])  # toward the camera
    tilts = {"top": 0.0}
    poses = {}
    for i, phi in enumerate((0, 90, 180, 270)):
        # a 30° board leaning toward phi, in camera coordinates (z away from the camera)
        n = to_vector(30, phi) * [1, 1, -1]
        poses[f"r{i}"] = _pose(n)
        tilts[f"r{i}"] = 30.0
    poses["top"] = _pose(to_vector(8, 45) * [1, 1, -1])  # 8° off: a badly conditioned pose
    R = level_top_board(poses, "top", tilts)
    assert np.degrees(np.arccos(R[:, 2] @ up)) == pytest.approx(0, abs=1e-6)
    # the in-plane rotation is kept: x stays close to what it was
    assert R[:, 0] @ poses["top"].R[:, 0] > 0.98
    poses["top"] = _pose(to_vector(2, 45) * [1, 1, -1])  # within 4°: trusted as it is
    np.testing.assert_allclose(level_top_board(poses, "top", tilts), poses["top"].R)
    del poses["r3"]  # a ring not fully placed: nothing to level on
    poses["top"] = _pose(to_vector(8, 45) * [1, 1, -1])
    np.testing.assert_allclose(level_top_board(poses, "top", tilts), poses["top"].R)


def test_the_capture_page_reads_the_marks_through_the_target_record(tmp_path):
    from processing.core.errors import SessionError

    state = AppState()
    s = state.new_session(tmp_path / "s")
    s.set_calibration({"K": [[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]], "dist": [0] * 5,
                       "image_size": [640, 480]})  # fmt: skip
    corners = [[200, 150], [440, 150], [440, 330], [200, 330]]
    # marked, but its diameter never given: the record names the field (not a KeyError)
    s.set_target({"boards": [{"id": "top", "size_mm": [100, 100], "corners_px": corners}],
                  "spheres": [{"id": "s0", "circle_px": [100, 100, 20]}]})  # fmt: skip
    with pytest.raises(SessionError, match=r"session\.json: target\.spheres\[0\]\.diameter_mm"):
        state.capture.prepare()
    state.close_session()


def test_prepare_leaves_out_a_stored_photo_that_cannot_be_read(tmp_path):
    """A shot damaged on disk since it was stored (emptied, cut short, replaced) is left out of
    the coverage plot and named; the other shots are still estimated and the file is kept."""
    state = AppState()
    s = state.new_session(tmp_path / "s")
    s.set_calibration({"K": [[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]], "dist": [0] * 5,
                       "image_size": [640, 480]})  # fmt: skip
    corners = [[200, 330], [440, 330], [440, 150], [200, 150]]
    s.set_target({"boards": [{"id": "top", "size_mm": [100, 100], "corners_px": corners}]})
    ok, jpg = cv2.imencode(".jpg", np.full((480, 640, 3), 90, np.uint8))
    shots = [s.add_shot(jpg.tobytes(), f"IMG_{k}.JPG") for k in range(3)]
    shots[1].path.write_bytes(b"")
    shots[2].path.write_bytes(b"not a photo")
    cap = state.capture
    assert cap.prepare() == []
    assert set(cap.results) == {sh.id for sh in shots}
    assert len(cap.unreadable) == 2
    assert f"{shots[1].path}: the photo file is empty" in cap.unreadable[0]
    assert str(shots[2].path) in cap.unreadable[1]
    assert "light_estimate" in cap.results[shots[1].id].flags
    assert "light_estimate" not in cap.results[shots[0].id].flags
    assert all(sh.path.is_file() for sh in shots)
    state.close_session()


@pytest.mark.parametrize(
    ("layout", "field"),
    [
        ([], "a layout must be a JSON object"),
        ({"name": "x"}, "the layout has no boards"),
        ({"boards": "many"}, "boards must be a list"),
        ({"boards": [1]}, r"boards\[0\] must be an object"),
        ({"boards": [{"id": "top"}]}, r"boards\[0\]\.size_mm"),
        ({"boards": [{"id": "top", "size_mm": [80, -1]}]}, r"boards\[0\]\.size_mm"),
        ({"boards": [{"id": "top", "size_mm": [80, 80], "tilt_deg": "steep"}]},
         r"boards\[0\]\.tilt_deg"),
        ({"boards": [{"id": "top", "size_mm": [80, 80], "view_deg": []}]},
         r"boards\[0\]\.view_deg"),
        ({"boards": [], "spheres": [{"id": "s0"}]}, r"spheres\[0\]\.diameter_mm"),
        ({"boards": [], "gray_cards": [{"id": "g0", "size_mm": [5, 5], "reflectance": 2}]},
         r"gray_cards\[0\]\.reflectance"),
    ],
)  # fmt: skip
def test_a_layout_of_the_wrong_shape_is_an_input_error_naming_the_file_and_field(layout, field):
    from app.models.app_state import check_layout
    from processing.core.errors import InputError

    with pytest.raises(InputError, match=f"pyramid13.json: {field}"):
        check_layout(layout, "layouts/pyramid13.json")


def test_marking_without_a_target_names_a_damaged_layout(tmp_path, monkeypatch):
    import app.models.app_state as app_state
    from processing.core.errors import InputError

    # a layout file whose boards lack their sizes: said as such, not a KeyError
    broken = {"boards": [{"id": "top"}]}
    monkeypatch.setattr(app_state, "read_layout", lambda name="pyramid13": broken)
    state = AppState()
    s = state.new_session(tmp_path / "s")  # made without a target to mark
    assert s.target is None
    ok, jpg = cv2.imencode(".jpg", np.full((40, 60, 3), 128, np.uint8))
    s.add_shot(jpg.tobytes(), "IMG_0.JPG")
    with pytest.raises(InputError, match=r"pyramid13\.json: boards\[0\]\.size_mm"):
        state.start_marking()
    state.close_session()


def test_a_target_that_names_a_layout_file_gets_that_layout(tmp_path):
    # as processing reads a target's layout (a shipped name or a file): a rig of one's own
    import json

    from app.models.app_state import load_layout as app_layout
    from processing.acquire.layout import load_layout as processing_layout

    own = app_layout("pyramid13")
    own["boards"] = own["boards"][:5]
    own["name"] = "five boards"
    path = tmp_path / "my_rig.json"
    path.write_text(json.dumps(own))
    assert app_layout(str(path)) == processing_layout(str(path)) == own
    state = AppState()
    s = state.new_session(tmp_path / "s")
    s.set_target({**(s.target or {}), "layout": str(path), "boards": []})
    state.close_session()
    state.open_session(tmp_path / "s")
    assert [b["id"] for b in state.layout["boards"]] == [b["id"] for b in own["boards"]]
    state.close_session()
