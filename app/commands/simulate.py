"""btfcap simulate: write a simulated capture session with its ground truth.

The virtual rig photographs the pyramid13 target covered with a virtual material under a flash
moved around the hemisphere, and the photos are stored as a real capture would leave them:
shots in SESSION/shots/, checkerboard photos in SESSION/calibration/, the target marks as an
operator would click them in SESSION/session.json, and the ground truth (camera, board poses,
flash positions and powers, shadowed cards, misfires) in SESSION/sim_truth.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.commands import _checks
from processing.core.errors import UsageError

MAX_SHOTS = 10_000


def _materials() -> tuple[str, ...]:
    try:
        from processing.synth.materials import MATERIALS
    except ImportError:
        return ()
    return tuple(MATERIALS)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    known = _materials()
    parser.add_argument(
        "--material",
        required=True,
        choices=known or None,
        metavar="NAME",
        help="virtual material" + (f": {', '.join(known)}" if known else ""),
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="SESSION", help="new session folder"
    )
    parser.add_argument(
        "--shots", type=int, default=100,
        help="photos to take (default 100)",
    )  # fmt: skip
    parser.add_argument(
        "--size",
        type=int,
        default=512,
        metavar="PX",
        help="texture size per board; the photo is sized so the top board is about this many "
        "pixels across (default 512)",
    )
    parser.add_argument(
        "--seed", type=_checks.integer(0, 2**32 - 1), default=1, help="random seed (default 1)"
    )
    parser.add_argument(
        "--calibration-photos", type=int, default=15, metavar="N",
        help="checkerboards (15)",
    )  # fmt: skip
    parser.add_argument(
        "--format", choices=("jpeg", "tiff"), default="jpeg", help="shot files (default jpeg)"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="processes that render photos side by side (default: one per core); the session "
        "is the same whatever the number",
    )
    parser.add_argument(
        "--color-chart", action="store_true",
        help="lay a ColorChecker Classic on the table (clicked like the cards) and see colour "
        "through a camera response the chart lets processing correct",
    )  # fmt: skip
    parser.add_argument(
        "--flat-field", action="store_true",
        help="also take a flat-field photo (a gray card filling the frame) for the vignetting",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.synth.rig import image_size_for_texture
    from processing.synth.simulate import simulate_session

    for bad, message in (
        (not 1 <= args.shots <= MAX_SHOTS, f"--shots must be within 1..{MAX_SHOTS}"),
        (not 8 <= args.size <= 4096, "--size must be within 8..4096"),
        (not 0 <= args.seed < 2**32, "--seed must be within 0..4294967295"),
        (not 0 <= args.calibration_photos <= 1000, "--calibration-photos must be within 0..1000"),
        (args.workers is not None and not 1 <= args.workers <= 1024,
         "--workers must be within 1..1024"),
    ):  # fmt: skip
        if bad:
            raise UsageError(message)
    # A new session never lands inside another one's photos, nor onto a file or a session.
    out = _checks.output(args.out, "folder", args, ours=lambda _: False)
    bar = TerminalProgress()
    try:
        path = simulate_session(
            out,
            args.material,
            shots=args.shots,
            size=args.size,
            seed=args.seed,
            progress=bar,
            calibration_photos=args.calibration_photos,
            fmt=args.format,
            workers=args.workers,
            color_chart=args.color_chart,
            flat_field=args.flat_field,
        )
    finally:
        bar.close()
    w, h = image_size_for_texture(args.size)
    summary = {
        "session": str(path),
        "material": args.material,
        "shots": args.shots,
        "calibration_photos": args.calibration_photos,
        "image_size": [w, h],
        "texture_size": args.size,
        "truth": str(path / "sim_truth.json"),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"wrote {path}: {args.shots} shots ({w}×{h}) and {args.calibration_photos} "
            f"checkerboards of '{args.material}'; ground truth in {summary['truth']}"
        )
    return 0
