"""The exposure lock, and the card and battery warnings, in real capture runs on the virtual
camera: the first shot's settings in session.json, a shot at another exposure flagged."""

from __future__ import annotations

import json

import pytest
from rig_helpers import make_session, open_session, run_capture, tiny_jpeg, tiny_renderer

from app.exposure_lock import SETTING_KEY, differences, shot_exposure
from app.runner import CaptureRunner, RunState
from processing.formats.photos import read_exposure
from rig.sim import SimCamera, jpeg_with_exposure_exif

FAST = "trigger_ms=2&download_ms=5"


def run(camera, session, count, on_shot=None):
    events = []
    runner = CaptureRunner(
        camera, session, count=count, press_s=0.005, drain_s=0.05, receive_timeout_s=2.0
    )

    def observe(event):
        events.append(event)
        if on_shot is not None and event.kind == "shot":
            on_shot(event.status.stored)

    runner.subscribe(observe)
    try:
        report = runner.run()
    finally:
        camera.close()
    return report, events


def test_a_shot_at_another_iso_is_flagged_and_the_series_goes_on(tmp_path):
    session = make_session(tmp_path / "s")
    cam = SimCamera(f"sim://?{FAST}", renderer=tiny_renderer)

    def operator(stored):  # someone turns the ISO dial after shot 2, and back after shot 3
        if stored == 2:
            cam.set_setting("iso", "400")
        elif stored == 3:
            cam.set_setting("iso", "100")

    report, events = run(cam, session, 5, operator)
    assert report.stopped is RunState.DONE and report.stored == 5 and report.flagged == 1
    flags = [s.flags.get("exposure_changed") for s in session.shots]
    assert flags[:2] == [None, None] and flags[3:] == [None, None]
    assert flags[2].startswith("ISO 400 (locked at ISO 100)")
    assert [e.shot.flags for e in events if e.kind == "shot"][2] == {"exposure_changed": flags[2]}
    manifest = json.loads((tmp_path / "s" / "session.json").read_text())
    lock = manifest["settings"][SETTING_KEY]
    assert lock["iso"] == 100 and lock["shutterspeed"] == pytest.approx(1 / 200)
    assert lock["shot_id"] == session.shots[0].id and lock["source"] == "camera"
    session.close()
    # the lock and the flag outlive the run: a later run on the session compares with shot 1
    again = open_session(tmp_path / "s")
    assert again.shots[2].flags["exposure_changed"] == flags[2]
    cam2 = SimCamera(f"sim://?{FAST}&start=5", renderer=tiny_renderer)
    cam2.connect()
    cam2.set_setting("aperture", "f/5.6")
    report2, _ = run(cam2, again, 1)
    assert "f/5.6 (locked at f/8)" in again.shots[5].flags["exposure_changed"]
    again.close()


def test_the_file_exif_is_what_counts(tmp_path):
    """The camera reports the same settings for every shot; the file of shot 3 says 1/100 s."""

    def render(k):
        data, truth = tiny_renderer(k)
        return jpeg_with_exposure_exif(data, 1 / 100 if k == 2 else 1 / 200, 8.0, 100), truth

    session = make_session(tmp_path / "s")
    report, _ = run(SimCamera(f"sim://?{FAST}", renderer=render), session, 4)
    assert report.stored == 4
    assert read_exposure(session.shots[2].path.read_bytes())["exposure_time_s"] == 0.01
    reasons = [s.flags.get("exposure_changed") for s in session.shots]
    assert reasons[0] is None and reasons[1] is None and reasons[3] is None
    assert reasons[2].startswith("1/100 s (locked at 1/200 s)")
    session.close()


def test_rounded_values_of_the_same_exposure_match():
    """EXIF's rationals and a camera's rounded labels name the same exposure."""
    camera = shot_exposure(tiny_jpeg(1), {"shutterspeed": "1/30", "aperture": "f/5.6"})
    exif = shot_exposure(jpeg_with_exposure_exif(tiny_jpeg(1), 0.0333, 5.66, 100), None)
    assert camera["source"] == "camera" and exif["source"] == "exif"
    assert differences(camera, exif) == []
    third_stop = shot_exposure(jpeg_with_exposure_exif(tiny_jpeg(1), 1 / 40, 5.6, 100), None)
    assert differences(camera, third_stop) == ["1/40 s (locked at 1/30 s)"]


def test_warnings_before_the_card_fills_and_on_a_low_battery(tmp_path):
    session = make_session(tmp_path / "s")
    cam = SimCamera(f"sim://?{FAST}&card_shots=8&battery=12", renderer=tiny_renderer)
    report, events = run(cam, session, 4)
    warnings = [e.message for e in events if e.kind == "warning"]
    assert report.stopped is RunState.DONE and report.stored == 4
    assert warnings == list(report.warnings)
    assert any("room for about 8 more photos and this run needs 4" in w for w in warnings)
    assert any("battery is at 12 %" in w for w in warnings)
    states = [e.message for e in events if e.kind == "camera"]
    assert states[0] == "battery 12 % · card: 8 photos · 3.2 MB free"  # before the first shot
    session.close()


def test_a_full_card_fails_the_run_and_keeps_every_shot(tmp_path):
    session = make_session(tmp_path / "s")
    cam = SimCamera(f"sim://?{FAST}&card_shots=2", renderer=tiny_renderer)
    _, report, events = run_capture(cam, session, count=4, max_missing=2)
    assert report.stopped is RunState.FAILED and report.stored == 2 == len(session.shots)
    assert any("card is full" in e.message for e in events if e.kind == "missing")
    session.close()


def test_read_exposure_agrees_with_pillow():
    """Our EXIF reading (no Pillow needed) gives what Pillow reads from the same files."""
    from io import BytesIO

    from PIL import Image

    from processing.synth.rig import VirtualRig

    rig_jpeg, _ = VirtualRig("flat", seed=1, image_size=(120, 80), texture_size=8).capture(0)
    for data in (rig_jpeg, jpeg_with_exposure_exif(tiny_jpeg(1), 1 / 60, 5.6, 800)):
        exif = Image.open(BytesIO(data)).getexif().get_ifd(0x8769)
        assert read_exposure(data) == {
            "exposure_time_s": pytest.approx(float(exif[0x829A])),
            "f_number": pytest.approx(float(exif[0x829D])),
            "iso": float(exif[0x8827]),
        }
    assert read_exposure(tiny_jpeg(2)) == {}


def test_a_damaged_lock_in_session_json_is_named(tmp_path):
    from processing.core.errors import SessionError
    from processing.store.records import check_setting

    check_setting("exposure_lock", {"shot_id": "000000", "iso": 100.0, "iso_auto": 1,
                                    "shutterspeed": 0.005, "source": "exif"})  # fmt: skip
    with pytest.raises(SessionError, match=r"settings\.exposure_lock\.shutterspeed must be a "
                       r"number > 0, got -0\.005"):  # fmt: skip
        check_setting("exposure_lock", {"shutterspeed": -0.005})
    session = make_session(tmp_path / "s")
    with pytest.raises(SessionError, match=r"settings\.exposure_lock must be an object"):
        session.set_setting(SETTING_KEY, [100])
    session.close()
