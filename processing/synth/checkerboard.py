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
from processing.synth.sensor import Sensor

PATTERN = (9, 6)  # inner corners (columns, rows)
SQUARE_MM = 25.0
MARGIN_MM = 20.0
N_DEFAULT_PHOTOS = 15
BLACK, WHITE = 0.035, 0.75  # linear reflectance × exposure of the print
FULL_WELL_E, READ_NOISE_E = 12000.0, 3.0  # the sensor of the virtual rig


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
    canvas, rng = checkerboard_canvas(camera, j, seed, supersample=supersample)
    sensor = Sensor(camera, vignetting, FULL_WELL_E, READ_NOISE_E)
    photo = sensor.develop(canvas, rng if noise else None)
    return np.clip(photo, 0, 1, out=photo)


def checkerboard_canvas(
    camera: PinholeCamera, j: int, seed: int = 0, *, supersample: int = 4
) -> tuple[np.ndarray, np.random.Generator]:
    """The ideal canvas (linear radiance, :meth:`PinholeCamera.ideal_maps`) of photo ``j``.

    Returns
    -------
    canvas : (ch, cw, 3) float32
        Before distortion, vignetting and noise.
    rng : numpy Generator
        The photo's generator, advanced past the room's draws: it seeds the sensor noise.
    """
    rot, t = checkerboard_pose(camera, j, seed)
    _, _, _, (_, _, cw, ch) = camera.ideal_maps()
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
    hi_ = np.linalg.inv(kc @ np.column_stack([rot[:, 0], rot[:, 1], t])).astype(np.float32)
    offs = ((np.arange(ss, dtype=np.float32) + 0.5) / ss - 0.5).astype(np.float32)
    f32 = np.float32
    # Soft light falling across the print: value = (black or white) · (g0 + g1 · x).
    g1 = f32(shade * 0.07 / (hi[0] - lo[0]))
    g0 = f32(shade * 0.93) - g1 * f32(lo[0])
    nx, ny = PATTERN
    inv_sq = f32(1 / SQUARE_MM)

    def sample(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(inside the print, black square, value) at canvas points; ``px``, ``py``
        broadcast (a row and a column of a grid, or two lists)."""
        inv_w = 1 / (hi_[2, 0] * px + (hi_[2, 1] * py + hi_[2, 2]))
        bx = hi_[0, 0] * px + (hi_[0, 1] * py + hi_[0, 2])
        bx *= inv_w
        by = hi_[1, 0] * px + (hi_[1, 1] * py + hi_[1, 2])
        by *= inv_w
        inside = (bx >= lo[0]) & (bx <= hi[0]) & (by >= lo[1]) & (by <= hi[1])
        # Squares (i, j) with i + j even are black, i, j counted from the corner square at
        # (-SQUARE_MM, -SQUARE_MM); the white margin lies outside nx + 1 by ny + 1 squares.
        black = (bx >= -SQUARE_MM) & (bx < nx * SQUARE_MM)
        black &= (by >= -SQUARE_MM) & (by < ny * SQUARE_MM)
        # (+ 2: positive before truncation inside the print, so truncation is the floor)
        parity = (bx * inv_sq + f32(2)).astype(np.int32)
        parity += (by * inv_sq + f32(2)).astype(np.int32)
        black &= (parity & 1) == 0
        v = np.where(black, f32(BLACK), f32(WHITE))
        bx *= g1
        bx += g0
        v *= bx
        v *= inside
        return inside, black, v

    # One sample per pixel, then supersampling only where the pattern changes (its edges).
    inside, black, val = sample(
        np.arange(x0, x1, dtype=np.float32)[None, :], np.arange(y0, y1, dtype=np.float32)[:, None]
    )
    # 0 room, 1 white, 2 black: differs across every edge of the pattern (print/room and
    # black/white), and only there (the soft light across the print is no edge: its samples
    # would average to the centre's value)
    key = inside.view(np.uint8) + black.view(np.uint8)
    cover = inside.astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(key, kernel) != cv2.erode(key, kernel)).view(np.uint8)
    # one pixel wider: a pattern corner can graze a pixel whose neighbours all agree
    ey, ex = np.nonzero(cv2.dilate(edge, kernel))
    if len(ey):
        sub_x = ((ex + x0).astype(np.float32)[:, None] + np.repeat(offs, ss)[None, :]).ravel()
        sub_y = ((ey + y0).astype(np.float32)[:, None] + np.tile(offs, ss)[None, :]).ravel()
        ins, _, v = sample(sub_x, sub_y)
        cover[ey, ex] = ins.reshape(-1, ss * ss).mean(axis=1)
        val[ey, ex] = v.reshape(-1, ss * ss).mean(axis=1)
    roi: np.ndarray = canvas[y0:y1, x0:x1]
    roi *= 1 - cover[..., None]
    roi += val[..., None] * tint
    return canvas, rng
