"""PTP's still-image class transport over USB (pyusb): containers and transactions on one claimed
interface, short and zero-length packets, stalled endpoints cleared."""

from __future__ import annotations

import errno
import struct
import time
from typing import Any

from rig.camera import CameraDisconnected, CameraError, CameraTimeout
from rig.ptp.protocol import (
    COMMAND,
    DATA,
    EVENT,
    HEADER,
    REQ_GET_DEVICE_STATUS,
    RESPONSE,
    STILL_IMAGE_CLASS,
    PtpStall,
)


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

    def __init__(self, dev: Any, timeout_ms: int = 3000, name: str = "ptp://") -> None:
        usb = _usb()
        self.dev = dev
        self.timeout_ms = timeout_ms
        self.name = name  # the camera's URI, for the errors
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
                raise CameraError(f"{name}: the USB device has no still-image (PTP) interface")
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
            raise CameraError(f"{name}: the PTP interface lacks its bulk endpoints")
        self.max_packet = int(self.ep_in.wMaxPacketSize) or 512

    def _raise(self, exc: Exception, what: str) -> None:
        kind = _classify(exc)
        if kind == "gone":
            raise CameraDisconnected(f"{self.name}: the camera is gone ({what}: {exc})") from exc
        if kind == "timeout":
            self._rx = b""  # the transaction is void: its part-read container must not linger
            raise CameraTimeout(f"{self.name}: the camera did not answer ({what}: {exc})") from exc
        if kind == "stall":
            self.recover()
            raise PtpStall(f"{self.name}: the camera stalled the pipe ({what}); cleared") from exc
        raise CameraError(f"{self.name}: USB error ({what}): {exc}") from exc

    def recover(self) -> None:
        """Clear a stall: Get Device Status, clear both bulk endpoints, drop partial input."""
        usb = _usb()
        self._rx = b""
        try:
            self.dev.ctrl_transfer(0xA1, REQ_GET_DEVICE_STATUS, 0, self.interface, 20, 500)
        except usb.core.USBError as exc:
            if _classify(exc) == "gone":
                raise CameraDisconnected(
                    f"{self.name}: the camera is gone (status: {exc})"
                ) from exc
        for ep in (self.ep_in, self.ep_out):
            try:
                self.dev.clear_halt(ep.bEndpointAddress)
            except usb.core.USBError as exc:
                if _classify(exc) == "gone":
                    raise CameraDisconnected(
                        f"{self.name}: the camera is gone (clear halt: {exc})"
                    ) from exc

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
                    raise CameraError(f"{self.name}: malformed PTP container (length {length})")
                if len(self._rx) >= length:
                    payload = self._rx[HEADER.size : length]
                    self._rx = self._rx[length:]
                    return ctype, code, tid, payload
                want = length - len(self._rx)
            else:
                want = HEADER.size
            left_ms = int((deadline - time.monotonic()) * 1000)
            if left_ms <= 0:
                partial, self._rx = len(self._rx), b""
                raise CameraTimeout(
                    f"{self.name}: the camera sent no whole answer in time "
                    f"({partial} bytes of a container pending)"
                )
            size = max(self.max_packet, min(1 << 20, -(-want // self.max_packet) * self.max_packet))
            try:
                chunk = self.dev.read(
                    self.ep_in.bEndpointAddress, size, max(1, min(self.timeout_ms, left_ms))
                )
            except usb.core.USBError as exc:
                self._raise(exc, "bulk in")
            self._rx += bytes(chunk)  # a zero-length packet adds nothing and is fine

    def transaction(
        self,
        code: int,
        params: tuple[int, ...] = (),
        *,
        timeout_s: float | None = None,
        data_out: bytes | None = None,
    ) -> tuple[int, tuple[int, ...], bytes]:
        """Run one operation; returns (response code, response params, data-in payload).

        ``data_out`` is the payload of an operation whose data phase goes to the camera
        (SetDevicePropValue): sent as a data container right after the command."""
        if len(params) > 5:
            raise ValueError(f"PTP commands take at most 5 parameters, got {len(params)}")
        self._tid = (self._tid + 1) & 0xFFFFFFFF or 1
        tid = self._tid
        body = struct.pack(f"<{len(params)}I", *params)
        self._write(HEADER.pack(HEADER.size + len(body), COMMAND, code, tid) + body)
        if data_out is not None:
            self._write(HEADER.pack(HEADER.size + len(data_out), DATA, code, tid) + data_out)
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
        # a length field below the header or beyond the packet carries no more parameters
        n = min(5, max(0, (min(length, len(raw)) - HEADER.size) // 4))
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
