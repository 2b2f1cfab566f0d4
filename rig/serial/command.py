"""``serial://PORT?mode=command``: our firmware's line protocol (docs/design.md;
resources/firmware/).

``PORT`` is a device path (``/dev/ttyACM0``) or any pyserial URL (``loop://``, ``socket://``).
Query parameters: ``mode`` (``command`` | ``rts``, required), ``ingest`` (the folder the camera's
tethering software fills; required to receive photos), ``baud`` (115200), ``reply_ms`` (1000: how
long an answer may take beyond the press itself), ``heartbeat_ms`` (500: with no traffic for this
long the host sends ``STATUS``; no answer within as long again means the trigger is gone, so a
hung or unplugged board is noticed within about a second), ``poll_ms`` / ``stable`` /
``existing`` (the ingest folder's, see :mod:`rig.folder`).

A serial trigger only presses the button: photos arrive through the ingest folder, handed out in
the order they become complete (see :mod:`rig.folder`). The modem lines are left alone in command
mode (DTR and RTS are not toggled; a pseudo-terminal rejects those ioctls and boards that reset on
DTR must not be reset by a fire); the connect handshake repeats ``PING`` until the board answers,
which covers the boot time of boards that reset when the port opens.

The ``PONG`` carries the firmware's protocol version, ``MAJOR.MINOR``. The host speaks
:data:`PROTOCOL_VERSION` (the ``BTFCAP_VERSION`` of the sketch in resources/firmware): a board
of the same major and any minor is accepted; another major, or a version that is not
``MAJOR.MINOR``, fails the connect with an error that names the port and both versions and asks
for the shipped firmware to be flashed.
"""

from __future__ import annotations

import re
import threading
import time
from typing import Any

import serial

from processing.core.errors import BtfcapError
from processing.core.resources import FIRMWARE_SKETCH, resource_root
from rig.camera import (
    CameraBusy,
    CameraDisconnected,
    CameraError,
    CameraTimeout,
    Delivery,
    Status,
)
from rig.controls import NoControls
from rig.serial.port import IngestReceiver, close_quietly, open_port
from rig.uri import CameraUri, parse_camera_uri

FOCUS_LEAD_S = 0.05  # the firmware holds focus this long before the shutter
PROTOCOL_VERSION = "1.0"  # the firmware protocol spoken here (the sketch's BTFCAP_VERSION)
_VERSION = re.compile(r"([0-9]{1,4})\.([0-9]{1,4})")


def protocol_major(version: str) -> int | None:
    """The major number of a ``MAJOR.MINOR`` protocol version; None if it is not one."""
    m = _VERSION.fullmatch(version)
    return int(m.group(1)) if m else None


def shipped_firmware() -> str:
    """Where the firmware this btfcap ships is (the installed package's copy, or the
    checkout's), for messages that ask for it to be flashed."""
    try:
        where = f"the sketch in {resource_root() / 'firmware' / FIRMWARE_SKETCH}"
    except BtfcapError:
        where = "the sketch btfcap ships"
    return f"{where} ('btfcap firmware --out DIR' writes it out)"


class SerialCommandCamera(NoControls):
    """The btfcap firmware (or its emulator) as a :class:`rig.camera.Camera` trigger."""

    controls_reason = (
        "a serial trigger only releases the shutter; set the camera on its own dials "
        "or in its tethering software"
    )

    def __init__(self, uri: CameraUri | str) -> None:
        self._u = parse_camera_uri(uri) if isinstance(uri, str) else uri
        self.uri = self._u.text
        self.baud = self._u.get_int("baud", 115200)
        self.reply_s = self._u.get_float("reply_ms", 1000.0) / 1000.0
        self.heartbeat_s = self._u.get_float("heartbeat_ms", 500.0) / 1000.0
        self.receiver = IngestReceiver(self._u)
        self.version: str | None = None
        self._port: serial.SerialBase | None = None
        self._write_lock = threading.Lock()
        self._lock = threading.Lock()
        self._pending: dict[int, tuple[Status, float]] = {}  # seq -> (status, deadline)
        self._seq = 0
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._gone: str | None = "not connected"
        self._last_rx = 0.0
        self._status_sent_at: float | None = None
        self.late_answers: list[str] = []
        self.device_state: str | None = None

    # -- protocol ---------------------------------------------------------------------------
    def connect(self, timeout_s: float = 5.0) -> None:
        self._shutdown_port()
        port = open_port(self._u, baudrate=self.baud, timeout=0.02, write_timeout=1.0)
        try:
            self.version = self._handshake(port, timeout_s)
        except BaseException:
            port.close()
            raise
        with self._lock:
            self._port = port
            self._gone = None
            self._last_rx = time.monotonic()
            self._status_sent_at = None
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name="serial-trigger", daemon=True)
        self._reader.start()
        if self.receiver.ingest is not None:
            self.receiver.start()

    def close(self) -> None:
        self._shutdown_port()
        self.receiver.stop()
        self.receiver.disconnect("closed")
        self._fail_pending(CameraDisconnected(f"{self.uri}: closed"))
        self._gone = "closed"

    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        press_ms = max(1, int(round(press_s * 1000)))
        with self._lock:
            self._seq += 1
            seq = self._seq
            status = Status(f"{self.uri} FIRE {seq}")
            if self._gone is not None:
                status.set_exception(CameraDisconnected(f"{self.uri}: {self._gone}"))
                return status
            deadline = time.monotonic() + FOCUS_LEAD_S + press_ms / 1000.0 + self.reply_s
            self._pending[seq] = (status, deadline)
        try:
            self._send(f"FIRE {seq} {press_ms}")
        except CameraDisconnected as exc:
            status.set_exception(exc)
        return status

    def receive(self, timeout_s: float) -> Delivery:
        return self.receiver.receive(self.uri, timeout_s, gone=self._gone)

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "serial",
            "mode": "command",
            "uri": self.uri,
            "port": self._u.location,
            "model": f"btfcap-shutter {self.version}" if self.version else "btfcap-shutter",
            "connected": self._gone is None,
            "ingest": str(self.receiver.ingest.folder) if self.receiver.ingest else None,
            "heartbeat_s": self.heartbeat_s,
        }

    # -- internals --------------------------------------------------------------------------
    def _handshake(self, port: serial.SerialBase, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        buf = b""
        next_ping = 0.0
        try:
            port.reset_input_buffer()
            while time.monotonic() < deadline:
                if time.monotonic() >= next_ping:
                    port.write(b"PING\n")
                    next_ping = time.monotonic() + 0.2
                buf += port.read(max(1, port.in_waiting))
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode("ascii", "replace").strip()
                    fields = line.split(" ")
                    if fields[:2] == ["PONG", "btfcap-shutter"]:
                        return self._compatible(" ".join(fields[2:]))
        except (serial.SerialException, OSError) as exc:
            raise CameraDisconnected(f"{self.uri}: the port failed during PING: {exc}") from exc
        raise CameraTimeout(
            f"{self.uri}: no 'PONG btfcap-shutter' within {timeout_s:g} s "
            "(is the btfcap firmware flashed, 115200 baud?)"
        )

    def _compatible(self, version: str) -> str:
        """``version`` (the PONG's) if this host speaks its protocol; else a CameraError."""
        ours = protocol_major(PROTOCOL_VERSION)
        theirs = protocol_major(version)
        if theirs is not None and theirs == ours:
            return version
        got = (
            f"reports firmware protocol {version}"
            if theirs is not None
            else f"reports a firmware version that is not MAJOR.MINOR ({version[:40]!r})"
        )
        raise CameraError(
            f"{self.uri}: the board on {self._u.location} {got}; this btfcap speaks protocol "
            f"{PROTOCOL_VERSION} (any {ours}.x). Flash the firmware this btfcap ships: "
            f"{shipped_firmware()}"
        )

    def _send(self, line: str) -> None:
        port = self._port
        if port is None:
            raise CameraDisconnected(f"{self.uri}: not connected")
        try:
            with self._write_lock:
                port.write((line + "\n").encode("ascii"))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: the reader thread closed the port under us
            self._lost(f"writing to the port failed: {exc}")
            raise CameraDisconnected(f"{self.uri}: {exc}") from exc

    def _read_loop(self) -> None:
        port = self._port
        buf = b""
        while not self._stop.is_set() and port is not None:
            try:
                chunk = port.read(max(1, port.in_waiting))
            except (serial.SerialException, OSError, TypeError) as exc:
                if not self._stop.is_set():
                    self._lost(f"the port failed: {exc}")
                return
            now = time.monotonic()
            if chunk:
                buf += chunk
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    self._last_rx = now
                    self._handle(raw.decode("ascii", "replace").strip())
            self._check_deadlines(now)
            if self._status_sent_at is not None and now - self._status_sent_at > self.heartbeat_s:
                self._lost(f"the trigger stopped answering (no reply to STATUS in "
                           f"{self.heartbeat_s:g} s)")  # fmt: skip
                return
            if self._status_sent_at is None and now - self._last_rx > self.heartbeat_s:
                self._status_sent_at = now
                try:
                    self._send("STATUS")
                except CameraDisconnected:
                    return

    def _handle(self, line: str) -> None:
        if not line:
            return
        parts = line.split(" ", 2)
        head = parts[0]
        if head in ("READY", "BUSY"):
            self.device_state = head
            self._status_sent_at = None
            return
        self._status_sent_at = None
        if head == "FIRED" and len(parts) >= 2 and parts[1].isdigit():
            entry = self._pop(int(parts[1]))
            if entry is None:
                self.late_answers.append(line)
            else:
                entry.set_finished()
        elif head == "ERR" and len(parts) >= 2:
            reason = parts[2] if len(parts) > 2 else "unknown"
            entry = self._pop(int(parts[1])) if parts[1].isdigit() else None
            if entry is None:
                self.late_answers.append(line)
            elif reason == "busy":
                entry.set_exception(CameraBusy(f"{self.uri}: the trigger is still pressing"))
            else:
                entry.set_exception(CameraError(f"{self.uri}: the trigger refused: {reason}"))

    def _pop(self, seq: int) -> Status | None:
        with self._lock:
            entry = self._pending.pop(seq, None)
        return entry[0] if entry else None

    def _check_deadlines(self, now: float) -> None:
        with self._lock:
            overdue = [s for s, (_, d) in self._pending.items() if d < now]
            expired = [self._pending.pop(s)[0] for s in overdue]
        for status in expired:
            status.set_exception(CameraTimeout(f"{self.uri}: no FIRED answer in time"))

    def _fail_pending(self, exc: BaseException) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for status, _ in pending.values():
            status.set_exception(exc)

    def _lost(self, reason: str) -> None:
        with self._lock:
            if self._gone is not None:
                return
            self._gone = reason
        self._fail_pending(CameraDisconnected(f"{self.uri}: {reason}"))
        self.receiver.disconnect(f"the trigger is gone: {reason}")
        self._stop.set()
        with self._write_lock:
            port, self._port = self._port, None
            close_quietly(port)

    def _shutdown_port(self) -> None:
        self._stop.set()
        reader = self._reader
        if reader is not None and reader is not threading.current_thread():
            reader.join(timeout=2.0)
        self._reader = None
        port, self._port = self._port, None
        close_quietly(port)
