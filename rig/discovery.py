"""What cameras and triggers this machine can use, and why a backend cannot work here.

:func:`discover` never raises for a missing library or device: each backend reports
``available`` and, when it is not, a ``reason`` a user can act on (install this, plug that in,
add a udev rule).
"""

from __future__ import annotations

import os
import sys
from typing import Any


def _serial_ports() -> dict[str, Any]:
    try:
        from serial.tools import list_ports
    except ImportError as exc:
        return {"available": False, "reason": f"pyserial is not installed ({exc})", "ports": []}
    ports = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        entry: dict[str, Any] = {
            "device": p.device,
            "description": p.description,
            "hwid": p.hwid,
            "vid": f"{p.vid:04x}" if p.vid is not None else None,
            "pid": f"{p.pid:04x}" if p.pid is not None else None,
            "uri_command": f"serial://{p.device}?mode=command&ingest=/path/to/tethered/folder",
            "uri_rts": f"serial://{p.device}?mode=rts&ingest=/path/to/tethered/folder",
        }
        if os.path.exists(p.device) and not os.access(p.device, os.R_OK | os.W_OK):
            entry["error"] = (
                f"no permission to open {p.device} (add your user to the 'dialout' group "
                "and log in again)"
            )
        ports.append(entry)
    return {"available": True, "reason": None, "ports": ports}


def _gphoto2() -> dict[str, Any]:
    try:
        from rig.gphoto2_camera import import_gphoto2, list_gphoto2_cameras

        import_gphoto2()
    except Exception as exc:  # noqa: BLE001 - CameraError (missing library) or a broken install
        return {"available": False, "reason": str(exc), "cameras": []}
    try:
        cameras = list_gphoto2_cameras()
    except Exception as exc:  # noqa: BLE001 - libgphoto2 failed to probe the ports
        return {"available": False, "reason": f"libgphoto2 could not list cameras: {exc}",
                "cameras": []}  # fmt: skip
    return {"available": True, "reason": None, "cameras": cameras}


def _usb_permission(bus: Any, address: Any) -> str | None:
    if not sys.platform.startswith("linux") or bus is None or address is None:
        return None
    node = f"/dev/bus/usb/{int(bus):03d}/{int(address):03d}"
    if os.path.exists(node) and not os.access(node, os.R_OK | os.W_OK):
        return (
            f"no permission to open {node} (add a udev rule for the camera, e.g. "
            "libgphoto2's udev rules, or run btfcap in the 'plugdev' group)"
        )
    return None


def _ptp(backend: Any = None) -> dict[str, Any]:
    try:
        import usb.backend.libusb1
        import usb.core  # noqa: F401
    except ImportError as exc:
        return {"available": False, "reason": f"pyusb is not installed ({exc})", "devices": []}
    if backend is None and usb.backend.libusb1.get_backend() is None:
        reason = "no libusb backend: install libusb-1.0 (Debian: libusb-1.0-0)"
        return {"available": False, "reason": reason, "devices": []}
    from rig.camera import CameraError
    from rig.ptp.camera import list_ptp_devices

    try:
        devices = list_ptp_devices(backend=backend)
    except CameraError as exc:
        return {"available": False, "reason": str(exc), "devices": []}
    except Exception as exc:  # noqa: BLE001 - a USB stack that fails to enumerate
        return {"available": False, "reason": f"cannot list USB devices: {exc}", "devices": []}
    for d in devices:
        problem = _usb_permission(d.get("bus"), d.get("address"))
        if problem:
            d["error"] = problem
    return {"available": True, "reason": None, "devices": devices}


def _sim() -> dict[str, Any]:
    try:
        import processing.synth.rig  # noqa: F401
    except Exception as exc:  # noqa: BLE001
        return {"available": False, "reason": f"the virtual rig cannot load: {exc}"}
    return {"available": True, "reason": None, "uri": "sim://"}


def discover(*, ptp_backend: Any = None) -> dict[str, Any]:
    """Every backend's availability and the devices found.

    Returns
    -------
    dict
        ``{"serial": {...ports}, "gphoto2": {...cameras}, "ptp": {...devices},
        "sim": {...}, "folder": {...}}``; each with ``available`` and ``reason``.
    """
    return {
        "sim": _sim(),
        "serial": _serial_ports(),
        "gphoto2": _gphoto2(),
        "ptp": _ptp(ptp_backend),
        "folder": {"available": True, "reason": None, "uri": "folder:///path/to/folder"},
    }
