"""Benchmark of ``btfcap process`` on a simulated capture (``btfcap bench --process``).

Simulates a session of ``--shots`` photos (100 by default) at ``--size`` texels a board (512:
5008 × 3336 photos, 16.7 MP, a real camera's size), calibrates it (neither is timed), then:

1. runs :func:`processing.acquire.pipeline.process` on it with ``--workers`` processes and
   times each of its stages from its progress reports (wall time, all shots);
2. on a sample of shots, in this one process, times the work of a shot stage by stage: decode,
   rectify (every lit board through its precomputed map), statistics (every slice), and the
   lights measurement; and the same shots through the same code with the caches off: the photo
   linearised whole and every board re-projected for every shot
   (:func:`processing.acquire.rectify.rectify_board`), the path before the maps existed.

Both figures come from the same run on the same machine, so their ratio holds however loaded
the machine is. The per-shot figures of the sample are single-process CPU work; the whole run's
per-shot figure is wall time on all the workers.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # pragma: no cover - run as a script
    sys.path.insert(0, str(ROOT))


def make_session(folder: Path, shots: int, size: int, material: str = "knit", seed: int = 1):
    """A simulated, calibrated session in ``folder`` (created); its path."""
    from processing.acquire.pipeline import calibrate
    from processing.store.session import Session
    from processing.synth.simulate import simulate_session

    path = simulate_session(folder, material, shots=shots, size=size, seed=seed)
    with Session.open(path) as s:
        calibrate(s)
    return path


class _StageClock:
    """A progress callback that records when each stage reported last."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.last: dict[str, float] = {}
        self.order: list[str] = []

    def __call__(self, p: Any) -> None:
        if p.stage not in self.last:
            self.order.append(p.stage)
        self.last[p.stage] = time.perf_counter()

    def stages(self, end: float) -> dict[str, float]:
        out, prev = {}, self.start
        for name in self.order:
            out[name] = self.last[name] - prev
            prev = self.last[name]
        out["other"] = end - prev  # writing measured.npz after the last statistics
        return out


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def time_whole_run(session: Path, size: int, workers: int | None) -> dict[str, Any]:
    """``process`` of a fresh copy of ``derived/`` (removed first): wall time per stage."""
    from processing.acquire.pipeline import process
    from processing.core.pool import available_cores
    from processing.store.session import Session

    shutil.rmtree(session / "derived", ignore_errors=True)
    cpu0 = _cpu_s()
    with Session.open(session) as s:
        w, h = s.calibration["image_size"] if s.calibration else (0, 0)
        clock = _StageClock()
        summary = process(s, clock, size=size, workers=workers)
        end = time.perf_counter()
        n_shots = len([x for x in s.shots if not x.rejected])
    wall = end - clock.start
    stages = clock.stages(end)
    cpu = _cpu_s() - cpu0
    return {
        "wall_s": wall,
        # CPU seconds of this process and its (finished) workers: on a machine shared with
        # other work, cpu_s / cores is what the run would take on idle cores (at best)
        "cpu_s": cpu,
        "idle_cores_estimate_s": cpu / max(1, workers or available_cores()),
        "shots": n_shots,
        "photo_mp": w * h / 1e6,
        "slices": summary["slices"],
        "per_shot_s": wall / max(1, n_shots),
        "stages_s": stages,
        "stages_share": {k: v / wall for k, v in stages.items()},
    }


def time_sample(session: Path, size: int, sample: int) -> dict[str, Any]:
    """Stage by stage in this process, caches on and off, on ``sample`` processed shots."""
    import cv2

    from processing.acquire.board_maps import rectify_mapped
    from processing.acquire.calibration import intrinsics_from_dict
    from processing.acquire.graycards import CardGeometry
    from processing.acquire.lights import SphereGeometry
    from processing.acquire.pipeline import MAX_THETA_I_DEG, vignetting_map
    from processing.acquire.process_work import (
        LightsContext,
        load_map_file,
        map_path,
        measure_shot,
    )
    from processing.acquire.rectify import board_directions, rectify_board
    from processing.formats.photos import read_photo, read_photo_samples
    from processing.store.session import Session
    from processing.texture.statistics import analyze

    cv2.setNumThreads(1)  # one core: what one worker does
    derived = session / "derived"
    geo = json.loads((derived / "geometry.json").read_text())
    lights = json.loads((derived / "lights.json").read_text())
    maps = json.loads((derived / "maps" / "index.json").read_text())
    keys = {m["board"]: m["key"] for m in maps["boards"] if m and m.get("ok")}
    boards = [b for b in geo["boards"] if b.get("ok") and b["id"] in keys]
    colour = np.asarray(lights["flash_colour"])
    with Session.open(session, readonly=True) as s:
        K, dist, img_size = intrinsics_from_dict(s.calibration)
        shots = {x.id: x for x in s.shots}
    vig = vignetting_map(K, dist, img_size, geo["settings"]["vignetting_strength"])
    spheres = [SphereGeometry.from_dict(x) for x in geo["spheres"] if x.get("ok")]
    cards = [
        CardGeometry(c["id"], np.asarray(c["R"]), np.asarray(c["t_mm"]), tuple(c["size_mm"]),
                     c["reflectance"])
        for c in geo["gray_cards"] if c.get("ok")
    ]  # fmt: skip
    lctx = LightsContext(K, dist, img_size, vig, spheres, cards)
    usable = [x for x in lights["shots"] if x["power"] and x["flash_camera_mm"]]
    picks = [
        usable[i] for i in np.linspace(0, len(usable) - 1, min(sample, len(usable))).astype(int)
    ]
    t0 = time.perf_counter()
    bmaps = {
        b["id"]: load_map_file(map_path(derived / "maps", b["id"]), keys[b["id"]]) for b in boards
    }
    load_maps_s = time.perf_counter() - t0
    on = {"lights": 0.0, "decode": 0.0, "rectify": 0.0, "statistics": 0.0}
    off = {"decode": 0.0, "rectify": 0.0}
    n_slices = 0
    for lt in picks:
        shot = shots[lt["shot_id"]]
        flash = np.asarray(lt["flash_camera_mm"], float)
        intensity = float(lt["power"]) * colour
        lit = [
            b for b in boards if board_directions(b["R"], b["t_mm"], flash)[0][0] <= MAX_THETA_I_DEG
        ]
        t0 = time.perf_counter()
        measure_shot(lctx, shot)
        t1 = time.perf_counter()
        photo = read_photo_samples(shot.path, expected_size=img_size)
        t2 = time.perf_counter()
        images = [rectify_mapped(photo.linear, bmaps[b["id"]], flash, intensity).image for b in lit]
        t3 = time.perf_counter()
        for im in images:
            analyze(im)
        t4 = time.perf_counter()
        on["lights"] += t1 - t0
        on["decode"] += t2 - t1
        on["rectify"] += t3 - t2
        on["statistics"] += t4 - t3
        n_slices += len(images)
        # caches off: the whole photo linearised, every board projected again for this shot
        t5 = time.perf_counter()
        img = read_photo(shot.path, expected_size=img_size).pixels
        t6 = time.perf_counter()
        ref = [
            rectify_board(img, np.asarray(b["R"]), np.asarray(b["t_mm"]), tuple(b["size_mm"]),
                          K, dist, flash, intensity, size=size, vignetting=vig).image
            for b in lit
        ]  # fmt: skip
        t7 = time.perf_counter()
        off["decode"] += t6 - t5
        off["rectify"] += t7 - t6
        for a, b in zip(images, ref, strict=True):
            if not np.array_equal(a, b):
                raise AssertionError("the mapped and the per-shot rectification differ")
    n = len(picks)
    per_on = {k: v / n for k, v in on.items()}
    per_off = {"lights": per_on["lights"], "decode": off["decode"] / n,
               "rectify": off["rectify"] / n, "statistics": per_on["statistics"]}  # fmt: skip
    tot_on, tot_off = sum(per_on.values()), sum(per_off.values())
    return {
        "shots": n,
        "slices_per_shot": n_slices / max(1, n),
        "load_maps_s": load_maps_s,
        "caches_on_s_per_shot": per_on,
        "caches_on_share": {k: v / tot_on for k, v in per_on.items()},
        "caches_off_s_per_shot": per_off,
        "caches_off_share": {k: v / tot_off for k, v in per_off.items()},
        "total_on_s_per_shot": tot_on,
        "total_off_s_per_shot": tot_off,
        "speedup_rectify": per_off["rectify"] / max(per_on["rectify"], 1e-9),
        "speedup_shot": tot_off / max(tot_on, 1e-9),
        "identical_slices": True,
    }


def run_process_bench(
    size: int = 512,
    shots: int = 100,
    workers: int | None = None,
    sample: int = 3,
    session: Path | None = None,
    keep: Path | None = None,
) -> dict[str, Any]:
    """Simulate (or reuse ``session``), run ``process`` timed, then the per-stage sample."""
    from processing.core.pool import available_cores

    result: dict[str, Any] = {"size": size, "cpu_count": available_cores()}
    with tempfile.TemporaryDirectory(prefix="btfcap-bench-process-") as tmp:
        t0 = time.perf_counter()
        if session is None:
            where = Path(keep) if keep is not None else Path(tmp) / "session"
            session = make_session(where, shots, size)
        result["setup_s"] = time.perf_counter() - t0
        if not (Path(session) / "sim_truth.json").is_file():
            raise ValueError(f"{session}: not a simulated session (its derived/ is rebuilt)")
        result["session"] = str(session)
        result["load_avg_before"] = os.getloadavg()
        result["run"] = time_whole_run(Path(session), size, workers)
        result["workers"] = workers or available_cores()
        if sample > 0:
            result["sample"] = time_sample(Path(session), size, sample)
        result["load_avg_after"] = os.getloadavg()
    return result


def format_report(r: dict[str, Any]) -> str:
    """A human-readable summary of :func:`run_process_bench`'s result."""
    run = r["run"]
    lines = [
        f"process: {run['shots']} shots of {run['photo_mp']:.1f} MP -> {run['slices']} slices"
        f" at {r['size']}², "
        f"{r['workers']} workers on {r['cpu_count']} cores",
        f"  wall time {run['wall_s']:.1f} s ({run['wall_s'] / 60:.2f} min), "
        f"{run['per_shot_s']:.2f} s a shot; CPU {run['cpu_s']:.0f} s "
        f"(on idle cores ~{run['idle_cores_estimate_s']:.0f} s)",
        "  stages: "
        + ", ".join(
            f"{k} {v:.1f} s ({run['stages_share'][k]:.0%})" for k, v in run["stages_s"].items()
        ),
    ]
    if "sample" in r:
        s = r["sample"]
        on, off = s["caches_on_s_per_shot"], s["caches_off_s_per_shot"]
        lines += [
            f"  one process, {s['shots']} shots ({s['slices_per_shot']:.1f} slices a shot), "
            "seconds a shot, caches on | off:",
        ]
        for k in ("lights", "decode", "rectify", "statistics"):
            lines.append(
                f"    {k:<11} {on[k]:7.3f} ({s['caches_on_share'][k]:4.0%}) | "
                f"{off[k]:7.3f} ({s['caches_off_share'][k]:4.0%})"
            )
        lines.append(
            f"    total       {s['total_on_s_per_shot']:7.3f}        | "
            f"{s['total_off_s_per_shot']:7.3f}   -> x{s['speedup_shot']:.1f} a shot, "
            f"rectify x{s['speedup_rectify']:.1f}; slices identical"
        )
    lines.append(
        f"  load average before {r['load_avg_before'][0]:.1f}, after {r['load_avg_after'][0]:.1f}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--shots", type=int, default=100)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--sample", type=int, default=3)
    p.add_argument("--session", type=Path, default=None, help="reuse a simulated session")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = run_process_bench(a.size, a.shots, a.workers, a.sample, a.session)
    print(json.dumps(r, indent=2) if a.json else format_report(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
