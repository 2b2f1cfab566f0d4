"""Benchmark of a whole BTF reconstruction (``btfcap bench --full``).

Builds the measured set a capture of a virtual material would give (:mod:`processing.synth`:
the ``paper13`` views, ``--lights`` lights spread over the hemisphere per view, ``--top-lights``
for the top view), then reconstructs every pair of the output sampling (``bonn81`` x
``bonn81`` = 6561 slices at 512² by default) with the streaming job
(:func:`processing.jobs.btf_job.run_btf_job`) on local worker processes, into a temporary ``exr``
folder. Prints wall time, slices per second, peak memory of every worker process (``VmHWM``),
and, measured in the same run on a sample of slices, the time per slice of the straightforward
pyrtools implementation (:mod:`benchmarks.reference_pyrtools`, one process) and of ours in one
process, so the ratio of throughputs on the same cores is

    (our slices/s with N workers) / (N / reference seconds per slice)

i.e. the reference is credited with perfect scaling over the same N cores.

The measured set's construction (rendering and analysis) is not part of the timed run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # pragma: no cover - run as a script
    sys.path.insert(0, str(ROOT))


def build_measured(
    material: str, size: int, lights: int, top_lights: int, seed: int = 0, cache: Path | None = None
):
    """The measured set of a virtual capture: paper13 views, analysed slices with their images
    (``ours`` blends every view's images into its base textures, as ``btfcap reconstruct``).

    Parameters
    ----------
    material : str
        A :data:`processing.synth.materials.MATERIALS` name.
    size : int
        Slice size in pixels.
    lights, top_lights : int
        Lights per view (from bonn81, farthest-point spread) and for the top view.
    cache : Path, optional
        An ``.npz`` to reuse (written when absent).
    """
    from processing.btf.footprint import with_footprint
    from processing.btf.measured import MeasuredSet, MeasuredSlice, load_measured_npz, save_measured
    from processing.core.directions import BONN81, PAPER13
    from processing.outputs.validate import select_lights
    from processing.synth.materials import get_material
    from processing.texture.statistics import analyze

    mat = get_material(material, seed)
    # the virtual rig's camera footprint, recorded as btfcap process records a camera's
    camera = with_footprint({"source": f"virtual {material}"}, mat.footprint_texels)
    if cache is not None and cache.exists():
        cached = load_measured_npz(cache)
        if all(s.image is not None for s in cached.slices):  # not a set of the top view's only
            return MeasuredSet(cached.slices, cached.size, {**camera, **cached.meta})
    out = []
    for vi, (vt, vp) in enumerate(PAPER13):
        n = top_lights if vi == 0 else lights
        ls = BONN81[select_lights(BONN81, n)]
        imgs = mat.render_many(ls, (vt, vp), size, supersample=1)
        for (lt, lp), img in zip(ls, imgs, strict=True):
            out.append(
                MeasuredSlice(
                    float(lt), float(lp), float(vt), float(vp), analyze(img), img, f"v{vi:02d}"
                )
            )
    m = MeasuredSet(out, size, camera)
    if cache is not None:
        save_measured(m, cache)
    return m


def sample_reference(measured, pairs, light_views=None) -> dict:
    """Seconds per slice of the pyrtools reference and of ours, one process on one thread (as a
    worker computes), same pairs; ours with its models fitted first (the job fits them once,
    before its first slice, in its set-up).

    ``light_views``: the output views; ours's steady state (``ours_warm_*``) is then the mean
    over every view of the first pair's light, as a worker computes a light's batch: what is
    made once a light (the base's decomposition, or each input view's where ours blends the
    views' own images) shared by its views.
    """
    import cv2
    from threadpoolctl import threadpool_limits

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            return _sample(measured, pairs, light_views)
    finally:
        cv2.setNumThreads(threads)


def _sample(measured, pairs, light_views) -> dict:
    from benchmarks import reference_pyrtools as ref
    from processing.btf.engine import SliceEngine
    from processing.btf.reconstruct import Reconstructor
    from processing.formats.btf_io import encode_exr

    rec = Reconstructor(measured)
    t_ref = []
    for light, view in pairs:
        t0 = time.perf_counter()
        base = rec.base_texture(light)
        stats = rec.target_stats(light, view)
        ref.transfer(base, stats.pixel, stats.bands)
        t_ref.append(time.perf_counter() - t0)
    eng = SliceEngine(measured)
    eng.rec.fit()
    t_cold = []
    for light, view in pairs:
        t0 = time.perf_counter()
        encode_exr(eng.slice(light, view))
        t_cold.append(time.perf_counter() - t0)
    warm: dict = {"ours_warm_s_per_slice": None, "ours_warm_cpu_s_per_slice": None}
    if light_views is not None and len(light_views):
        light = pairs[0][0]
        eng = SliceEngine(measured, fits=eng.rec.fitted_state())  # the light not yet made
        t0, c0 = time.perf_counter(), time.process_time()
        for v in light_views:
            encode_exr(eng.slice(light, (float(v[0]), float(v[1]))))
        n = len(light_views)
        warm = {
            "ours_warm_s_per_slice": (time.perf_counter() - t0) / n,
            # CPU seconds: what a slice costs however loaded the machine is (the job's too)
            "ours_warm_cpu_s_per_slice": (time.process_time() - c0) / n,
            "ours_warm_light": list(light),
            "ours_warm_slices": n,
        }
    return {
        "pairs": [[*lt, *v] for lt, v in pairs],
        "reference_s_per_slice": float(np.median(t_ref)),
        "ours_cold_s_per_slice": float(np.median(t_cold)),
        **warm,
    }


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def run_full(
    size: int = 512,
    sampling: str = "bonn81",
    workers: int | None = None,
    material: str = "knit",
    lights: int = 12,
    top_lights: int = 20,
    reference_samples: int = 3,
    out: Path | None = None,
    cache: Path | None = None,
    device: str = "cpu",
) -> dict:
    """Build the measured set, time the reference sample, run the whole job; the figures."""
    from processing.btf.reconstruct import output_pairs
    from processing.jobs.btf_job import run_btf_job
    from processing.jobs.executors import make_executor

    workers = int(workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    measured = build_measured(material, size, lights, top_lights, cache=cache)
    setup_s = time.perf_counter() - t0
    pairs = output_pairs(sampling, sampling)
    rng = np.random.default_rng(1)
    sample = [pairs[i] for i in rng.choice(len(pairs), reference_samples, replace=False)]
    result: dict = {
        "size": size,
        "sampling": sampling,
        "slices": len(pairs),
        "material": material,
        "measured_slices": len(measured),
        "setup_s": setup_s,
        "cpu_count": os.cpu_count(),
        "load_avg_before": os.getloadavg(),
    }
    if reference_samples > 0 and importlib.util.find_spec("pyrtools") is None:
        result["sample_skipped"] = "pyrtools is not installed (the dev extra): no reference"
    elif reference_samples > 0:
        from processing.core.directions import direction_set

        result["sample"] = sample_reference(measured, sample, direction_set(sampling))
    executor = make_executor(workers, None, device)
    with tempfile.TemporaryDirectory(prefix="btfcap-bench-full-") as tmp:
        folder = Path(out) if out is not None else Path(tmp) / "btf"
        cpu0 = _cpu_s()
        rep = run_btf_job(measured, folder, sampling, sampling, executor=executor)
        job_cpu_s = _cpu_s() - cpu0  # this process and its (finished) workers
        disk = sum(p.stat().st_size for p in folder.iterdir())
    result["load_avg_after"] = os.getloadavg()
    result["job"] = rep.as_dict()
    result["job"]["peak_rss_mb_per_worker"] = sorted(rep.worker_peak_rss_mb.values())
    result["job"]["cpu_s"] = job_cpu_s
    result["job"]["cpu_s_per_slice"] = job_cpu_s / max(1, rep.computed)
    result["bytes_written"] = disk
    result["device"] = device
    warm = (result.get("sample") or {}).get("ours_warm_cpu_s_per_slice")
    if warm and rep.computed:
        # what the job adds to a slice (round trips, files, journal, start-up), as CPU seconds:
        # the job's CPU a slice over one process's, both measured here
        result["job_cpu_over_single_process"] = result["job"]["cpu_s_per_slice"] / warm
        # and as wall time on the workers: slots used a slice over one process's wall time
        result["job_wall_over_single_process"] = (
            rep.seconds * workers / rep.computed / result["sample"]["ours_warm_s_per_slice"]
        )
    if "sample" in result and rep.seconds > 0:
        ref_rate = workers / result["sample"]["reference_s_per_slice"]
        result["reference_slices_per_second_same_cores"] = ref_rate
        result["ratio_vs_reference"] = rep.slices_per_second / ref_rate
        result["reference_full_btf_estimate_s"] = len(pairs) / ref_rate
    return result


def format_report(r: dict) -> str:
    """A human-readable summary of :func:`run_full`'s result."""
    j = r["job"]
    lines = [
        f"full BTF: {r['slices']} slices ({r['sampling']} x {r['sampling']}) at {r['size']}² "
        f"from {r['measured_slices']} measured slices of the virtual {r['material']}",
        f"  wall time {j['seconds']:.1f} s ({j['seconds'] / 60:.2f} min), "
        f"{j['slices_per_second']:.2f} slices/s, {j['workers']} {j['executor']} workers"
        f" on {r['cpu_count']} cores",
        "  peak memory per worker process: "
        + ", ".join(f"{m:.0f}" for m in j["peak_rss_mb_per_worker"])
        + " MiB (VmHWM)",
        f"  of which the job's set-up (the measured set saved, its models fitted once): "
        f"{j['setup_seconds']:.1f} s",
        f"  written: {r['bytes_written'] / 1e9:.2f} GB; measured-set setup (not timed) "
        f"{r['setup_s']:.1f} s",
        f"  load average before {r['load_avg_before'][0]:.1f}, after {r['load_avg_after'][0]:.1f}",
    ]
    if "sample" in r:
        s = r["sample"]
        lines += [
            f"  sample of {len(s['pairs'])} slices, one process: pyrtools reference "
            f"{s['reference_s_per_slice']:.3f} s/slice, ours {s['ours_cold_s_per_slice']:.3f} s "
            f"(a slice alone), {s['ours_warm_s_per_slice']:.3f} s (a light's every view)",
            f"  reference on the same {j['workers']} cores: "
            f"{r['reference_slices_per_second_same_cores']:.2f} slices/s "
            f"(full BTF ~{r['reference_full_btf_estimate_s'] / 60:.1f} min); "
            f"ratio {r['ratio_vs_reference']:.1f}x",
        ]
    if "job_cpu_over_single_process" in r:
        lines.append(
            f"  a slice in the job: {j['cpu_s_per_slice'] * 1e3:.1f} CPU-ms "
            f"({r['job_cpu_over_single_process']:.2f}x one process's "
            f"{r['sample']['ours_warm_cpu_s_per_slice'] * 1e3:.1f}); wall x workers a slice "
            f"{r['job_wall_over_single_process']:.2f}x one process's"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--sampling", default="bonn81")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--material", default="knit")
    p.add_argument("--reference-samples", type=int, default=3)
    p.add_argument("--out", type=Path, default=None, help="keep the BTF here (default: temporary)")
    p.add_argument("--cache", type=Path, default=None, help="reuse/write the measured set .npz")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = run_full(
        a.size,
        a.sampling,
        a.workers,
        a.material,
        reference_samples=a.reference_samples,
        out=a.out,
        cache=a.cache,
        device=a.device,
    )
    print(json.dumps(r, indent=2) if a.json else format_report(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
