"""btfcap process: lights, flash power, rectification, slices and statistics of a session.

Needs a calibrated session ('btfcap calibrate') whose boards, spheres and gray cards are marked.
Writes SESSION/derived/ (lights.json, qa.json, slices/*.exr with slices/index.json, measured.npz);
what is up to date is skipped, so an interrupted run resumes. Shots that cannot be used are
flagged with the reason (also in the session's journal) and processing goes on with the rest.
The work runs in named stages (geometry, lights, maps, slices, statistics); ``--stage NAME``
runs one again alone, from the stored files of the stages before it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.commands import _checks

# the stages of processing.acquire.pipeline.process, in order (a test keeps them equal; the
# pipeline is not imported here so that 'btfcap --help' stays quick)
STAGE_NAMES = ("geometry", "lights", "colour", "maps", "slices", "statistics")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION", type=Path, help="a session folder")
    parser.add_argument(
        "--size",
        type=_checks.size_px,
        default=512,
        metavar="PX",
        help="slice size, even, 8..4096 (default 512)",
    )
    parser.add_argument(
        "--no-brdf-rescale",
        action="store_true",
        help="keep each slice's own scale (skip the smoothed average-BRDF rescale)",
    )
    parser.add_argument(
        "--workers",
        type=_checks.integer(1),
        default=None,
        metavar="N",
        help="processes decoding and rectifying shots side by side (default: one per core;"
        " the result is the same whatever the number)",
    )
    parser.add_argument(
        "--stage",
        action="append",
        choices=STAGE_NAMES,
        metavar="NAME",
        help="run only this stage again, even if it is up to date, from the stored files of the"
        " stages before it (which must be up to date); repeatable. Stages, in order:"
        f" {', '.join(STAGE_NAMES)}",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.acquire.pipeline import process

    with _checks.open_session(args.session, "process", must_write=True) as session:
        bar = TerminalProgress()
        try:
            res = process(
                session,
                bar,
                size=args.size,
                brdf_rescale=not args.no_brdf_rescale,
                workers=args.workers,
                stages=args.stage,
            )
        finally:
            bar.close()
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(
        f"{res['slices']} slices ({res['views']} views) from {res['shots']} shots "
        f"in {res['derived']}; {res['shots_flagged']} shots flagged"
    )
    colour = res.get("colour") or {}
    if colour.get("found"):
        b, a = colour["delta_e2000_before"], colour["delta_e2000_after"]
        print(
            f"colour: ColorChecker ({colour['source']}), ΔE2000 median {b['median']:.2f} before"
            f" the colour matrix, {a['median']:.2f} after (worst {a['max']:.2f})"
        )
    vig = res.get("vignetting") or {}
    if vig:
        print(f"vignetting: {vig.get('source', 'none')}")
    for note, reason in (res.get("notes") or {}).items():
        print(f"  note {note}: {reason}")
    for move in res.get("camera_moves", []):  # once a knock, before the shots' flags
        print(f"  camera moved: {move}")
    for sid, flags in res["flags"].items():
        for flag, reason in flags.items():
            print(f"  shot {sid}: {flag}: {reason}")
    return 0
