"""The ``btfcap`` command line (also ``python -m app``). No Qt here.

Each subcommand lives in its own module of :mod:`app.commands` with two functions:
``add_arguments(parser)`` and ``run(args) -> int``. Exit codes: 0 done, 1 a failed run (a message
on stderr naming the file and what is wrong), 2 bad usage (argparse's, or a
:class:`~processing.core.errors.UsageError` a command raises for a value out of its range).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Sequence

from processing.core.errors import BtfcapError, UsageError
from processing.core.version import __version__

# name -> one-line help; the module app.commands.<name> implements it.
COMMANDS: dict[str, str] = {
    "demo": "simulated capture -> process -> reconstruct -> export",
    "simulate": "write a simulated capture session with ground truth",
    "devices": "list the cameras and serial ports that can be used",
    "firmware": "write the serial shutter release's Arduino sketch and wiring guide",
    "shoot": "fire a camera and store every photo in a session",
    "calibrate": "calibrate the camera from a session's checkerboard photos",
    "process": "lights, flash power, rectification, slices, statistics",
    "reconstruct": "reconstruct the full BTF of a session",
    "export": "write a session's BTF in a file format",
    "validate": "validate reconstruction against a dense ground-truth BTF",
    "bench": "benchmark the statistics core against a pyrtools reference",
    "gui": "open the desktop application",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="btfcap",
        description="Capture a material's BTF with a low-cost rig (Ngan & Durand, EGSR 2006).",
    )
    parser.add_argument("--version", action="version", version=f"btfcap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text in COMMANDS.items():
        module = importlib.import_module(f"app.commands.{name}")
        p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip())
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except UsageError as exc:
        print(f"btfcap {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BtfcapError as exc:
        print(f"btfcap {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"btfcap {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"btfcap {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: say so plainly, keep the traceback for --debug
        if args.debug:
            traceback.print_exc()
        print(
            f"btfcap {args.command}: internal error: {type(exc).__name__}: {exc}"
            " (run with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
