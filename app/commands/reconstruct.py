"""Reconstruct the full BTF of a processed session.

Every (light, view) pair of the output sampling (default bonn81 x bonn81) is reconstructed from
the session's measured statistics (Ngan & Durand 2006, Sec. 3.2) and streamed to a BTF: by default
an `exr` folder in SESSION/derived/btf/. Run `btfcap process SESSION` first.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from app.commands import _checks
from app.progress import TerminalProgress
from processing.btf.reconstruct import METHODS
from processing.core.errors import SessionError, UsageError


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


def _load_measured(session_path: Path):
    from processing.acquire import pipeline

    session = _checks.open_session(session_path, "reconstruct")
    try:
        return session, pipeline.load_measured(session)
    except FileNotFoundError as exc:
        session.close()
        raise SessionError(
            "the session has not been processed (no measured slices"
            f"{': ' + str(exc.filename) if exc.filename else ''}); run 'btfcap process "
            f"{session_path}' first",
            session_path,
        ) from exc
    except BaseException:
        session.close()
        raise


def run(args: argparse.Namespace) -> int:
    from processing.core.directions import direction_set

    if getattr(args, "from_stats", None) is not None:
        from app.commands.export import run_from_stats

        return run_from_stats(args)
    if args.session is None:
        raise UsageError("give a SESSION folder, or --from-stats FILE")
    if args.slice is not None:
        raise UsageError("--slice rebuilds one slice of a stats BTF: it needs --from-stats FILE")
    if (args.scheduler or args.device != "cpu") and args.format != "exr":
        raise UsageError("--scheduler and --device write an exr folder; use --format exr")
    sampling = direction_set(args.sampling)
    if not args.session.is_dir():
        raise SessionError("no session folder here", args.session)
    session, measured = _load_measured(args.session)
    try:
        return _run_session(args, session, measured, sampling)
    finally:
        close = getattr(session, "close", None)  # the lock is held until the BTF is written
        if close is not None:
            close()


def _run_session(args: argparse.Namespace, session, measured, sampling) -> int:
    from processing.btf.reconstruct import reconstruct_btf, resize_measured
    from processing.formats.btf_io import writer_for

    if args.size is not None:
        measured = resize_measured(measured, args.size)
    size = measured.size
    kind = "folder" if args.format == "exr" else "file"
    if args.out is None:
        out = Path(session.derived_dir) / ("btf" if args.format == "exr" else "btf.zip")
        out = _checks.output(out, kind, args, default_place=True)
    else:
        # an exr folder of the same job is resumed, never replaced: the job engine checks it
        out = _checks.output(args.out, kind, args, resumable=args.format == "exr")
    workers = args.workers or os.cpu_count() or 1
    provenance = {
        "session_id": session.id,
        "calibration": session.calibration,
        "software": "btfcap reconstruct",
        "method": args.method,
        "sampling": args.sampling,
    }
    bar = TerminalProgress()
    if args.format == "exr":  # resumable job, local workers, Dask or the GPU
        from processing.jobs.btf_job import run_btf_job
        from processing.jobs.executors import make_executor

        try:
            executor = make_executor(args.workers, args.scheduler, args.device)
            job = run_btf_job(
                measured,
                out,
                sampling,
                sampling,
                executor=executor,
                method=args.method,
                provenance=provenance,
                progress=bar,
            )
        finally:
            bar.close()
        result = {**job.as_dict(), "out": str(out), "size": size}
        workers = job.workers
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(
                f"{job.slices} slices of {size} px ({job.computed} computed, {job.reused} already "
                f"done) in {job.seconds:.1f} s ({job.slices_per_second:.1f}/s, {workers} "
                f"{job.executor} workers): {out}"
            )
        return 0
    try:
        with writer_for(
            args.format, out, size=size, lights=sampling, views=sampling, provenance=provenance
        ) as writer:
            result = reconstruct_btf(
                measured,
                sampling,
                sampling,
                writer=writer,
                progress=bar,
                method=args.method,
                workers=workers,
            )
    finally:
        bar.close()
    result = {**result, "out": str(out), "size": size, "workers": workers}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{int(result['slices'])} slices of {size} px in {result['seconds']:.1f} s "
            f"({result['slices_per_second']:.1f}/s, {workers} workers): {out}"
        )
    return 0
