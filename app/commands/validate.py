"""Validate reconstruction against a dense ground-truth BTF.

Reads a dense BTF (an `exr` folder, a `ubo2003` zip, or a published Bonn UBO2003 zip), keeps only
the input views' slices (with all, or N, of their lights), builds their statistics, reconstructs
every (light, view) pair of the ground truth with each method, writes each method's BTF to
DIR/<method>/, and writes DIR/report.json and DIR/report.html (distances to the ground truth on
the views that were not inputs, contact sheets, pixel histograms).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.commands import _checks
from app.progress import TerminalProgress
from processing.btf.reconstruct import METHODS
from processing.store.outputs import OutputRefused


def _lights(text: str) -> str | int:
    if text == "all":
        return "all"
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'all' or a number of lights, got {text!r}"
        ) from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"the number of lights must be at least 1, got {n}")
    return n


def _methods(text: str) -> list[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in METHODS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown method(s) {', '.join(bad) or '(none)'}; known: {','.join(METHODS)}"
        )
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("ground_truth", metavar="GROUND_TRUTH", type=Path, help="dense BTF")
    parser.add_argument(
        "--views", default="paper13", type=_checks.sampling,
        help="input views: a direction set (default paper13)",
    )  # fmt: skip
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument(
        "--format", default="exr", choices=("exr", "ubo2003"), help="the methods' BTF format"
    )
    parser.add_argument(
        "--size", type=_checks.size_px, default=None, metavar="PX", help="slice size, 8..4096"
    )
    parser.add_argument(
        "--lights",
        type=_lights,
        default="all",
        metavar="all|N",
        help="lights kept per input view: all, or N spread over the hemisphere",
    )
    parser.add_argument(
        "--methods",
        type=_methods,
        default=list(METHODS),
        metavar="LIST",
        help=f"comma-separated, from {','.join(METHODS)} (default all)",
    )
    _checks.add_force(parser)
    parser.add_argument(
        "--no-parallax",
        action="store_true",
        help="ours: leave the base texture undisplaced (no relief from the top view)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


def run(args: argparse.Namespace) -> int:
    from processing.formats.btf_io import open_btf
    from processing.outputs.validate import validate_btf

    out = _checks.output(args.out, "folder", args)
    gt = args.ground_truth.absolute()
    if (
        out.resolve() == gt.resolve()
        or out.resolve().is_relative_to(gt.resolve())
        or (gt.resolve().is_relative_to(out.resolve()))
    ):
        raise OutputRefused(
            f"is {'inside ' if out.resolve() != gt.resolve() else ''}the ground truth {gt} "
            "(or holds it); the ground truth is read, never written. Choose another --out",
            out,
        )
    reader = open_btf(args.ground_truth)
    bar = TerminalProgress()
    try:
        result = validate_btf(
            reader,
            out,
            views=args.views,
            fmt=args.format,
            size=args.size,
            lights=args.lights,
            methods=args.methods,
            label=str(args.ground_truth),
            progress=bar,
            parallax=not args.no_parallax,
        )
    finally:
        bar.close()
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(
        f"{result['evaluated_views']} views not among the inputs, "
        f"{result['size']} px, {result['seconds']} s"
    )
    print(f"{'method':<16}{'W1 pixels':>12}{'W1 subbands':>13}{'RMSE':>10}{'SSIM':>8}{'detail':>9}")
    for m, r in result["methods"].items():
        if not r.get("slices"):
            continue
        print(
            f"{m:<16}{r['w1_pixel']:>12.4g}{r['w1_subband']:>13.4g}{r['rmse']:>10.4g}"
            f"{r['ssim']:>8.4f}{r['hf_energy_ratio']:>9.3f}"
        )
    print(f"report: {Path(args.out) / 'report.html'}")
    return 0
