"""btfcap devices: the cameras, triggers and serial ports this machine can use.

Lists serial ports (for the btfcap firmware or a USB shutter cable), cameras libgphoto2 finds,
PTP (still-image class) USB devices, and for every backend that cannot work here, why.
``--settings URI`` connects to one camera and prints its settings with the values it allows,
whether it has live view, and its battery and free space where it reports them.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from app.commands import _checks
from processing.core.errors import UsageError
from rig.controls import CameraSetting, CameraState, LiveViewUnsupported
from rig.discovery import discover
from rig.uri import open_camera


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--settings",
        metavar="URI",
        help="connect to this camera and print its settings and the values it allows",
    )
    parser.add_argument(
        "--connect-timeout",
        type=_checks.number(0.0, 86_400.0, open_lo=True),
        default=60.0,
        metavar="S",
        help="with --settings: give up when the camera has not connected within this long "
        "(default 60)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def camera_settings(uri: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """Connect to ``uri`` and read its settings, live view and state (JSON-able)."""
    camera = open_camera(uri)
    camera.connect(timeout_s=timeout_s)
    try:
        settings = camera.settings()
        state = camera.camera_state()
        try:
            frame = camera.live_view()
            live: dict[str, Any] = {"available": True, "frame_bytes": len(frame.data)}
        except LiveViewUnsupported as exc:
            live = {"available": False, "reason": str(exc)}
        return {
            "uri": uri,
            "camera": camera.describe(),
            "settings": {k: v.to_dict() for k, v in settings.items()},
            "live_view": live,
            "state": state.to_dict(),
        }
    finally:
        camera.close()


def _size(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e9:.2f} GB" if n >= 1e9 else f"{n / 1e6:.1f} MB"


def _print_settings(found: dict[str, Any]) -> None:
    out = sys.stdout
    desc = found["camera"]
    out.write(f"{found['uri']}: {desc.get('model') or desc.get('backend', '')}\n")
    for entry in found["settings"].values():
        s = CameraSetting(
            entry["name"], entry["value"], tuple(entry["choices"]), entry["writable"],
            entry["supported"], entry["reason"],
        )  # fmt: skip
        if not s.supported:
            out.write(f"  {s.label:<14} -        cannot be read here: {s.reason}\n")
            continue
        allowed = ", ".join(s.choices) if s.choices else "(any value)"
        lock = "" if s.writable else f"  [read-only: {s.reason}]"
        out.write(f"  {s.label:<14} {s.value:<8} allowed: {allowed}{lock}\n")
    live = found["live_view"]
    out.write(
        "  live view: yes\n" if live["available"] else f"  live view: no ({live['reason']})\n"
    )
    st = CameraState(**found["state"])
    total = f" of {_size(st.capacity_bytes)}" if st.capacity_bytes else ""
    out.write(f"  {st.summary()}{total if st.free_bytes is not None else ''}\n")


def _print(found: dict[str, Any]) -> None:
    out = sys.stdout

    def status(key: str, title: str) -> bool:
        entry = found[key]
        if entry["available"]:
            out.write(f"{title}: available\n")
            return True
        out.write(f"{title}: unavailable: {entry['reason']}\n")
        return False

    status("sim", "sim:// (virtual rig)")
    if status("serial", "serial:// ports"):
        ports = found["serial"]["ports"]
        if not ports:
            out.write("  (no serial ports)\n")
        for p in ports:
            line = f"  {p['device']}  {p['description']}"
            out.write(line + (f"  [{p['error']}]" if p.get("error") else "") + "\n")
            out.write(f"    {p['uri_command']}\n    {p['uri_rts']}\n")
    if status("gphoto2", "gphoto2:// cameras"):
        cams = found["gphoto2"]["cameras"]
        if not cams:
            out.write("  (no cameras found)\n")
        for c in cams:
            out.write(f"  {c['model']}  {c['uri']}\n")
    if status("ptp", "ptp:// USB devices"):
        devs = found["ptp"]["devices"]
        if not devs:
            out.write("  (no PTP devices found)\n")
        for d in devs:
            name = d.get("name") or "PTP device"
            line = f"  {name}  {d['uri']}  (bus {d['bus']} address {d['address']})"
            out.write(line + (f"  [{d['error']}]" if d.get("error") else "") + "\n")
    status("folder", "folder:// (tethering software folder)")


def run(args: argparse.Namespace) -> int:
    if args.settings is not None and not args.settings.strip():
        raise UsageError("--settings needs a camera URI (see 'btfcap devices' for the ones found)")
    if args.settings:  # a camera that is not there or refuses: a one-line error, exit 1
        result = camera_settings(args.settings, timeout_s=args.connect_timeout)
        if args.json:
            json.dump(result, sys.stdout, indent=2)
            sys.stdout.write("\n")
        else:
            _print_settings(result)
        return 0
    found = discover()
    if args.json:
        json.dump(found, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print(found)
    return 0
