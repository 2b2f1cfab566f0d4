"""Damaged inputs in the window, offscreen: each is said on the page that meets it, naming the
file and the problem, never as an internal error or an exception in a slot; the shots stay."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.gui

K = [[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]]
TOP = [[200, 330], [440, 330], [440, 150], [200, 150]]


def _jpeg() -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((480, 640, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


def test_a_worker_says_a_disk_error_as_the_file_and_the_problem(qtbot):
    from app.gui.workers import Worker

    def job():
        raise PermissionError(13, "Permission denied", "/data/session/derived/measured.npz")

    w = Worker(job)
    with qtbot.waitSignal(w.errored, timeout=10000) as sig:
        w.start()
    assert sig.args == ["/data/session/derived/measured.npz: Permission denied"]
    qtbot.waitUntil(lambda: not w.is_running, timeout=5000)


def test_the_capture_page_goes_on_without_a_stored_shot_that_cannot_be_read(
    qtbot, make_window, tmp_path
):
    w = make_window()
    with qtbot.waitSignal(w.capture_page.prepared, timeout=20000):  # the new session's
        assert w.create_session(str(tmp_path / "s"))
    s = w.state.session
    s.set_calibration({"K": K, "dist": [0] * 5, "image_size": [640, 480]})
    s.set_target({"boards": [{"id": "top", "size_mm": [100, 100], "corners_px": TOP}]})
    shots = [s.add_shot(_jpeg(), f"IMG_{k}.JPG") for k in range(3)]
    shots[1].path.write_bytes(b"")  # emptied on disk since it was stored
    with qtbot.waitSignal(w.capture_page.prepared, timeout=20000) as ready:
        w.go_to(3)
    assert ready.args == [[]]
    banner = w.capture_page.banner
    assert banner.kind == "warn", banner.text()
    assert f"{shots[1].path}: the photo file is empty" in banner.text()
    assert w.capture_page.shot_list.count() == 3
    assert all(sh.path.is_file() for sh in shots)


def test_the_target_page_names_a_layout_of_the_wrong_shape(qtbot, make_window, tmp_path,
                                                           monkeypatch):  # fmt: skip
    import app.models.app_state as app_state

    broken = {"boards": [{"id": "top", "size_mm": "80 mm"}]}
    monkeypatch.setattr(app_state, "read_layout", lambda name="pyramid13": broken)
    w = make_window()
    assert w.create_session(str(tmp_path / "s"))
    assert w.state.session.target is None  # nothing to mark from that layout
    w.state.keep_reference_photo(_jpeg(), "IMG_0.JPG")
    w.go_to(2)
    page = w.target_page
    page.load_button.click()
    qtbot.waitUntil(lambda: page.load_button.isEnabled(), timeout=20000)
    assert page.banner.kind == "error"
    assert "pyramid13.json: boards[0].size_mm must be [width, height]" in page.banner.text()
    assert w.state.marking is None
