"""Checkerboard calibration photos taken with the virtual rig's camera.

A printed 9 × 6 inner-corner checkerboard (25 mm squares, a 20 mm white margin) held in front of
the camera in varied poses that together cover the frame, rendered with the camera's distortion,
antialiased (4 × 4 supersampling of the exact board pattern at its edges), under soft room
light, with sensor noise and vignetting. The ground truth is the board's pose and the distorted
pixel positions of its inner corners, in the order ``cv2.findChessboardCorners`` reports them
for pattern (9, 6) (row by row along the board's x axis).

References
----------
Z. Zhang, "A flexible new technique for camera calibration", IEEE TPAMI 22(11), 2000.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from processing.synth.geometry import PinholeCamera

PATTERN = (9, 6)  # inner corners (columns, rows)
SQUARE_MM = 25.0
MARGIN_MM = 20.0
N_DEFAULT_PHOTOS = 15
BLACK, WHITE = 0.035, 0.75  # linear reflectance × exposure of the print


def board_points_mm() -> np.ndarray:
    """Inner corners (54, 3) in the board frame, mm: row by row, x fastest, z = 0."""
    nx, ny = PATTERN
    gx, gy = np.meshgrid(np.arange(nx) * SQUARE_MM, np.arange(ny) * SQUARE_MM)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)], axis=-1)


def _outline_mm() -> np.ndarray:
    nx, ny = PATTERN
    lo_x, hi_x = -SQUARE_MM - MARGIN_MM, nx * SQUARE_MM + MARGIN_MM
    lo_y, hi_y = -SQUARE_MM - MARGIN_MM, ny * SQUARE_MM + MARGIN_MM
    return np.array([[lo_x, lo_y, 0], [hi_x, lo_y, 0], [hi_x, hi_y, 0], [lo_x, hi_y, 0]], float)


def checkerboard_pose(
    camera: PinholeCamera, j: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``(R, t)`` (board to camera, mm) of calibration photo ``j``; deterministic.

    Photo ``j`` aims the board at cell ``j mod 15`` of a 5 × 3 grid over the frame, so that the
    first 15 photos cover the whole frame (corners included), at 500–950 mm, tilted up to 40°.
    """
    if int(j) != j or j < 0:
        raise ValueError(f"calibration photo index must be a non-negative integer, got {j!r}")
    w, h = camera.image_size
    k_inv = np.linalg.inv(camera.K)
    center_board = np.array([(PATTERN[0] - 1) * SQUARE_MM / 2, (PATTERN[1] - 1) * SQUARE_MM / 2, 0])
    rng = np.random.default_rng([seed, 61, int(j)])
    cell = int(j) % 15
    gx, gy = cell % 5, cell // 5
    for attempt in range(400):
        shrink = 1.0 if attempt < 200 else 0.5  # fall back toward the centre if it won't fit
        tx = 0.5 + shrink * ((gx + rng.uniform(0.2, 0.8)) / 5 - 0.5)
        ty = 0.5 + shrink * ((gy + rng.uniform(0.2, 0.8)) / 3 - 0.5)
        dist = rng.uniform(500, 950)
        ang = np.radians([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-25, 25)])
        rot, _ = cv2.Rodrigues(ang)
        ray = k_inv @ np.array([tx * w, ty * h, 1.0])
        c = ray / ray[2] * dist
        t = c - rot @ center_board
        corners_cam = _outline_mm() @ rot.T + t
        normal = rot[:, 2]
        if np.any(corners_cam[:, 2] < 200) or abs(normal @ (c / np.linalg.norm(c))) < 0.45:
            continue
        px = camera.project_camera(corners_cam)
        m = 0.02 * w
        if np.all((px[:, 0] > m) & (px[:, 0] < w - m) & (px[:, 1] > m) & (px[:, 1] < h - m)):
            return rot, t
    raise RuntimeError(f"no checkerboard pose fits photo {j} of a {w}×{h} frame")


def checkerboard_truth(camera: PinholeCamera, j: int, seed: int = 0) -> dict[str, Any]:
    """Pose and inner corners (distorted pixels, findChessboardCorners order) of photo ``j``."""
    rot, t = checkerboard_pose(camera, j, seed)
    pts = board_points_mm() @ rot.T + t
    return {
        "j": int(j),
        "pattern": list(PATTERN),
        "square_mm": SQUARE_MM,
        "R": rot.tolist(),
        "t_mm": t.tolist(),
        "corners_px": camera.project_camera(pts).tolist(),
    }


def render_checkerboard_photo(
    camera: PinholeCamera,
    j: int,
    seed: int = 0,
    *,
    noise: bool = True,
    supersample: int = 4,
    vignetting: float = 0.15,
) -> np.ndarray:
    """Linear photo (H, W, 3) float32 in [0, 1] of the checkerboard in pose ``j``."""
    rot, t = checkerboard_pose(camera, j, seed)
    map_x, map_y, field_cos, (ox, oy, cw, ch) = camera.ideal_maps()
    kc = camera.canvas_K()
    rng = np.random.default_rng([seed, 62, int(j)])
    # The room behind: a soft gradient of walls and desk, a little mottled.
    # (Smooth: built on a coarse grid and upsampled.)
    yy, xx = np.mgrid[0:60, 0:90].astype(np.float32)
    a = rng.uniform(0, 2 * np.pi)
    grad = 0.5 + 0.5 * (np.cos(a) * xx / 90 + np.sin(a) * yy / 60)
    base = rng.uniform(0.06, 0.14)
    mottle = cv2.resize(
        rng.uniform(0.8, 1.2, (12, 18)).astype(np.float32), (90, 60), interpolation=cv2.INTER_CUBIC
    )
    room = (base * (0.6 + 0.8 * grad) * mottle).astype(np.float32)
    tint = np.array([1.0, 0.97, 0.92], np.float32)
    canvas = cv2.resize(room[..., None] * tint, (cw, ch), interpolation=cv2.INTER_LINEAR)
    # The board region of the canvas, supersampled.
    outline = _outline_mm() @ rot.T + t
    p = outline @ kc.T
    p = p[:, :2] / p[:, 2:3]
    x0, y0 = max(0, int(np.floor(p[:, 0].min())) - 2), max(0, int(np.floor(p[:, 1].min())) - 2)
    x1, y1 = min(cw, int(np.ceil(p[:, 0].max())) + 3), min(ch, int(np.ceil(p[:, 1].max())) + 3)
    ss = int(supersample)
    normal = rot[:, 2]
    light_dir = np.array([0.3, -0.5, -0.8])
    light_dir /= np.linalg.norm(light_dir)
    shade = 0.85 + 0.15 * abs(float(normal @ light_dir))
    lo = _outline_mm()[0, :2]
    hi = _outline_mm()[2, :2]
    # Canvas point -> board (x, y): the inverse of the plane's homography K [r1 r2 t].
    h_inv = np.linalg.inv(kc @ np.column_stack([rot[:, 0], rot[:, 1], t])).astype(np.float32)
    offs = ((np.arange(ss, dtype=np.float32) + 0.5) / ss - 0.5).astype(np.float32)

    def sample(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inside the print, its value) at canvas points."""
        w_ = h_inv[2, 0] * px + h_inv[2, 1] * py + h_inv[2, 2]
        bx = (h_inv[0, 0] * px + h_inv[0, 1] * py + h_inv[0, 2]) / w_
        by = (h_inv[1, 0] * px + h_inv[1, 1] * py + h_inv[1, 2]) / w_
        inside = (bx >= lo[0]) & (bx <= hi[0]) & (by >= lo[1]) & (by <= hi[1])
        ix = np.floor(bx * np.float32(1 / SQUARE_MM)).astype(np.int32) + 1
        iy = np.floor(by * np.float32(1 / SQUARE_MM)).astype(np.int32) + 1
        black = (ix >= 0) & (ix <= PATTERN[0]) & (iy >= 0) & (iy <= PATTERN[1])
        black &= (ix + iy) % 2 == 0
        v = np.where(black, np.float32(BLACK), np.float32(WHITE))
        # Soft light falling across the print.
        v *= np.float32(shade) * (0.93 + 0.07 * (bx - lo[0]) / (hi[0] - lo[0]))
        return inside, np.where(inside, v, np.float32(0))

    # One sample per pixel, then supersampling only where the pattern changes (its edges).
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    inside, val = sample(gx, gy)
    cover = inside.astype(np.float32)
    key = val + 2 * cover  # differs across every edge: print/room and black/white
    kernel = np.ones((3, 3), np.uint8)
    edge = cv2.dilate(key, kernel) != cv2.erode(key, kernel)
    ey, ex = np.nonzero(edge)
    if len(ey):
        sub_x = (gx[ey, ex][:, None] + np.repeat(offs, ss)[None, :]).astype(np.float32)
        sub_y = (gy[ey, ex][:, None] + np.tile(offs, ss)[None, :]).astype(np.float32)
        ins, v = sample(sub_x, sub_y)
        cover[ey, ex] = ins.mean(axis=1)
        val[ey, ex] = v.mean(axis=1)
    roi: np.ndarray = canvas[y0:y1, x0:x1]
    roi *= 1 - cover[..., None]
    roi += val[..., None] * tint
    photo: np.ndarray = cv2.remap(
        canvas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    photo *= (1 - vignetting * (1 - field_cos**4))[..., None]
    if noise:
        var = np.maximum(photo, 0) / np.float32(12000.0) + np.float32((3 / 12000.0) ** 2)
        photo += np.sqrt(var) * rng.standard_normal(photo.shape, dtype=np.float32)
    return np.clip(photo, 0, 1).astype(np.float32)
