"""A flat list of the cameras that can be used now, for pickers (the GUI's Setup page).

:func:`rig.discovery.discover` has the full picture (what is unavailable and why); this keeps
only what can be opened: one entry per camera URI with a one-line description.
"""

from __future__ import annotations

from typing import Any

from rig.discovery import discover


def list_devices(found: dict[str, Any] | None = None) -> list[dict[str, str]]:
    """``[{"uri", "description", "backend"}]`` of every camera or trigger found, sim first."""
    found = discover() if found is None else found
    out: list[dict[str, str]] = []
    if found["sim"]["available"]:
        out.append({"uri": "sim://", "description": "Simulated rig (virtual camera)",
                    "backend": "sim"})  # fmt: skip
    for cam in found["gphoto2"].get("cameras", []):
        out.append({"uri": cam["uri"], "description": f"{cam['model']} (libgphoto2)",
                    "backend": "gphoto2"})  # fmt: skip
    for dev in found["ptp"].get("devices", []):
        if dev.get("error"):
            continue
        out.append({"uri": dev["uri"], "description": f"{dev.get('name') or 'PTP camera'} (PTP)",
                    "backend": "ptp"})  # fmt: skip
    for port in found["serial"].get("ports", []):
        if port.get("error"):
            continue
        desc = port["description"] if port["description"] != "n/a" else port["device"]
        out.append({"uri": port["uri_command"], "description": f"{desc} (btfcap firmware)",
                    "backend": "serial"})  # fmt: skip
        out.append({"uri": port["uri_rts"], "description": f"{desc} (USB shutter cable)",
                    "backend": "serial"})  # fmt: skip
    return out
