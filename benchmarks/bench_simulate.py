"""Benchmark of ``btfcap simulate``: where a simulated session's time goes.

Two parts, both at the requested texture size (default 512, the command's default: a
5008 × 3336 photo):

- ``stages``: one :class:`processing.synth.rig.VirtualRig` in this process, OpenCV limited to one
  thread (as in a worker), timing the one-off setup (the first shot: marching the boards' view
  rays, the sphere rays, warps, the cloth), a checkerboard photo, and then per shot the board
  slices, the rest of the canvas, the sensor (distortion, noise, quantisation) and the JPEG.
- ``session``: :func:`processing.synth.simulate.simulate_session` end to end into a temporary
  folder (worker processes as the command uses them), wall time and the CPU time of this
  process and its children.

Usage: ``python benchmarks/bench_simulate.py [--material knit] [--shots 6] [--size 512]
[--workers N] [--calibration-photos 2] [--json]``. Keep the shot count small on a shared
machine: the per-shot figures scale linearly.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def bench_stages(material: str, size: int, shots: int) -> dict[str, Any]:
    """Seconds per stage of a shot, in this process with one OpenCV thread."""
    from processing.synth.camera_files import encode_jpeg
    from processing.synth.rig import VirtualRig, image_size_for_texture

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    rig = VirtualRig(material, seed=1, image_size=image_size_for_texture(size), texture_size=size)
    rig.camera.ideal_maps()
    t1 = time.perf_counter()
    rig.calibration_photo(0)
    t2 = time.perf_counter()
    rig.calibration_photo(1)
    t3 = time.perf_counter()
    rig.capture(0)
    t4 = time.perf_counter()
    slices = 0.0
    render = rig._board_texture

    def timed_texture(*args: Any) -> np.ndarray:
        nonlocal slices
        a = time.perf_counter()
        out = render(*args)
        slices += time.perf_counter() - a
        return out

    rig._board_texture = timed_texture  # type: ignore[method-assign,assignment]
    canvas_s = develop_s = encode_s = 0.0
    for k in range(1, shots + 1):
        a = time.perf_counter()
        truth = rig.shot_truth(k)
        canvas = rig._render_canvas(rig.shot_parameters(k), truth)
        b = time.perf_counter()
        bgr = rig.sensor.develop(canvas, np.random.default_rng([1, 41, k]), "srgb8")
        c = time.perf_counter()
        encode_jpeg(bgr)
        d = time.perf_counter()
        canvas_s += b - a
        develop_s += c - b
        encode_s += d - c
    n = float(shots)
    return {
        "image_size": list(rig.camera.image_size),
        "rig_and_maps_s": t1 - t0,
        "first_checkerboard_s": t2 - t1,
        "checkerboard_s": t3 - t2,
        "first_shot_setup_s": t4 - t3,
        "per_shot_s": {
            "board_slices": slices / n,
            "canvas_rest": (canvas_s - slices) / n,
            "sensor": develop_s / n,
            "jpeg": encode_s / n,
            "total": (canvas_s + develop_s + encode_s) / n,
        },
    }


def bench_session(
    material: str, size: int, shots: int, calibration_photos: int, workers: int | None
) -> dict[str, Any]:
    """Wall and CPU seconds of one simulated session, end to end."""
    from processing.synth.simulate import available_cores, simulate_session

    with tempfile.TemporaryDirectory(prefix="btfcap-bench-sim-") as tmp:
        cpu0, t0 = _cpu_s(), time.perf_counter()
        simulate_session(
            Path(tmp) / "S",
            material,
            shots=shots,
            size=size,
            seed=1,
            calibration_photos=calibration_photos,
            workers=workers,
        )
        wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
    return {
        "shots": shots,
        "calibration_photos": calibration_photos,
        "workers": workers if workers is not None else available_cores(),
        "wall_s": wall,
        "cpu_s": cpu,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="knit")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--shots", type=int, default=6)
    ap.add_argument("--calibration-photos", type=int, default=2)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--skip-session", action="store_true", help="only the per-stage part")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"material": args.material, "size": args.size}
    out["stages"] = bench_stages(args.material, args.size, max(1, min(args.shots, 4)))
    if not args.skip_session:
        out["session"] = bench_session(
            args.material, args.size, args.shots, args.calibration_photos, args.workers
        )
    if args.json:
        print(json.dumps(out))
        return 0
    st = out["stages"]
    print(f"{args.material} at texture {args.size} (photo {st['image_size'][0]}×"
          f"{st['image_size'][1]}), one OpenCV thread:")  # fmt: skip
    print(f"  rig + distortion maps   {st['rig_and_maps_s']:6.2f} s")
    print(f"  checkerboard photo      {st['checkerboard_s']:6.2f} s")
    print(f"  setup (first shot)      {st['first_shot_setup_s']:6.2f} s")
    for key, value in st["per_shot_s"].items():
        print(f"  per shot: {key:13s} {value:6.2f} s")
    if "session" in out:
        se = out["session"]
        print(
            f"session of {se['shots']} shots + {se['calibration_photos']} checkerboards, "
            f"{se['workers']} workers: {se['wall_s']:.1f} s wall, {se['cpu_s']:.1f} s CPU"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
