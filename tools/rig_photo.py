"""Write a sample photo of the virtual rig to out/rig_photo.png (and a few more to look at).

    .venv/bin/python tools/rig_photo.py [--material knit] [--shot 60] [--size 256] [--seed 1]
        [--out out/rig_photo.png] [--crops]

The photo is the JPEG the virtual camera delivers, saved losslessly as PNG; with ``--crops`` the
spheres and the top board are also written at full resolution next to it, to check the
highlights and the texture for aliasing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.synth.rig import VirtualRig, image_size_for_texture  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--material", default="knit")
    p.add_argument("--shot", type=int, default=60)
    p.add_argument("--size", type=int, default=256, help="texture size per board")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="out/rig_photo.png")
    p.add_argument("--crops", action="store_true")
    args = p.parse_args(argv)
    rig = VirtualRig(
        args.material,
        seed=args.seed,
        image_size=image_size_for_texture(args.size),
        texture_size=args.size,
    )
    data, truth = rig.capture(args.shot)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img)
    print(f"{out}: {img.shape[1]}×{img.shape[0]}, shot {args.shot} of '{args.material}'")
    print(f"  flash at {np.round(truth['flash_world_mm'], 1).tolist()} mm (world)")
    print(f"  misfire {truth['misfire']}, shadowed cards {truth['shadowed_cards']}")
    if args.crops:
        full = rig.truth()
        for s in full["spheres"]:
            cx, cy, r = s["circle_px"]
            h = truth["sphere_highlights"][s["id"]]
            x0, y0 = int(cx - 1.3 * r), int(cy - 1.3 * r)
            crop = img[max(0, y0) : int(cy + 1.3 * r), max(0, x0) : int(cx + 1.3 * r)].copy()
            hx, hy = h["px"][0] - max(0, x0), h["px"][1] - max(0, y0)
            big = cv2.resize(crop, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)
            cv2.circle(big, (int(4 * hx + 2), int(4 * hy + 2)), 14, (0, 255, 0), 1)
            path = out.with_name(f"{out.stem}_{s['id']}.png")
            cv2.imwrite(str(path), big)
            print(f"  {path}: sphere {s['id']} ×4, green ring = predicted highlight")
        top = np.array(full["boards"][0]["corners_px"])
        x0, y0 = np.floor(top.min(0)).astype(int) - 10
        x1, y1 = np.ceil(top.max(0)).astype(int) + 10
        path = out.with_name(f"{out.stem}_top.png")
        cv2.imwrite(str(path), img[y0:y1, x0:x1])
        print(f"  {path}: the top board at full resolution")
    return 0


if __name__ == "__main__":
    sys.exit(main())
