"""Hostile and broken devices: malformed PTP containers and datasets through the emulated pyusb
backend, garbage on the firmware's serial line.

Whatever the device sends, the driver raises one :class:`rig.camera.CameraError` naming the
camera's URI (never another exception type, never from a dead I/O thread), gives up within its
timeouts, and keeps delivering the photos it can still fetch.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rig_helpers import make_session, run_capture

from app.runner import RunState
from processing.store.plain_json import check_file_name
from rig.camera import CameraError, CameraTimeout, PhotoNotDownloaded
from rig.firmware_emulator import FirmwareEmulator
from rig.ptp import protocol as ptp
from rig.ptp.camera import GET_OBJECT_ATTEMPTS, PtpCamera
from rig.serial import open_serial_camera
from rig.testing.ptp_responder import PtpResponder

FUZZ = settings(
    derandomize=True, max_examples=150, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
URI = "ptp://?event_ms=5&timeout_ms=150&capture_timeout_ms=500"

# a container the responder queued: (type, code, tid, payload) -> the containers it sends instead
Mangle = Callable[[int, int, int, bytes], list[bytes]]


def container(ctype: int, code: int, tid: int, payload: bytes = b"", length: int | None = None):
    size = ptp.HEADER.size + len(payload) if length is None else length
    return ptp.HEADER.pack(size, ctype, code, tid) + payload


class HostileResponder(PtpResponder):
    """A :class:`PtpResponder` whose answers to chosen operations a test rewrites.

    ``answers[op] = (rc, data)`` replaces what the camera answers (``data`` None: no data
    phase); ``mangle[op]`` rewrites each container it sends for ``op`` (an empty list: it sends
    nothing, a device that stops answering). ``times[op]`` limits how often (then it behaves).
    """

    def __init__(self, personality: str = "generic", **kw) -> None:
        self.answers: dict[int, tuple[int, bytes | None]] = {}
        self.mangle: dict[int, Mangle] = {}
        self.times: dict[int, int] = {}
        super().__init__(personality, **kw)

    def _use(self, op: int) -> bool:
        left = self.times.get(op)
        if left is None:
            return True
        self.times[op] = left - 1
        return left > 0

    def _operation(self, code, tid, params, data_out=None):
        if code in self.answers and self._use(code):
            self.stats["transactions"] += 1
            return self.answers[code]
        return super()._operation(code, tid, params, data_out)

    def send_events(self, *events: bytes) -> None:
        """Queue raw interrupt containers, as the camera would send them."""
        with self._lock:
            self._events.extend(events)
            self._lock.notify_all()

    def rewrite_data(self, op: int, rewrite: Callable[[bytes], bytes]) -> None:
        """Have every successful answer to ``op`` carry ``rewrite(data)`` instead of its data."""
        real = self._operation

        def answer(code, tid, params, data_out=None):
            rc, data = real(code, tid, params, data_out)
            if code == op and rc == ptp.RC_OK and data is not None:
                data = rewrite(data)
            return rc, data

        self._operation = answer

    def _handle_container(self, raw: bytes) -> None:
        before = len(self._out)
        super()._handle_container(raw)
        op = self._cur_op
        if op in self.mangle and len(self._out) > before and self._use(-op):
            out = []
            for c in self._out[before:]:
                length, ctype, code, tid = ptp.HEADER.unpack_from(c)
                out += [bytearray(b) for b in self.mangle[op](ctype, code, tid, bytes(c[12:]))]
            self._out[before:] = out


@contextmanager
def caught_thread_errors() -> Iterator[list[BaseException]]:
    """Exceptions that escape any thread meanwhile (a dead I/O thread)."""
    seen: list[BaseException] = []
    old = threading.excepthook
    threading.excepthook = lambda args: seen.append(args.exc_value)
    try:
        yield seen
    finally:
        threading.excepthook = old


@pytest.fixture
def thread_errors():
    """Exceptions that escaped any thread during the test."""
    with caught_thread_errors() as seen:
        yield seen


def assert_clear(exc: BaseException, uri: str = URI) -> None:
    assert isinstance(exc, CameraError), f"{type(exc).__name__}: {exc}"
    assert uri in str(exc), f"the error does not name the camera: {exc}"


def attempt(fn: Callable[[], object], limit_s: float) -> BaseException | None:
    """Run ``fn``; the exception it raised (or None), checked to come within ``limit_s``."""
    t0 = time.monotonic()
    try:
        fn()
        err = None
    except Exception as exc:  # noqa: BLE001 - the test judges the type
        err = exc
    assert time.monotonic() - t0 < limit_s, f"took {time.monotonic() - t0:.2f} s"
    return err


# -- datasets, parsed directly ---------------------------------------------------------------
def _valid_datasets() -> list[tuple[type, bytes]]:
    r = PtpResponder("nikon")
    props = list(r.props.values())
    obj = ptp.ObjectInfo(0x10001, 0x3801, 1234, 0, "DSC_0001.JPG", "20240102T030405")
    store = ptp.StorageInfo(4, 1 << 30, 1 << 29, 99, "SD")
    fixed = [(ptp.DeviceInfo, r.info.pack()), (ptp.ObjectInfo, obj.pack())]
    return (
        fixed + [(ptp.StorageInfo, store.pack())] + [(ptp.DevicePropDesc, p.pack()) for p in props]
    )


DATASETS = _valid_datasets()


def parse_fully(kind: type, data: bytes) -> None:
    value = kind.parse(data)
    if isinstance(value, ptp.DevicePropDesc):
        value.allowed()


@FUZZ
@given(
    which=st.integers(0, len(DATASETS) - 1),
    cut=st.integers(0, 400),
    flips=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=6),
)
def test_datasets_cut_or_corrupted_raise_only_camera_errors(which, cut, flips):
    kind, good = DATASETS[which]
    data = bytearray(good[: min(cut, len(good))] if cut < len(good) else good)
    for pos, byte in flips:
        if pos < len(data):
            data[pos] = byte
    try:
        parse_fully(kind, bytes(data))
    except CameraError:
        pass


@FUZZ
@given(kind=st.sampled_from([ptp.DeviceInfo, ptp.ObjectInfo, ptp.DevicePropDesc,
                             ptp.StorageInfo]), data=st.binary(max_size=200))  # fmt: skip
def test_datasets_of_random_bytes_raise_only_camera_errors(kind, data):
    try:
        parse_fully(kind, data)
    except CameraError:
        pass


@pytest.mark.parametrize(
    "data",
    [
        struct.pack("<I", 2**31),  # an array count far beyond the data
        struct.pack("<I", 0xFFFFFFFF) + b"\x01\x00",
    ],
)
def test_reader_absurd_array_counts(data):
    t0 = time.monotonic()
    with pytest.raises(CameraError, match="truncated"):
        ptp.Reader(data).u16_array()
    assert time.monotonic() - t0 < 0.5


@pytest.mark.parametrize(
    "data",
    [
        b"\xff" + "ab".encode("utf-16-le"),  # a string longer than the data
        b"\x03" + b"\x00\xd8\x41\x00\x00\x00",  # an unpaired UTF-16 surrogate
        b"\x02" + b"\x00\xdc\x00\x00",
    ],
)
def test_reader_strings_beyond_the_data_or_not_utf16(data):
    try:
        text = ptp.Reader(data).string()
    except CameraError:
        return
    assert isinstance(text, str)


def test_string_property_with_a_range_form_allows_nothing():
    desc = ptp.DevicePropDesc(0x5001, ptp.DT_STRING, False, "a", "b", "range", ("x", "y", "z"))
    assert ptp.DevicePropDesc.parse(desc.pack()).allowed() == []


# -- the PTP transport and camera, through the emulated backend -------------------------------
def _connect(r: HostileResponder, timeout_s: float = 5.0) -> PtpCamera:
    cam = PtpCamera(URI, backend=r)
    cam.connect(timeout_s=timeout_s)
    return cam


@contextmanager
def connected(r: HostileResponder) -> Iterator[PtpCamera]:
    """The camera of ``r``, connected, closed when the block ends."""
    cam = _connect(r)
    try:
        yield cam
    finally:
        cam.close()


def _tid_plus(ctype, code, tid, payload):
    return [container(ctype, code, tid + 7, payload)]


CONTAINER_FAULTS: dict[str, Mangle] = {
    "truncated header": lambda t, c, i, p: [container(t, c, i, p)[:6]],
    "length beyond the data": lambda t, c, i, p: [container(t, c, i, p, 12 + len(p) + 100)],
    "length below the header": lambda t, c, i, p: [container(t, c, i, p, 4)],
    "length inside the data": lambda t, c, i, p: [container(t, c, i, p, 12 + len(p) // 2)],
    "zero length": lambda t, c, i, p: [container(t, c, i, p, 0)],
    "wrong container type": lambda t, c, i, p: [container(7, c, i, p)],
    "event on bulk-in": lambda t, c, i, p: [container(ptp.EVENT, c, i, p)],
    "wrong transaction id": _tid_plus,
    "silence": lambda t, c, i, p: [],
    "data only": lambda t, c, i, p: [container(t, c, i, p)] if t == ptp.DATA else [],
    "garbage": lambda t, c, i, p: [bytes(range(256)) * 2],
}


@pytest.mark.parametrize("fault", sorted(CONTAINER_FAULTS))
def test_connect_with_malformed_containers(fault, thread_errors):
    r = HostileResponder()
    r.mangle[ptp.OC_GET_DEVICE_INFO] = CONTAINER_FAULTS[fault]
    err = attempt(lambda: _connect(r, timeout_s=1.0).close(), limit_s=1.8)
    assert err is not None
    assert_clear(err)
    assert not thread_errors


RESPONSE_FAULTS = {
    "error code, no data": (ptp.RC_GENERAL_ERROR, None),
    "unknown code": (0xBEEF, b""),
    "OK, no data": (ptp.RC_OK, None),
}


@pytest.mark.parametrize("fault", sorted(RESPONSE_FAULTS))
def test_connect_with_a_wrong_device_info_response(fault):
    r = HostileResponder()
    r.answers[ptp.OC_GET_DEVICE_INFO] = RESPONSE_FAULTS[fault]
    err = attempt(lambda: _connect(r).close(), limit_s=2.0)
    assert err is not None
    assert_clear(err)


def _device_info_variants() -> dict[str, bytes]:
    good = PtpResponder().info.pack()
    return {
        "cut after the version": good[:2],
        "cut in the operations": good[:20],
        "operations count 2**31": good[:9] + struct.pack("<I", 2**31) + good[13:],
        "description longer than the data": good[:8] + b"\xff" + good[9:30],
        "surrogate in the description": good[:8]
        + b"\x02\x00\xd8\x00\x00"
        + good[9 + 2 * good[8] :],
        "empty": b"",
    }


@pytest.mark.parametrize("variant", sorted(_device_info_variants()))
def test_connect_with_a_malformed_device_info(variant, thread_errors):
    r = HostileResponder()
    r.answers[ptp.OC_GET_DEVICE_INFO] = (ptp.RC_OK, _device_info_variants()[variant])
    err = attempt(lambda: _connect(r).close(), limit_s=2.0)
    if err is not None:
        assert_clear(err)
    assert not thread_errors


def test_connect_honours_its_timeout_on_a_silent_camera():
    r = HostileResponder()
    r.mangle[ptp.OC_OPEN_SESSION] = CONTAINER_FAULTS["silence"]
    cam = PtpCamera("ptp://?timeout_ms=3000", backend=r)
    err = attempt(lambda: cam.connect(timeout_s=0.5), limit_s=1.2)
    assert isinstance(err, CameraTimeout)
    assert_clear(err, "ptp://?timeout_ms=3000")


def _fire_and_receive(cam: PtpCamera, receive_s: float = 1.5):
    cam.fire().wait(2.0)
    return cam.receive(receive_s)


def test_a_malformed_container_mid_session_is_cleared_and_the_next_photo_comes(thread_errors):
    for fault in sorted(CONTAINER_FAULTS):
        r = HostileResponder()
        with connected(r) as cam:
            r.mangle[ptp.OC_INITIATE_CAPTURE] = CONTAINER_FAULTS[fault]
            r.times[-ptp.OC_INITIATE_CAPTURE] = 1
            err = attempt(lambda c=cam: c.fire().wait(3.0), limit_s=3.5)
            if err is not None:
                assert_clear(err)
            # the camera took the photo either way; it and the next one are delivered
            got = [cam.receive(2.0).name]
            cam.fire().wait(3.0)
            got.append(cam.receive(2.0).name)
            assert got == r.taken, (fault, got, r.taken)
    assert not thread_errors


def _object_info(name: str = "PTP_0001.JPG", size: int = 0) -> bytes:
    return ptp.ObjectInfo(0x10001, 0x3801, size, 0, name, "20240102T030405").pack()


OBJECT_INFO_VARIANTS = {
    "cut": lambda good: good[:30],
    "name longer than the data": lambda good: good[:52] + b"\xff" + b"A\x00" * 4,
    "surrogate in the name": lambda good: good[:52] + b"\x03\x00\xd8A\x00\x00\x00" + good[-2:],
    "empty": lambda good: b"",
}


@pytest.mark.parametrize("variant", sorted(OBJECT_INFO_VARIANTS))
def test_a_malformed_object_info_loses_no_later_photo(variant, thread_errors):
    r = HostileResponder()
    with connected(r) as cam:
        info = OBJECT_INFO_VARIANTS[variant](_object_info())
        r.answers[ptp.OC_GET_OBJECT_INFO] = (ptp.RC_OK, info)
        r.times[ptp.OC_GET_OBJECT_INFO] = 2
        cam.fire().wait(2.0)
        delivered = []
        for _ in range(2):
            try:
                delivered.append(cam.receive(1.0).read_bytes())
            except CameraTimeout:
                pass
        cam.fire().wait(2.0)
        delivered.append(cam.receive(2.0).read_bytes())
        assert r.card[2][1] in delivered
    assert not thread_errors


@pytest.mark.parametrize(
    "name", ["../../evil.JPG", "/etc/x.JPG", "DSC\x00_1.JPG", ".hidden.JPG", "..", "A\\B.JPG"]
)
def test_camera_file_names_become_plain_names(name, thread_errors):
    r = HostileResponder()
    with connected(r) as cam:

        def renamed(data):
            info = ptp.ObjectInfo.parse(data)
            return ptp.ObjectInfo(info.storage_id, info.object_format, info.compressed_size,
                                  0, name, info.capture_date).pack()  # fmt: skip

        r.rewrite_data(ptp.OC_GET_OBJECT_INFO, renamed)
        d = _fire_and_receive(cam)
        check_file_name(d.name, "shot name")
    assert not thread_errors


def test_a_short_get_object_is_retried_and_does_not_block_later_photos(thread_errors):
    r = HostileResponder()
    with connected(r) as cam:
        r.mangle[ptp.OC_GET_OBJECT] = lambda t, c, i, p: [
            container(t, c, i, p[: len(p) // 2]) if t == ptp.DATA else container(t, c, i, p)
        ]
        r.times[-ptp.OC_GET_OBJECT] = 3  # three short answers, then whole ones
        cam.fire().wait(2.0)
        d = cam.receive(3.0)
        assert d.read_bytes() == r.card[1][1]
    assert not thread_errors


def wait_for(done: Callable[[], object], limit_s: float) -> None:
    """Poll ``done()`` until it is true; fail the test after ``limit_s``."""
    deadline = time.monotonic() + limit_s
    while not done():
        assert time.monotonic() < deadline, f"not done within {limit_s:g} s"
        threading.Event().wait(0.01)


SHORT = 1000  # the bytes a camera sends of the photo it always sends short
FIRST_PHOTO = {"generic": "PTP_0001.JPG", "canon": "IMG_0001.JPG", "nikon": "DSC_0001.JPG"}


@pytest.mark.parametrize("personality", sorted(FIRST_PHOTO))
def test_a_photo_the_camera_always_sends_short_is_left_on_it_and_reported(
    personality, thread_errors
):
    first = FIRST_PHOTO[personality]
    r = HostileResponder(personality, short_files={first: SHORT})
    with connected(r) as cam:
        cam.fire().wait(2.0)
        # receive says what became of the photo, in its place
        with pytest.raises(PhotoNotDownloaded) as raised:
            cam.receive(3.0)
        err = raised.value
        assert_clear(err)
        text = str(err)
        assert f"{first} could not be downloaded" in text
        assert f"sent {SHORT} of {len(r.photo(1))} bytes, {GET_OBJECT_ATTEMPTS} times" in text
        if personality == "nikon":  # a capture into the camera's memory: no card holds it
            assert "held in the camera's memory, not on its card: take it again" in text
        else:
            assert "it stays on the camera's card: copy it from there" in text
        got = []
        for _ in range(2):  # the captures after it are plain ones
            cam.fire().wait(2.0)
            got.append(cam.receive(2.0))
        assert [d.name for d in got] == r.taken[1:]
        assert [d.read_bytes() for d in got] == [r.photo(2), r.photo(3)]
        # a bounded number of tries, none since; nothing deleted
        assert r.fetched[first] == GET_OBJECT_ATTEMPTS
        assert not [op for op, _ in r.requests if op == ptp.OC_DELETE_OBJECT]
        if personality != "nikon":
            assert r.card[1][0].filename == first
        assert cam.describe()["left_on_camera"] == [first]
    assert not thread_errors


def test_a_capture_run_goes_on_past_a_photo_the_camera_always_sends_short(tmp_path):
    r = PtpResponder(short_files={"PTP_0002.JPG": SHORT})
    cam = PtpCamera(URI, backend=r)
    session = make_session(tmp_path / "s")
    _, report, events = run_capture(cam, session, count=4, press_s=0.001, receive_timeout_s=0.5,
                                    drain_s=0.3, max_missing=3)  # fmt: skip
    assert report.stopped is RunState.DONE, report.reason
    names = sorted(s.name for s in session.shots)
    assert names == sorted(n for n in r.taken if n != "PTP_0002.JPG")  # each once, none lost
    # the run's events say what became of it, once
    told = [e.message for e in events if e.kind == "missing" and "PTP_0002.JPG" in e.message]
    assert len(told) == 1 and URI in told[0] and f"{SHORT} of {len(r.photo(2))} bytes" in told[0]
    assert report.missing == 1
    assert r.fetched["PTP_0002.JPG"] == GET_OBJECT_ATTEMPTS
    assert r.card[2][0].filename == "PTP_0002.JPG"  # still on the card


def test_a_photo_libgphoto2_cannot_download_is_reported_in_its_place(gphoto2_virtual_camera):
    from rig_benches import Gphoto2Bench

    bench = Gphoto2Bench(gphoto2_virtual_camera)
    cam = bench.camera
    try:
        cam.connect(timeout_s=5)
        bench.refuse_downloads = 1
        cam.fire(press_s=0.005).wait(5.0)
        with pytest.raises(PhotoNotDownloaded) as raised:
            cam.receive(5.0)
        text = str(raised.value)
        assert text.startswith(cam.uri) and "could not be downloaded" in text
        assert "Corrupted data" in text and "it stays on the camera's card" in text
        cam.fire(press_s=0.005).wait(5.0)  # the camera goes on
        assert cam.receive(5.0).read_bytes() in bench.produced
    finally:
        bench.close()


def test_a_capture_run_counts_a_photo_it_cannot_download_at_once(
    gphoto2_virtual_camera, tmp_path
):
    from rig_benches import Gphoto2Bench

    bench = Gphoto2Bench(gphoto2_virtual_camera)
    session = make_session(tmp_path / "s")
    bench.refuse_downloads = 1
    _, report, events = run_capture(bench.camera, session, count=3, receive_timeout_s=30.0,
                                    drain_s=0.3, max_missing=3)  # fmt: skip
    assert report.stopped is RunState.DONE, report.reason
    # the lost photo's fire counts missing, and one more fire makes up the count
    assert (report.fired, report.missing, len(session.shots)) == (4, 1, 3)
    missing = [e.message for e in events if e.kind == "missing"]
    # the camera's reason, at once: not a timeout after 30 s
    assert len(missing) == 1 and "could not be downloaded" in missing[0], missing
    assert report.elapsed_s < 20.0


def test_a_camera_that_stops_mid_get_object_is_retried(thread_errors):
    r = HostileResponder()
    with connected(r) as cam:
        r.mangle[ptp.OC_GET_OBJECT] = lambda t, c, i, p: (
            [container(t, c, i, p)[: 12 + len(p) // 3]] if t == ptp.DATA else []
        )
        r.times[-ptp.OC_GET_OBJECT] = 2
        cam.fire().wait(2.0)
        d = cam.receive(4.0)
        assert d.read_bytes() == r.card[1][1]
    assert not thread_errors


EVENTS = {
    "short": b"\x01\x02\x03",
    "length zero": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, struct.pack("<I", 5), 0),
    "length four": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, struct.pack("<I", 5), 4),
    "length huge": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, b"", 0xFFFFFFFF),
    "sixty-four bytes of params": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, bytes(52)),
    "not an event": container(ptp.DATA, 0x1234, 9, b"xx"),
    "unknown handle": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, struct.pack("<I", 0xDEAD)),
    "odd bytes": container(ptp.EVENT, ptp.EC_OBJECT_ADDED, 0, b"\x01\x02\x03"),
}


@settings(FUZZ, max_examples=20)
@given(garbage=st.lists(st.one_of(st.sampled_from(sorted(EVENTS.values())), st.binary(max_size=64)),
                        min_size=1, max_size=4))  # fmt: skip
def test_garbage_events_leave_the_camera_working(garbage):
    # (hypothesis runs the examples inside one call: no function-scoped fixture)
    r = HostileResponder()
    with caught_thread_errors() as seen:
        with connected(r) as cam:
            r.send_events(*garbage)
            d = _fire_and_receive(cam, receive_s=2.0)
            assert d.name == r.taken[-1]
    assert not seen


def test_an_unknown_handle_the_camera_refuses_does_not_block_photos(thread_errors):
    r = HostileResponder()
    with connected(r) as cam:
        real = r._operation

        def answer(code, tid, params, data_out=None):
            if code in (ptp.OC_GET_OBJECT_INFO, ptp.OC_GET_OBJECT) and params[0] == 0xDEAD:
                return ptp.RC_GENERAL_ERROR, None
            return real(code, tid, params, data_out)

        r._operation = answer
        r.send_events(EVENTS["unknown handle"])
        time.sleep(0.1)
        d = _fire_and_receive(cam, receive_s=2.0)
        assert d.name == r.taken[-1]
    assert not thread_errors


PROP_DESC_VARIANTS = {
    "cut": lambda good: good[:3],
    "unknown data type": lambda good: good[:2] + b"\x77\x00" + good[4:],
    "enum count beyond the data": lambda good: good[:-2] + b"\xff\xff",
    "string with a range": lambda good: ptp.DevicePropDesc(
        ptp.DPC_BATTERY_LEVEL, ptp.DT_STRING, False, "a", "b", "range", ("x", "y", "z")
    ).pack(),
    "string battery": lambda good: ptp.DevicePropDesc(
        ptp.DPC_BATTERY_LEVEL, ptp.DT_STRING, False, "full", "full"
    ).pack(),
    "range of step zero": lambda good: ptp.DevicePropDesc(
        ptp.DPC_BATTERY_LEVEL, ptp.DT_UINT8, False, 0, 5, "range", (0, 0, 0)
    ).pack(),
}


@pytest.mark.parametrize("variant", sorted(PROP_DESC_VARIANTS))
@pytest.mark.parametrize("call", ["settings", "camera_state"])
def test_malformed_property_descriptions(variant, call, thread_errors):
    r = HostileResponder()
    with connected(r) as cam:
        r.rewrite_data(ptp.OC_GET_DEVICE_PROP_DESC, PROP_DESC_VARIANTS[variant])
        err = attempt(getattr(cam, call), limit_s=2.0)
        if err is not None:
            assert_clear(err)
        # the I/O thread lives on: a photo still comes
        assert _fire_and_receive(cam).name == r.taken[-1]
    assert not thread_errors


# -- the firmware's serial line ---------------------------------------------------------------
class HostileFirmware(FirmwareEmulator):
    """The firmware emulator with a rewritten answer: ``reply(line) -> bytes`` or None (the
    firmware's own answer)."""

    def __init__(self, reply: Callable[[str], bytes | None], **kw) -> None:
        super().__init__(**kw)
        self.reply = reply

    def _handle_line(self, line: str) -> None:
        out = self.reply(line)
        if out is None:
            super()._handle_line(line)
            return
        fd = self._master
        if fd is not None and out:
            os.write(fd, out)
            self.lines_received.append(line)


SERIAL_PONGS = {
    "garbage": b"\x00\xff\xfe garbage \x80\r\n",
    "non-ascii pong": "PONG btfcap-shutter 1.0\u00e9\r\n".encode("latin-1"),
    "pong without version": b"PONG btfcap-shutter\r\n",
    "pong with a wrong version": b"PONG btfcap-shutter 99.7-beta\r\n",
    "pong of another device": b"PONG other-thing 1.0\r\n",
    "overlong line": b"X" * 5000,
    "silence": b"",
}


@pytest.mark.parametrize("kind", sorted(SERIAL_PONGS))
def test_serial_connect_against_wrong_handshakes(kind, thread_errors):
    answer = SERIAL_PONGS[kind]
    with HostileFirmware(lambda line: answer if line == "PING" else None) as emu:
        uri = f"serial://{emu.path}?mode=command&heartbeat_ms=200"
        cam = open_serial_camera(uri)
        err = attempt(lambda: cam.connect(timeout_s=0.5), limit_s=1.3)
        cam.close()
    if err is not None:
        assert_clear(err, uri)
    else:
        assert cam.version
    assert not thread_errors


SERIAL_FIRE_REPLIES = {
    "garbage": lambda seq: b"\xde\xad\xbe\xef\r\n",
    "wrong seq": lambda seq: f"FIRED {seq + 1000}\r\n".encode(),
    "huge seq": lambda seq: b"FIRED 999999999999999999999999999999\r\n",
    "negative seq": lambda seq: f"FIRED -{seq}\r\n".encode(),
    "err without seq": lambda seq: b"ERR\r\n",
    "err for another": lambda seq: f"ERR {seq + 1} jam\r\n".encode(),
    "overlong without newline": lambda seq: b"F" * 4000,
    "non-ascii": lambda seq: "FIRED \u0663\r\n".encode(),
    "status answer": lambda seq: b"READY\r\n",
    "pong": lambda seq: b"PONG btfcap-shutter 7\r\n",
    "silence": lambda seq: b"",
}


@pytest.mark.parametrize("kind", sorted(SERIAL_FIRE_REPLIES))
def test_serial_fire_against_wrong_replies(kind, thread_errors):
    make = SERIAL_FIRE_REPLIES[kind]

    def reply(line: str) -> bytes | None:
        if line.startswith("FIRE "):
            return make(int(line.split()[1])) or b""
        return None

    with HostileFirmware(reply, focus_lead_s=0.001) as emu:
        uri = f"serial://{emu.path}?mode=command&reply_ms=200&heartbeat_ms=200"
        cam = open_serial_camera(uri)
        cam.connect(timeout_s=1.0)
        try:
            err = attempt(lambda: cam.fire(press_s=0.01).wait(2.0), limit_s=1.0)
            assert err is not None
            assert_clear(err, uri)
        finally:
            cam.close()
    assert not thread_errors
