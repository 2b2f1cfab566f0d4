"""Per-shot light estimate on an 8-megapixel JPEG, decoding included (target: <= 300 ms).

The GUI's live coverage plot runs this after every shot: decode the photo, find the mirror
highlight on each calibrated sphere, reflect the camera rays and intersect them. A synthetic
3456 x 2304 JPEG with four glossy spheres lit by a point flash stands in for a real photo (the
work does not depend on what else is in the frame). Not a timed test: run
``.venv/bin/python benchmarks/bench_lights.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.acquire.lights import SphereGeometry, estimate_flash  # noqa: E402
from processing.core.color import linear_to_srgb8  # noqa: E402

W, H = 3456, 2304
F = 3400.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
RADIUS = 28.6
CENTERS = [(-360, 180, 1080), (360, 180, 1080), (360, -180, 1080), (-360, -180, 1080)]
FLASH = np.array([300.0, -500.0, 400.0])


def _photo() -> np.ndarray:
    """Dark cloth with four glossy spheres (diffuse base + mirror highlight of a small flash)."""
    rng = np.random.default_rng(0)
    img = (0.02 + 0.005 * rng.random((H, W, 3))).astype(np.float32)
    for c in CENTERS:
        c = np.asarray(c, float)
        u, v = F * c[0] / c[2] + W / 2, F * c[1] / c[2] + H / 2
        r = F * RADIUS / c[2] * 1.05
        x0, x1, y0, y1 = int(u - r - 2), int(u + r + 3), int(v - r - 2), int(v + r + 3)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        ray = np.stack([(xs - W / 2) / F, (ys - H / 2) / F, np.ones_like(xs)], -1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        b = ray @ c
        disc = b**2 - (c @ c - RADIUS**2)
        hit = disc > 0
        P = (b - np.sqrt(np.clip(disc, 0, None)))[..., None] * ray
        N = (P - c) / RADIUS
        refl = ray - 2 * np.sum(ray * N, -1, keepdims=True) * N
        L = FLASH - P
        L /= np.linalg.norm(L, axis=-1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip(np.sum(refl * L, -1), -1, 1)))
        val = 0.05 + 0.1 * np.clip(np.sum(N * L, -1), 0, None) + 3.0 * np.exp(-((ang / 1.0) ** 2))
        img[y0:y1, x0:x1] = np.where(hit[..., None], val[..., None], img[y0:y1, x0:x1])
    return img


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args()
    img = _photo()
    spheres = []
    for j, c in enumerate(CENTERS):
        c = np.asarray(c, float)
        circle = (F * c[0] / c[2] + W / 2, F * c[1] / c[2] + H / 2, F * RADIUS / c[2])
        spheres.append(SphereGeometry(f"s{j}", circle, c, RADIUS))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "shot.jpg"
        ok, buf = cv2.imencode(
            ".jpg", linear_to_srgb8(img)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92]
        )
        path.write_bytes(buf.tobytes())
        times = []
        est = None
        for _ in range(args.repeat):
            t = time.perf_counter()
            photo = cv2.imread(str(path), cv2.IMREAD_COLOR)  # uint8: highlights need no linearising
            est = estimate_flash(photo, spheres, K)
            times.append(time.perf_counter() - t)
    assert est is not None and est.position_mm is not None, est.reason if est else ""
    err = float(np.linalg.norm(est.position_mm - FLASH))
    med = statistics.median(times) * 1000
    print(
        f"light estimate, {W}x{H} JPEG incl. decoding: median {med:.0f} ms, "
        f"min {min(times) * 1000:.0f} ms over {args.repeat} (target <= 300 ms); "
        f"flash position error {err:.1f} mm"
    )
    return 0 if med <= 300 else 1


if __name__ == "__main__":
    sys.exit(main())
