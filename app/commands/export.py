"""Write a processed session's BTF in a file format (docs/design.md, "Files that leave").

--format exr       half-float OpenEXR slices + btf.json (folder, default SESSION/export/btf)
--format ubo2003   sRGB JPEGs in the Bonn UBO2003 layout (zip, default export/btf_ubo2003.zip)
--format stats     the compact statistical BTF (one .btfstats.npz, docs/stats_format.md)
--format bundle    (the default) all of: exr BTF, stats BTF, preview renders, report.html

The full BTF is copied from SESSION/derived/btf when 'btfcap reconstruct' left a complete one of
the same sampling; otherwise it is reconstructed here. Run 'btfcap process SESSION' first.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.commands import _checks
from processing.core.errors import UsageError
from processing.store.outputs import Kind

FORMATS = ("exr", "ubo2003", "stats", "bundle")
# What each format writes: a folder or one file.
OUTPUT_KIND: dict[str, Kind] = {
    "exr": "folder",
    "bundle": "folder",
    "ubo2003": "file",
    "stats": "file",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION", type=Path, help="a processed session folder")
    parser.add_argument(
        "--format", default="bundle", choices=FORMATS, help="what to write (default bundle)"
    )
    parser.add_argument("--out", type=Path, default=None, metavar="PATH", help="where to write")
    parser.add_argument(
        "--sampling", default="bonn81", type=_checks.sampling,
        help="output light and view directions (default bonn81)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=_checks.integer(1, 1024), default=None, metavar="N",
        help="reconstruction worker processes (default: all local cores)",
    )  # fmt: skip
    _checks.add_force(parser)
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDR", help="a Dask scheduler, tcp://HOST:PORT"
    )
    parser.add_argument(
        "--device", default="cpu", choices=("cpu", "cuda"),
        help="cuda: compute the slices on the GPU with PyTorch (the gpu extra)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    _checks.add_parallax(parser)


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.outputs.export import default_output, export_format
    from processing.outputs.export_report import format_bytes

    session = _checks.open_session(args.session, "export")
    try:
        kind = OUTPUT_KIND[args.format]
        if args.out is not None:
            out = _checks.output(args.out, kind, args)
        else:
            out = _checks.output(
                default_output(session, args.format), kind, args, default_place=True
            )
    except BaseException:
        session.close()
        raise
    bar = TerminalProgress()
    try:
        result = export_format(
            session, args.format, out, lights=args.sampling, views=args.sampling,
            workers=args.workers, scheduler=args.scheduler, device=args.device,
            parallax=args.parallax, progress=bar,
        )  # fmt: skip
    finally:
        bar.close()
        session.close()
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    elif args.format == "bundle":
        s = result["sizes"]
        print(
            f"bundle in {result['out']}: full BTF {format_bytes(s['exr_bytes'])}, stats BTF "
            f"{format_bytes(s['stats_bytes'])} (full/stats = {s['ratio']:.1f}); report "
            f"{result['report']}"
        )
    else:
        print(f"{args.format}: {result['out']} ({format_bytes(result['bytes'])})")
    return 0


# ------------------------------------------------------------------ btfcap reconstruct --from-stats


def add_from_stats_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--from-stats FILE`` and ``--slice`` options of ``btfcap reconstruct``."""
    parser.add_argument(
        "--from-stats", type=Path, default=None, metavar="FILE",
        help="reconstruct from a stats BTF (.btfstats.npz) alone; SESSION is then not needed",
    )  # fmt: skip
    parser.add_argument(
        "--slice", type=_checks.number(-3600.0, 3600.0), nargs=4, default=None,
        metavar=("TL", "PL", "TV", "PV"),
        help="with --from-stats: rebuild only this slice (θ_i φ_i θ_v φ_v degrees) into --out "
        "(an .exr file)",
    )  # fmt: skip


def run_from_stats(args: argparse.Namespace) -> int:
    """``btfcap reconstruct --from-stats FILE [--slice TL PL TV PV] [--out PATH]``."""
    from app.commands.reconstruct import print_job
    from app.progress import TerminalProgress
    from processing.btf.engine import SliceEngine
    from processing.btf.stats_btf import read_stats_btf
    from processing.core.directions import direction_set, slice_name
    from processing.formats.btf_io import encode_exr
    from processing.jobs.reconstruction import reconstruct_measured
    from processing.store.durable import write_bytes_durably

    if args.session is not None:
        raise UsageError("give a SESSION or --from-stats FILE, not both")
    if args.scheduler is not None or args.device != "cpu":
        raise UsageError(
            "--scheduler and --device run the session's reconstruction job; a stats BTF is "
            "rebuilt locally (leave them out with --from-stats)"
        )
    if args.slice is not None:
        tl, pl, tv, pv = args.slice
        for name, t in (("θ_i", tl), ("θ_v", tv)):
            if not 0 <= t <= 90:
                raise UsageError(f"--slice: {name} must be within [0, 90] degrees, got {t:g}")
    stats = read_stats_btf(args.from_stats)
    if getattr(args, "size", None) not in (None, stats.size):
        raise UsageError(
            f"--size {args.size}: a stats BTF rebuilds slices at its own size ({stats.size} px)"
        )
    method = getattr(args, "method", "ours")
    if args.slice is not None:
        tl, pl, tv, pv = args.slice
        out = args.out or Path(f"{slice_name(tl, pl, tv, pv)}.exr")
        out = _checks.output(out, "file", args, default_place=args.out is None)
        image = SliceEngine(stats, parallax=getattr(args, "parallax", None)).slice(
            (tl, pl), (tv, pv), method
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_durably(out, encode_exr(image))
        result = {"slices": 1, "out": str(out), "size": stats.size}
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(f"slice {slice_name(tl, pl, tv, pv)} ({stats.size} px): {out}")
        return 0
    if args.sampling == "bonn81" and len(stats.sampling_lights):
        lights, views = stats.sampling_lights, stats.sampling_views
    else:
        lights = views = direction_set(args.sampling)
    out = args.out
    if out is None:
        stem = args.from_stats.name.removesuffix(".npz").removesuffix(".btfstats")
        out = args.from_stats.with_name(stem + ("_btf" if args.format == "exr" else "_btf.zip"))
    kind: Kind = "folder" if args.format == "exr" else "file"
    out = _checks.output(out, kind, args, default_place=args.out is None)
    prov = {**stats.provenance, "software": "btfcap reconstruct --from-stats",
            "stats_file": str(args.from_stats), "method": method}  # fmt: skip
    bar = TerminalProgress()
    try:
        job = reconstruct_measured(
            stats, out, fmt=args.format, lights=lights, views=views, workers=args.workers,
            scheduler=args.scheduler, device=args.device, method=method,
            parallax=getattr(args, "parallax", None), provenance=prov, progress=bar,
        )  # fmt: skip
    finally:
        bar.close()
    print_job(job, out, stats.size, args.json, source=f" from {args.from_stats}")
    return 0
