"""What both serial triggers share: opening the port with clear errors, and receiving photos
through the paired ingest folder (``&ingest=/path``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import serial

from processing.core.errors import InputError
from rig.camera import (
    CameraDisconnected,
    CameraError,
    CameraTimeout,
    Delivery,
)
from rig.folder import IngestFolder
from rig.uri import CameraUri


def close_quietly(port: serial.SerialBase | None) -> None:
    """Close a port that may already be gone (unplugged): errors closing it change nothing."""
    if port is not None:
        try:
            port.close()
        except (serial.SerialException, OSError):
            pass


def open_port(
    u: CameraUri, *, initial_lines: dict[str, bool] | None = None, **settings: Any
) -> serial.SerialBase:
    """Open the URI's port with pyserial; a missing port is :class:`CameraDisconnected`.

    ``initial_lines`` (``{"rts": False, "dtr": False}``) are set before the port opens, so that
    opening does not assert them (pyserial applies them at open)."""
    if not u.location:
        raise InputError(f"camera URI {u.text!r}: no port (serial:///dev/ttyUSB0?mode=...)")
    try:
        port = serial.serial_for_url(u.location, do_not_open=True, **settings)
        for line, state in (initial_lines or {}).items():
            setattr(port, line, state)
        port.open()
    except serial.SerialException as exc:
        text = str(exc)
        if "Permission denied" in text or "Errno 13" in text:
            raise CameraError(
                f"{u.text}: permission denied on {u.location} (add your user to the 'dialout' "
                "group, then log in again)"
            ) from exc
        raise CameraDisconnected(f"{u.text}: cannot open {u.location}: {exc}") from exc
    return port


class IngestReceiver:
    """The receive half of a serial trigger: the paired ingest folder (``&ingest=/path``)."""

    def __init__(self, u: CameraUri) -> None:
        folder = u.params.get("ingest")
        self.ingest: IngestFolder | None = None
        if folder:
            self.ingest = IngestFolder(
                Path(folder),
                poll_s=u.get_float("poll_ms", 100.0) / 1000.0,
                stable=u.get_int("stable", 2),
                existing=u.params.get("existing", "skip"),
            )

    def start(self) -> None:
        if self.ingest is not None:
            self.ingest.start()

    def stop(self) -> None:
        if self.ingest is not None:
            self.ingest.stop()

    def receive(self, uri: str, timeout_s: float, gone: str | None = None) -> Delivery:
        """The next complete photo; ``gone`` is why the trigger's port is lost, if it is.

        Photos already in the folder are still delivered after the port is lost; a wait that
        then times out says the trigger is disconnected rather than that the camera is slow.
        """
        if self.ingest is None:
            if gone is not None:
                raise CameraDisconnected(f"{uri}: {gone}")
            raise CameraError(
                f"{uri}: a serial trigger only presses the shutter; add &ingest=/path/to/folder "
                "(the folder the camera's tethering software writes) to receive photos"
            )
        try:
            return self.ingest.get(timeout_s)
        except CameraTimeout:
            if gone is not None:
                raise CameraDisconnected(f"{uri}: {gone}") from None
            raise

    def disconnect(self, reason: str) -> None:
        if self.ingest is not None:
            self.ingest.queue.disconnect(reason)
