"""Benchmark of the statistics core (``btfcap bench``).

Times :func:`processing.texture.statistics.analyze` and
:func:`~processing.texture.statistics.transfer` on one RGB float32 slice, side by side in the same
run with the straightforward pyrtools implementation of :mod:`benchmarks.reference_pyrtools`, and
estimates the floor set by the work neither can avoid: the FFTs of one pyramid decomposition (and,
for transfer, one collapse) and one pass of histogram work over every coefficient.

Peak memory is the peak resident set size (``VmHWM`` of ``/proc/self/status``) of a fresh
subprocess that imports the module and runs one analysis and one transfer; it includes the
interpreter and numpy/scipy (reported separately as ``baseline``). ``ru_maxrss`` is not used: on
Linux it survives ``execve`` and would report the parent's peak. The subprocess also reports
``tracemalloc``'s peak of the arrays the operations allocate (numpy reports its buffers to it;
scipy.fft's internal scratch is not included).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from processing.texture import pyramid, statistics
from processing.texture.pyramid import SteerablePyramid

ROOT = Path(__file__).resolve().parents[1]


def test_image(size: int, seed: int = 0) -> np.ndarray:
    """A deterministic periodic coloured texture (size x size x 3 float32, linear RGB)."""
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft2(rng.standard_normal((3, size, size)))
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    spec /= 1.0 + (np.hypot(fx, fy) / 0.05) ** 1.5  # 1/f-like falloff
    shade = np.fft.irfft2(spec, s=(size, size))
    shade /= shade.std(axis=(1, 2), keepdims=True)
    lum = np.exp(0.4 * shade[0])
    img = np.stack([0.45 * lum, 0.32 * lum, 0.2 * lum], axis=-1)
    img *= 1.0 + 0.05 * np.moveaxis(shade[1:], 0, -1).mean(axis=-1, keepdims=True)
    return img.astype(np.float32)


def _time(fn: Callable[[], object], repeat: int) -> dict[str, float]:
    fn()  # warm-up: plans, caches, first-touch of memory
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"min_s": min(wall), "median_s": float(np.median(wall)), "cpu_min_s": min(cpu)}


def _time_interleaved(fns: dict[str, Callable[[], object]], repeat: int) -> dict[str, dict]:
    """Time several functions in turn, ``repeat`` rounds, so that load changes hit all alike."""
    for fn in fns.values():
        fn()  # warm-up
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeat):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {
        k: {
            "min_s": min(wall[k]),
            "median_s": float(np.median(wall[k])),
            "cpu_min_s": min(cpu[k]),
        }
        for k in fns
    }


def floor_estimate(size: int, repeat: int) -> dict[str, float]:
    """Time the unavoidable work at ``size``: the FFTs and one histogram pass.

    The FFTs of one decomposition of 3 channels: one forward real DFT, the high-pass inverse,
    the 4 oriented bands' inverses at every scale and the low-pass inverse; a collapse does the
    same count in the other direction. They are bare calls of the fastest real DFT we have here
    (OpenCV's ``cv2.dft`` on its packed layout, one thread), without the masks or any copies.
    The sort pass sorts every coefficient of one decomposition once (the cheapest exact way to
    get all the quantiles). The binning pass bins every coefficient once (a 16-bit cell index,
    then a histogram): all a histogram-based analysis must do; the matching pass also looks each
    coefficient up once in a table (the least a histogram match can do).
    """
    pyr = SteerablePyramid((size, size))
    rng = np.random.default_rng(0)
    # one plane per subband of each of 3 channels (high-pass first: the image's size)
    shapes = pyr.band_shapes
    planes = [rng.standard_normal(shp).astype(np.float32) for shp in shapes] * 3
    spectra = [cv2.dft(p) for p in planes]
    inverse_flags = cv2.DFT_INVERSE | cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE

    def decompose_ffts():  # 3 forward transforms of the image, an inverse per subband
        for p in planes[:: len(shapes)]:
            cv2.dft(p)
        for sp in spectra:
            cv2.dft(sp, flags=inverse_flags)

    def collapse_ffts():  # a forward transform per subband, 3 inverses of the image
        for p in planes:
            cv2.dft(p)
        for sp in spectra[:: len(shapes)]:
            cv2.dft(sp, flags=inverse_flags)

    # every subband coefficient, and the 3 channels' pixels (their histograms too)
    rows = [p.reshape(1, -1) for p in planes + planes[:: len(shapes)]]

    def sort_pass():
        for r in rows:
            np.sort(r, axis=-1)

    def binning_pass():  # bin every coefficient once
        for r in rows:
            idx = cv2.normalize(r, None, 0, 4095, cv2.NORM_MINMAX, cv2.CV_16U)
            cv2.calcHist([idx], [0], None, [4096], [0, 4096])

    def histogram_pass():  # bin every coefficient once and look every one up once
        table = np.zeros(4096, dtype=np.float32)
        for r in rows:
            idx = cv2.normalize(r, None, 0, 4095, cv2.NORM_MINMAX, cv2.CV_16U)
            cv2.calcHist([idx], [0], None, [4096], [0, 4096])
            np.take(table, idx)

    out: dict[str, float] = {"n_coefficients": int(sum(r.size for r in rows))}
    for name, fn in (
        ("decompose_ffts", decompose_ffts),
        ("collapse_ffts", collapse_ffts),
        ("sort_pass", sort_pass),
        ("binning_pass", binning_pass),
        ("histogram_pass", histogram_pass),
    ):
        t = _time(fn, repeat)
        out[f"{name}_s"] = t["min_s"]
        out[f"{name}_cpu_s"] = t["cpu_min_s"]
    return out


def _peak_rss_mb() -> float:
    """Peak resident set size of this process in MB (VmHWM; ru_maxrss where /proc is absent)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def memory_child(which: str, size: int) -> dict[str, float]:
    """Run in a fresh process: peak RSS before and after one analysis + one transfer."""
    import tracemalloc

    if which == "reference":
        from benchmarks import reference_pyrtools as ref

    img = test_image(size)
    base = test_image(size, seed=1)
    baseline = _peak_rss_mb()
    tracemalloc.start()
    if which == "ours":
        s = statistics.analyze(img)
        statistics.transfer(base, s)
    elif which == "reference":
        pixel, bands = ref.analyze(img)
        ref.transfer(base, pixel, bands)
    else:
        raise ValueError(f"unknown implementation {which!r}")
    traced = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return {"baseline_mb": baseline, "peak_mb": _peak_rss_mb(), "tracemalloc_peak_mb": traced}


def measure_memory(which: str, size: int) -> dict[str, float]:
    """Peak RSS of :func:`memory_child` run in a subprocess."""
    code = (
        "import json, sys; from benchmarks.bench_stats import memory_child; "
        f"print(json.dumps(memory_child({which!r}, {int(size)})))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=False
    )
    if res.returncode != 0:
        raise RuntimeError(f"memory subprocess failed: {res.stderr.strip()[-400:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def run_benchmark(
    size: int = 512,
    repeat: int = 3,
    reference: bool = True,
    memory: bool = True,
    fft_workers: int = 1,
) -> dict:
    """Time ours against the pyrtools reference on one size x size RGB float32 slice.

    Returns
    -------
    dict
        ``ours`` / ``reference``: {"analyze": {min_s, median_s}, "transfer": {...}};
        ``speedup``: reference min / ours min per operation; ``floor``: see
        :func:`floor_estimate`; ``memory``: peak RSS in MB per implementation.
    """
    pyramid.FFT_WORKERS = fft_workers  # ours only: pyrtools' numpy FFT has one thread
    if fft_workers == 1:
        cv2.setNumThreads(1)  # OpenCV's DFT, binning and histograms: one thread, as claimed
    img = test_image(size)
    base = test_image(size, seed=1)
    stats = statistics.analyze(img)
    result: dict = {"size": size, "repeat": repeat, "fft_workers": fft_workers}
    fns: dict[str, Callable[[], object]] = {
        "ours.analyze": lambda: statistics.analyze(img),
        "ours.transfer": lambda: statistics.transfer(base, stats),
    }
    if reference:
        from benchmarks import reference_pyrtools as ref

        pixel, bands = ref.analyze(img)
        fns["reference.analyze"] = lambda: ref.analyze(img)
        fns["reference.transfer"] = lambda: ref.transfer(base, pixel, bands)
    times = _time_interleaved(fns, repeat)
    for key, t in times.items():
        impl, op = key.split(".")
        result.setdefault(impl, {})[op] = t
    if reference:
        result["speedup"] = {
            op: result["reference"][op]["min_s"] / result["ours"][op]["min_s"]
            for op in ("analyze", "transfer")
        }
        result["speedup_cpu"] = {
            op: result["reference"][op]["cpu_min_s"] / result["ours"][op]["cpu_min_s"]
            for op in ("analyze", "transfer")
        }
    result["floor"] = floor_estimate(size, repeat)
    if memory:
        result["memory"] = {"ours": measure_memory("ours", size)}
        if reference:
            result["memory"]["reference"] = measure_memory("reference", size)
    return result


def format_report(r: dict) -> str:
    """Human-readable table of :func:`run_benchmark`'s result."""
    lines = [
        f"statistics core, one {r['size']}x{r['size']} RGB float32 slice, best of "
        f"{r['repeat']} interleaved runs (single process, {r['fft_workers']} FFT thread(s) for "
        "btfcap); wall time (CPU time)"
    ]
    lines.append(f"{'operation':<10} {'btfcap':>17} {'pyrtools':>17} {'speed-up':>9} {'(CPU)':>7}")
    for op in ("analyze", "transfer"):
        o = r["ours"][op]
        ours = f"{o['min_s'] * 1e3:7.1f} ({o['cpu_min_s'] * 1e3:6.1f})"
        if "reference" in r:
            t = r["reference"][op]
            theirs = f"{t['min_s'] * 1e3:7.1f} ({t['cpu_min_s'] * 1e3:6.1f})"
            lines.append(
                f"{op:<10} {ours:>17} {theirs:>17} {r['speedup'][op]:8.1f}x "
                f"{r['speedup_cpu'][op]:6.1f}x"
            )
        else:
            lines.append(f"{op:<10} {ours:>17} {'-':>17} {'-':>9}")
    lines.append("(times in ms)")
    f = r["floor"]
    lines.append(
        f"floor (CPU ms): FFTs of a decomposition {f['decompose_ffts_cpu_s'] * 1e3:.1f}, of a "
        f"collapse {f['collapse_ffts_cpu_s'] * 1e3:.1f}; over all {f['n_coefficients']:,} "
        f"coefficients and pixels one sort {f['sort_pass_cpu_s'] * 1e3:.1f}, one binning pass "
        f"{f['binning_pass_cpu_s'] * 1e3:.1f}, one histogram-matching pass "
        f"{f['histogram_pass_cpu_s'] * 1e3:.1f}"
    )
    floor_a = f["decompose_ffts_cpu_s"] + f["binning_pass_cpu_s"]
    floor_t = f["decompose_ffts_cpu_s"] + f["collapse_ffts_cpu_s"] + f["histogram_pass_cpu_s"]
    lines.append(
        f"btfcap CPU time / floor: analyze {r['ours']['analyze']['cpu_min_s'] / floor_a:.2f}x "
        f"(FFTs + binning pass), transfer {r['ours']['transfer']['cpu_min_s'] / floor_t:.2f}x "
        "(FFTs + histogram-matching pass)"
    )
    if "memory" in r:
        for name, m in r["memory"].items():
            lines.append(
                f"peak RSS ({name}, subprocess, analyze + transfer): {m['peak_mb']:.0f} MB "
                f"(interpreter + imports + inputs {m['baseline_mb']:.0f} MB; arrays allocated "
                f"{m['tracemalloc_peak_mb']:.0f} MB by tracemalloc)"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--fft-workers", type=int, default=1)
    args = parser.parse_args(argv)
    r = run_benchmark(args.size, args.repeat, fft_workers=args.fft_workers)
    print(json.dumps(r, indent=2) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
