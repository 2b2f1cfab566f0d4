"""What every command checks the same way: argument ranges, output paths, what reconcile found.

Argument types here raise :class:`argparse.ArgumentTypeError`, so a value out of its range ends
the command with argparse's usage message and exit status 2, before anything is opened.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from processing.store.outputs import Kind, check_output

# The largest slice a machine of today holds comfortably: a 4096² float32 RGB slice is 192 MiB,
# and reconstruction keeps several of them per worker.
MAX_SIZE_PX = 4096
MIN_SIZE_PX = 8


def integer(lo: int, hi: int | None = None, *, even: bool = False) -> Callable[[str], int]:
    """An argparse type: an integer within [lo, hi] (and even, when asked)."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if n < lo or (hi is not None and n > hi):
            span = f"within {lo}..{hi}" if hi is not None else f"at least {lo}"
            raise argparse.ArgumentTypeError(f"expected an integer {span}, got {n}")
        if even and n % 2:
            raise argparse.ArgumentTypeError(f"expected an even number, got {n}")
        return n

    return parse


def size_px(text: str) -> int:
    """An argparse type: a slice size in pixels, even, within 8..4096."""
    return integer(MIN_SIZE_PX, MAX_SIZE_PX, even=True)(text)


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    open_lo: bool = False,
) -> Callable[[str], float]:
    """An argparse type: a finite number within [lo, hi] (``open_lo``: strictly above lo)."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if lo is not None and (v <= lo if open_lo else v < lo):
            raise argparse.ArgumentTypeError(
                f"expected a number {'above' if open_lo else 'at least'} {lo:g}, got {v:g}"
            )
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"expected a number at most {hi:g}, got {v:g}")
        return v

    return parse


def sampling(text: str) -> str:
    """An argparse type: the name of a direction set (``bonn81``, ``paper13``)."""
    from processing.core.directions import direction_set

    try:
        direction_set(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_force(parser: argparse.ArgumentParser) -> None:
    """The ``--force`` option: replace an earlier output that btfcap wrote."""
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier output at --out (only one btfcap wrote; never a session's "
        "photos, manifest or journal)",
    )


def add_parallax(parser: argparse.ArgumentParser) -> None:
    """``--parallax`` / ``--no-parallax``: displace the texture by the recovered relief or not."""
    parser.add_argument(
        "--parallax", action=argparse.BooleanOptionalAction, default=None,
        help="displace the texture per view by the relief recovered from the top view "
        "(default: the session's 'parallax' setting, on)",
    )  # fmt: skip


def output(
    path: Path,
    kind: Kind,
    args: argparse.Namespace,
    *,
    default_place: bool = False,
    resumable: bool = False,
    ours: Callable[[Path], bool] | None = None,
) -> Path:
    """:func:`processing.store.outputs.check_output` with the command's ``--force``."""
    return check_output(
        path,
        kind=kind,
        force=bool(getattr(args, "force", False)),
        default_place=default_place,
        resumable=resumable,
        ours=ours,
    )


def report_reconcile(session: Any, command: str, stream: TextIO | None = None) -> None:
    """Print what opening the session found (missing, changed, unexpected files; bad journal
    lines), one line each, on stderr; nothing when the journal and the files agree."""
    stream = stream or sys.stderr
    for line in reconcile_lines(session):
        print(f"btfcap {command}: {line}", file=stream)


def reconcile_lines(session: Any) -> list[str]:
    """The reconcile report of an open session as lines for a terminal."""
    rep = getattr(session, "reconcile_report", None)
    if rep is None or rep.clean:
        return []
    return [f"{session.path}: {rep.summary()}"] + [f"  {line}" for line in rep.details(session)]


def open_session(path: Path, command: str, *, must_write: bool = False) -> Any:
    """Open a session for a command that writes into it, holding its lock, and print what
    reconcile found.

    Every writer of a session (process, reconstruct, export, the application) holds the one
    lock, so two of them never write the same session at once. A session folder that cannot be
    written at all (a read-only disk, another user's folder) is opened read-only instead, unless
    the command writes into the session itself (``must_write``): no one can write it then, and
    the command writes its output elsewhere or fails naming the file.
    """
    from processing.core.errors import SessionError
    from processing.store.session import Session

    if not path.is_dir():
        raise SessionError("no session folder here", path)
    writable = must_write or os.access(path, os.W_OK)
    session = Session.open(path, readonly=not writable)
    report_reconcile(session, command)
    return session
