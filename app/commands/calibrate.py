"""btfcap calibrate: solve the camera from a session's checkerboard photos.

Detects the chessboard's inner corners (subpixel) in every photo of SESSION/calibration/,
calibrates (Zhang's method, through OpenCV), rejects outlier photos with the reason, and stores
the intrinsics, distortion, per-photo errors and corner coverage in the session.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.commands import _checks


def _pattern(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS such as 9x6, got {text!r}") from None
    if a < 2 or b < 2 or a > 100 or b > 100:
        raise argparse.ArgumentTypeError(f"need 2x2 to 100x100 inner corners, got {text!r}")
    return a, b


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION", type=Path, help="a session folder")
    parser.add_argument(
        "--pattern",
        type=_pattern,
        default=None,
        metavar="COLSxROWS",
        help="inner corners of the chessboard (default: the session's setting, else 9x6)",
    )
    parser.add_argument(
        "--square-mm",
        type=_checks.number(0.0, 10_000.0, open_lo=True),
        default=None,
        metavar="MM",
        help="side of a square (default: the session's setting, else 25)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.acquire.pipeline import calibrate

    with _checks.open_session(args.session, "calibrate", must_write=True) as session:
        bar = TerminalProgress()
        try:
            res = calibrate(session, pattern=args.pattern, square_mm=args.square_mm, progress=bar)
        finally:
            bar.close()
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    K = res["K"]
    print(
        f"calibrated from {res['n_used']} of {len(res['images'])} photos: "
        f"fx {K[0][0]:.2f} fy {K[1][1]:.2f} cx {K[0][2]:.2f} cy {K[1][2]:.2f} px, "
        f"RMS {res['rms_px']:.3f} px, coverage {100 * res['coverage']:.0f}% of the frame"
    )
    for r in res["images"]:
        if not r["used"]:
            print(f"  not used: {r['name']}: {r['reason']}")
    return 0
