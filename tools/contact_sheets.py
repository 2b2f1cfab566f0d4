"""Write PNG contact sheets of the virtual materials over light and view directions.

Rows are view directions (θ_v 0, 30, 60, 75 at a chosen φ_v), columns light directions; each
cell is one rendered BTF slice, tone-mapped simply (exposure, a soft shoulder above 0.8, sRGB).
A last sheet per material shows a 2 × 2 tiling of one slice, so that seams would show.

Usage::

    .venv/bin/python tools/contact_sheets.py --out out/contact [--size 128] [--materials knit,...]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.core.color import linear_to_srgb8  # noqa: E402
from processing.synth.materials import MATERIALS, get_material  # noqa: E402

VIEWS_THETA = (0, 30, 60, 75)
LIGHTS = ((0, 0), (30, 0), (45, 90), (60, 180), (75, 0), (75, 90))


def tone_map(img: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear reflectance factors to 8-bit sRGB: exposure, a soft shoulder above 0.8, sRGB."""
    x = np.asarray(img, np.float32) * exposure
    knee = 0.8
    over = np.maximum(x - knee, 0)
    x = np.where(x > knee, knee + (1 - knee) * (1 - np.exp(-over / (1 - knee))), x)
    return linear_to_srgb8(x)


def _label(cell: np.ndarray, text: str) -> np.ndarray:
    out = cell.copy()
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def contact_sheet(name: str, size: int, phi_v: float, seed: int, exposure: float) -> np.ndarray:
    """The sheet of one material as an RGB uint8 image."""
    m = get_material(name, seed)
    gap = 4
    rows = []
    for tv in VIEWS_THETA:
        imgs = m.render_many(LIGHTS, (tv, phi_v), size)
        cells = [
            _label(tone_map(img, exposure), f"v{tv}/{phi_v:g} l{lt[0]}/{lt[1]}")
            for img, lt in zip(imgs, LIGHTS, strict=True)
        ]
        row = np.full((size, len(cells) * (size + gap) - gap, 3), 255, np.uint8)
        for k, c in enumerate(cells):
            row[:, k * (size + gap) : k * (size + gap) + size] = c
        rows.append(row)
    sheet = np.full((len(rows) * (size + gap) - gap, rows[0].shape[1], 3), 255, np.uint8)
    for k, r in enumerate(rows):
        sheet[k * (size + gap) : k * (size + gap) + size] = r
    return sheet


def tiled(name: str, size: int, seed: int, exposure: float, light, view) -> np.ndarray:
    """A 2 × 2 tiling of one slice (seams at the tile borders would show here)."""
    img = tone_map(get_material(name, seed).render(light, view, size), exposure)
    return np.tile(img, (2, 2, 1))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/contact"))
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--phi-v", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--exposure", type=float, default=1.0)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.materials.split(","):
        t = time.perf_counter()
        sheet = contact_sheet(name, args.size, args.phi_v, args.seed, args.exposure)
        path = args.out / f"{name}_phiv{int(args.phi_v):03d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        tile = tiled(name, args.size, args.seed, args.exposure, (45, 30), (30, 0))
        cv2.imwrite(str(args.out / f"{name}_tiled.png"), cv2.cvtColor(tile, cv2.COLOR_RGB2BGR))
        print(f"{path}  ({time.perf_counter() - t:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
