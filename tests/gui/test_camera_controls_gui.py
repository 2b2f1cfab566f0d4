"""The camera's controls in the window: the settings panel (ISO changed and read back, a value
the camera refuses), live view on the Setup and Target pages (frames, 100 %, focus peaking, the
marks over it, a camera that drops mid-preview) and the exposure lock live on the Capture page."""

from __future__ import annotations

import pytest
from gui_helpers import SIM

from rig.controls import SettingRefused

pytestmark = pytest.mark.gui


def _connect(qtbot, w, uri=SIM):
    w.setup_page.set_uri(uri)
    panel = w.setup_page.settings_panel
    with qtbot.waitSignal(panel.read_back, timeout=30000):  # connected, then read
        w.setup_page.connect_button.click()
    return panel


def _choose(panel, name, value):
    """What picking ``value`` in the setting's list does."""
    combo = panel.combos[name]
    i = combo.findText(value)
    assert i >= 0, f"{value} is not offered"
    combo.setCurrentIndex(i)
    combo.activated.emit(i)


def test_settings_panel_changes_iso_and_reads_it_back(qtbot, make_window):
    w = make_window()
    panel = _connect(qtbot, w)
    iso = panel.combos["iso"]
    assert iso.isEnabled() and iso.currentText() == "100"
    assert [iso.itemText(i) for i in range(iso.count())] == [
        "100", "200", "400", "800", "1600", "3200",
    ]  # fmt: skip
    assert not panel.combos["imageformat"].isEnabled()  # the virtual camera writes JPEG only
    assert "battery 100 %" in panel.state_label.text()
    with qtbot.waitSignal(panel.read_back, timeout=10000) as got:
        _choose(panel, "iso", "400")
    assert got.args[0]["iso"] == "400" and iso.currentText() == "400"
    assert w.state.camera.camera.settings()["iso"].value == "400"  # the camera's own value


def test_a_value_the_camera_refuses_snaps_back_with_a_message(qtbot, make_window, monkeypatch):
    w = make_window()
    panel = _connect(qtbot, w)
    cam = w.state.camera.camera

    def refuse(name, value):
        raise SettingRefused(f"{cam.uri}: the camera refused {name}={value} (mode dial)")

    monkeypatch.setattr(cam, "set_setting", refuse)
    with qtbot.waitSignal(panel.read_back, timeout=10000):  # the re-read after the error
        _choose(panel, "aperture", "f/4")
    assert panel.combos["aperture"].currentText() == "f/8"
    page = w.setup_page
    assert page.banner.kind == "error" and "refused aperture=f/4" in page.banner.text()


def test_live_view_frames_zoom_peaking_and_a_camera_that_drops(qtbot, make_window):
    w = make_window()
    _connect(qtbot, w)
    live = w.setup_page.live
    assert w.setup_page.tabs.currentWidget() is live
    with qtbot.waitSignal(live.frame_shown, timeout=20000):
        live.start_button.click()
    for _ in range(3):  # a stream, not one picture
        with qtbot.waitSignal(live.frame_shown, timeout=5000):
            pass
    assert live.last_frame.size == (640, 427)  # 900x600 shown 640 wide
    assert "frames/s" in live.status.text()
    live.actual_button.click()
    assert live.view.scale() == pytest.approx(1.0)
    live.peaking_box.click()
    qtbot.waitUntil(lambda: live.last_frame.peaking_fraction > 0, timeout=5000)
    assert "in focus" in live.status.text()
    # the camera goes away mid-preview: the stream stops and says so; nothing hangs
    w.state.camera.camera.unplug(for_s=60)
    with qtbot.waitSignal(live.stopped, timeout=5000) as got:
        pass
    assert got.args[1] == "error" and "went away during live view" in got.args[0]
    assert not live.start_button.isChecked()
    assert w.setup_page.banner.kind == "error"
    assert live.model.wait_stopped(2.0)


def test_live_view_stops_when_the_page_is_left_and_shows_the_marks_on_target(
    qtbot, make_window, tmp_path
):
    w = make_window()
    assert w.create_session(str(tmp_path / "s"))
    _connect(qtbot, w)
    with qtbot.waitSignal(w.setup_page.test_shot_taken, timeout=20000):
        w.setup_page.test_button.click()
    rig = w.state.camera.camera.virtual_rig
    w.state.session.set_target(rig.clicked_target(click_noise_px=0.0))
    live = w.setup_page.live
    assert w.setup_page.tabs.currentWidget() is w.setup_page.photo  # the test shot is shown
    w.setup_page.tabs.setCurrentWidget(live)
    with qtbot.waitSignal(live.frame_shown, timeout=20000):
        live.start_button.click()
    w.go_to(2)  # Target: Setup's stream ends, the camera is free
    assert live.model.wait_stopped(2.0)
    tl = w.target_page.live
    w.target_page.tabs.setCurrentWidget(tl)
    with qtbot.waitSignal(tl.frame_shown, timeout=20000):
        tl.start_button.click()
    target, photo_size = w.state.marks_and_photo_size()
    assert photo_size == (900, 600)
    from app.models.live_view import board_outlines

    outlines = board_outlines(target, photo_size, tl.last_frame.size)
    assert len(outlines) == 13
    top = dict(outlines)[target["boards"][0]["id"]]
    truth = rig.clicked_target(click_noise_px=0.0)["boards"][0]["corners_px"]
    assert top[0] == pytest.approx((truth[0][0] * 640 / 900, truth[0][1] * 427 / 600))
    tl.set_running(False)
    assert tl.model.wait_stopped(2.0)
    # the Setup stream comes back by itself when its page is shown again (it was on)
    w.go_to(0)
    with qtbot.waitSignal(live.frame_shown, timeout=20000):
        pass
    live.set_running(False)
    assert live.model.wait_stopped(2.0)


def test_an_exposure_change_is_flagged_live_on_the_capture_page(qtbot, make_window, tmp_path):
    w = make_window()
    assert w.create_session(str(tmp_path / "s"))
    panel = _connect(qtbot, w)
    cap = w.capture_page
    w.go_to(3)
    with qtbot.waitSignal(cap.run_finished, timeout=30000):
        cap.fire()
    with qtbot.waitSignal(panel.read_back, timeout=10000):
        _choose(panel, "shutterspeed", "1/60")
    with qtbot.waitSignal(cap.run_finished, timeout=30000):
        cap.fire()
    first, second = w.state.session.shots
    assert "exposure_changed" not in first.flags
    assert second.flags["exposure_changed"].startswith("1/60 s (locked at 1/200 s)")
    assert "exposure changed" in cap.shot_list.item(0).text()
    assert cap.banner.kind == "warn" and "exposure changed: 1/60 s" in cap.banner.text()
    assert cap.camera_label.text().startswith(
        "Camera: battery 100 % · card: 1999 photos"
    )  # read as the run began


def test_a_camera_without_controls_or_live_view_says_so(qtbot, make_window, tmp_path):
    folder = tmp_path / "tethered"
    folder.mkdir()
    w = make_window()
    panel = _connect(qtbot, w, f"folder://{folder}")
    assert not any(c.isEnabled() for c in panel.combos.values())
    assert "tethering software" in panel.combos["iso"].toolTip()
    live = w.setup_page.live
    with qtbot.waitSignal(live.stopped, timeout=5000) as got:
        live.start_button.click()
    message, kind = got.args
    assert kind == "warn" and "This camera has no live view" in message
    assert live.status.text() == message and not live.start_button.isChecked()
    assert w.setup_page.banner.kind == "warn"
