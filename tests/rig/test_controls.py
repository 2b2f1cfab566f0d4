"""The camera controls (settings, live view, battery and card) on every backend, against the
emulated hardware on the other end: the PTP responder's own property table, libgphoto2's
virtual camera, the virtual rig."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from rig_benches import BENCHES

from rig.camera import CameraDisconnected, CameraError
from rig.controls import (
    SETTING_NAMES,
    CameraSetting,
    CameraState,
    LiveViewUnsupported,
    SettingRefused,
    SettingUnsupported,
    exposure_numbers,
    parse_shutter_s,
)
from rig.ptp import protocol as ptp

# what each bench's camera can do: (settings it can set, has live view)
CAN = {
    "sim": (set(SETTING_NAMES) - {"imageformat"}, True),  # one format only: nothing to switch
    "serial-command": (set(), False),
    "serial-rts": (set(), False),
    "gphoto2": ({"shutterspeed", "aperture"}, False),  # the virtual camera's widgets
    "ptp-generic": (set(SETTING_NAMES), False),
    "ptp-nikon": (set(SETTING_NAMES), True),
    "ptp-canon": (set(), True),  # EOS keeps its settings in EOS properties
    "folder": (set(), False),
}


@pytest.fixture(params=sorted(BENCHES))
def bench(request, tmp_path):
    if request.param == "gphoto2":
        request.getfixturevalue("gphoto2_virtual_camera")
    b = BENCHES[request.param](tmp_path)
    b.name = request.param
    b.camera.connect(timeout_s=5)
    yield b
    b.close()


def benches_that(can) -> list[str]:
    return [name for name in sorted(CAN) if can(*CAN[name])]


def other_choice(setting: CameraSetting) -> str:
    return next(c for c in setting.choices if c != setting.value)


def test_settings_list_every_setting_or_say_why_not(bench):
    settable, _ = CAN[bench.name]
    settings = bench.camera.settings()
    assert list(settings) == list(SETTING_NAMES)
    json.dumps({k: v.to_dict() for k, v in settings.items()})
    for name, s in settings.items():
        if name in settable:
            assert s.supported and s.writable and s.value in s.choices and len(s.choices) >= 2
        elif not s.supported:
            assert s.value is None and s.reason  # says why
            with pytest.raises(SettingUnsupported, match=s.label):
                bench.camera.set_setting(name, "100")


@pytest.mark.parametrize("bench", benches_that(lambda s, _: s), indirect=True)
def test_a_setting_set_is_read_back(bench):
    settable, _ = CAN[bench.name]
    cam = bench.camera
    for name in sorted(settable):
        want = other_choice(cam.settings()[name])
        cam.set_setting(name, want)
        assert cam.settings()[name].value == want
    if bench.name.startswith("ptp"):  # the camera's own table changed too
        props = bench.responder.props
        assert props[ptp.DPC_EXPOSURE_INDEX].current == int(cam.settings()["iso"].value)


@pytest.mark.parametrize("bench", benches_that(lambda s, _: "aperture" in s), indirect=True)
def test_a_value_the_camera_does_not_allow_is_refused_with_the_allowed_ones(bench):
    cam = bench.camera
    before = cam.settings()["aperture"]
    with pytest.raises(SettingRefused) as err:
        cam.set_setting("aperture", "f/0.7")
    assert "f/0.7" in str(err.value) and before.choices[0] in str(err.value)
    assert cam.settings()["aperture"].value == before.value


@pytest.mark.parametrize("bench", benches_that(lambda s, _: "shutterspeed" in s), indirect=True)
def test_a_value_is_matched_by_number(bench):
    """'1/200', '0.005' and libgphoto2's '0.0050s' are the same shutter speed."""
    cam = bench.camera
    target = next(c for c in cam.settings()["shutterspeed"].choices if parse_shutter_s(c) == 0.005)
    cam.set_setting("shutterspeed", "1/200" if "/" not in target else "0.005")
    assert cam.settings()["shutterspeed"].value == target


def test_live_view_gives_jpeg_frames_or_says_there_is_none(bench):
    _, live = CAN[bench.name]
    cam = bench.camera
    if not live:
        with pytest.raises(LiveViewUnsupported, match="no live view"):
            cam.live_view()
        return
    frames = [cam.live_view() for _ in range(3)]
    for f in frames:
        img = cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 20 and img.shape[1] > 20
    assert len({f.data for f in frames}) == 3  # live: each frame is a new one
    if bench.name.startswith("ptp"):  # exactly the frames the camera sent
        from rig.testing.ptp_responder import live_view_jpeg

        n = bench.responder.live_frames
        assert [f.data for f in frames] == [live_view_jpeg(k) for k in (n - 2, n - 1, n)]


def test_camera_state_reports_what_the_camera_reports(bench):
    state = bench.camera.camera_state()
    assert isinstance(state, CameraState)
    json.dumps(state.to_dict())
    expected_battery = {"gphoto2": 50.0, "ptp-generic": 80.0, "ptp-nikon": 80.0, "sim": 100.0}
    assert state.battery_percent == expected_battery.get(bench.name)
    if bench.name in ("serial-command", "serial-rts", "folder"):
        assert state.free_bytes is None and state.reason
    else:
        assert state.free_bytes is not None and 0 < state.free_bytes <= state.capacity_bytes
    if bench.name == "gphoto2":  # the virtual camera's own numbers
        assert state.free_shots == 150 and state.free_bytes == 542792 * 1024


@pytest.mark.parametrize("bench", benches_that(lambda s, _: "aperture" in s), indirect=True)
def test_each_photo_carries_the_exposure_it_was_taken_at(bench):
    cam = bench.camera
    want = other_choice(cam.settings()["aperture"])
    cam.set_setting("aperture", want)
    cam.fire(press_s=0.005).wait(5)
    d = cam.receive(5)
    assert d.meta["exposure"]["aperture"] == want
    if bench.name.startswith("ptp"):  # the camera's record of the photo
        assert bench.responder.exposures[-1][ptp.DPC_F_NUMBER] / 100 == pytest.approx(
            exposure_numbers({"aperture": want})["aperture"]
        )


# -- PTP cameras that refuse, drop, fill up --------------------------------------------------
@pytest.fixture
def make_ptp(tmp_path):
    from rig_benches import PtpBench

    made = []

    def make(personality="generic", **kw):
        b = PtpBench(tmp_path, "", personality, **kw)
        b.camera.connect(timeout_s=5)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def test_a_camera_that_refuses_a_listed_value_is_reported_and_keeps_its_value(make_ptp):
    b = make_ptp("nikon", refuse={ptp.DPC_F_NUMBER: {400}})
    assert "f/4" in b.camera.settings()["aperture"].choices
    with pytest.raises(SettingRefused, match=r"refused aperture=f/4 .*0x201C.*stays at f/8"):
        b.camera.set_setting("aperture", "f/4")
    assert b.responder.props[ptp.DPC_F_NUMBER].current == 800
    assert b.camera.settings()["aperture"].value == "f/8"
    b.camera.set_setting("aperture", "f/11")  # the camera still takes others
    assert b.responder.props[ptp.DPC_F_NUMBER].current == 1100


def test_a_read_only_property_cannot_be_set(make_ptp):
    b = make_ptp("generic", read_only={ptp.DPC_EXPOSURE_TIME})
    s = b.camera.settings()["shutterspeed"]
    assert s.supported and not s.writable
    with pytest.raises(SettingUnsupported, match="does not let Shutter speed be changed"):
        b.camera.set_setting("shutterspeed", "1/500")


def test_a_camera_that_drops_mid_preview_is_noticed_and_loses_no_photo(make_ptp):
    from rig.testing.ptp_responder import ResponderFaults

    b = make_ptp("nikon", faults=ResponderFaults(unplug_after_live_frames=3))
    cam = b.camera
    cam.fire(press_s=0.005).wait(5)
    first = cam.receive(5).read_bytes()
    for _ in range(3):
        cam.live_view()
    with pytest.raises(CameraDisconnected):
        cam.live_view()
    with pytest.raises(CameraDisconnected):
        cam.live_view()  # and says so at once afterwards
    b.replug()
    cam.connect(timeout_s=5)
    cam.fire(press_s=0.005).wait(5)
    second = cam.receive(5).read_bytes()
    assert [first, second] == b.produced[-2:]
    assert cam.live_view().data[:2] == b"\xff\xd8"  # live view works again


def test_the_card_filling_up_is_reported(make_ptp):
    b = make_ptp("generic", card_bytes=1_000_000)
    before = b.camera.camera_state()
    b.camera.fire(press_s=0.005).wait(5)
    size = len(b.camera.receive(5).read_bytes())
    after = b.camera.camera_state()
    assert before.free_bytes - after.free_bytes == size
    assert after.free_shots == after.free_bytes // 50_000  # the responder's own estimate
    b.responder.card_bytes = sum(len(d) for _, d in b.responder.card.values()) + 10
    with pytest.raises(CameraError, match="card is full"):
        b.camera.fire(press_s=0.005).wait(5)
