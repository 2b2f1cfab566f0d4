"""``serial://PORT?mode=rts``: a plain USB-serial shutter-release cable.

Astrophotography software drives these cables through the adapter's modem lines: RTS closes the
shutter contact, DTR the focus contact (through opto-couplers, see resources/firmware/WIRING.md).
A fire asserts DTR, waits ``focus_ms`` (50), asserts RTS for the press, then releases both. The
lines are set released *before* the port opens, so opening the port never fires the camera.

There is no acknowledgement on such a cable: the fire's status finishes when the release ends.
A lost adapter is noticed by polling the modem status (CTS) every ``heartbeat_ms`` (250): an
unplugged USB-serial adapter fails that ioctl. Photos arrive through ``&ingest=/path`` as with
``mode=command`` (see :mod:`rig.serial.command`, :mod:`rig.folder`).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import serial

from rig.camera import CameraBusy, CameraDisconnected, Delivery, Status
from rig.controls import NoControls
from rig.serial.port import IngestReceiver, close_quietly, open_port
from rig.uri import CameraUri, parse_camera_uri


class SerialRtsCamera(NoControls):
    """A USB-serial shutter cable (RTS = shutter, DTR = focus) as a camera trigger."""

    controls_reason = (
        "a shutter-release cable only releases the shutter; set the camera on its own dials "
        "or in its tethering software"
    )

    def __init__(self, uri: CameraUri | str) -> None:
        self._u = parse_camera_uri(uri) if isinstance(uri, str) else uri
        self.uri = self._u.text
        self.focus_s = self._u.get_float("focus_ms", 50.0) / 1000.0
        self.heartbeat_s = self._u.get_float("heartbeat_ms", 250.0) / 1000.0
        self.receiver = IngestReceiver(self._u)
        self._port: serial.SerialBase | None = None
        self._lock = threading.Lock()
        self._gone: str | None = "not connected"
        self._pressing = False
        self._stop = threading.Event()
        self._watch: threading.Thread | None = None

    def connect(self, timeout_s: float = 5.0) -> None:
        self._shutdown()
        port = open_port(self._u, initial_lines={"rts": False, "dtr": False}, timeout=0)
        with self._lock:
            self._port = port
            self._gone = None
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_loop, name="rts-trigger", daemon=True)
        self._watch.start()
        self.receiver.start()

    def close(self) -> None:
        self._shutdown()
        self.receiver.stop()
        self.receiver.disconnect("closed")
        self._gone = "closed"

    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        status = Status(f"{self.uri} release")
        with self._lock:
            if self._gone is not None or self._port is None:
                status.set_exception(CameraDisconnected(f"{self.uri}: {self._gone}"))
                return status
            if self._pressing:
                status.set_exception(CameraBusy(f"{self.uri}: still pressing"))
                return status
            self._pressing = True
        threading.Thread(
            target=self._press, args=(press_s, status), name="rts-press", daemon=True
        ).start()
        return status

    def receive(self, timeout_s: float) -> Delivery:
        return self.receiver.receive(self.uri, timeout_s, gone=self._gone)

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "serial",
            "mode": "rts",
            "uri": self.uri,
            "port": self._u.location,
            "model": "USB-serial shutter cable (RTS = shutter, DTR = focus)",
            "connected": self._gone is None,
            "ingest": str(self.receiver.ingest.folder) if self.receiver.ingest else None,
            "focus_s": self.focus_s,
        }

    # -- internals --------------------------------------------------------------------------
    def _press(self, press_s: float, status: Status) -> None:
        port = self._port
        try:
            if port is None:
                raise serial.SerialException("not connected")
            port.dtr = True
            time.sleep(self.focus_s)  # the lines are the timing: a real wait, on this thread
            port.rts = True
            time.sleep(press_s)
            port.rts = False
            port.dtr = False
        except (serial.SerialException, OSError) as exc:
            self._lost(f"the adapter failed while pressing: {exc}")
            status.set_exception(CameraDisconnected(f"{self.uri}: {exc}"))
            return
        finally:
            with self._lock:
                self._pressing = False
        status.set_finished()

    def _watch_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            port = self._port
            if port is None:
                return
            try:
                _ = port.cts
            except (serial.SerialException, OSError) as exc:
                self._lost(f"the USB-serial adapter is gone: {exc}")
                return

    def _lost(self, reason: str) -> None:
        with self._lock:
            if self._gone is not None:
                return
            self._gone = reason
        self.receiver.disconnect(f"the trigger is gone: {reason}")
        self._stop.set()
        port, self._port = self._port, None
        close_quietly(port)

    def _shutdown(self) -> None:
        self._stop.set()
        watch = self._watch
        if watch is not None and watch is not threading.current_thread():
            watch.join(timeout=2.0)
        self._watch = None
        port, self._port = self._port, None
        if port is not None:
            try:
                port.rts = False
                port.dtr = False
            except (serial.SerialException, OSError):
                pass
            close_quietly(port)
