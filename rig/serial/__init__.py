"""``serial://PORT?mode=...``: shutter triggers on a serial port: our firmware's line protocol
(:mod:`.command`) or a plain USB-serial shutter-release cable (:mod:`.rts`)."""

from __future__ import annotations

from typing import Any

from processing.core.errors import InputError
from rig.serial.command import SerialCommandCamera
from rig.serial.rts import SerialRtsCamera
from rig.uri import CameraUri, parse_camera_uri


def open_serial_camera(uri: CameraUri | str, **kwargs: Any) -> Any:
    """The serial backend the URI's ``mode`` names (``command`` or ``rts``)."""
    u = parse_camera_uri(uri) if isinstance(uri, str) else uri
    mode = u.params.get("mode")
    if mode == "command":
        return SerialCommandCamera(u, **kwargs)
    if mode == "rts":
        return SerialRtsCamera(u, **kwargs)
    raise InputError(
        f"camera URI {u.text!r}: mode must be 'command' (btfcap firmware) or 'rts' "
        f"(a plain USB-serial shutter cable), got {mode!r}"
    )
