"""The main window: pages, shortcuts, settings, sessions, camera, Fire, closing mid-capture."""

from __future__ import annotations

import numpy as np
import pytest
from gui_helpers import SIM, leaked_widgets
from PySide6.QtCore import QSettings, Qt
from PySide6.QtWidgets import QWidget

from app.gui import theme
from app.gui.main_window import STEPS

pytestmark = pytest.mark.gui


def _connect(qtbot, w, uri=SIM):
    w.setup_page.set_uri(uri)
    with qtbot.waitSignal(w.setup_page.connected, timeout=20000):
        w.setup_page.connect_button.click()


def test_leak_check_sees_a_stray_widget(qapp):
    before = set(qapp.topLevelWidgets())
    stray = QWidget()
    stray.show()
    assert stray in leaked_widgets(qapp, before)
    stray.close()
    stray.deleteLater()
    assert leaked_widgets(qapp, before) == []


def test_pages_sidebar_and_shortcuts(qtbot, make_window):
    w = make_window()
    assert [w.sidebar.item(i).text().split()[1] for i in range(w.sidebar.count())] == list(STEPS)
    assert w.stack.currentWidget() is w.setup_page
    qtbot.keyClick(w, Qt.Key.Key_4, Qt.KeyboardModifier.ControlModifier)
    assert w.stack.currentWidget() is w.capture_page
    w.go_to(5)
    assert w.stack.currentWidget() is w.process_page
    assert w.session_status.text() == "No session open"
    assert "not connected" in w.camera_status.text()
    # nothing to fire without a session and a camera
    assert not w.capture_page.fire_button.isEnabled()


def test_new_session_is_remembered_with_the_camera(qtbot, make_window, tmp_path):
    w = make_window()
    path = tmp_path / "s1"
    assert w.create_session(str(path))
    assert (path / "session.json").is_file()
    assert "s1" in w.session_status.text()
    _connect(qtbot, w)
    assert "connected" in w.camera_status.text()
    w.close()
    s = QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)
    assert s.value("recent_sessions") in ([str(path)], str(path))
    w2 = make_window()
    assert w2.recent_sessions() == [str(path)]
    assert w2.setup_page.camera_combo.currentText() == SIM
    assert [a.text() for a in w2.recent_menu.actions()] == [str(path)]
    assert w2.open_session(str(path))
    assert w2.state.session.path == path


def test_open_a_folder_that_is_no_session_says_so(make_window, tmp_path):
    w = make_window()
    assert not w.open_session(str(tmp_path / "nothing"))
    assert w.setup_page.banner.kind == "error"
    assert "nothing" in w.setup_page.banner.text()


def test_bad_camera_uri_is_reported(qtbot, make_window, tmp_path):
    w = make_window()
    w.setup_page.set_uri("nosuch://x")
    with qtbot.waitSignal(w.setup_page.connect_button.clicked, timeout=1000):
        w.setup_page.connect_button.click()
    qtbot.waitUntil(lambda: w.setup_page.banner.kind == "error", timeout=10000)
    assert "nosuch" in w.setup_page.banner.text()
    assert not w.state.camera.connected


def test_test_shot_then_space_bar_fires_on_the_capture_page(qtbot, make_window, tmp_path):
    w = make_window()
    w.create_session(str(tmp_path / "s"))
    _connect(qtbot, w)
    with qtbot.waitSignal(w.setup_page.test_shot_taken, timeout=20000):
        w.setup_page.test_button.click()
    assert w.setup_page.photo.image is not None
    assert w.state.reference_photo.is_file()  # kept for marking, not stored as a shot
    assert len(w.state.session.shots) == 0
    # space does nothing on other pages
    qtbot.keyClick(w, Qt.Key.Key_Space)
    assert not w.state.capture.running
    w.go_to(3)
    with qtbot.waitSignal(w.capture_page.run_finished, timeout=20000) as blocker:
        qtbot.keyClick(w, Qt.Key.Key_Space)
    assert blocker.args[0].stored == 1
    assert len(w.state.session.shots) == 1
    qtbot.waitUntil(lambda: w.shots_status.text().startswith("Shots: 1"), timeout=5000)
    assert w.capture_page.shot_list.count() == 1
    # delete: the file stays, the shot is rejected
    w.capture_page.shot_list.setCurrentRow(0)
    w.capture_page.delete_button.click()
    shot = w.state.session.shots[0]
    assert shot.rejected and shot.path.is_file()
    assert w.capture_page.shot_list.item(0).text().endswith("deleted")


def test_closing_mid_capture_asks_then_stops_cleanly(qtbot, make_window, tmp_path):
    w = make_window()
    w.create_session(str(tmp_path / "s"))
    _connect(qtbot, w)
    with qtbot.waitSignal(w.capture_page.prepared, timeout=10000):
        w.go_to(3)
    w.capture_page.series_count.setValue(50)
    w.capture_page.series_interval.setValue(0.3)
    w.capture_page.series_button.click()
    qtbot.waitUntil(lambda: len(w.state.capture.results) >= 1, timeout=20000)
    with qtbot.waitSignal(w.capture_page.run_finished, timeout=20000) as blocker:
        assert not w.close()  # refused while the run stops
    assert w.asked == ["A capture is running"]
    report = blocker.args[0]
    assert report.stopped.value == "cancelled"
    qtbot.waitUntil(lambda: not w.isVisible(), timeout=5000)
    # every shot reported is stored, and nothing else
    from processing.store.session import Session

    s = Session.open(tmp_path / "s", readonly=True)
    try:
        assert len(s.shots) == report.stored >= 1
        assert all(x.path.is_file() for x in s.shots)
    finally:
        s.close()


def test_palettes_dark_and_light(qapp):
    theme.apply(qapp, dark=True)
    dark = qapp.palette().window().color().lightness()
    theme.apply(qapp, dark=False)
    light = qapp.palette().window().color().lightness()
    assert dark < 80 < 200 < light
    assert theme.colors()["text"].lightness() < 80


def test_mark_with_the_mouse_then_copy_marks_into_a_new_session(qtbot, make_window, tmp_path):
    """Mouse clicks on the photo view reach the marking model in image pixels; marks saved in
    one session are copied into the next one with the same rig."""
    from PySide6.QtCore import QPoint

    w = make_window()
    w.create_session(str(tmp_path / "first"))
    _connect(qtbot, w)
    with qtbot.waitSignal(w.setup_page.test_shot_taken, timeout=20000):
        w.setup_page.test_button.click()
    w.go_to(2)
    page = w.target_page
    with qtbot.waitSignal(page.loaded, timeout=20000):
        page.load_button.click()
    m = w.state.marking
    assert m.current.id == "top"
    view = page.view
    # clicked counter-clockwise on screen: (x, y) with y down → 0 bottom-left ... 3 top-left
    targets = [(300.5, 240.5), (380.5, 240.5), (380.5, 160.5), (300.5, 160.5)]
    for x, y in targets:
        p = view.to_widget(x, y)
        qtbot.mouseClick(view, Qt.MouseButton.LeftButton, pos=QPoint(round(p.x()), round(p.y())))
    got = np.asarray(m.marks(m.element("top")))
    tol = 1.0 / view.scale()  # a click lands on a whole screen pixel
    assert np.abs(got - np.asarray(targets)).max() <= tol + 1e-6
    assert m.current.id != "top"  # moved on to the next board
    qtbot.keyClick(w, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)  # undo
    assert m.marks(m.element("top")) is None and len(m.pending) == 3
    qtbot.keyClick(
        w, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.ShiftModifier
    )
    assert m.marks(m.element("top")) is not None
    page.save_button.click()
    saved = w.state.session.target["boards"][0]["corners_px"]
    # after processing, each board's residual from the whole-target fit beside it in the list
    import json
    from pathlib import Path

    from app.models.app_state import AppEvent

    fit = {"held_by_layout": True, "residual_px": [0.2, 2.61, 0.1, 0.3], "deviation_mm": 0.3,
           "deviation_deg": 0.2, "off_layout": ""}  # fmt: skip
    top = {"id": "top", "ok": True, "R": np.eye(3).tolist(), "t_mm": [0, 0, 500],
           "size_mm": [100, 100], "fit": fit}  # fmt: skip
    geo = Path(w.state.session.derived_dir) / "geometry.json"
    geo.parent.mkdir(parents=True, exist_ok=True)
    geo.write_text(json.dumps({"settings": {}, "boards": [top], "gray_cards": [], "spheres": []}))
    w.state.events.emit(AppEvent.PROCESSED, None)
    qtbot.waitUntil(lambda: "2.61 px" in page.warnings.text(), timeout=5000)
    item = next(
        page.elements.item(i) for i in range(page.elements.count())
        if "board top" in page.elements.item(i).text()
    )  # fmt: skip
    assert item.text().endswith("2.61 px") and "worst corner 2.61 px" in item.toolTip()
    assert "board top: last processing: worst corner 2.61 px" in page.warnings.text()

    # a second session: copy the marks of the first
    w.create_session(str(tmp_path / "second"))
    with qtbot.waitSignal(w.setup_page.test_shot_taken, timeout=20000):
        w.setup_page.test_button.click()
    w.go_to(2)
    with qtbot.waitSignal(page.loaded, timeout=20000):
        page.load_button.click()
    page.copy_from_session(str(tmp_path / "first"))
    m2 = w.state.marking
    assert m2 is not m
    assert m2.marks(m2.element("top")) == saved
    assert page.banner.kind == "ok"


def test_gui_command_line(capsys):
    from app.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["gui", "--help"])
    assert exc.value.code == 0
    assert "--camera" in capsys.readouterr().out
