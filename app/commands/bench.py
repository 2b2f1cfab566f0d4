"""btfcap bench: time the statistics core against a straightforward pyrtools implementation.

``--full`` times a whole BTF reconstruction; ``--process`` times ``btfcap process`` on a
simulated session (100 shots of 16.7 MP at the default ``--size 512``).

Times analyze and transfer on one RGB float32 slice of --size pixels (512 by default), side by
side with the pyrtools reference in benchmarks/, prints both, the speed-ups, the peak memory of
each (peak RSS of a subprocess) and the floor set by the unavoidable FFTs and histogram pass.
Needs a source checkout (benchmarks/) and pyrtools (the dev extra).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
from pathlib import Path

from app.commands import _checks
from processing.core.errors import BtfcapError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--size", type=int, default=512, metavar="PX", help="slice size in pixels (default 512)"
    )
    parser.add_argument(
        "--repeat", type=int, default=3, metavar="N", help="timed runs per operation (default 3)"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--no-reference", action="store_true", help="time btfcap only (no pyrtools needed)"
    )
    parser.add_argument(
        "--no-memory", action="store_true", help="skip the peak-memory subprocesses"
    )
    parser.add_argument(
        "--fft-workers",
        type=int,
        default=1,
        metavar="N",
        help="FFT threads for btfcap (default 1: single core; -1 = all cores)",
    )
    parser.add_argument(
        "--full",
        action="store_true",
        help="benchmark a whole bonn81 x bonn81 BTF reconstruction (benchmarks/bench_full.py)",
    )
    parser.add_argument(
        "--process",
        action="store_true",
        help="benchmark 'btfcap process' on a simulated session, stage by stage, beside the"
        " same code with its caches off (benchmarks/bench_process.py)",
    )
    parser.add_argument(
        "--export",
        action="store_true",
        help="export of a session that was not reconstructed vs reconstruct, same run",
    )
    parser.add_argument(  # --full, --process and --export
        "--workers", type=_checks.integer(1, 1024), default=None, metavar="N",
        help="--full, --process, --export: processes (default: all local cores)",
    )  # fmt: skip
    parser.add_argument(  # --process only
        "--shots", type=int, default=100, metavar="N", help="--process: shots (default 100)"
    )
    parser.add_argument(
        "--sample",
        type=int,
        default=3,
        metavar="N",
        help="--process: shots timed stage by stage in one process, caches on and off",
    )
    parser.add_argument(
        "--session",
        type=Path,
        default=None,
        metavar="DIR",
        help="--process: reuse this simulated session (its derived/ is rebuilt)",
    )
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="--full: device")
    parser.add_argument(
        "--sampling",
        default="bonn81",
        type=_checks.sampling,
        help="--full, --export: output sampling (default bonn81)",
    )


def _bench_module():
    """``benchmarks.bench_stats``: benchmarks/ is a developer tool of the source checkout, not
    part of the installed package, and is importable where the checkout is on the path (an
    editable install, ``python -m app`` in the checkout); the path is never changed here."""
    try:
        return importlib.import_module("benchmarks.bench_stats")
    except ModuleNotFoundError as exc:
        if exc.name not in ("benchmarks", "benchmarks.bench_stats"):
            raise
    raise BtfcapError(
        "btfcap bench runs in a source checkout of btfcap (its benchmarks/ are not installed): "
        "pip install -e '.[dev]' there, or run python -m app bench in it"
    )


def run(args: argparse.Namespace) -> int:
    if args.process:
        if args.full:
            raise BtfcapError("--process and --full are separate benchmarks: pass one")
        if args.size < 8 or args.size % 2:
            raise BtfcapError(f"--size must be an even number of pixels >= 8, got {args.size}")
        if args.shots < 1 or args.sample < 0:
            raise BtfcapError("--shots must be >= 1 and --sample >= 0")
        if args.session is not None and not (args.session / "sim_truth.json").is_file():
            raise BtfcapError(f"{args.session}: not a simulated session (no sim_truth.json)")
        _bench_module()  # the checkout's benchmarks/, or the error saying where they are
        proc = importlib.import_module("benchmarks.bench_process")
        r = proc.run_process_bench(
            args.size, args.shots, args.workers, args.sample, session=args.session
        )
        print(json.dumps(r, indent=2) if args.json else proc.format_report(r))
        return 0
    if args.export:
        _bench_module()  # the checkout's benchmarks/, or the error saying where they are
        exp = importlib.import_module("benchmarks.bench_export")
        r = exp.run_export(
            args.size, sampling=args.sampling, workers=args.workers, rounds=max(1, args.repeat)
        )
        print(json.dumps(r, indent=2) if args.json else exp.format_report(r))
        return 0
    if args.full:
        _bench_module()  # the checkout's benchmarks/, or the error saying where they are
        full = importlib.import_module("benchmarks.bench_full")
        samples = 0 if args.no_reference else 3
        r = full.run_full(
            args.size,
            sampling=args.sampling,
            workers=args.workers,
            reference_samples=samples,
            device=args.device,
        )
        print(json.dumps(r, indent=2) if args.json else full.format_report(r))
        return 0
    if args.size < 8 or args.size % 2:
        raise BtfcapError(f"--size must be an even number of pixels >= 8, got {args.size}")
    if args.fft_workers == 0:
        raise BtfcapError("--fft-workers must not be 0")
    if args.repeat < 1:
        raise BtfcapError(f"--repeat must be >= 1, got {args.repeat}")
    bench = _bench_module()
    reference = not args.no_reference
    if reference and importlib.util.find_spec("pyrtools") is None:
        raise BtfcapError(
            "the reference needs pyrtools (pip install 'btfcap[dev]'), or pass --no-reference"
        )
    result = bench.run_benchmark(
        args.size,
        args.repeat,
        reference=reference,
        memory=not args.no_memory,
        fft_workers=args.fft_workers,
    )
    print(json.dumps(result, indent=2) if args.json else bench.format_report(result))
    return 0
