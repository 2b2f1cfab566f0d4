"""Backend specifics: the firmware protocol on a real pty, RTS/DTR timing, folder completeness,
PTP transport details, URIs."""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path

import pytest
import serial
from rig_helpers import tiny_jpeg

from processing.core.errors import BtfcapError, InputError
from processing.core.resources import FIRMWARE_SKETCH, resource_root
from rig.camera import CameraBusy, CameraDisconnected, CameraError, CameraTimeout, Status
from rig.firmware_emulator import VERSION as EMULATED_VERSION
from rig.firmware_emulator import FirmwareEmulator
from rig.folder import FolderCamera, IngestFolder, open_for_writing
from rig.ptp.camera import PtpCamera
from rig.ptp.protocol import DeviceInfo, ObjectInfo, Reader, pack_string
from rig.serial import open_serial_camera
from rig.serial.command import PROTOCOL_VERSION, protocol_major
from rig.sim import SimCamera
from rig.testing import protocol_linerecorder as lr
from rig.testing.ptp_responder import PtpResponder
from rig.uri import open_camera, parse_camera_uri


# -- errors and Status ------------------------------------------------------------------------
def test_errors_are_btfcap_errors_and_builtins():
    assert issubclass(CameraTimeout, BtfcapError) and issubclass(CameraTimeout, TimeoutError)
    assert issubclass(CameraDisconnected, ConnectionError)
    assert issubclass(CameraBusy, CameraError)


def test_status_wait_callback_and_timeout():
    st = Status("x")
    seen = []
    st.add_callback(seen.append)
    with pytest.raises(CameraTimeout):
        st.wait(0.01)
    assert st.set_finished() and not st.set_exception(RuntimeError("late"))  # first answer wins
    st.wait(0)
    assert seen == [st] and st.success
    st.add_callback(seen.append)  # already done: called at once
    assert len(seen) == 2
    failed = Status.failed(CameraBusy("busy"))
    with pytest.raises(CameraBusy):
        failed.wait(1)
    with pytest.raises(ValueError):
        st.wait(-1)


# -- URIs --------------------------------------------------------------------------------------
def test_parse_camera_uri():
    u = parse_camera_uri("serial:///dev/ttyUSB0?mode=command&ingest=/tmp/in%20box")
    assert (u.scheme, u.location, u.params) == (
        "serial",
        "/dev/ttyUSB0",
        {"mode": "command", "ingest": "/tmp/in box"},
    )
    assert parse_camera_uri("gphoto2://usb:001,004").location == "usb:001,004"
    assert parse_camera_uri("ptp://04b0:0441").location == "04b0:0441"
    assert parse_camera_uri("serial://loop://?mode=rts").location == "loop://"
    with pytest.raises(InputError, match="unknown scheme 'http'"):
        parse_camera_uri("http://x")
    with pytest.raises(InputError, match="scheme://"):
        parse_camera_uri("/dev/ttyUSB0")
    with pytest.raises(InputError, match="mode must be"):
        open_camera("serial:///dev/ttyUSB0")
    with pytest.raises(InputError, match="not a number"):
        SimCamera("sim://?trigger_ms=soon")
    with pytest.raises(CameraError, match="probability"):
        SimCamera("sim://?drop=2")


# -- firmware protocol over a real pty -----------------------------------------------------
def test_firmware_emulator_speaks_the_design_protocol(tmp_path):
    with FirmwareEmulator(focus_lead_s=0.001) as emu:
        port = serial.Serial(emu.path, 115200, timeout=1.0)  # a real tty; DTR/RTS untouched
        try:

            def ask(line: str) -> str:
                port.write((line + "\n").encode())
                return port.readline().decode().strip()

            assert ask("PING") == "PONG btfcap-shutter 1.0"
            assert ask("STATUS") == "READY"
            assert ask("HELLO") == "ERR - unknown"
            assert ask("FIRE x 100") == "ERR - bad-arguments"
            assert ask("FIRE 7 0") == "ERR 7 press-out-of-range"
            port.write(b"FIRE 8 200\n")
            assert ask("STATUS") == "BUSY"  # answered while the press is held
            assert ask("FIRE 9 10") == "ERR 9 busy"
            assert port.readline().decode().strip() == "FIRED 8"
            assert ask("STATUS") == "READY"
            emu.fail_next = "shutter-jammed"
            assert ask("FIRE 10 5") == "ERR 10 shutter-jammed"
            assert ask("X" * 80) == "ERR - unknown"  # an over-long line
            press = emu.presses[0]
            assert press.seq == 8 and press.released_at - press.shutter_at >= 0.2
        finally:
            port.close()


def test_firmware_sketch_and_emulator_agree_on_the_protocol():
    from pathlib import Path

    sketch = (
        Path(__file__).resolve().parents[2] / "resources/firmware/btfcap_shutter/btfcap_shutter.ino"
    ).read_text()
    for text in ('"PONG btfcap-shutter "', '"READY"', '"BUSY"', '"ERR - unknown"', '"FIRED "',
                 '" busy"', '" bad-arguments"', '" press-out-of-range"'):  # fmt: skip
        assert text.strip('"') in sketch
    assert "115200" in sketch and "millis()" in sketch and "delay(" not in sketch


def test_serial_command_errors_map_to_typed_errors(tmp_path):
    with FirmwareEmulator(focus_lead_s=0.001) as emu:
        cam = open_serial_camera(f"serial://{emu.path}?mode=command&reply_ms=300")
        cam.connect(timeout_s=2)
        try:
            long_press = cam.fire(press_s=0.3)
            with pytest.raises(CameraBusy):
                cam.fire(press_s=0.01).wait(2)
            long_press.wait(2)
            emu.fail_next = "no-camera"
            with pytest.raises(CameraError, match="no-camera"):
                cam.fire(press_s=0.01).wait(2)
            with pytest.raises(CameraError, match="ingest"):
                cam.receive(0.1)
            emu.hang()
            # the fire times out; then the heartbeat (STATUS unanswered) declares the board gone
            errors = []
            for _ in range(4):
                try:
                    cam.fire(press_s=0.01).wait(3)
                except (CameraTimeout, CameraDisconnected) as exc:
                    errors.append(type(exc))
                    if isinstance(exc, CameraDisconnected):
                        break
            assert (
                errors[-1] is CameraDisconnected
                and "stopped answering" in str(cam.describe())
                or cam.describe()["connected"] is False
            )
        finally:
            cam.close()


def test_serial_connect_without_firmware_times_out(tmp_path):
    master, slave = os.openpty()
    try:
        cam = open_serial_camera(f"serial://{os.ttyname(slave)}?mode=command")
        with pytest.raises(CameraTimeout, match="PONG"):
            cam.connect(timeout_s=0.3)
    finally:
        os.close(master)
        os.close(slave)
    with pytest.raises(CameraDisconnected, match="cannot open"):
        open_serial_camera(f"serial://{tmp_path}/nope?mode=command").connect(timeout_s=0.2)


FIRMWARE = Path(__file__).resolve().parents[2] / "resources/firmware/btfcap_shutter"


def test_the_host_the_emulator_and_the_sketch_speak_one_protocol_version():
    sketch = (FIRMWARE / "btfcap_shutter.ino").read_text()
    (version,) = re.findall(r'#define BTFCAP_VERSION "([^"]*)"', sketch)
    assert version == PROTOCOL_VERSION == EMULATED_VERSION
    assert protocol_major(PROTOCOL_VERSION) is not None


@pytest.mark.parametrize(
    "version, why",
    [
        ("2.0", "reports firmware protocol 2.0"),
        ("0.9", "reports firmware protocol 0.9"),
        ("1", "not MAJOR.MINOR ('1')"),
        ("v1.0", "not MAJOR.MINOR ('v1.0')"),
        ("1.0 beta", "not MAJOR.MINOR ('1.0 beta')"),
        ("", "not MAJOR.MINOR ('')"),
    ],
)
def test_serial_connect_refuses_firmware_of_another_protocol(version, why):
    with FirmwareEmulator(version=version) as emu:
        uri = f"serial://{emu.path}?mode=command"
        cam = open_serial_camera(uri)
        with pytest.raises(CameraError) as caught:
            cam.connect(timeout_s=2.0)
        cam.close()
    assert not isinstance(caught.value, (CameraTimeout, CameraDisconnected))  # no retrying it
    text = str(caught.value)
    assert text.startswith(f"{uri}: the board on {emu.path} ") and why in text
    assert f"this btfcap speaks protocol {PROTOCOL_VERSION} (any 1.x)" in text
    shipped = resource_root() / "firmware" / FIRMWARE_SKETCH
    assert f"Flash the firmware this btfcap ships: the sketch in {shipped} " in text
    assert cam.describe()["connected"] is False


@pytest.mark.parametrize("version", ["1.0", "1.7", "1.12"])
def test_serial_connect_takes_firmware_of_the_same_major_and_any_minor(version):
    with FirmwareEmulator(version=version, focus_lead_s=0.001) as emu:
        cam = open_serial_camera(f"serial://{emu.path}?mode=command")
        cam.connect(timeout_s=2.0)
        try:
            assert cam.version == version
            assert cam.describe()["model"] == f"btfcap-shutter {version}"
            cam.fire(press_s=0.01).wait(2.0)
        finally:
            cam.close()


# -- RTS/DTR cable -------------------------------------------------------------------------
def test_rts_cable_lines(tmp_path):
    lr.register()
    rec = lr.recorder("lines-test")
    cam = open_serial_camera("serial://linerecorder://lines-test?mode=rts&focus_ms=20")
    cam.connect()
    try:
        # opening released both lines: the camera was not fired by opening the port
        assert [(line, state) for _, line, state in rec.changes] == [("dtr", False), ("rts", False)]
        cam.fire(press_s=0.05).wait(2)
        (rts,) = rec.pulses("rts")
        (dtr,) = rec.pulses("dtr")
        assert rts[1] - rts[0] >= 0.05  # the press lasts press_s
        assert dtr[0] <= rts[0] - 0.02 and dtr[1] >= rts[1]  # focus before and through it
    finally:
        cam.close()


# -- folder ------------------------------------------------------------------------------------
def test_folder_waits_for_complete_files(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    ingest = IngestFolder(folder, poll_s=0.01, stable=2)
    ingest.start()
    data = tiny_jpeg(5)
    try:
        # 1. a writer that keeps the file open and pauses between chunks
        f = open(folder / "A.JPG", "wb")  # noqa: SIM115
        f.write(data[:100])
        f.flush()
        assert open_for_writing(folder / "A.JPG") is True
        with pytest.raises(CameraTimeout):
            ingest.get(0.1)  # stable for many polls, but still open: not complete
        f.write(data[100:])
        f.close()
        d = ingest.get(2.0)
        assert d.name == "A.JPG" and d.read_bytes() == data
        # 2. a writer that closes between chunks: the JPEG's end marker is missing
        (folder / "B.JPG").write_bytes(data[:-50])
        with pytest.raises(CameraTimeout):
            ingest.get(0.1)
        with open(folder / "B.JPG", "ab") as g:
            g.write(data[-50:])
        assert ingest.get(2.0).read_bytes() == data
        # 3. temporary names are ignored until renamed
        (folder / "C.JPG.part").write_bytes(data)
        with pytest.raises(CameraTimeout):
            ingest.get(0.1)
        os.replace(folder / "C.JPG.part", folder / "C.JPG")
        assert ingest.get(2.0).name == "C.JPG"
    finally:
        ingest.stop()


def test_folder_existing_files_skipped_or_included(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "OLD.JPG").write_bytes(tiny_jpeg(1))
    cam = FolderCamera(f"folder://{folder}?poll_ms=5")
    cam.connect()
    with pytest.raises(CameraTimeout):
        cam.receive(0.1)
    cam.close()
    cam = FolderCamera(f"folder://{folder}?poll_ms=5&existing=include")
    cam.connect()
    assert cam.receive(1.0).name == "OLD.JPG"
    cam.close()
    with pytest.raises(CameraDisconnected, match="does not exist"):
        FolderCamera(f"folder://{tmp_path}/none").connect()


# -- PTP -------------------------------------------------------------------------------------
def test_ptp_datasets_round_trip():
    assert pack_string("") == b"\x00"
    assert Reader(pack_string("Nikon")).string() == "Nikon"
    info = DeviceInfo(100, 0xA, "ext", frozenset({0x1001, 0x90C0}), frozenset({0x4002}),
                      "Nikon", "D750", "1.0", "123")  # fmt: skip
    assert DeviceInfo.parse(info.pack()) == info
    obj = ObjectInfo(0x10001, 0x3801, 1234, 0, "DSC_0001.JPG", "20240102T030405")
    assert ObjectInfo.parse(obj.pack()) == obj


def test_ptp_zero_length_packets_and_packet_boundaries():
    # containers whose length is a multiple of the packet size end with a zero-length packet
    size = 512 * 8 - 12
    photo = b"\xff\xd8" + bytes(range(256)) * ((size - 4) // 256) + b"\x00" * ((size - 4) % 256)
    photo += b"\xff\xd9"
    assert len(photo) == size
    r = PtpResponder("generic", photo=lambda n: photo)
    cam = PtpCamera("ptp://?event_ms=10", backend=r)
    cam.connect()
    try:
        cam.fire().wait(2)
        assert cam.receive(2).data == photo
        assert r.stats["zlps"] >= 1
    finally:
        cam.close()


def test_ptp_canon_release_on_off_bodies():
    r = PtpResponder("canon", canon_release_on_off=True)
    cam = PtpCamera("ptp://?event_ms=10", backend=r)
    cam.connect()
    try:
        assert cam.describe()["capture"] == "canon"
        cam.fire().wait(2)
        assert cam.receive(2).name == r.taken[-1] == "IMG_0001.JPG"
    finally:
        cam.close()


def test_ptp_vid_pid_filter_and_absent_device():
    r = PtpResponder("nikon")
    cam = PtpCamera("ptp://04a9:3294", backend=r)  # Canon's ids: the Nikon is not it
    with pytest.raises(CameraDisconnected, match="no PTP camera"):
        cam.connect()
    cam = PtpCamera("ptp://04b0:0441", backend=r)
    cam.connect()
    assert cam.describe()["capture"] == "nikon" and "D750" in cam.describe()["model"]
    cam.close()
    with pytest.raises(CameraError, match="VID:PID"):
        PtpCamera("ptp://nikon")


def test_ptp_photos_taken_while_unplugged_come_after_reconnect():
    r = PtpResponder("generic", preload=4, replug_after_s=1e9)
    cam = PtpCamera("ptp://?event_ms=10", backend=r)
    cam.connect()
    try:
        cam.fire().wait(2)
        first = cam.receive(2)
        r.unplug()
        with pytest.raises(CameraDisconnected):
            cam.receive(2)
        # the operator pressed the camera's own button twice while the cable was out
        r._take_photo(to_card=True)
        r._take_photo(to_card=True)
        r.replug()
        cam.connect()
        names = [cam.receive(2).name, cam.receive(2).name]
        assert names == r.taken[-2:] and first.name == r.taken[-3]
        with pytest.raises(CameraTimeout):  # and the 4 photos from before btfcap are not fetched
            cam.receive(0.1)
    finally:
        cam.close()


def test_sim_busy_while_exposing():
    cam = SimCamera("sim://?trigger_ms=200", renderer=lambda k: (tiny_jpeg(k), {}))
    cam.connect()
    try:
        first = cam.fire(press_s=0.0)
        with pytest.raises(CameraBusy):
            cam.fire(press_s=0.0).wait(1)
        first.wait(2)
    finally:
        cam.close()


@pytest.mark.slow
def test_sim_default_renderer_is_the_virtual_rig():
    from processing.synth.rig import VirtualRig, image_size_for_texture

    cam = SimCamera("sim://?material=plaster&seed=3&texture=16&trigger_ms=1&download_ms=1")
    cam.connect()
    try:
        cam.fire(press_s=0).wait(60)
        d = cam.receive(60)
    finally:
        cam.close()
    rig = VirtualRig("plaster", seed=3, image_size=image_size_for_texture(16), texture_size=16)
    data, truth = rig.capture(0)
    assert d.data == data and d.meta["truth"]["k"] == truth["k"] == 0


def test_threads_do_not_leak_after_close(tmp_path):
    before = threading.active_count()
    for _ in range(3):
        cam = SimCamera("sim://?trigger_ms=1&download_ms=1", renderer=lambda k: (b"x", {}))
        cam.connect()
        cam.fire(press_s=0).wait(1)
        cam.close()
    assert threading.active_count() <= before
