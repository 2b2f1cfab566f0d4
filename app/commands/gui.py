"""btfcap gui: open the desktop application (optionally on a session, with a camera URI).

SESSION is opened when it holds a session.json, otherwise created there. --camera fills in the
camera URI on the Setup page (e.g. sim:// for the simulated rig).
"""

from __future__ import annotations

import argparse
import os

from processing.core.errors import BtfcapError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", nargs="?", metavar="SESSION", help="session folder")
    parser.add_argument("--camera", metavar="URI", help="camera URI, e.g. sim://")


def run(args: argparse.Namespace) -> int:
    try:
        from app.gui.main_window import run_app
    except ImportError as exc:  # PySide6 or the Qt platform libraries are missing
        raise BtfcapError(f"the desktop application cannot start: {exc}") from None
    if (
        not os.environ.get("DISPLAY")
        and not os.environ.get("WAYLAND_DISPLAY")
        and not (os.environ.get("QT_QPA_PLATFORM"))
    ):
        raise BtfcapError("no display: run it on a desktop (or set QT_QPA_PLATFORM=offscreen)")
    return run_app(args.session, args.camera)
