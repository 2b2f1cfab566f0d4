"""btfcap demo: the whole chain on the virtual rig, in a few minutes.

Simulates a capture session (the pyramid target covered with a virtual knit, a flash moved around
the hemisphere), calibrates the camera from its checkerboard photos, processes the photos into
BTF slices and their statistics, reconstructs the full bonn81 x bonn81 BTF at a small size and
exports it as an `exr` folder. Prints what was made and where.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from app.commands import _checks
from processing.core.errors import UsageError

DEFAULT_OUT = Path("btfcap-demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"a new or empty folder (default {DEFAULT_OUT})",
    )
    parser.add_argument("--material", default="knit", help="virtual material (default knit)")
    parser.add_argument("--shots", type=int, default=30, help="photos to simulate (default 30)")
    parser.add_argument(
        "--size", type=int, default=64, metavar="PX", help="measured slice size (default 64)"
    )
    parser.add_argument(
        "--btf-size", type=int, default=16, metavar="PX", help="reconstructed slice size (16)"
    )
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.acquire.pipeline import calibrate, load_measured, process
    from processing.btf.reconstruct import resize_measured
    from processing.jobs.reconstruction import reconstruct_measured
    from processing.store.session import Session
    from processing.synth.rig import image_size_for_texture
    from processing.synth.simulate import simulate_session

    for bad, message in (
        (not 10 <= args.shots <= 1000, f"--shots must be within 10..1000, got {args.shots}"),
        (not 0 <= args.seed < 2**32, f"--seed must be within 0..4294967295, got {args.seed}"),
    ):
        if bad:
            raise UsageError(message)
    for name in ("size", "btf_size"):
        v = getattr(args, name)
        if not 16 <= v <= 1024 or v % 2:
            raise UsageError(f"--{name.replace('_', '-')} must be even, within 16..1024, got {v}")
    # A new or empty folder, never inside a session's photos, never onto a file.
    out: Path = _checks.output(args.out, "folder", args, ours=lambda _: False)
    t0 = time.monotonic()
    times: dict[str, float] = {}
    bar = TerminalProgress()
    try:
        # The photo resolves twice the slice size (as a real camera does): the spheres' highlights
        # and the boards' edges need the pixels.
        session_path = simulate_session(
            out / "session", args.material, shots=args.shots, size=args.size, seed=args.seed,
            progress=bar, image_size=image_size_for_texture(2 * args.size),
        )  # fmt: skip
        times["simulate"] = time.monotonic() - t0
        with Session.open(session_path) as session:
            t = time.monotonic()
            cal = calibrate(session, progress=bar)
            times["calibrate"] = time.monotonic() - t
            t = time.monotonic()
            summary = process(session, bar, size=args.size)
            times["process"] = time.monotonic() - t
            measured = load_measured(session)
            t = time.monotonic()
            small = resize_measured(measured, args.btf_size)
            provenance = {
                "session_id": session.id,
                "calibration": {"K": cal["K"], "dist": cal["dist"], "rms_px": cal["rms_px"]},
                "software": "btfcap demo",
                "material": args.material,
            }
            btf_dir = out / "btf"
            job = reconstruct_measured(small, btf_dir, provenance=provenance, progress=bar)
            times["reconstruct+export"] = time.monotonic() - t
    finally:
        bar.close()
    result = {
        "session": str(session_path),
        "calibration_rms_px": cal["rms_px"],
        "shots": summary["shots"],
        "shots_flagged": summary["shots_flagged"],
        "measured_slices": summary["slices"],
        "views": summary["views"],
        "derived": summary["derived"],
        "btf": str(btf_dir),
        "btf_slices": job.slices,
        "btf_size": args.btf_size,
        "seconds": {k: round(v, 1) for k, v in times.items()},
        "total_seconds": round(time.monotonic() - t0, 1),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"btfcap demo ({args.material}, {result['total_seconds']:.0f} s):")
    print(f"  simulated session   {result['session']} ({result['shots']} shots)")
    print(
        f"  calibration         RMS {result['calibration_rms_px']:.3f} px "
        f"(stored in {Path(result['session']) / 'session.json'})"
    )
    print(
        f"  processed           {result['measured_slices']} slices of {args.size} px over "
        f"{result['views']} views, {result['shots_flagged']} shots flagged: {result['derived']}"
    )
    print(
        f"  reconstructed BTF   {result['btf_slices']} slices (bonn81 x bonn81) of "
        f"{args.btf_size} px, exr: {result['btf']}"
    )
    print("  times (s)           " + ", ".join(f"{k} {v}" for k, v in result["seconds"].items()))
    return 0
