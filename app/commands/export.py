"""Write a processed session's BTF in a file format (DESIGN.md, "Files that leave the program").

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
import os
from pathlib import Path

from processing.core.errors import BtfcapError, SessionError

FORMATS = ("exr", "ubo2003", "stats", "bundle")


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION", type=Path, help="a processed session folder")
    parser.add_argument(
        "--format", default="bundle", choices=FORMATS, help="what to write (default bundle)"
    )
    parser.add_argument("--out", type=Path, default=None, metavar="PATH", help="where to write")
    parser.add_argument(
        "--sampling", default="bonn81", help="output light and view directions (default bonn81)"
    )
    parser.add_argument(
        "--workers", type=_positive, default=None, metavar="N",
        help="reconstruction worker processes (default: all local cores)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _fmt_bytes(n: int) -> str:
    v = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if v < 1024:
            return f"{v:.1f} {unit}"
        v /= 1024
    return f"{v:.1f} TB"


def run(args: argparse.Namespace) -> int:
    from app.progress import TerminalProgress
    from processing.core.directions import direction_set
    from processing.outputs.export import export_format
    from processing.store.session import Session

    try:
        direction_set(args.sampling)
    except ValueError as exc:
        raise BtfcapError(f"--sampling: {exc}") from exc
    if not args.session.is_dir():
        raise SessionError("no session folder here", args.session)
    workers = args.workers or os.cpu_count() or 1
    bar = TerminalProgress()
    session = Session.open(args.session, readonly=True)
    try:
        result = export_format(
            session, args.format, args.out, lights=args.sampling, views=args.sampling,
            workers=workers, progress=bar,
        )  # fmt: skip
    finally:
        bar.close()
        session.close()
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    elif args.format == "bundle":
        s = result["sizes"]
        print(
            f"bundle in {result['out']}: full BTF {_fmt_bytes(s['exr_bytes'])}, stats BTF "
            f"{_fmt_bytes(s['stats_bytes'])} (full/stats = {s['ratio']:.1f}); report "
            f"{result['report']}"
        )
    else:
        print(f"{args.format}: {result['out']} ({_fmt_bytes(result['bytes'])})")
    return 0


# ------------------------------------------------------------------ btfcap reconstruct --from-stats


def add_from_stats_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--from-stats FILE`` and ``--slice`` options of ``btfcap reconstruct``."""
    parser.add_argument(
        "--from-stats", type=Path, default=None, metavar="FILE",
        help="reconstruct from a stats BTF (.btfstats.npz) alone; SESSION is then not needed",
    )  # fmt: skip
    parser.add_argument(
        "--slice", type=float, nargs=4, default=None, metavar=("TL", "PL", "TV", "PV"),
        help="with --from-stats: rebuild only this slice (θ_i φ_i θ_v φ_v degrees) into --out "
        "(an .exr file)",
    )  # fmt: skip


def run_from_stats(args: argparse.Namespace) -> int:
    """``btfcap reconstruct --from-stats FILE [--slice TL PL TV PV] [--out PATH]``."""
    from app.progress import TerminalProgress
    from processing.btf.reconstruct import Reconstructor, reconstruct_btf
    from processing.btf.stats_btf import read_stats_btf
    from processing.core.directions import direction_set, slice_name
    from processing.formats.btf_io import encode_exr, writer_for

    stats = read_stats_btf(args.from_stats)
    if getattr(args, "size", None) not in (None, stats.size):
        raise BtfcapError(
            f"--size {args.size}: a stats BTF rebuilds slices at its own size ({stats.size} px)"
        )
    method = getattr(args, "method", "ours")
    if args.slice is not None:
        tl, pl, tv, pv = args.slice
        for name, t in (("θ_i", tl), ("θ_v", tv)):
            if not 0 <= t <= 90:
                raise BtfcapError(f"--slice: {name} must be within [0, 90] degrees, got {t:g}")
        out = args.out or Path(f"{slice_name(tl, pl, tv, pv)}.exr")
        image = Reconstructor(stats).slice((tl, pl), (tv, pv), method)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(encode_exr(image))
        result = {"slices": 1, "out": str(out), "size": stats.size}
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(f"slice {slice_name(tl, pl, tv, pv)} ({stats.size} px): {out}")
        return 0
    if args.sampling == "bonn81" and len(stats.sampling_lights):
        lights, views = stats.sampling_lights, stats.sampling_views
    else:
        try:
            lights = views = direction_set(args.sampling)
        except ValueError as exc:
            raise BtfcapError(f"--sampling: {exc}") from exc
    out = args.out
    if out is None:
        stem = args.from_stats.name.removesuffix(".npz").removesuffix(".btfstats")
        out = args.from_stats.with_name(stem + ("_btf" if args.format == "exr" else "_btf.zip"))
    workers = args.workers or os.cpu_count() or 1
    prov = {**stats.provenance, "software": "btfcap reconstruct --from-stats",
            "stats_file": str(args.from_stats), "method": method}  # fmt: skip
    bar = TerminalProgress()
    try:
        with writer_for(
            args.format, out, size=stats.size, lights=lights, views=views, provenance=prov
        ) as writer:
            result = reconstruct_btf(
                stats, lights, views, writer=writer, progress=bar, method=method, workers=workers
            )
    finally:
        bar.close()
    result = {**result, "out": str(out), "size": stats.size, "workers": workers}
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"{int(result['slices'])} slices of {stats.size} px from {args.from_stats} in "
            f"{result['seconds']:.1f} s ({workers} workers): {out}"
        )
    return 0
