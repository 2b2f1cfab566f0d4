"""Camera URIs (docs/design.md "Camera URIs") and the one function that opens any of them.

``sim://`` · ``serial:///dev/ttyUSB0?mode=command&ingest=/path`` · ``serial:///dev/ttyUSB0?mode=rts``
· ``gphoto2://`` or ``gphoto2://usb:001,004`` · ``ptp://`` or ``ptp://VID:PID`` ·
``folder:///path``. Query parameters configure the backend (each module documents its own).
Backend modules are imported only when used, so a missing optional library (python-gphoto2,
a libusb backend) never breaks start-up; it is reported when that backend is opened.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qsl, unquote, urlsplit

from processing.core.errors import InputError

# scheme -> (module, class)
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("rig.sim", "SimCamera"),
    "serial": ("rig.serial", "open_serial_camera"),
    "gphoto2": ("rig.gphoto2_camera", "Gphoto2Camera"),
    "ptp": ("rig.ptp.camera", "PtpCamera"),
    "folder": ("rig.folder", "FolderCamera"),
}


@dataclass(frozen=True)
class CameraUri:
    """A parsed camera URI: ``scheme://location?key=value&...``."""

    text: str
    scheme: str
    location: str
    params: dict[str, str] = field(default_factory=dict)

    def get_float(self, key: str, default: float) -> float:
        value = self.params.get(key)
        if value is None or value == "":
            return default
        try:
            return float(value)
        except ValueError:
            raise InputError(f"camera URI {self.text!r}: {key}={value!r} is not a number") from None

    def get_int(self, key: str, default: int) -> int:
        value = self.params.get(key)
        if value is None or value == "":
            return default
        try:
            return int(value)
        except ValueError:
            raise InputError(
                f"camera URI {self.text!r}: {key}={value!r} is not an integer"
            ) from None


def parse_camera_uri(text: str) -> CameraUri:
    """Split a camera URI into scheme, location (host + path, unquoted) and query parameters.

    Raises
    ------
    InputError
        Not a URI, or an unknown scheme (the message lists the known ones).
    """
    if not isinstance(text, str) or "://" not in text:
        raise InputError(
            f"camera URI {text!r}: expected scheme://..., one of "
            + ", ".join(f"{s}://" for s in BACKENDS)
        )
    parts = urlsplit(text)
    scheme = parts.scheme.lower()
    if scheme not in BACKENDS:
        raise InputError(
            f"camera URI {text!r}: unknown scheme {scheme!r}; known: "
            + ", ".join(f"{s}://" for s in BACKENDS)
        )
    location = unquote(parts.netloc + parts.path)
    params: dict[str, str] = {}
    for key, value in parse_qsl(parts.query, keep_blank_values=True):
        params[key] = value
    return CameraUri(text=text, scheme=scheme, location=location, params=params)


def open_camera(uri: str, **kwargs: Any) -> Any:
    """Build (not connect) the camera a URI names; ``kwargs`` go to the backend's constructor.

    Returns
    -------
    Camera
        Call ``connect()`` on it before firing.
    """
    parsed = parse_camera_uri(uri)
    module_name, attr = BACKENDS[parsed.scheme]
    module = importlib.import_module(module_name)
    factory = getattr(module, attr)
    return factory(parsed, **kwargs)
