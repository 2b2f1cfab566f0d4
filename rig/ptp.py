"""``ptp://`` or ``ptp://VID:PID``: a camera over PTP (ISO 15740) on USB, with pyusb.

The still-image class transport: every operation is a transaction of a *command* container on
the bulk-out endpoint, an optional *data* container in either direction, and a *response*
container on bulk-in; containers start with ``length u32, type u16 (1 command, 2 data,
3 response, 4 event), code u16, transaction id u32`` and command/response carry up to five u32
parameters. Events arrive as event containers on the interrupt endpoint.

Capture, by what the device offers in its DeviceInfo:

- ``InitiateCapture`` (0x100E): the standard; the photo is announced by ``ObjectAdded``
  (0x4002) on the interrupt endpoint.
- Nikon ``InitiateCaptureRecInSdram`` (0x90C0) with ``DeviceReady`` (0x90C8) polling: the photo
  waits in the camera's memory as object 0xFFFF0001, announced by ``ObjectAddedInSdram``
  (0xC101) on the interrupt endpoint or in Nikon ``GetEvent`` (0x90C7).
- Canon EOS ``SetRemoteMode`` (0x9114) + ``SetEventMode`` (0x9115) at connect, then
  ``RemoteRelease`` (0x910F) (or ``RemoteReleaseOn/Off`` 0x9128/0x9129); EOS cameras report
  through ``GetEvent`` (0x9116) polls, whose records ``ObjectAddedEx`` (0xC181) carry the handle.

Every photo is then fetched with ``GetObjectInfo`` (0x1008) and ``GetObject`` (0x1009).

Robustness: reads accumulate until a container's declared length is in hand (short packets,
zero-length packets); a stalled endpoint (EPIPE) is cleared (``clear_halt``, class request Get
Device Status) and a read-only operation is retried; a device that disappears (ENODEV) marks the
camera gone at once. On reconnect the host lists the card's objects and fetches the ones it was
told of (or that appeared) but never received, so a photo whose download an unplug cut is
delivered after the re-plug. One I/O thread owns the device.

Query parameters: ``event_ms`` (50: interrupt-endpoint poll slice), ``timeout_ms`` (3000: one
USB transfer), ``capture_timeout_ms`` (10000).
"""

from __future__ import annotations

import errno
import queue
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rig.camera import (
    CameraBusy,
    CameraDisconnected,
    CameraError,
    CameraTimeout,
    Delivery,
    DeliveryQueue,
    Status,
)
from rig.uri import CameraUri, parse_camera_uri

# container types
COMMAND, DATA, RESPONSE, EVENT = 1, 2, 3, 4
HEADER = struct.Struct("<IHHI")

# operation codes
OC_GET_DEVICE_INFO = 0x1001
OC_OPEN_SESSION = 0x1002
OC_CLOSE_SESSION = 0x1003
OC_GET_STORAGE_IDS = 0x1004
OC_GET_OBJECT_HANDLES = 0x1007
OC_GET_OBJECT_INFO = 0x1008
OC_GET_OBJECT = 0x1009
OC_INITIATE_CAPTURE = 0x100E
OC_NIKON_CAPTURE_SDRAM = 0x90C0
OC_NIKON_GET_EVENT = 0x90C7
OC_NIKON_DEVICE_READY = 0x90C8
OC_CANON_REMOTE_RELEASE = 0x910F
OC_CANON_SET_REMOTE_MODE = 0x9114
OC_CANON_SET_EVENT_MODE = 0x9115
OC_CANON_GET_EVENT = 0x9116
OC_CANON_REMOTE_RELEASE_ON = 0x9128
OC_CANON_REMOTE_RELEASE_OFF = 0x9129

# response codes
RC_OK = 0x2001
RC_GENERAL_ERROR = 0x2002
RC_SESSION_NOT_OPEN = 0x2003
RC_OPERATION_NOT_SUPPORTED = 0x2005
RC_INVALID_OBJECT_HANDLE = 0x2009
RC_STORE_FULL = 0x200C
RC_DEVICE_BUSY = 0x2019
RC_SESSION_ALREADY_OPEN = 0x201E

# event codes
EC_OBJECT_ADDED = 0x4002
EC_CAPTURE_COMPLETE = 0x400D
EC_NIKON_OBJECT_ADDED_IN_SDRAM = 0xC101
EC_CANON_OBJECT_ADDED_EX = 0xC181

# still-image class requests
REQ_CANCEL = 0x64
REQ_DEVICE_RESET = 0x66
REQ_GET_DEVICE_STATUS = 0x67

VENDOR_NIKON = 0x0000000A
VENDOR_CANON = 0x0000000B
NIKON_SDRAM_HANDLE = 0xFFFF0001
IDEMPOTENT = {
    OC_GET_DEVICE_INFO,
    OC_GET_STORAGE_IDS,
    OC_GET_OBJECT_HANDLES,
    OC_GET_OBJECT_INFO,
    OC_GET_OBJECT,
    OC_NIKON_GET_EVENT,
    OC_NIKON_DEVICE_READY,
    OC_CANON_GET_EVENT,
}
STILL_IMAGE_CLASS = 6


class PtpError(CameraError):
    """The device answered an operation with a response code other than OK."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class PtpStall(CameraError):
    """An endpoint stalled during a transaction (cleared; the transaction is void)."""


# -- datasets --------------------------------------------------------------------------------
class Reader:
    """Little-endian PTP dataset reader (u8/u16/u32/u64, arrays, UCS-2 strings)."""

    def __init__(self, data: bytes) -> None:
        self.data = bytes(data)
        self.pos = 0

    def _take(self, fmt: str) -> Any:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise CameraError(f"PTP dataset truncated at byte {self.pos} (needs {size} more)")
        (value,) = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return value

    def u8(self) -> int:
        return int(self._take("<B"))

    def u16(self) -> int:
        return int(self._take("<H"))

    def u32(self) -> int:
        return int(self._take("<I"))

    def u16_array(self) -> list[int]:
        return [self.u16() for _ in range(self.u32())]

    def u32_array(self) -> list[int]:
        return [self.u32() for _ in range(self.u32())]

    def string(self) -> str:
        n = self.u8()
        if n == 0:
            return ""
        raw = self.data[self.pos : self.pos + 2 * n]
        if len(raw) < 2 * n:
            raise CameraError(f"PTP string truncated at byte {self.pos}")
        self.pos += 2 * n
        return raw.decode("utf-16-le").rstrip("\x00")


def pack_string(text: str) -> bytes:
    """A PTP string: u8 character count including the terminating NUL, then UCS-2 LE."""
    if not text:
        return b"\x00"
    encoded = (text + "\x00").encode("utf-16-le")
    return struct.pack("<B", len(encoded) // 2) + encoded


def pack_u16_array(values: list[int]) -> bytes:
    return struct.pack(f"<I{len(values)}H", len(values), *values)


def pack_u32_array(values: list[int]) -> bytes:
    return struct.pack(f"<I{len(values)}I", len(values), *values)


@dataclass(frozen=True)
class DeviceInfo:
    standard_version: int
    vendor_extension_id: int
    vendor_extension_desc: str
    operations: frozenset[int]
    events: frozenset[int]
    manufacturer: str
    model: str
    device_version: str
    serial_number: str

    @classmethod
    def parse(cls, data: bytes) -> DeviceInfo:
        r = Reader(data)
        std = r.u16()
        vendor = r.u32()
        r.u16()  # vendor extension version
        desc = r.string()
        r.u16()  # functional mode
        ops = r.u16_array()
        events = r.u16_array()
        r.u16_array()  # device properties
        r.u16_array()  # capture formats
        r.u16_array()  # image formats
        return cls(
            standard_version=std,
            vendor_extension_id=vendor,
            vendor_extension_desc=desc,
            operations=frozenset(ops),
            events=frozenset(events),
            manufacturer=r.string(),
            model=r.string(),
            device_version=r.string(),
            serial_number=r.string(),
        )

    def pack(self) -> bytes:
        return b"".join(
            [
                struct.pack("<HIH", self.standard_version, self.vendor_extension_id, 100),
                pack_string(self.vendor_extension_desc),
                struct.pack("<H", 0),
                pack_u16_array(sorted(self.operations)),
                pack_u16_array(sorted(self.events)),
                pack_u16_array([]),
                pack_u16_array([0x3801]),
                pack_u16_array([0x3801]),
                pack_string(self.manufacturer),
                pack_string(self.model),
                pack_string(self.device_version),
                pack_string(self.serial_number),
            ]
        )


@dataclass(frozen=True)
class ObjectInfo:
    storage_id: int
    object_format: int
    compressed_size: int
    parent: int
    filename: str
    capture_date: str

    @classmethod
    def parse(cls, data: bytes) -> ObjectInfo:
        r = Reader(data)
        storage = r.u32()
        fmt = r.u16()
        r.u16()  # protection
        size = r.u32()
        r.u16()  # thumb format
        for _ in range(6):  # thumb size/w/h, image w/h/depth
            r.u32()
        parent = r.u32()
        r.u16()  # association type
        r.u32()  # association desc
        r.u32()  # sequence number
        filename = r.string()
        capture_date = r.string()
        return cls(storage, fmt, size, parent, filename, capture_date)

    def pack(self) -> bytes:
        return b"".join(
            [
                struct.pack(
                    "<IHHIH", self.storage_id, self.object_format, 0, self.compressed_size, 0
                ),  # fmt: skip
                struct.pack("<6I", 0, 0, 0, 0, 0, 0),
                struct.pack("<IHII", self.parent, 0, 0, 0),
                pack_string(self.filename),
                pack_string(self.capture_date),
                pack_string(self.capture_date),
                pack_string(""),
            ]
        )


def ptp_date_to_epoch(text: str) -> float | None:
    """``YYYYMMDDThhmmss[.s]`` (local time) as seconds since the epoch; None if unparseable."""
    try:
        base = text[:15]
        return time.mktime(time.strptime(base, "%Y%m%dT%H%M%S"))
    except (ValueError, OverflowError):
        return None


# -- transport -------------------------------------------------------------------------------
def _usb() -> Any:
    try:
        import usb.core
        import usb.util
    except ImportError as exc:
        raise CameraError(f"ptp://: pyusb is not installed ({exc})") from exc
    return usb


def _classify(exc: Exception) -> str:
    """'gone', 'stall', 'timeout' or 'other' for a pyusb error."""
    usb = _usb()
    if isinstance(exc, usb.core.USBTimeoutError):
        return "timeout"
    code = getattr(exc, "backend_error_code", None)
    err = getattr(exc, "errno", None)
    if err == errno.ENODEV or code == -4 or "No such device" in str(exc):
        return "gone"
    if err == errno.EPIPE or code == -9 or "Pipe error" in str(exc):
        return "stall"
    if err == errno.ETIMEDOUT or code == -7:
        return "timeout"
    return "other"


def is_still_image_device(dev: Any) -> bool:
    """True if a pyusb device has a still-image class (PTP) interface."""
    if dev.bDeviceClass == STILL_IMAGE_CLASS:
        return True
    try:
        for cfg in dev:
            for intf in cfg:
                if intf.bInterfaceClass == STILL_IMAGE_CLASS:
                    return True
    except Exception:  # noqa: BLE001 - unreadable descriptors: not ours to judge
        return False
    return False


class PtpTransport:
    """Containers and transactions on one claimed still-image interface."""

    def __init__(self, dev: Any, timeout_ms: int = 3000) -> None:
        usb = _usb()
        self.dev = dev
        self.timeout_ms = timeout_ms
        self._tid = 0
        self._rx = b""
        try:
            try:
                dev.set_configuration()
            except usb.core.USBError as exc:
                if _classify(exc) == "gone":
                    raise
            cfg = dev.get_active_configuration()
            intf = usb.util.find_descriptor(cfg, bInterfaceClass=STILL_IMAGE_CLASS)
            if intf is None:
                raise CameraError("the USB device has no still-image (PTP) interface")
            self.interface = intf.bInterfaceNumber
            try:
                if dev.is_kernel_driver_active(self.interface):
                    dev.detach_kernel_driver(self.interface)
            except (NotImplementedError, usb.core.USBError):
                pass
            usb.util.claim_interface(dev, self.interface)

            def ep(direction: int, kind: int) -> Any:
                return usb.util.find_descriptor(
                    intf,
                    custom_match=lambda e: (
                        usb.util.endpoint_direction(e.bEndpointAddress) == direction
                        and usb.util.endpoint_type(e.bmAttributes) == kind
                    ),
                )

            self.ep_in = ep(usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_BULK)
            self.ep_out = ep(usb.util.ENDPOINT_OUT, usb.util.ENDPOINT_TYPE_BULK)
            self.ep_int = ep(usb.util.ENDPOINT_IN, usb.util.ENDPOINT_TYPE_INTR)
        except usb.core.USBError as exc:
            self._raise(exc, "opening the interface")
        if self.ep_in is None or self.ep_out is None:
            raise CameraError("the PTP interface lacks its bulk endpoints")
        self.max_packet = int(self.ep_in.wMaxPacketSize) or 512

    def _raise(self, exc: Exception, what: str) -> None:
        kind = _classify(exc)
        if kind == "gone":
            raise CameraDisconnected(f"the camera is gone ({what}: {exc})") from exc
        if kind == "timeout":
            raise CameraTimeout(f"the camera did not answer ({what}: {exc})") from exc
        if kind == "stall":
            self.recover()
            raise PtpStall(f"the camera stalled the pipe ({what}); cleared") from exc
        raise CameraError(f"USB error ({what}): {exc}") from exc

    def recover(self) -> None:
        """Clear a stall: Get Device Status, clear both bulk endpoints, drop partial input."""
        usb = _usb()
        self._rx = b""
        try:
            self.dev.ctrl_transfer(0xA1, REQ_GET_DEVICE_STATUS, 0, self.interface, 20, 500)
        except usb.core.USBError as exc:
            if _classify(exc) == "gone":
                raise CameraDisconnected(f"the camera is gone (status: {exc})") from exc
        for ep in (self.ep_in, self.ep_out):
            try:
                self.dev.clear_halt(ep.bEndpointAddress)
            except usb.core.USBError as exc:
                if _classify(exc) == "gone":
                    raise CameraDisconnected(f"the camera is gone (clear halt: {exc})") from exc

    def _write(self, data: bytes) -> None:
        usb = _usb()
        try:
            self.dev.write(self.ep_out.bEndpointAddress, data, self.timeout_ms)
            if len(data) % self.max_packet == 0:
                self.dev.write(self.ep_out.bEndpointAddress, b"", self.timeout_ms)  # ZLP
        except usb.core.USBError as exc:
            self._raise(exc, "bulk out")

    def _read_container(self, deadline: float) -> tuple[int, int, int, bytes]:
        """One whole container from bulk-in, however the device splits it into packets."""
        usb = _usb()
        while True:
            if len(self._rx) >= HEADER.size:
                length, ctype, code, tid = HEADER.unpack_from(self._rx)
                if length < HEADER.size:
                    self.recover()
                    raise CameraError(f"malformed PTP container (length {length})")
                if len(self._rx) >= length:
                    payload = self._rx[HEADER.size : length]
                    self._rx = self._rx[length:]
                    return ctype, code, tid, payload
                want = length - len(self._rx)
            else:
                want = HEADER.size
            if time.monotonic() > deadline:
                raise CameraTimeout("the camera stopped sending mid-container")
            size = max(self.max_packet, min(1 << 20, -(-want // self.max_packet) * self.max_packet))
            try:
                chunk = self.dev.read(self.ep_in.bEndpointAddress, size, self.timeout_ms)
            except usb.core.USBError as exc:
                self._raise(exc, "bulk in")
            self._rx += bytes(chunk)  # a zero-length packet adds nothing and is fine

    def transaction(
        self, code: int, params: tuple[int, ...] = (), *, timeout_s: float | None = None
    ) -> tuple[int, tuple[int, ...], bytes]:
        """Run one operation; returns (response code, response params, data-in payload)."""
        if len(params) > 5:
            raise ValueError(f"PTP commands take at most 5 parameters, got {len(params)}")
        self._tid = (self._tid + 1) & 0xFFFFFFFF or 1
        tid = self._tid
        body = struct.pack(f"<{len(params)}I", *params)
        self._write(HEADER.pack(HEADER.size + len(body), COMMAND, code, tid) + body)
        deadline = time.monotonic() + (timeout_s or self.timeout_ms / 1000.0 * 4)
        data = b""
        while True:
            ctype, rcode, rtid, payload = self._read_container(deadline)
            if rtid != tid:
                continue  # a stale container from a voided transaction
            if ctype == DATA:
                data = payload
            elif ctype == RESPONSE:
                n = len(payload) // 4
                return rcode, struct.unpack(f"<{n}I", payload[: 4 * n]), data

    def read_event(self, timeout_ms: int) -> tuple[int, tuple[int, ...]] | None:
        """One event from the interrupt endpoint, or None when none came in time."""
        if self.ep_int is None:
            return None
        usb = _usb()
        try:
            raw = bytes(self.dev.read(self.ep_int.bEndpointAddress, 64, timeout_ms))
        except usb.core.USBError as exc:
            if _classify(exc) == "timeout":
                return None
            self._raise(exc, "interrupt in")
        if len(raw) < HEADER.size:
            return None
        length, ctype, code, _ = HEADER.unpack_from(raw)
        if ctype != EVENT:
            return None
        n = (min(length, len(raw)) - HEADER.size) // 4
        return code, struct.unpack_from(f"<{n}I", raw, HEADER.size)

    def release(self) -> None:
        usb = _usb()
        try:
            usb.util.release_interface(self.dev, self.interface)
        except Exception:  # noqa: BLE001 - releasing a vanished device
            pass
        try:
            usb.util.dispose_resources(self.dev)
        except Exception:  # noqa: BLE001
            pass


# -- the camera ------------------------------------------------------------------------------
@dataclass
class _Pending:
    handle: int
    announced_at: float = field(default_factory=time.monotonic)


class PtpCamera:
    """A PTP camera over USB behind the :class:`rig.camera.Camera` protocol.

    Parameters
    ----------
    uri : CameraUri or str
        ``ptp://`` (the first still-image device) or ``ptp://VID:PID`` (hex).
    backend : usb.backend.IBackend, optional
        The pyusb backend (default: libusb); tests pass :class:`rig.testing.ptp_responder.
        PtpResponder`.
    """

    def __init__(self, uri: CameraUri | str = "ptp://", *, backend: Any = None) -> None:
        self._u = parse_camera_uri(uri) if isinstance(uri, str) else uri
        self.uri = self._u.text
        self.backend = backend
        self.vid: int | None = None
        self.pid: int | None = None
        if self._u.location:
            try:
                v, _, p = self._u.location.partition(":")
                self.vid, self.pid = int(v, 16), int(p, 16) if p else None
            except ValueError:
                raise CameraError(f"{self.uri}: expected ptp://VID:PID in hex") from None
        self.event_ms = self._u.get_int("event_ms", 50)
        self.timeout_ms = self._u.get_int("timeout_ms", 3000)
        self.capture_timeout_s = self._u.get_float("capture_timeout_ms", 10000.0) / 1000.0
        self.info: DeviceInfo | None = None
        self.method = ""
        self._t: PtpTransport | None = None
        self._queue = DeliveryQueue(self.uri)
        self._queue.disconnect("not connected")
        self._commands: queue.Queue[tuple[str, Status]] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._gone: str | None = "not connected"
        self._session_id = 0
        self._baseline: set[int] | None = None  # card objects before our first connect
        self._delivered: set[tuple[int, str]] = set()  # (handle, filename+date)
        self._handled: set[int] = set()  # card handles delivered or pre-existing
        self._pending: list[_Pending] = []  # announced, not yet downloaded
        self._nikon_waiting = False
        self.stats = {"stalls": 0, "retries": 0, "events": 0, "duplicate_events": 0}

    # -- protocol ---------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        self._shutdown()
        usb = _usb()
        try:
            kw: dict[str, Any] = {"find_all": True}
            if self.backend is not None:
                kw["backend"] = self.backend
            if self.vid is not None:
                kw["idVendor"] = self.vid
            if self.pid is not None:
                kw["idProduct"] = self.pid
            devices = [d for d in usb.core.find(**kw) if is_still_image_device(d)]
        except usb.core.NoBackendError as exc:
            raise CameraError(f"{self.uri}: no libusb backend: install libusb-1.0") from exc
        except usb.core.USBError as exc:
            raise CameraDisconnected(f"{self.uri}: cannot list USB devices: {exc}") from exc
        if not devices:
            raise CameraDisconnected(f"{self.uri}: no PTP camera on USB (is it on, in PTP mode?)")
        try:
            t = PtpTransport(devices[0], timeout_ms=self.timeout_ms)
            self._t = t
            rc, _, data = self._op(OC_GET_DEVICE_INFO)
            self.info = DeviceInfo.parse(data)
            self._session_id += 1
            rc, _, _ = self._op(OC_OPEN_SESSION, (self._session_id,))
            if rc == RC_SESSION_ALREADY_OPEN:  # a session left over from a crash: restart it
                self._op(OC_CLOSE_SESSION)
                rc, _, _ = self._op(OC_OPEN_SESSION, (self._session_id,))
            if rc != RC_OK:
                raise PtpError(f"{self.uri}: OpenSession answered 0x{rc:04X}", rc)
            self.method = self._capture_method(self.info)
            if self.method == "canon":
                self._expect(OC_CANON_SET_REMOTE_MODE, (1,))
                self._expect(OC_CANON_SET_EVENT_MODE, (1,))
            self._catch_up()
        except (CameraDisconnected, PtpStall) as exc:
            self._drop_transport()
            raise CameraDisconnected(f"{self.uri}: lost during connect: {exc}") from exc
        except CameraError:
            self._drop_transport()
            raise
        self._gone = None
        self._queue.reconnect()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="ptp-io", daemon=True)
        self._thread.start()

    def close(self) -> None:
        if self._thread is not None and self._gone is None:
            done = Status("close session")
            self._commands.put(("close", done))
            try:
                done.wait(timeout_s=1.0)
            except CameraError:
                pass  # the camera went or did not answer; the session dies with the transport
        self._shutdown()
        self._queue.disconnect("closed")
        self._gone = "closed"

    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        status = Status(f"{self.uri} capture")
        if self._gone is not None:
            status.set_exception(CameraDisconnected(f"{self.uri}: {self._gone}"))
            return status
        self._commands.put(("fire", status))
        return status

    def receive(self, timeout_s: float) -> Delivery:
        return self._queue.get(timeout_s)

    def describe(self) -> dict[str, Any]:
        info = self.info
        return {
            "backend": "ptp",
            "uri": self.uri,
            "model": f"{info.manufacturer} {info.model}".strip() if info else "",
            "serial": info.serial_number if info else "",
            "capture": self.method,
            "connected": self._gone is None,
            "stats": dict(self.stats),
        }

    # -- operations -------------------------------------------------------------------------
    @staticmethod
    def _capture_method(info: DeviceInfo) -> str:
        ops = info.operations
        if OC_INITIATE_CAPTURE in ops:
            return "standard"
        if OC_NIKON_CAPTURE_SDRAM in ops:
            return "nikon"
        if OC_CANON_REMOTE_RELEASE in ops or OC_CANON_REMOTE_RELEASE_ON in ops:
            return "canon"
        return "none"

    def _op(
        self, code: int, params: tuple[int, ...] = (), timeout_s: float | None = None
    ) -> tuple[int, tuple[int, ...], bytes]:
        """A transaction; stalls on read-only operations are cleared and retried (3 tries)."""
        assert self._t is not None
        tries = 3 if code in IDEMPOTENT else 1
        for attempt in range(tries):
            try:
                return self._t.transaction(code, params, timeout_s=timeout_s)
            except PtpStall:
                self.stats["stalls"] += 1
                if attempt == tries - 1:
                    raise
                self.stats["retries"] += 1
        raise AssertionError("unreachable")

    def _expect(self, code: int, params: tuple[int, ...] = ()) -> tuple[tuple[int, ...], bytes]:
        rc, rparams, data = self._op(code, params)
        if rc == RC_DEVICE_BUSY:
            raise CameraBusy(f"{self.uri}: the camera is busy (operation 0x{code:04X})")
        if rc != RC_OK:
            raise PtpError(f"{self.uri}: operation 0x{code:04X} answered 0x{rc:04X}", rc)
        return rparams, data

    def _card_handles(self) -> set[int]:
        _, data = self._expect(OC_GET_OBJECT_HANDLES, (0xFFFFFFFF, 0, 0))
        return set(Reader(data).u32_array())

    def _catch_up(self) -> None:
        """On (re)connect: what appeared on the card since the first connect, and what we were
        told of but never received, is fetched now."""
        try:
            handles = self._card_handles()
        except PtpError:
            handles = set()
        known = {p.handle for p in self._pending}
        if self._baseline is None:
            self._baseline = set(handles)
            self._handled |= handles
        else:
            for h in sorted(handles - self._handled - known):
                self._pending.append(_Pending(h))
        if self.method == "nikon" and NIKON_SDRAM_HANDLE not in known:
            # the ObjectAddedInSdram event may have died with the link: ask the memory itself
            rc, _, _ = self._op(OC_GET_OBJECT_INFO, (NIKON_SDRAM_HANDLE,))
            if rc == RC_OK:
                self._pending.append(_Pending(NIKON_SDRAM_HANDLE))

    # -- the I/O thread ---------------------------------------------------------------------
    def _loop(self) -> None:
        canon_next = 0.0
        while not self._stop.is_set():
            try:
                cmd, status = self._commands.get_nowait()
            except queue.Empty:
                cmd, status = "", None
            try:
                # fetch what is owed before firing again: a Nikon's SDRAM holds one photo
                try:
                    self._download_pending()
                except CameraDisconnected:
                    raise
                except CameraError:
                    pass  # retried below and on the next pass; the fire is not at fault
                if cmd == "fire":
                    assert status is not None
                    self._capture(status)
                elif cmd == "close":
                    assert status is not None
                    self._op(OC_CLOSE_SESSION)
                    status.set_finished()
                    return
                self._download_pending()
                if self.method == "canon" and time.monotonic() >= canon_next:
                    self._canon_events()
                    canon_next = time.monotonic() + 0.1
                if self._nikon_waiting and self.info and OC_NIKON_GET_EVENT in self.info.operations:
                    self._nikon_events()
                event = self._t.read_event(self.event_ms) if self._t else None
                if event is not None:
                    self._on_event(*event)
            except CameraDisconnected as exc:
                self._lost(str(exc), status)
                return
            except (PtpStall, CameraTimeout, CameraError) as exc:
                if status is not None:
                    status.set_exception(exc)
                # a failed download stays pending and is retried on the next pass

    def _capture(self, status: Status) -> None:
        if self.method == "standard":
            rc, _, _ = self._op(OC_INITIATE_CAPTURE, (0, 0))
        elif self.method == "nikon":
            rc, _, _ = self._op(OC_NIKON_CAPTURE_SDRAM, (0xFFFFFFFF,))
            if rc == RC_OK:
                deadline = time.monotonic() + self.capture_timeout_s
                while True:  # DeviceReady answers DeviceBusy until the photo is in SDRAM
                    r2, _, _ = self._op(OC_NIKON_DEVICE_READY)
                    if r2 != RC_DEVICE_BUSY or time.monotonic() > deadline:
                        break
                    time.sleep(0.01)  # the device's own pacing; bounded by the deadline
                self._nikon_waiting = True
        elif self.method == "canon":
            if self.info and OC_CANON_REMOTE_RELEASE in self.info.operations:
                rc, _, _ = self._op(OC_CANON_REMOTE_RELEASE)
            else:
                rc, _, _ = self._op(OC_CANON_REMOTE_RELEASE_ON, (3, 0))
                if rc == RC_OK:
                    rc, _, _ = self._op(OC_CANON_REMOTE_RELEASE_OFF, (3,))
        else:
            status.set_exception(CameraError(f"{self.uri}: this camera offers no remote capture"))
            return
        if rc == RC_OK:
            status.set_finished()
        elif rc == RC_DEVICE_BUSY:
            status.set_exception(CameraBusy(f"{self.uri}: the camera is busy"))
        elif rc == RC_STORE_FULL:
            status.set_exception(CameraError(f"{self.uri}: the camera's card is full"))
        else:
            status.set_exception(PtpError(f"{self.uri}: capture answered 0x{rc:04X}", rc))

    def _announce(self, handle: int) -> None:
        self.stats["events"] += 1
        if handle in self._handled or any(p.handle == handle for p in self._pending):
            self.stats["duplicate_events"] += 1
            return
        self._pending.append(_Pending(handle))

    def _on_event(self, code: int, params: tuple[int, ...]) -> None:
        if code in (EC_OBJECT_ADDED, EC_NIKON_OBJECT_ADDED_IN_SDRAM) and params:
            self._announce(params[0])

    def _nikon_events(self) -> None:
        rc, _, data = self._op(OC_NIKON_GET_EVENT)
        if rc != RC_OK or len(data) < 2:
            return
        (count,) = struct.unpack_from("<H", data)
        for i in range(count):
            off = 2 + 6 * i
            if off + 6 > len(data):
                break
            code, param = struct.unpack_from("<HI", data, off)
            self._on_event(code, (param,))

    def _canon_events(self) -> None:
        rc, _, data = self._op(OC_CANON_GET_EVENT)
        if rc != RC_OK:
            return
        pos = 0
        while pos + 8 <= len(data):
            size, code = struct.unpack_from("<II", data, pos)
            if size < 8 or code == 0:
                break
            if code == EC_CANON_OBJECT_ADDED_EX and size >= 12:
                (handle,) = struct.unpack_from("<I", data, pos + 8)
                self._announce(handle)
            pos += size

    def _download_pending(self) -> None:
        while self._pending:
            p = self._pending[0]
            try:
                _, info_data = self._expect(OC_GET_OBJECT_INFO, (p.handle,))
            except PtpError as exc:
                if exc.code == RC_INVALID_OBJECT_HANDLE:  # already fetched (a repeated event)
                    self._pending.pop(0)
                    self.stats["duplicate_events"] += 1
                    continue
                raise
            info = ObjectInfo.parse(info_data)
            if info.object_format == 0x3001:  # an association (folder), not a photo
                self._pending.pop(0)
                self._handled.add(p.handle)
                continue
            key = (p.handle, f"{info.filename}@{info.capture_date}")
            if key in self._delivered:
                self._pending.pop(0)
                self.stats["duplicate_events"] += 1
                continue
            _, data = self._expect(OC_GET_OBJECT, (p.handle,))
            if info.compressed_size and len(data) != info.compressed_size:
                raise CameraError(
                    f"{self.uri}: {info.filename}: got {len(data)} of "
                    f"{info.compressed_size} bytes; will retry"
                )
            self._pending.pop(0)
            self._delivered.add(key)
            if p.handle == NIKON_SDRAM_HANDLE:
                self._nikon_waiting = False
            else:
                self._handled.add(p.handle)
            serial = self.info.serial_number if self.info else ""
            self._queue.put(
                Delivery(
                    data=data,
                    name=info.filename or f"PTP_{p.handle:08X}.JPG",
                    camera_time=ptp_date_to_epoch(info.capture_date),
                    source_id=f"ptp:{serial}:{p.handle:08X}:{info.filename}:{info.capture_date}",
                    meta={"ptp_handle": p.handle, "capture": self.method},
                )
            )

    def _lost(self, reason: str, status: Status | None) -> None:
        self._gone = reason
        exc = CameraDisconnected(f"{self.uri}: {reason}")
        if status is not None:
            status.set_exception(exc)
        self._fail_commands(exc)
        self._queue.disconnect(reason)
        self._drop_transport()

    def _fail_commands(self, exc: BaseException) -> None:
        while True:
            try:
                _, pending = self._commands.get_nowait()
            except queue.Empty:
                return
            pending.set_exception(exc)

    def _drop_transport(self) -> None:
        t, self._t = self._t, None
        if t is not None:
            t.release()

    def _shutdown(self) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._thread = None
        self._fail_commands(CameraDisconnected(f"{self.uri}: closed"))
        self._drop_transport()


def list_ptp_devices(backend: Any = None) -> list[dict[str, Any]]:
    """Still-image (PTP) USB devices: ``[{"vid", "pid", "bus", "address", "uri", ...}]``.

    Raises :class:`CameraError` when no libusb backend is available, and lets a permission
    error surface as ``"error"`` in the device's entry."""
    usb = _usb()
    try:
        found = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError as exc:
        raise CameraError("no libusb backend (install libusb-1.0)") from exc
    out: list[dict[str, Any]] = []
    for dev in found:
        if not is_still_image_device(dev):
            continue
        entry: dict[str, Any] = {
            "vid": f"{dev.idVendor:04x}",
            "pid": f"{dev.idProduct:04x}",
            "bus": dev.bus,
            "address": dev.address,
            "uri": f"ptp://{dev.idVendor:04x}:{dev.idProduct:04x}",
        }
        try:
            entry["name"] = f"{dev.manufacturer or ''} {dev.product or ''}".strip()
        except (usb.core.USBError, ValueError, NotImplementedError) as exc:
            entry["error"] = (
                "no permission to open it (add a udev rule for the camera)"
                if "Access denied" in str(exc) or getattr(exc, "errno", None) == errno.EACCES
                else str(exc)
            )
        out.append(entry)
    return out
