"""A PTP camera (ISO 15740 over the USB still-image class) emulated as a pyusb backend.

``usb.core.find(backend=PtpResponder(...))`` finds one still-image device (interface class 6,
bulk-in 0x81, bulk-out 0x02, interrupt-in 0x83); :class:`rig.ptp.camera.PtpCamera` then talks to it
through pyusb exactly as to a camera on libusb. The responder parses command containers, runs
the operation, and queues the data and response containers for bulk-in reads; events go to the
interrupt endpoint. Three personalities:

- ``generic``: ``InitiateCapture`` (0x100E) -> ``ObjectAdded`` (0x4002), ``CaptureComplete``.
- ``nikon``: no InitiateCapture; ``InitiateCaptureRecInSdram`` (0x90C0), ``DeviceReady``
  (0x90C8) busy until the photo is in memory, ``ObjectAddedInSdram`` (0xC101) with handle
  0xFFFF0001 on the interrupt endpoint and in ``GetEvent`` (0x90C7); the SDRAM object is gone
  once fetched.
- ``canon``: EOS style; ``SetRemoteMode``/``SetEventMode`` required before ``RemoteRelease``
  (0x910F), or on newer bodies (``canon_release_on_off``) ``RemoteReleaseOn``/``Off``
  (0x9128/0x9129, parameter 3 = full press); photos are announced only through ``GetEvent``
  (0x9116) records ``ObjectAddedEx``
  (0xC181: size u32, code u32, handle u32, storage u32, format u32, size u32), ended by an
  8-byte record of code 0.

Camera controls: the generic and Nikon cameras list the standard exposure properties (ISO,
exposure time, f-number, white balance, compression, focus mode, battery) with enumerated
allowed values and answer GetDevicePropDesc / GetDevicePropValue / SetDevicePropValue (a value
outside the list answers Invalid_DeviceProp_Value; ``refuse`` names values the camera refuses
although it lists them, as a body whose mode dial decides; ``read_only`` properties it will not
change); each photo records the exposure it was taken at (``exposures``). GetStorageInfo
reports the card (``card_bytes``; a full card answers Store_Full to a capture). Live view: the
Nikon camera answers StartLiveView / GetLiveViewImage (a 384-byte header, then the JPEG) /
EndLiveView; the Canon one sends viewfinder frames (GetViewFinderData records) once its EVF
output property 0xD1B0 is set to the PC with SetDevicePropValueEx; the generic camera has no
live view. Canon EOS bodies do not use the standard properties: this one lists none.

Faults (:class:`ResponderFaults`, drawn from a seeded generator): short packets (a bulk-in read
returns fewer bytes than asked: a short USB transfer), zero-length packets after containers that
end on a packet boundary, stalls (bulk-in answers EPIPE until ``clear_halt``; the transaction's
remaining output is void), an unplug in the middle of a GetObject data phase (every call then
fails with ENODEV; the device re-enumerates after ``replug_after_s``, its card intact), and
repeated ``ObjectAdded`` events. ``short_files`` names photos the camera always sends short: the
GetObject data phase of each carries only the given number of bytes, whatever its ObjectInfo
says, as a camera with a damaged file or a firmware fault does.

``requests`` counts the operations the host asked for, by (operation code, first parameter);
``fetched`` counts the GetObject answers by file name. ``DeleteObject`` (0x100B) removes a file
from the card, so a test sees what a host deleted.
"""

from __future__ import annotations

import array
import errno
import random
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

from rig.ptp import protocol as ptp

PROPERTY_OPS = {
    ptp.OC_GET_DEVICE_PROP_DESC,
    ptp.OC_GET_DEVICE_PROP_VALUE,
    ptp.OC_SET_DEVICE_PROP_VALUE,
}
PersonalityOps = {
    "generic": {ptp.OC_INITIATE_CAPTURE} | PROPERTY_OPS,
    "nikon": {
        ptp.OC_NIKON_CAPTURE_SDRAM,
        ptp.OC_NIKON_DEVICE_READY,
        ptp.OC_NIKON_GET_EVENT,
        ptp.OC_NIKON_START_LIVE_VIEW,
        ptp.OC_NIKON_END_LIVE_VIEW,
        ptp.OC_NIKON_GET_LIVE_VIEW_IMAGE,
    }
    | PROPERTY_OPS,
    "canon": {
        ptp.OC_CANON_SET_REMOTE_MODE,
        ptp.OC_CANON_SET_EVENT_MODE,
        ptp.OC_CANON_REMOTE_RELEASE,
        ptp.OC_CANON_GET_EVENT,
        ptp.OC_CANON_SET_DEVICE_PROP_VALUE_EX,
        ptp.OC_CANON_GET_VIEWFINDER_DATA,
    },
}
NIKON_LIVE_VIEW_HEADER = 384  # bytes before the JPEG in a D750's GetLiveViewImage data


def standard_properties(personality: str) -> dict[int, ptp.DevicePropDesc]:
    """The exposure properties a standard (or Nikon) camera lists, at their power-on values."""
    nikon = personality == "nikon"
    U8, U16, U32 = ptp.DT_UINT8, ptp.DT_UINT16, ptp.DT_UINT32

    def enum(code: int, dt: int, current: int, values: list[int]) -> ptp.DevicePropDesc:
        return ptp.DevicePropDesc(code, dt, True, current, current, "enum", tuple(values))

    props = [
        ptp.DevicePropDesc(ptp.DPC_BATTERY_LEVEL, U8, False, 100, 80, "range", (0, 100, 1)),
        enum(ptp.DPC_EXPOSURE_INDEX, U16, 100, [100, 200, 400, 800, 1600, 3200]),
        # 1/30 ... 1/1000 s in units of 0.1 ms
        enum(ptp.DPC_EXPOSURE_TIME, U32, 50, [333, 166, 80, 50, 40, 20, 10]),
        enum(ptp.DPC_F_NUMBER, U16, 800, [400, 560, 800, 1100, 1600, 2200]),
        enum(ptp.DPC_WHITE_BALANCE, U16, 7, [2, 4, 6, 7] + ([0x8010] if nikon else [])),
        enum(ptp.DPC_COMPRESSION_SETTING, U8, 2, [0, 1, 2, 4, 7]),
        enum(
            ptp.DPC_FOCUS_MODE,
            U16,
            0x8013 if nikon else 1,
            [0x8010, 0x8011, 0x8013] if nikon else [1, 2],
        ),  # fmt: skip
    ]
    return {p.code: p for p in props}


def live_view_jpeg(n: int, size: tuple[int, int] = (160, 106)) -> bytes:
    """Live-view frame ``n``: a small JPEG whose bytes differ frame to frame."""
    import cv2
    import numpy as np

    w, h = size
    img = np.full((h, w, 3), 90, np.uint8)
    x = (8 * n) % w
    img[:, x : x + 6] = 250  # a bright bar that moves from frame to frame
    cv2.putText(img, f"LV {n}", (4, h - 6), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255))
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return buf.tobytes()


BASE_OPS = {
    ptp.OC_GET_DEVICE_INFO,
    ptp.OC_OPEN_SESSION,
    ptp.OC_CLOSE_SESSION,
    ptp.OC_GET_STORAGE_IDS,
    ptp.OC_GET_STORAGE_INFO,
    ptp.OC_GET_OBJECT_HANDLES,
    ptp.OC_GET_OBJECT_INFO,
    ptp.OC_GET_OBJECT,
    ptp.OC_DELETE_OBJECT,
}
IDENTITY = {
    "generic": (0x1209, 0x0001, "btfcap", "PTP responder", 0x00000000),
    "nikon": (0x04B0, 0x0441, "Nikon Corporation", "D750 (emulated)", ptp.VENDOR_NIKON),
    "canon": (0x04A9, 0x3294, "Canon Inc.", "EOS 80D (emulated)", ptp.VENDOR_CANON),
}
STORAGE_ID = 0x00010001
EP_IN, EP_OUT, EP_INT = 0x81, 0x02, 0x83
RC_INVALID_PARAMETER = 0x201D


@dataclass
class ResponderFaults:
    """Probabilities of the responder's faults (each drawn per opportunity)."""

    short_packet: float = 0.0  # a bulk-in read returns a short transfer
    stall: float = 0.0  # a bulk-in read at the start of a container stalls the pipe
    unplug_mid_transfer: float = 0.0  # a GetObject data phase is cut by an unplug
    duplicate_event: float = 0.0  # an ObjectAdded event is sent twice
    unplug_after_live_frames: int | None = None  # the cable goes during live-view frame N + 1
    seed: int = 0


def _gone() -> usb.core.USBError:
    return usb.core.USBError(
        "No such device (it may have been disconnected)", error_code=-4, errno=errno.ENODEV
    )


def _stall() -> usb.core.USBError:
    return usb.core.USBError("Pipe error", error_code=-9, errno=errno.EPIPE)


def _timeout() -> usb.core.USBError:
    return usb.core.USBTimeoutError("Operation timed out", error_code=-7, errno=errno.ETIMEDOUT)


def default_photo(n: int) -> bytes:
    """A JPEG-framed blob of 20-60 kB (several USB packets), different for each ``n``."""
    rng = random.Random(n)
    body = rng.randbytes(rng.randint(20_000, 60_000)).replace(b"\xff\xd9", b"\xff\x00")
    return b"\xff\xd8\xff\xe0" + body + b"\xff\xd9"


class PtpResponder(usb.backend.IBackend):
    """One emulated PTP camera, as a pyusb backend."""

    def __init__(
        self,
        personality: str = "generic",
        *,
        serial: str = "000001",
        photo: Callable[[int], bytes] = default_photo,
        capture_s: float = 0.01,
        max_packet: int = 512,
        faults: ResponderFaults | None = None,
        replug_after_s: float = 0.2,
        preload: int = 0,
        canon_release_on_off: bool = False,
        refuse: dict[int, set[int]] | None = None,
        read_only: set[int] | None = None,
        card_bytes: int = 8 << 30,
        short_files: dict[str, int] | None = None,
    ) -> None:
        if personality not in IDENTITY:
            raise ValueError(f"personality must be one of {sorted(IDENTITY)}, got {personality!r}")
        self.personality = personality
        vid, pid, manufacturer, model, vendor = IDENTITY[personality]
        self.vid, self.pid = vid, pid
        ops = BASE_OPS | PersonalityOps[personality]
        if personality == "canon" and canon_release_on_off:  # newer EOS bodies
            ops = (ops - {ptp.OC_CANON_REMOTE_RELEASE}) | {
                ptp.OC_CANON_REMOTE_RELEASE_ON,
                ptp.OC_CANON_REMOTE_RELEASE_OFF,
            }
        self.props = {} if personality == "canon" else standard_properties(personality)
        for code in read_only or set():
            p = self.props[code]
            self.props[code] = ptp.DevicePropDesc(
                p.code, p.data_type, False, p.default, p.current, p.form, p.values
            )
        self.refuse = {k: set(v) for k, v in (refuse or {}).items()}
        self.card_bytes = card_bytes
        self.short_files = dict(short_files or {})  # file name -> bytes its GetObject carries
        self.requests: Counter[tuple[int, int]] = Counter()  # (operation, first parameter)
        self.fetched: Counter[str] = Counter()  # GetObject answers by file name
        self.evf_output = 0  # Canon: where the viewfinder goes (2: the PC)
        self.live_view_on = False
        self.live_frames = 0
        self.exposures: list[dict[int, int | str]] = []  # per photo taken: property -> value
        self.info = ptp.DeviceInfo(
            standard_version=100,
            vendor_extension_id=vendor,
            vendor_extension_desc=f"{manufacturer} PTP extensions" if vendor else "",
            operations=frozenset(ops),
            events=frozenset({ptp.EC_OBJECT_ADDED, ptp.EC_CAPTURE_COMPLETE}),
            manufacturer=manufacturer,
            model=model,
            device_version="1.0",
            serial_number=serial,
            properties=frozenset(self.props),
        )
        self.photo = photo
        self.capture_s = capture_s
        self.max_packet = max_packet
        self.faults = faults or ResponderFaults()
        self.rng = random.Random(self.faults.seed)
        self.replug_after_s = replug_after_s
        self.strings = {1: manufacturer, 2: model, 3: serial}
        self._lock = threading.Condition(threading.RLock())
        self.generation = 0
        self.plugged = True
        self._replug_at: float | None = None
        # the camera's state (survives an unplug: it is the card)
        self.card: dict[int, tuple[ptp.ObjectInfo, bytes]] = {}
        self.sdram: tuple[ptp.ObjectInfo, bytes] | None = None
        self._next_handle = 1
        self.shots_taken = 0
        self.taken: list[str] = []  # filenames of every photo the camera took
        self.stats = {"stalls": 0, "short_reads": 0, "zlps": 0, "unplugs": 0,
                      "duplicate_events": 0, "transactions": 0}  # fmt: skip
        for _ in range(preload):
            self._take_photo(to_card=True)
        self._reset_link()

    # -- link state (lost on unplug) --------------------------------------------------------
    def _reset_link(self) -> None:
        self.session_id: int | None = None
        self.remote_mode = False
        self._in_buf = b""
        self._out: list[bytearray] = []  # containers waiting for bulk-in reads
        self._zlp_due = False
        self._halted: set[int] = set()
        self._events: list[bytes] = []
        self._nikon_events: list[tuple[int, int]] = []
        self._canon_events: list[bytes] = []
        self._scheduled: list[tuple[float, Callable[[], None]]] = []
        self._capturing = False
        self._cur_op: int | None = None
        self._sent_in_container = 0
        self._unplug_next = False
        self._data_out_for: tuple[int, int, tuple[int, ...]] | None = None  # (code, tid, params)
        self.live_view_on = False
        self.evf_output = 0

    def unplug(self) -> None:
        """Pull the cable: every call fails with ENODEV; re-enumerates after replug_after_s."""
        with self._lock:
            if not self.plugged:
                return
            self.plugged = False
            self.stats["unplugs"] += 1
            self._replug_at = time.monotonic() + self.replug_after_s
            # a capture in progress still completes onto the card
            for _, fn in self._scheduled:
                fn()
            self._reset_link()
            self._lock.notify_all()

    def replug(self) -> None:
        with self._lock:
            self.plugged = True
            self.generation += 1
            self._replug_at = None

    def _check_replug(self) -> None:
        if not self.plugged and self._replug_at is not None and time.monotonic() >= self._replug_at:
            self.replug()

    # -- the camera -------------------------------------------------------------------------
    def _take_photo(self, to_card: bool) -> int:
        self.shots_taken += 1
        n = self.shots_taken
        prefix = {"generic": "PTP", "nikon": "DSC", "canon": "IMG"}[self.personality]
        data = self.photo(n)
        name = f"{prefix}_{n:04d}.JPG"
        date = time.strftime("%Y%m%dT%H%M%S", time.localtime()) + f".{n % 10}"
        info = ptp.ObjectInfo(STORAGE_ID, 0x3801, len(data), 0, name, date)
        self.taken.append(name)
        self.exposures.append({code: p.current for code, p in self.props.items()})
        if self.personality == "nikon":
            self.live_view_on = False  # a Nikon leaves live view to take a photo
        if not to_card:
            self.sdram = (info, data)
            return ptp.NIKON_SDRAM_HANDLE
        handle = self._next_handle
        self._next_handle += 1
        self.card[handle] = (info, data)
        return handle

    def _event(self, code: int, *params: int) -> None:
        body = struct.pack(f"<{len(params)}I", *params)
        self._events.append(ptp.HEADER.pack(ptp.HEADER.size + len(body), ptp.EVENT, code, 0) + body)

    def _due(self) -> None:
        now = time.monotonic()
        due = [item for item in self._scheduled if item[0] <= now]
        if due:
            self._scheduled = [item for item in self._scheduled if item[0] > now]
            for _, fn in due:
                fn()
            self._lock.notify_all()

    def _schedule_capture(self, tid: int) -> None:
        self._capturing = True

        def done() -> None:
            self._capturing = False
            if self.personality == "nikon":
                handle = self._take_photo(to_card=False)
                self._nikon_events.append((ptp.EC_NIKON_OBJECT_ADDED_IN_SDRAM, handle))
                self._event(ptp.EC_NIKON_OBJECT_ADDED_IN_SDRAM, handle)
            elif self.personality == "canon":
                handle = self._take_photo(to_card=True)
                info = self.card[handle][0]
                rec = struct.pack("<IIIIII", 24, ptp.EC_CANON_OBJECT_ADDED_EX, handle,
                                  STORAGE_ID, info.object_format, info.compressed_size)  # fmt: skip
                self._canon_events.append(rec)
                if self.rng.random() < self.faults.duplicate_event:
                    self.stats["duplicate_events"] += 1
                    self._canon_events.append(rec)
            else:
                handle = self._take_photo(to_card=True)
                self._event(ptp.EC_OBJECT_ADDED, handle)
                if self.rng.random() < self.faults.duplicate_event:
                    self.stats["duplicate_events"] += 1
                    self._event(ptp.EC_OBJECT_ADDED, handle)
                self._event(ptp.EC_CAPTURE_COMPLETE, tid)

        self._scheduled.append((time.monotonic() + self.capture_s, done))

    def _card_free_bytes(self) -> int:
        return max(0, self.card_bytes - sum(len(d) for _, d in self.card.values()))

    def _property_operation(
        self, code: int, params: tuple[int, ...], data_out: bytes | None
    ) -> tuple[int, bytes | None]:
        prop = self.props.get(params[0] if params else 0)
        if prop is None:
            return ptp.RC_DEVICE_PROP_NOT_SUPPORTED, None
        if code == ptp.OC_GET_DEVICE_PROP_DESC:
            return ptp.RC_OK, prop.pack()
        if code == ptp.OC_GET_DEVICE_PROP_VALUE:
            return ptp.RC_OK, ptp.pack_value(prop.data_type, prop.current)
        # SetDevicePropValue
        if data_out is None:
            return RC_INVALID_PARAMETER, None
        try:
            value = ptp.read_value(ptp.Reader(data_out), prop.data_type)
        except ptp.CameraError:
            return ptp.RC_INVALID_DEVICE_PROP_FORMAT, None
        if not prop.writable:
            return ptp.RC_ACCESS_DENIED, None
        if value not in prop.allowed() or value in self.refuse.get(prop.code, set()):
            return ptp.RC_INVALID_DEVICE_PROP_VALUE, None
        self.props[prop.code] = ptp.DevicePropDesc(
            prop.code, prop.data_type, prop.writable, prop.default, value, prop.form, prop.values
        )
        self._event(ptp.EC_DEVICE_PROP_CHANGED, prop.code)
        return ptp.RC_OK, None

    def _live_view_operation(
        self, code: int, params: tuple[int, ...], data_out: bytes | None
    ) -> tuple[int, bytes | None]:
        if code == ptp.OC_NIKON_START_LIVE_VIEW:
            self.live_view_on = True
            return ptp.RC_OK, None
        if code == ptp.OC_NIKON_END_LIVE_VIEW:
            self.live_view_on = False
            return ptp.RC_OK, None
        if code == ptp.OC_CANON_SET_DEVICE_PROP_VALUE_EX:
            # data: size u32, property u32, value u32 (only the EVF output device is emulated)
            if data_out is None or len(data_out) < 12:
                return RC_INVALID_PARAMETER, None
            _, prop, value = struct.unpack_from("<III", data_out)
            if prop != ptp.DPC_CANON_EVF_OUTPUT_DEVICE:
                return ptp.RC_DEVICE_PROP_NOT_SUPPORTED, None
            self.evf_output = value
            return ptp.RC_OK, None
        # a frame: GetLiveViewImage (Nikon) or GetViewFinderData (Canon)
        if code == ptp.OC_NIKON_GET_LIVE_VIEW_IMAGE and not self.live_view_on:
            return ptp.RC_NIKON_NOT_LIVE_VIEW, None
        if code == ptp.OC_CANON_GET_VIEWFINDER_DATA and self.evf_output & 2 == 0:
            return ptp.RC_CANON_NOT_READY, None
        limit = self.faults.unplug_after_live_frames
        if limit is not None and self.live_frames == limit:
            self._unplug_next = True  # the cable goes while this frame is read
        self.live_frames += 1
        jpeg = live_view_jpeg(self.live_frames)
        if code == ptp.OC_NIKON_GET_LIVE_VIEW_IMAGE:
            return ptp.RC_OK, bytes(NIKON_LIVE_VIEW_HEADER) + jpeg
        record = struct.pack("<II", 8 + len(jpeg), 1) + jpeg  # type 1: the JPEG
        return ptp.RC_OK, record + struct.pack("<II", 8, 0)

    def _operation(
        self, code: int, tid: int, params: tuple[int, ...], data_out: bytes | None = None
    ) -> tuple[int, bytes | None]:
        """Run one operation: (response code, data-in payload or None)."""
        self.stats["transactions"] += 1
        self.requests[(code, params[0] if params else 0)] += 1
        if code not in self.info.operations:
            return ptp.RC_OPERATION_NOT_SUPPORTED, None
        if code == ptp.OC_GET_DEVICE_INFO:
            return ptp.RC_OK, self.info.pack()
        if code == ptp.OC_OPEN_SESSION:
            if not params or params[0] == 0:
                return RC_INVALID_PARAMETER, None
            if self.session_id is not None:
                return ptp.RC_SESSION_ALREADY_OPEN, None
            self.session_id = params[0]
            return ptp.RC_OK, None
        if self.session_id is None:
            return ptp.RC_SESSION_NOT_OPEN, None
        if code == ptp.OC_CLOSE_SESSION:
            self.session_id = None
            return ptp.RC_OK, None
        if code == ptp.OC_GET_STORAGE_IDS:
            return ptp.RC_OK, ptp.pack_u32_array([STORAGE_ID])
        if code == ptp.OC_GET_STORAGE_INFO:
            if not params or params[0] != STORAGE_ID:
                return 0x2008, None  # Invalid_StorageID
            free = self._card_free_bytes()
            info = ptp.StorageInfo(0x0004, self.card_bytes, free, free // 50_000, "SD card")
            return ptp.RC_OK, info.pack()
        if code in PROPERTY_OPS:
            return self._property_operation(code, params, data_out)
        if code in (
            ptp.OC_NIKON_START_LIVE_VIEW,
            ptp.OC_NIKON_END_LIVE_VIEW,
            ptp.OC_NIKON_GET_LIVE_VIEW_IMAGE,
            ptp.OC_CANON_SET_DEVICE_PROP_VALUE_EX,
            ptp.OC_CANON_GET_VIEWFINDER_DATA,
        ):
            return self._live_view_operation(code, params, data_out)
        if code == ptp.OC_GET_OBJECT_HANDLES:
            return ptp.RC_OK, ptp.pack_u32_array(sorted(self.card))
        if code in (ptp.OC_GET_OBJECT_INFO, ptp.OC_GET_OBJECT):
            handle = params[0] if params else 0
            if handle == ptp.NIKON_SDRAM_HANDLE and self.sdram is not None:
                obj = self.sdram
            elif handle in self.card:
                obj = self.card[handle]
            else:
                return ptp.RC_INVALID_OBJECT_HANDLE, None
            if code == ptp.OC_GET_OBJECT_INFO:
                return ptp.RC_OK, obj[0].pack()
            self.fetched[obj[0].filename] += 1
            short = self.short_files.get(obj[0].filename)
            return ptp.RC_OK, obj[1] if short is None else obj[1][:short]
        if code == ptp.OC_DELETE_OBJECT:
            if not params or params[0] not in self.card:
                return ptp.RC_INVALID_OBJECT_HANDLE, None
            del self.card[params[0]]
            return ptp.RC_OK, None
        if code == ptp.OC_INITIATE_CAPTURE or code == ptp.OC_NIKON_CAPTURE_SDRAM:
            if self._capturing:
                return ptp.RC_DEVICE_BUSY, None
            if self._card_free_bytes() < 50_000:
                return ptp.RC_STORE_FULL, None
            self._schedule_capture(tid)
            return ptp.RC_OK, None
        if code == ptp.OC_NIKON_DEVICE_READY:
            return (ptp.RC_DEVICE_BUSY if self._capturing else ptp.RC_OK), None
        if code == ptp.OC_NIKON_GET_EVENT:
            events, self._nikon_events = self._nikon_events, []
            body = struct.pack("<H", len(events)) + b"".join(
                struct.pack("<HI", c, p) for c, p in events
            )
            return ptp.RC_OK, body
        if code in (ptp.OC_CANON_SET_REMOTE_MODE, ptp.OC_CANON_SET_EVENT_MODE):
            self.remote_mode = True
            return ptp.RC_OK, None
        if code == ptp.OC_CANON_REMOTE_RELEASE:
            if not self.remote_mode:
                return ptp.RC_GENERAL_ERROR, None
            if self._capturing:
                return ptp.RC_DEVICE_BUSY, None
            self._schedule_capture(tid)
            return ptp.RC_OK, None
        if code == ptp.OC_CANON_REMOTE_RELEASE_ON:  # param 3: full press (focus + shutter)
            if not self.remote_mode:
                return ptp.RC_GENERAL_ERROR, None
            if self._capturing:
                return ptp.RC_DEVICE_BUSY, None
            if params and params[0] & 2:
                self._schedule_capture(tid)
            return ptp.RC_OK, None
        if code == ptp.OC_CANON_REMOTE_RELEASE_OFF:
            return ptp.RC_OK, None
        if code == ptp.OC_CANON_GET_EVENT:
            records, self._canon_events = self._canon_events, []
            return ptp.RC_OK, b"".join(records) + struct.pack("<II", 8, 0)
        return ptp.RC_OPERATION_NOT_SUPPORTED, None

    def _handle_container(self, raw: bytes) -> None:
        length, ctype, code, tid = ptp.HEADER.unpack_from(raw)
        data_out: bytes | None = None
        if ctype == ptp.DATA:
            pending, self._data_out_for = self._data_out_for, None
            if pending is None or pending[:2] != (code, tid):
                return  # stray data: no command waits for it
            code, tid, params = pending
            data_out = raw[ptp.HEADER.size : length]
        elif ctype != ptp.COMMAND:
            return
        else:
            n = (length - ptp.HEADER.size) // 4
            params = struct.unpack_from(f"<{n}I", raw, ptp.HEADER.size)
            if code in ptp.DATA_OUT_OPERATIONS and code in self.info.operations:
                self._data_out_for = (code, tid, params)  # the data container follows
                return
        rc, data = self._operation(code, tid, params, data_out)
        self._cur_op = code
        if data is not None:
            self._out.append(
                bytearray(ptp.HEADER.pack(ptp.HEADER.size + len(data), ptp.DATA, code, tid) + data)
            )
        self._out.append(bytearray(ptp.HEADER.pack(ptp.HEADER.size, ptp.RESPONSE, rc, tid)))
        self._sent_in_container = 0

    # -- pyusb backend ----------------------------------------------------------------------
    def _handle_ok(self, handle: Any) -> None:
        self._check_replug()
        if not self.plugged or handle.generation != self.generation:
            raise _gone()
        self._due()

    def enumerate_devices(self) -> Any:
        with self._lock:
            self._check_replug()
            if self.plugged:
                yield SimpleNamespace(generation=self.generation)

    def get_device_descriptor(self, dev: Any) -> Any:
        return SimpleNamespace(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=self.vid, idProduct=self.pid,
            bcdDevice=0x0100, iManufacturer=1, iProduct=2, iSerialNumber=3,
            bNumConfigurations=1, address=dev.generation + 2, bus=1, port_number=1,
            port_numbers=(1,), speed=3,
        )  # fmt: skip

    def get_configuration_descriptor(self, dev: Any, config: int) -> Any:
        if config != 0:
            raise IndexError(f"configuration {config}")
        return SimpleNamespace(
            bLength=9, bDescriptorType=2, wTotalLength=39, bNumInterfaces=1,
            bConfigurationValue=1, iConfiguration=0, bmAttributes=0xC0, bMaxPower=50,
            extra_descriptors=[],
        )  # fmt: skip

    def get_interface_descriptor(self, dev: Any, intf: int, alt: int, config: int) -> Any:
        if intf != 0 or alt != 0 or config != 0:
            raise IndexError(f"interface {intf} alt {alt}")
        return SimpleNamespace(
            bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0,
            bNumEndpoints=3, bInterfaceClass=ptp.STILL_IMAGE_CLASS, bInterfaceSubClass=1,
            bInterfaceProtocol=1, iInterface=0, extra_descriptors=[],
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev: Any, ep: int, intf: int, alt: int, config: int) -> Any:
        mp = self.max_packet
        table = [(EP_IN, 2, mp, 0), (EP_OUT, 2, mp, 0), (EP_INT, 3, 64, 8)]
        if not 0 <= ep < len(table):
            raise IndexError(f"endpoint {ep}")
        address, attrs, size, interval = table[ep]
        return SimpleNamespace(
            bLength=7, bDescriptorType=5, bEndpointAddress=address, bmAttributes=attrs,
            wMaxPacketSize=size, bInterval=interval, bRefresh=0, bSynchAddress=0,
            extra_descriptors=[],
        )  # fmt: skip

    def open_device(self, dev: Any) -> Any:
        with self._lock:
            self._check_replug()
            if not self.plugged or dev.generation != self.generation:
                raise _gone()
            return SimpleNamespace(generation=dev.generation)

    def close_device(self, dev_handle: Any) -> None:
        pass

    def set_configuration(self, dev_handle: Any, config_value: int) -> None:
        with self._lock:
            self._handle_ok(dev_handle)

    def get_configuration(self, dev_handle: Any) -> int:
        with self._lock:
            self._handle_ok(dev_handle)
            return 1

    def set_interface_altsetting(self, dev_handle: Any, intf: int, altsetting: int) -> None:
        pass

    def claim_interface(self, dev_handle: Any, intf: int) -> None:
        with self._lock:
            self._handle_ok(dev_handle)

    def release_interface(self, dev_handle: Any, intf: int) -> None:
        pass

    def is_kernel_driver_active(self, dev_handle: Any, intf: int) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle: Any, intf: int) -> None:
        pass

    def clear_halt(self, dev_handle: Any, ep: int) -> None:
        with self._lock:
            self._handle_ok(dev_handle)
            self._halted.discard(ep)

    def reset_device(self, dev_handle: Any) -> None:
        with self._lock:
            self._handle_ok(dev_handle)
            self._reset_link()

    def bulk_write(self, dev_handle: Any, ep: int, intf: int, data: Any, timeout: int) -> int:
        with self._lock:
            self._handle_ok(dev_handle)
            if ep in self._halted:
                raise _stall()
            chunk = bytes(data)
            self._in_buf += chunk
            while len(self._in_buf) >= ptp.HEADER.size:
                (length,) = struct.unpack_from("<I", self._in_buf)
                if length < ptp.HEADER.size:
                    self._in_buf = b""  # garbage: a real device would stall; drop it
                    break
                if len(self._in_buf) < length:
                    break
                raw, self._in_buf = self._in_buf[:length], self._in_buf[length:]
                self._out.clear()  # a new command voids whatever was not read
                self._handle_container(raw)
            self._lock.notify_all()
            return len(chunk)

    def bulk_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        with self._lock:
            self._handle_ok(dev_handle)
            if ep in self._halted:
                raise _stall()
            if self._zlp_due:
                self._zlp_due = False
                self.stats["zlps"] += 1
                return 0
            deadline = time.monotonic() + timeout / 1000.0
            while not self._out:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise _timeout()
                self._lock.wait(left)
                self._handle_ok(dev_handle)
            current = self._out[0]
            fresh = self._sent_in_container == 0
            if fresh and self.rng.random() < self.faults.stall:
                self._halted.add(EP_IN)
                self._out.clear()
                self.stats["stalls"] += 1
                raise _stall()
            room = len(buff) * buff.itemsize
            n = min(room, len(current))
            if n > 1 and self.rng.random() < self.faults.short_packet:
                n = self.rng.randint(1, min(n - 1, self.max_packet - 1))
                self.stats["short_reads"] += 1
            else:
                # a transfer is whole packets and ends on a short one (or the buffer's end)
                n = n if n == len(current) else (n // self.max_packet) * self.max_packet or n
            if self._unplug_next:
                self._unplug_next = False
                self.unplug()
                raise _gone()
            if (
                self._cur_op == ptp.OC_GET_OBJECT
                and current[4:6] == struct.pack("<H", ptp.DATA)
                and n > 2 * ptp.HEADER.size
                and self.rng.random() < self.faults.unplug_mid_transfer
            ):
                n //= 2  # part of the photo gets through, then the cable goes
                self._unplug_next = True
            payload = bytes(current[:n])
            del current[:n]
            self._sent_in_container += n
            buff[:n] = array.array("B", payload)
            if not current:
                self._out.pop(0)
                total = self._sent_in_container
                self._sent_in_container = 0
                if total % self.max_packet == 0:
                    self._zlp_due = True
            return n

    def intr_read(self, dev_handle: Any, ep: int, intf: int, buff: Any, timeout: int) -> int:
        with self._lock:
            self._handle_ok(dev_handle)
            deadline = time.monotonic() + timeout / 1000.0
            while not self._events:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise _timeout()
                next_due = min((t for t, _ in self._scheduled), default=None)
                if next_due is not None:
                    left = max(0.0, min(left, next_due - time.monotonic()))
                wait = left
                self._lock.wait(wait)
                self._handle_ok(dev_handle)
            event = self._events.pop(0)
            n = min(len(event), len(buff))
            buff[:n] = array.array("B", event[:n])
            return n

    def ctrl_transfer(
        self, dev_handle: Any, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
        data: Any, timeout: int,
    ) -> int:  # fmt: skip
        with self._lock:
            self._handle_ok(dev_handle)
            if bmRequestType == 0x80 and bRequest == 0x06 and wValue >> 8 == 3:  # string
                index = wValue & 0xFF
                if index == 0:
                    desc = b"\x04\x03\x09\x04"
                else:
                    text = self.strings.get(index, "").encode("utf-16-le")
                    desc = bytes([2 + len(text), 3]) + text
                n = min(len(desc), len(data))
                data[:n] = array.array("B", desc[:n])
                return n
            if bmRequestType == 0xA1 and bRequest == ptp.REQ_GET_DEVICE_STATUS:
                status = struct.pack("<HH", 4, ptp.RC_OK)
                n = min(len(status), len(data))
                data[:n] = array.array("B", status[:n])
                return n
            if bmRequestType == 0x21 and bRequest == ptp.REQ_DEVICE_RESET:
                self.session_id = None
                self._out.clear()
                self._halted.clear()
                return 0
            if bmRequestType == 0x21 and bRequest == ptp.REQ_CANCEL:
                self._out.clear()
                return 0
            raise _stall()
