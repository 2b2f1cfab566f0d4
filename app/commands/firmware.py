"""btfcap firmware: write the serial shutter release's Arduino sketch and its wiring guide.

The sketch ships with btfcap (package data). Flash it onto any Arduino-class board (Arduino IDE,
or arduino-cli), wire the board to the camera's remote port as WIRING.md shows, then capture
with --camera 'serial:///dev/ttyACM0?mode=command'. An existing file that differs is kept
unless --force is given.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from processing.core.errors import BtfcapError
from processing.core.resources import FIRMWARE_SKETCH, firmware_files
from processing.store.durable import write_bytes_durably
from processing.store.outputs import check_output


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("btfcap-firmware"),
        metavar="DIR",
        help="folder to write into (default ./btfcap-firmware)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace files there that differ from the shipped ones"
    )
    parser.add_argument("--json", action="store_true", help="print the files written as JSON")


def _is_firmware_folder(path: Path) -> bool:
    """A folder this command wrote before: the sketch's folder or the wiring guide is there."""
    return (path / FIRMWARE_SKETCH).is_dir() or (path / "WIRING.md").is_file()


def run(args: argparse.Namespace) -> int:
    files = firmware_files()
    # Never into a session's photos, onto a device, or through a link; a folder of ours is
    # written into again (unchanged files are left, changed ones need --force below).
    out = check_output(
        args.out, kind="folder", force=args.force, resumable=True, ours=_is_firmware_folder
    )
    # Check every target before writing any, so a refusal leaves the folder as it was.
    for rel, data in files.items():
        target = out / rel
        if target.is_symlink() or (target.exists() and not target.is_file()):
            raise BtfcapError("exists and is not a regular file", target)
        if target.is_file() and target.read_bytes() != data and not args.force:
            raise BtfcapError("exists and differs from the shipped firmware (use --force)", target)
    written = []
    for rel, data in files.items():
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if not (target.is_file() and target.read_bytes() == data):
            write_bytes_durably(target, data)
        written.append(str(target))
    sketch = out / FIRMWARE_SKETCH
    if args.json:
        print(json.dumps({"sketch": str(sketch), "files": written}, indent=2))
    else:
        for w in written:
            print(w)
        print(
            f"flash {sketch} onto the board (Arduino IDE, or arduino-cli compile + upload), wire "
            f"it as {out / 'WIRING.md'} shows, then use --camera "
            "'serial:///dev/ttyACM0?mode=command'"
        )
    return 0
