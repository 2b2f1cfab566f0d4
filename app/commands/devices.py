"""btfcap devices: the cameras, triggers and serial ports this machine can use.

Lists serial ports (for the btfcap firmware or a USB shutter cable), cameras libgphoto2 finds,
PTP (still-image class) USB devices, and for every backend that cannot work here, why.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from rig.discovery import discover


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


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
    found = discover()
    if args.json:
        json.dump(found, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print(found)
    return 0
