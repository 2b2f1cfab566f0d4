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

A photo whose GetObject data is not the size its ObjectInfo gives is fetched again, behind the
photos announced after it; after ``GET_OBJECT_ATTEMPTS`` such answers it is left on the camera
(the host never deletes a camera's files) and ``receive`` raises
:class:`rig.camera.PhotoNotDownloaded` in its turn, naming the camera, the file and the bytes
received against those expected. ``describe()["left_on_camera"]`` lists such files.

Controls (:mod:`rig.controls`): settings are the standard device properties (GetDevicePropDesc
for the allowed values, GetDevicePropValue, SetDevicePropValue with its data phase to the camera;
see :mod:`rig.ptp.properties`); a camera whose DeviceInfo lists no property operations (Canon EOS
bodies keep theirs in EOS-specific properties) reports the settings as unsupported. Live view: the
Nikon operations (StartLiveView 0x9201, GetLiveViewImage 0x9203: a header, then the JPEG;
EndLiveView 0x9202 once no frame was asked for 2 s, and before a capture) or Canon EOS
(SetDevicePropValueEx 0x9110 of the EVF output 0xD1B0 to the PC, then GetViewFinderData 0x9153
records); none on other cameras. Battery: property 0x5001; free space: GetStorageInfo. The values
of the exposure properties are read just before each capture and travel with the photo
(``Delivery.meta["exposure"]``).

Query parameters: ``event_ms`` (50: interrupt-endpoint poll slice), ``timeout_ms`` (3000: one
USB transfer), ``capture_timeout_ms`` (10000).
"""

from __future__ import annotations

import errno
import queue
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from rig.camera import (
    CameraBusy,
    CameraDisconnected,
    CameraError,
    CameraTimeout,
    Delivery,
    PhotoNotDownloaded,
    Status,
)
from rig.controls import (
    SETTING_NAMES,
    CameraSetting,
    CameraState,
    ControlCall,
    LiveViewUnsupported,
    PreviewFrame,
    SettingRefused,
    check_value,
    unsupported_settings,
)
from rig.io_thread import IoThreadCamera
from rig.ptp.properties import SETTING_PROPERTIES, value_raw, value_text
from rig.ptp.protocol import (
    DPC_BATTERY_LEVEL,
    DPC_CANON_EVF_OUTPUT_DEVICE,
    EC_CANON_OBJECT_ADDED_EX,
    EC_NIKON_OBJECT_ADDED_IN_SDRAM,
    EC_OBJECT_ADDED,
    IDEMPOTENT,
    NIKON_SDRAM_HANDLE,
    OC_CANON_GET_EVENT,
    OC_CANON_GET_VIEWFINDER_DATA,
    OC_CANON_REMOTE_RELEASE,
    OC_CANON_REMOTE_RELEASE_OFF,
    OC_CANON_REMOTE_RELEASE_ON,
    OC_CANON_SET_DEVICE_PROP_VALUE_EX,
    OC_CANON_SET_EVENT_MODE,
    OC_CANON_SET_REMOTE_MODE,
    OC_CLOSE_SESSION,
    OC_GET_DEVICE_INFO,
    OC_GET_DEVICE_PROP_DESC,
    OC_GET_DEVICE_PROP_VALUE,
    OC_GET_OBJECT,
    OC_GET_OBJECT_HANDLES,
    OC_GET_OBJECT_INFO,
    OC_GET_STORAGE_IDS,
    OC_GET_STORAGE_INFO,
    OC_INITIATE_CAPTURE,
    OC_NIKON_CAPTURE_SDRAM,
    OC_NIKON_DEVICE_READY,
    OC_NIKON_END_LIVE_VIEW,
    OC_NIKON_GET_EVENT,
    OC_NIKON_GET_LIVE_VIEW_IMAGE,
    OC_NIKON_START_LIVE_VIEW,
    OC_OPEN_SESSION,
    OC_SET_DEVICE_PROP_VALUE,
    RC_CANON_NOT_READY,
    RC_DEVICE_BUSY,
    RC_INVALID_OBJECT_HANDLE,
    RC_NIKON_NOT_LIVE_VIEW,
    RC_OK,
    RC_SESSION_ALREADY_OPEN,
    RC_STORE_FULL,
    RESPONSE_NAMES,
    DeviceInfo,
    DevicePropDesc,
    ObjectInfo,
    PtpError,
    PtpStall,
    Reader,
    StorageInfo,
    pack_value,
    ptp_date_to_epoch,
    read_value,
)
from rig.ptp.transport import PtpTransport, _usb, is_still_image_device
from rig.uri import CameraUri, parse_camera_uri

_T = TypeVar("_T")
LIVE_VIEW_IDLE_S = 2.0  # live view is ended when no frame was asked for this long
# a photo whose GetObject data is not its ObjectInfo's size this many times (the first try and
# three more) is left on the camera: a transient fault has had its chances, a damaged file or a
# firmware fault would be fetched again without end
GET_OBJECT_ATTEMPTS = 4


@dataclass
class _Pending:
    handle: int
    announced_at: float = field(default_factory=time.monotonic)
    short_answers: int = 0  # GetObject answers shorter (or longer) than the ObjectInfo's size


@dataclass(frozen=True)
class _LeftOnCamera:
    """A photo the camera would not hand over whole: what the operator is told."""

    name: str
    received: int
    expected: int
    in_memory: bool  # a Nikon capture to memory (not on the card)

    def text(self) -> str:
        where = (
            "it was held in the camera's memory, not on its card: take it again"
            if self.in_memory
            else "it stays on the camera's card: copy it from there"
        )
        return (
            f"{self.name} could not be downloaded: the camera sent {self.received} of "
            f"{self.expected} bytes, {GET_OBJECT_ATTEMPTS} times; {where}"
        )


def _rc_text(rc: int) -> str:
    name = RESPONSE_NAMES.get(rc)
    return f"PTP 0x{rc:04X}" + (f", {name}" if name else "")


class PtpCamera(IoThreadCamera):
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
        self._init_io(self._u.text)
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
        self._session_id = 0
        self._baseline: set[int] | None = None  # card objects before our first connect
        self._delivered: set[tuple[int, str]] = set()  # (handle, filename+date)
        self._handled: set[int] = set()  # card handles delivered or pre-existing
        self._pending: list[_Pending] = []  # announced, not yet downloaded
        self._nikon_waiting = False
        self._live_view_on = False
        self._live_view_last = 0.0
        self._exposure: dict[str, str] = {}  # the exposure properties before the last capture
        self._left_on_camera: list[_LeftOnCamera] = []  # photos the camera would not hand over
        self._deadline: float | None = None  # while connecting: when connect's time is up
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
        self._deadline = time.monotonic() + timeout_s
        try:
            t = PtpTransport(devices[0], timeout_ms=self.timeout_ms, name=self.uri)
            self._t = t
            _, data = self._expect(OC_GET_DEVICE_INFO)
            self.info = self._dataset(DeviceInfo.parse, data, "DeviceInfo")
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
            self._release_device()
            raise CameraDisconnected(f"{self.uri}: lost during connect: {exc}") from exc
        except CameraError:
            self._release_device()
            raise
        finally:
            self._deadline = None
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

    def describe(self) -> dict[str, Any]:
        info = self.info
        return {
            "backend": "ptp",
            "uri": self.uri,
            "model": f"{info.manufacturer} {info.model}".strip() if info else "",
            "serial": info.serial_number if info else "",
            "capture": self.method,
            "live_view": self._live_view_kind() if info else "",
            "connected": self._gone is None,
            "stats": dict(self.stats),
            "left_on_camera": [p.name for p in self._left_on_camera],
        }

    # -- controls (run on the I/O thread) -----------------------------------------------------
    def _call_timeout_s(self) -> float:
        return 4 * self.timeout_ms / 1000.0 + 1.0

    def live_view(self) -> PreviewFrame:
        if self.info is not None and self._live_view_kind() == "none":
            raise LiveViewUnsupported(
                f"{self.uri}: this camera has no live view (its DeviceInfo lists neither the "
                "Nikon nor the Canon live-view operations)"
            )
        return PreviewFrame(self._call("live_view"))

    def _ops(self) -> frozenset[int]:
        return self.info.operations if self.info else frozenset()

    def _live_view_kind(self) -> str:
        ops = self._ops()
        if OC_NIKON_GET_LIVE_VIEW_IMAGE in ops and OC_NIKON_START_LIVE_VIEW in ops:
            return "nikon"
        if OC_CANON_GET_VIEWFINDER_DATA in ops and OC_CANON_SET_DEVICE_PROP_VALUE_EX in ops:
            return "canon"
        return "none"

    def _has_properties(self) -> bool:
        return OC_GET_DEVICE_PROP_DESC in self._ops() and OC_GET_DEVICE_PROP_VALUE in self._ops()

    def _prop_desc(self, code: int) -> DevicePropDesc:
        _, data = self._expect(OC_GET_DEVICE_PROP_DESC, (code,))
        return self._dataset(DevicePropDesc.parse, data, f"DevicePropDesc 0x{code:04X}")

    def _read_settings(self) -> dict[str, CameraSetting]:
        if not self._has_properties():
            return unsupported_settings(
                "this camera offers no standard PTP device properties (Canon EOS bodies keep "
                "theirs in EOS properties); use gphoto2:// for its settings"
            )
        vendor = self.info.vendor_extension_id if self.info else 0
        listed = self.info.properties if self.info else frozenset()
        out: dict[str, CameraSetting] = {}
        for name in SETTING_NAMES:
            code = SETTING_PROPERTIES[name]
            if code not in listed:
                out[name] = CameraSetting(
                    name, None, (), False, False, f"the camera lists no property 0x{code:04X}"
                )
                continue
            desc = self._prop_desc(code)
            out[name] = CameraSetting(
                name,
                value_text(name, desc.current, vendor),
                tuple(value_text(name, v, vendor) for v in desc.allowed()),
                desc.writable,
                True,
                "" if desc.writable else "the camera's mode decides it",
            )
        return out

    def _write_setting(self, name: str, value: str) -> None:
        setting = self._read_settings()[name]
        choice = check_value(setting, value, self.uri)
        code = SETTING_PROPERTIES[name]
        desc = self._prop_desc(code)
        vendor = self.info.vendor_extension_id if self.info else 0
        raw = next((v for v in desc.allowed() if value_text(name, v, vendor) == choice), None)
        if raw is None:
            raw = value_raw(name, choice)
        if raw is None:
            raise SettingRefused(f"{self.uri}: {name}={value!r} is not a value the camera takes")
        assert self._t is not None
        rc, _, _ = self._t.transaction(
            OC_SET_DEVICE_PROP_VALUE, (code,), data_out=pack_value(desc.data_type, raw)
        )
        if rc == RC_DEVICE_BUSY:
            raise CameraBusy(f"{self.uri}: the camera is busy; {name} not set")
        if rc != RC_OK:
            raise SettingRefused(
                f"{self.uri}: the camera refused {name}={choice} ({_rc_text(rc)}); "
                f"it stays at {setting.value}"
            )
        _, data = self._expect(OC_GET_DEVICE_PROP_VALUE, (code,))
        now_raw = self._dataset(lambda d: read_value(Reader(d), desc.data_type), data, name)
        now = value_text(name, now_raw, vendor)
        if now != choice:
            raise SettingRefused(
                f"{self.uri}: the camera accepted {name}={choice} but reports {now}"
            )

    def _read_exposure(self) -> dict[str, str]:
        if not self._has_properties() or self.info is None:
            return {}
        out: dict[str, str] = {}
        for name, code in SETTING_PROPERTIES.items():
            if code not in self.info.properties:
                continue
            try:
                desc = self._prop_desc(code)
            except PtpError:
                continue
            out[name] = value_text(name, desc.current, self.info.vendor_extension_id)
        return out

    def _read_state(self) -> CameraState:
        battery: float | None = None
        if self.info and DPC_BATTERY_LEVEL in self.info.properties and self._has_properties():
            desc = self._prop_desc(DPC_BATTERY_LEVEL)
            lo, hi = (0, 100) if desc.form != "range" else desc.values[:2]
            if isinstance(desc.current, int) and isinstance(lo, int) and isinstance(hi, int):
                battery = round(100.0 * (desc.current - lo) / max(1, hi - lo), 1)
        if OC_GET_STORAGE_INFO not in self._ops():
            return CameraState(battery_percent=battery, reason="the camera reports no storage")
        ids = self._dataset(
            lambda d: Reader(d).u32_array(), self._expect(OC_GET_STORAGE_IDS)[1], "storage ids"
        )
        if not ids:
            return CameraState(battery_percent=battery, reason="no card in the camera")
        info = self._dataset(
            StorageInfo.parse, self._expect(OC_GET_STORAGE_INFO, (ids[0],))[1], "StorageInfo"
        )
        return CameraState(
            battery_percent=battery,
            free_bytes=info.free_bytes,
            capacity_bytes=info.max_capacity,
            free_shots=info.free_images if info.free_images != 0xFFFFFFFF else None,
        )

    def _live_view_frame(self) -> bytes:
        kind = self._live_view_kind()
        assert self._t is not None
        self._live_view_last = time.monotonic()
        if kind == "nikon":
            for _ in range(2):
                if not self._live_view_on:
                    self._expect(OC_NIKON_START_LIVE_VIEW)
                    deadline = time.monotonic() + 2.0
                    while self._op(OC_NIKON_DEVICE_READY)[0] == RC_DEVICE_BUSY:
                        if time.monotonic() > deadline:
                            raise CameraTimeout(f"{self.uri}: live view did not start")
                        time.sleep(0.01)  # the camera's own pacing, bounded by the deadline
                    self._live_view_on = True
                rc, _, data = self._op(OC_NIKON_GET_LIVE_VIEW_IMAGE)
                if rc == RC_NIKON_NOT_LIVE_VIEW:  # the camera left live view (a capture)
                    self._live_view_on = False
                    continue
                if rc != RC_OK:
                    raise PtpError(f"{self.uri}: live-view frame: {_rc_text(rc)}", rc)
                return _jpeg_in(data, self.uri)
            raise CameraError(f"{self.uri}: the camera will not stay in live view")
        if kind == "canon":
            if not self._live_view_on:
                self._canon_evf(2)
                self._live_view_on = True
            deadline = time.monotonic() + 1.0
            while True:
                rc, _, data = self._op(OC_CANON_GET_VIEWFINDER_DATA, (0x00200000, 0, 0))
                if rc == RC_OK:
                    return _canon_viewfinder_jpeg(data, self.uri)
                if rc != RC_CANON_NOT_READY or time.monotonic() > deadline:
                    raise PtpError(f"{self.uri}: live-view frame: {_rc_text(rc)}", rc)
                time.sleep(0.02)  # the first frames take a moment; bounded by the deadline
        raise LiveViewUnsupported(f"{self.uri}: this camera has no live view")

    def _canon_evf(self, value: int) -> None:
        assert self._t is not None
        payload = struct.pack("<III", 12, DPC_CANON_EVF_OUTPUT_DEVICE, value)
        rc, _, _ = self._t.transaction(OC_CANON_SET_DEVICE_PROP_VALUE_EX, data_out=payload)
        if rc != RC_OK:
            raise PtpError(f"{self.uri}: live view could not be switched: {_rc_text(rc)}", rc)

    def _end_live_view(self) -> None:
        if not self._live_view_on:
            return
        self._live_view_on = False
        if self._live_view_kind() == "nikon":
            self._op(OC_NIKON_END_LIVE_VIEW)
        elif self._live_view_kind() == "canon":
            self._canon_evf(0)

    def _run_call(self, cmd: str, call: ControlCall) -> None:
        if cmd == "settings":
            call.result = self._read_settings()
        elif cmd == "set":
            self._write_setting(*call.args)
        elif cmd == "live_view":
            call.result = self._live_view_frame()
        elif cmd == "state":
            call.result = self._read_state()
        call.set_finished()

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
        if self._deadline is not None:  # connecting: no operation outlasts connect's timeout
            left = self._deadline - time.monotonic()
            if left <= 0:
                raise CameraTimeout(f"{self.uri}: the camera did not finish connecting in time")
            timeout_s = min(timeout_s, left) if timeout_s else left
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

    def _dataset(self, parse: Callable[[bytes], _T], data: bytes, what: str) -> _T:
        """``parse(data)``; a malformed dataset is a :class:`CameraError` naming the camera."""
        try:
            return parse(data)
        except CameraError as exc:
            raise CameraError(f"{self.uri}: malformed {what} from the camera: {exc}") from exc

    def _card_handles(self) -> set[int]:
        _, data = self._expect(OC_GET_OBJECT_HANDLES, (0xFFFFFFFF, 0, 0))
        return set(self._dataset(lambda d: Reader(d).u32_array(), data, "object handles"))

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
                self._try_downloads()
                if cmd == "fire":
                    assert status is not None
                    self._capture(status)
                elif cmd == "close":
                    assert status is not None
                    self._end_live_view()
                    self._op(OC_CLOSE_SESSION)
                    status.set_finished()
                    return
                elif isinstance(status, ControlCall):
                    self._run_call(cmd, status)
                if (
                    self._live_view_on
                    and time.monotonic() - self._live_view_last > LIVE_VIEW_IDLE_S
                ):
                    self._end_live_view()
                self._try_downloads()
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

    def _try_downloads(self) -> None:
        """Download what is pending; a failed download stays pending for the next pass (the
        command being run and the events still to read are not at fault), until the camera has
        sent it short ``GET_OBJECT_ATTEMPTS`` times (then the next capture reports it)."""
        try:
            self._download_pending()
        except CameraDisconnected:
            raise
        except CameraError:
            pass

    def _capture(self, status: Status) -> None:
        self._end_live_view()  # a photo is taken out of live view
        try:
            self._exposure = self._read_exposure()
        except CameraDisconnected:
            raise
        except CameraError:  # the photo matters more than its record (refused or malformed)
            self._exposure = {}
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
                self._download(p)
            except CameraDisconnected:
                raise
            except CameraError:
                # retried on the next pass, behind the others: one object the camera will not
                # hand over must not hold back the photos announced after it
                if self._pending and self._pending[0] is p:
                    self._pending.append(self._pending.pop(0))
                raise

    def _download(self, p: _Pending) -> None:
        """Fetch the first pending object and deliver it (or drop it as not a new photo)."""
        try:
            _, info_data = self._expect(OC_GET_OBJECT_INFO, (p.handle,))
        except PtpError as exc:
            if exc.code == RC_INVALID_OBJECT_HANDLE:  # already fetched (a repeated event)
                self._pending.pop(0)
                self.stats["duplicate_events"] += 1
                return
            raise
        info = self._dataset(ObjectInfo.parse, info_data, f"ObjectInfo of 0x{p.handle:08X}")
        if info.object_format == 0x3001:  # an association (folder), not a photo
            self._pending.pop(0)
            self._handled.add(p.handle)
            return
        key = (p.handle, f"{info.filename}@{info.capture_date}")
        if key in self._delivered:
            self._pending.pop(0)
            self.stats["duplicate_events"] += 1
            return
        _, data = self._expect(OC_GET_OBJECT, (p.handle,))
        name = _plain_name(info.filename, p.handle)
        if info.compressed_size and len(data) != info.compressed_size:
            p.short_answers += 1
            if p.short_answers < GET_OBJECT_ATTEMPTS:
                raise CameraError(
                    f"{self.uri}: {name}: got {len(data)} of {info.compressed_size} bytes; "
                    "will retry"
                )
            self._give_up(p, name, len(data), info.compressed_size)
            return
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
                name=name,
                camera_time=ptp_date_to_epoch(info.capture_date),
                source_id=f"ptp:{serial}:{p.handle:08X}:{info.filename}:{info.capture_date}",
                meta={
                    "ptp_handle": p.handle,
                    "capture": self.method,
                    "exposure": dict(self._exposure),
                },
            )
        )

    def _give_up(self, p: _Pending, name: str, received: int, expected: int) -> None:
        """Stop fetching the first pending object, which the camera keeps sending the wrong
        size: it stays where it is (nothing is deleted), and ``receive`` says so in its turn."""
        self._pending.pop(0)
        in_memory = p.handle == NIKON_SDRAM_HANDLE
        if in_memory:
            self._nikon_waiting = False
        else:
            self._handled.add(p.handle)  # not fetched again on a reconnect or a repeated event
        left = _LeftOnCamera(name, received, expected, in_memory)
        self._left_on_camera.append(left)
        self._queue.fail(PhotoNotDownloaded(f"{self.uri}: {left.text()}"))

    def _release_device(self) -> None:
        t, self._t = self._t, None
        if t is not None:
            t.release()

    def _shutdown(self) -> None:
        self._stop_thread(join_s=2.0)
        self._fail_commands(CameraDisconnected(f"{self.uri}: closed"))
        self._release_device()


def _plain_name(filename: str, handle: int) -> str:
    """The camera's file name as a plain name to store under: its last path component, without
    NUL or control characters or leading dots; ``PTP_<handle>.JPG`` where nothing is left."""
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c >= " " and c != "\x7f").lstrip(".").strip()
    return base[:200] or f"PTP_{handle:08X}.JPG"


def _jpeg_in(data: bytes, where: str) -> bytes:
    """The JPEG inside a vendor's live-view data (after its header, up to the last EOI)."""
    start = data.find(b"\xff\xd8")
    end = data.rfind(b"\xff\xd9")
    if start < 0 or end < start:
        raise CameraError(f"{where}: the live-view data holds no JPEG ({len(data)} bytes)")
    return data[start : end + 2]


def _canon_viewfinder_jpeg(data: bytes, where: str) -> bytes:
    """The JPEG record (type 1) of Canon GetViewFinderData: records of size u32, type u32."""
    pos = 0
    while pos + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, pos)
        if size < 8:
            break
        if kind == 1:
            return _jpeg_in(data[pos + 8 : pos + size], where)
        pos += size
    raise CameraError(f"{where}: the viewfinder data holds no JPEG record")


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
