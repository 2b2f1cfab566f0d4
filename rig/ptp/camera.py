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
from rig.ptp.protocol import (
    EC_CANON_OBJECT_ADDED_EX,
    EC_NIKON_OBJECT_ADDED_IN_SDRAM,
    EC_OBJECT_ADDED,
    IDEMPOTENT,
    NIKON_SDRAM_HANDLE,
    OC_CANON_GET_EVENT,
    OC_CANON_REMOTE_RELEASE,
    OC_CANON_REMOTE_RELEASE_OFF,
    OC_CANON_REMOTE_RELEASE_ON,
    OC_CANON_SET_EVENT_MODE,
    OC_CANON_SET_REMOTE_MODE,
    OC_CLOSE_SESSION,
    OC_GET_DEVICE_INFO,
    OC_GET_OBJECT,
    OC_GET_OBJECT_HANDLES,
    OC_GET_OBJECT_INFO,
    OC_INITIATE_CAPTURE,
    OC_NIKON_CAPTURE_SDRAM,
    OC_NIKON_DEVICE_READY,
    OC_NIKON_GET_EVENT,
    OC_OPEN_SESSION,
    RC_DEVICE_BUSY,
    RC_INVALID_OBJECT_HANDLE,
    RC_OK,
    RC_SESSION_ALREADY_OPEN,
    RC_STORE_FULL,
    DeviceInfo,
    ObjectInfo,
    PtpError,
    PtpStall,
    Reader,
    ptp_date_to_epoch,
)
from rig.ptp.transport import PtpTransport, _usb, is_still_image_device
from rig.uri import CameraUri, parse_camera_uri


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
