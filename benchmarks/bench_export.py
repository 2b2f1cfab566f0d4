"""Benchmark: ``btfcap export`` of a session that was not reconstructed, against ``btfcap
reconstruct`` of the same session, in the same run (``btfcap bench --export``).

Both faces run the one resumable job (:mod:`processing.jobs.reconstruction`), so an export that
has to reconstruct should be as fast as a reconstruction: the ratio of their throughputs
(export slices/s ÷ reconstruct slices/s) is what this prints. The session is a real session
folder whose ``derived/measured.npz`` holds the measured set of a virtual capture
(:func:`benchmarks.bench_full.build_measured`); the runs alternate (reconstruct, export,
reconstruct, export ...) so that a slow stretch of the machine falls on both.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.bench_full import build_measured


def run_export(
    size: int = 64,
    *,
    sampling: str = "bonn81",
    rounds: int = 2,
    workers: int | None = None,
    material: str = "knit",
) -> dict[str, Any]:
    """Time ``reconstruct`` and ``export --format exr`` of one processed session, alternately.

    Parameters
    ----------
    size : int
        Slice size in pixels.
    sampling : str
        Output light and view directions (``bonn81``: 6561 slices).
    rounds : int
        How many (reconstruct, export) pairs to run, back to back; the ratio reported is the
        median over rounds of reconstruct time ÷ export time.
    workers : int, optional
        Worker processes of both (default: one per core).
    """
    from processing.acquire.pipeline import MEASURED_FILE
    from processing.btf.measured import save_measured
    from processing.jobs.reconstruction import reconstruct
    from processing.outputs.export import export_format
    from processing.store.session import Session

    measured = build_measured(material, size, lights=20, top_lights=40)
    times: dict[str, list[float]] = {"reconstruct": [], "export": []}
    slices = 0
    with tempfile.TemporaryDirectory(prefix="btfcap-bench-export-") as tmp:
        root = Path(tmp)
        with Session.create(root / "session") as session:
            save_measured(measured, Path(session.derived_dir) / MEASURED_FILE)
            for k in range(rounds):
                t = time.perf_counter()
                job, _, _ = reconstruct(
                    session, root / f"rec{k}", sampling=sampling, workers=workers
                )
                times["reconstruct"].append(time.perf_counter() - t)
                slices = job.slices
                t = time.perf_counter()
                export_format(
                    session, "exr", root / f"exp{k}", lights=sampling, views=sampling,
                    workers=workers,
                )  # fmt: skip
                times["export"].append(time.perf_counter() - t)
    # each round's pair ran back to back: its ratio is the least disturbed by the machine's load
    ratios = [r / e for r, e in zip(times["reconstruct"], times["export"], strict=True)]
    best = {k: min(v) for k, v in times.items()}
    return {
        "size": size,
        "sampling": sampling,
        "slices": slices,
        "workers": workers,
        "seconds": times,
        "slices_per_second": {k: slices / v for k, v in best.items()},
        "round_ratios": ratios,
        "export_over_reconstruct": statistics.median(ratios),
        "best_of_ratio": best["reconstruct"] / best["export"],
    }


def format_report(r: dict[str, Any]) -> str:
    """The result as a few lines of text."""
    rate = r["slices_per_second"]
    return "\n".join(
        [
            f"export vs reconstruct: {r['slices']} slices of {r['size']} px ({r['sampling']})",
            f"  reconstruct  {rate['reconstruct']:.1f} slices/s best  (runs: "
            + ", ".join(f"{s:.1f} s" for s in r["seconds"]["reconstruct"]) + ")",
            f"  export exr   {rate['export']:.1f} slices/s best  (runs: "
            + ", ".join(f"{s:.1f} s" for s in r["seconds"]["export"]) + ")",
            f"  export / reconstruct throughput: {r['export_over_reconstruct']:.2f}x (median of the"
            " rounds: " + ", ".join(f"{x:.2f}" for x in r["round_ratios"])
            + f"; best of each {r['best_of_ratio']:.2f}x)",
        ]
    )
