"""Reconstruct the full BTF of a processed session.

Every (light, view) pair of the output sampling (default bonn81 x bonn81) is reconstructed from
the session's measured statistics (Ngan & Durand 2006, Sec. 3.2) and streamed to a BTF: by default
an `exr` folder in SESSION/derived/btf/. Run `btfcap process SESSION` first.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.commands import _checks
from app.progress import TerminalProgress
from processing.btf.reconstruct import METHODS
from processing.core.errors import UsageError
from processing.store.outputs import Kind


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "session", metavar="SESSION", type=Path, nargs="?", help="a processed session folder"
    )
    parser.add_argument(
        "--sampling", default="bonn81", type=_checks.sampling,
        help="output light and view directions (default bonn81)",
    )  # fmt: skip
    parser.add_argument(
        "--size", type=_checks.size_px, default=None, metavar="PX",
        help="slice size, even, 8..4096 (default: measured)",
    )  # fmt: skip
    parser.add_argument(
        "--workers",
        type=_checks.integer(1, 1024),
        default=None,
        metavar="N",
        help="worker processes (default: all local cores)",
    )
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDR", help="a Dask scheduler, tcp://HOST:PORT"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output (default SESSION/derived/btf[.zip])"
    )
    parser.add_argument("--format", default="exr", choices=("exr", "ubo2003"), help="BTF format")
    parser.add_argument("--method", default="ours", choices=METHODS, help=argparse.SUPPRESS)
    _checks.add_parallax(parser)
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    _checks.add_force(parser)
    parser.add_argument(
        "--device",
        default="cpu",
        choices=("cpu", "cuda"),
        help="cuda: compute the slices on the GPU with PyTorch (the gpu extra)",
    )
    from app.commands.export import add_from_stats_arguments  # --from-stats FILE

    add_from_stats_arguments(parser)


def print_job(job: Any, out: Path, size: int, as_json: bool, source: str = "") -> None:
    """What a whole-BTF job did, as one line or as JSON."""
    if as_json:
        print(json.dumps({**job.as_dict(), "out": str(out), "size": size}, indent=2))
        return
    print(
        f"{job.slices} slices of {size} px{source} ({job.computed} computed, {job.reused} already "
        f"done) in {job.seconds:.1f} s ({job.slices_per_second:.1f}/s, {job.workers} "
        f"{job.executor} workers): {out}"
    )


def run(args: argparse.Namespace) -> int:
    from processing.jobs.reconstruction import DEFAULT_OUT, reconstruct

    if getattr(args, "from_stats", None) is not None:
        from app.commands.export import run_from_stats

        return run_from_stats(args)
    if args.session is None:
        raise UsageError("give a SESSION folder, or --from-stats FILE")
    if args.slice is not None:
        raise UsageError("--slice rebuilds one slice of a stats BTF: it needs --from-stats FILE")
    session = _checks.open_session(args.session, "reconstruct")
    try:  # the lock is held until the BTF is written
        kind: Kind = "folder" if args.format == "exr" else "file"
        if args.out is None:
            out = Path(session.derived_dir) / DEFAULT_OUT[args.format]
            out = _checks.output(out, kind, args, default_place=True)
        else:
            # an exr folder of the same job is resumed, never replaced: the job engine checks it
            out = _checks.output(args.out, kind, args, resumable=args.format == "exr")
        bar = TerminalProgress()
        try:
            job, out, size = reconstruct(
                session, out, fmt=args.format, sampling=args.sampling, size=args.size,
                workers=args.workers, scheduler=args.scheduler, device=args.device,
                method=args.method, parallax=args.parallax, progress=bar,
                replace=bool(args.force),
            )  # fmt: skip
        finally:
            bar.close()
    finally:
        session.close()
    print_job(job, out, size, args.json)
    return 0
