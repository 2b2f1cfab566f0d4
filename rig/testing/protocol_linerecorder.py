"""``linerecorder://NAME``: a pyserial URL handler whose RTS/DTR changes are recorded.

Register it with ``serial.protocol_handler_packages.append("rig.testing")`` (see
:func:`register`); then ``serial.serial_for_url("linerecorder://cam")`` opens a port whose
modem-line changes land in ``RECORDERS["cam"].changes`` as ``(monotonic time, line, state)``.
``RECORDERS[name].unplug()`` makes every later port operation fail as an unplugged USB-serial
adapter does (``SerialException``); ``replug()`` undoes it. ``on_change(line, state)`` lets a
test play the camera (take a photo on the RTS rising edge).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from urllib.parse import urlsplit

import serial
from serial.urlhandler import protocol_loop


class LineRecorder:
    """The far end of a ``linerecorder://`` port: what the lines did, and the plug."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.changes: list[tuple[float, str, bool]] = []
        self.plugged = True
        self.opens = 0
        self.on_change: Callable[[str, bool], None] | None = None
        self.lock = threading.Lock()

    def record(self, line: str, state: bool) -> None:
        with self.lock:
            self.changes.append((time.monotonic(), line, bool(state)))
        if self.on_change is not None:
            self.on_change(line, bool(state))

    def unplug(self) -> None:
        self.plugged = False

    def replug(self) -> None:
        self.plugged = True

    def pulses(self, line: str) -> list[tuple[float, float]]:
        """(rise, fall) times of each high pulse on ``line``."""
        out, rise = [], None
        for t, name, state in self.changes:
            if name != line:
                continue
            if state and rise is None:
                rise = t
            elif not state and rise is not None:
                out.append((rise, t))
                rise = None
        return out


RECORDERS: dict[str, LineRecorder] = {}


def recorder(name: str) -> LineRecorder:
    """The recorder for ``linerecorder://name`` (made on first use)."""
    if name not in RECORDERS:
        RECORDERS[name] = LineRecorder(name)
    return RECORDERS[name]


def register() -> None:
    """Make pyserial find this handler (idempotent)."""
    if "rig.testing" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("rig.testing")


class Serial(protocol_loop.Serial):
    """A loop:// port that records modem-line changes and can be unplugged."""

    _rec: LineRecorder | None = None

    def from_url(self, url: str) -> None:
        parts = urlsplit(url)
        if parts.scheme != "linerecorder":
            raise serial.SerialException(f"expected linerecorder://NAME, got {url!r}")
        rec = recorder(parts.netloc or parts.path.strip("/") or "default")
        if not rec.plugged:
            raise serial.SerialException(
                f"[Errno 2] could not open port {url}: No such file or directory"
            )
        self._rec = rec
        rec.opens += 1

    def _check(self) -> None:
        if self._rec is not None and not self._rec.plugged:
            raise serial.SerialException("[Errno 5] Input/output error (device disconnected)")

    def _update_rts_state(self) -> None:
        self._check()
        if self._rec is not None:
            self._rec.record("rts", self._rts_state)

    def _update_dtr_state(self) -> None:
        self._check()
        if self._rec is not None:
            self._rec.record("dtr", self._dtr_state)

    @property
    def in_waiting(self) -> int:
        self._check()
        return super().in_waiting

    @property
    def cts(self) -> bool:
        self._check()
        return bool(super().cts)

    def read(self, size: int = 1) -> bytes:
        self._check()
        return super().read(size)

    def write(self, data: bytes) -> int | None:
        self._check()
        return super().write(data)
