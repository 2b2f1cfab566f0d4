"""The camera-bump guard: is every shot taken from where the marking photo was?

An operator walking round a tripod with a flash knocks it. Every shot is registered to the
marking photo over the target's static structure: per board, the region about its quad, as the
gradient magnitude of the log luminance (the boards' outlines and the material's relief, whose
positions the moving flash does not change, while its shading and shadows it does), aligned by
phase correlation (subpixel); the boards' shifts then make one image motion (translation, turn
and scale about the target's centre, robust least squares). A shot whose motion moves any board
by more than ``MOVED_PX`` (clearly beyond the boards' scatter about the motion, and as a shot
beside it in the capture order moved: a knocked tripod stays knocked, while a grazing flash
can confuse one shot's registration) is flagged ``camera_moved`` with the shift: its geometry
is not the marking photo's, and it must neither feed the spheres' refinement or the flash
power of the shots that were not moved, nor give slices on the marked poses.

References
----------
B. S. Reddy, B. N. Chatterji, "An FFT-based technique for translation, rotation, and
scale-invariant image registration", IEEE TIP 5(8), 1996.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

MOVED_PX = 0.5  # a board moved farther than this between the marking photo and a shot
TILE_MARGIN_PX = 10  # around each board's quad
MIN_RESPONSE = 0.05  # phase-correlation peaks weaker than this are not trusted
MAX_SHIFT_PX = 20.0  # beyond this a tile's shift is not a small knock but a mismatch
MIN_ALIGNED_FRACTION = 0.5  # of the boards' tiles, for a registration to be believed


def structure_image(image: np.ndarray) -> np.ndarray:
    """Gradient magnitude of the log luminance (H, W) float32: what a flash does not move.

    A multiplicative change of light (the flash's distance, the cosine, a soft shadow) is an
    additive change of the log, whose gradient is small except at shadow edges.
    """
    img = np.asarray(image, np.float32)
    if img.ndim == 3:
        img = img[:, :, :3].mean(axis=2)
    lg = np.log(np.maximum(img, 1e-4))
    lg = cv2.GaussianBlur(lg, (0, 0), 1.0)
    gx = cv2.Sobel(lg, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(lg, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy)


def board_tiles(
    quads_px: list[np.ndarray], image_size: tuple[int, int], margin: int = TILE_MARGIN_PX
) -> list[tuple[int, int, int, int]]:
    """Per board quad (4, 2) px, its box with a margin (x0, y0, x1, y1), clipped to the photo."""
    w, h = image_size
    out = []
    for q in quads_px:
        q = np.asarray(q, np.float64)
        x0 = max(0, int(math.floor(q[:, 0].min())) - margin)
        y0 = max(0, int(math.floor(q[:, 1].min())) - margin)
        x1 = min(w, int(math.ceil(q[:, 0].max())) + margin)
        y1 = min(h, int(math.ceil(q[:, 1].max())) + margin)
        if x1 - x0 >= 16 and y1 - y0 >= 16:
            out.append((x0, y0, x1, y1))
    return out


@dataclass
class Registration:
    """A shot's image motion relative to the marking photo.

    Attributes
    ----------
    shift_px : (2,)
        Translation at the target's centre (x, y), pixels.
    rotation_deg, scale : float
        In-image turn and scale change about the target's centre.
    max_move_px : float
        The largest motion of any board's centre.
    residual_px : float
        RMS of the boards' shifts about the fitted motion.
    tiles : int
        Boards whose shift was measured.
    centre_px : (2,) or None
        The point the turn and the scale are about: the measured boards' centre.
    """

    shift_px: np.ndarray
    rotation_deg: float
    scale: float
    max_move_px: float
    residual_px: float
    tiles: int
    centre_px: np.ndarray | None = None  # where the turn and scale are about (x, y)

    @property
    def moved(self) -> bool:
        """Moved beyond ``MOVED_PX``, and clearly beyond the boards' scatter about the motion
        (a flash that confuses a board or two makes scatter, not a consistent motion)."""
        return self.max_move_px > MOVED_PX and self.max_move_px > 2.0 * self.residual_px

    def to_dict(self) -> dict[str, Any]:
        return {
            "shift_px": [round(float(v), 3) for v in self.shift_px],
            "rotation_deg": round(float(self.rotation_deg), 4),
            "scale": round(float(self.scale), 6),
            "max_move_px": round(float(self.max_move_px), 3),
            "residual_px": round(float(self.residual_px), 3),
            "tiles": int(self.tiles),
            **(
                {}
                if self.centre_px is None
                else {"centre_px": [round(float(v), 3) for v in self.centre_px]}
            ),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Registration:
        """The inverse of :meth:`to_dict` (the rounding it did aside)."""
        c = d.get("centre_px")
        return cls(
            np.asarray(d["shift_px"], np.float64),
            float(d["rotation_deg"]),
            float(d["scale"]),
            float(d["max_move_px"]),
            float(d["residual_px"]),
            int(d["tiles"]),
            None if c is None else np.asarray(c, np.float64),
        )

    def reason(self) -> str:
        dx, dy = (float(v) for v in self.shift_px)
        return (
            f"the camera moved: the target is {self.max_move_px:.1f} px from where it was marked"
            f" (shift {dx:+.1f}, {dy:+.1f} px, turn {self.rotation_deg:+.2f}°); the marked"
            " geometry does not hold for this shot"
        )


STRUCTURE_PAD_PX = 8  # what the structure image's blur and gradient reach beyond a pixel


def structure_tiles(
    linear_box: Any, tiles: list[tuple[int, int, int, int]], image_size: tuple[int, int]
) -> list[np.ndarray]:
    """:func:`structure_image` inside each tile only (the same values as the whole photo's:
    each tile is computed on its box padded by what the blur and the gradient reach).

    Parameters
    ----------
    linear_box : callable
        ``linear_box((x0, y0, x1, y1))`` → that box of the photo, linear (e.g.
        :meth:`processing.formats.photos.PhotoSamples.linear`), or an (H, W[, 3]) array.
    tiles : :func:`board_tiles`
    image_size : (w, h)
    """
    w, h = image_size
    out = []
    for x0, y0, x1, y1 in tiles:
        px0, py0 = max(0, x0 - STRUCTURE_PAD_PX), max(0, y0 - STRUCTURE_PAD_PX)
        px1, py1 = min(w, x1 + STRUCTURE_PAD_PX), min(h, y1 + STRUCTURE_PAD_PX)
        box = (px0, py0, px1, py1)
        crop = (
            linear_box[py0:py1, px0:px1] if isinstance(linear_box, np.ndarray) else linear_box(box)
        )
        st = structure_image(crop)
        out.append(np.ascontiguousarray(st[y0 - py0 : y1 - py0, x0 - px0 : x1 - px0]))
    return out


def register_to_reference(
    reference: np.ndarray | list[np.ndarray],
    image: np.ndarray | list[np.ndarray],
    tiles: list[tuple[int, int, int, int]],
) -> Registration | None:
    """The image motion of ``image`` against ``reference`` over the boards' tiles.

    Parameters
    ----------
    reference, image : (H, W) float32, or a list of per-tile arrays
        :func:`structure_image` of the marking photo and of the shot (or
        :func:`structure_tiles` of them).
    tiles : list of (x0, y0, x1, y1)
        :func:`board_tiles`.

    Returns
    -------
    Registration, or None when fewer than 3 tiles, or than half of them, could be aligned.
    """
    centres, shifts, weights = [], [], []
    for i, (x0, y0, x1, y1) in enumerate(tiles):
        a = reference[i] if isinstance(reference, list) else reference[y0:y1, x0:x1]
        b = image[i] if isinstance(image, list) else image[y0:y1, x0:x1]
        win = cv2.createHanningWindow((x1 - x0, y1 - y0), cv2.CV_32F)
        (dx, dy), resp = cv2.phaseCorrelate(a, b, win)
        if resp < MIN_RESPONSE or math.hypot(dx, dy) > MAX_SHIFT_PX:
            continue
        centres.append([0.5 * (x0 + x1 - 1), 0.5 * (y0 + y1 - 1)])
        shifts.append([dx, dy])
        weights.append(resp)
    # a motion that rests on a few boards out of many is a chance match, not the target's
    if len(centres) < max(3, math.ceil(MIN_ALIGNED_FRACTION * len(tiles))):
        return None
    c = np.asarray(centres)
    d = np.asarray(shifts)
    w = np.asarray(weights)
    c0 = (w[:, None] * c).sum(0) / w.sum()
    r = c - c0
    # d = t + [[s, -a], [a, s]] r: four unknowns (tx, ty, s, a), robust (Huber) reweighting
    A = np.zeros((2 * len(c), 4))
    A[0::2, 0] = 1
    A[1::2, 1] = 1
    A[0::2, 2] = r[:, 0]
    A[0::2, 3] = -r[:, 1]
    A[1::2, 2] = r[:, 1]
    A[1::2, 3] = r[:, 0]
    y = d.ravel()
    ww = np.repeat(w, 2)
    sol = np.zeros(4)
    for _ in range(5):
        sol, *_ = np.linalg.lstsq(A * ww[:, None], y * ww, rcond=None)
        res = (A @ sol - y).reshape(-1, 2)
        miss = np.linalg.norm(res, axis=1)
        k = max(1.5 * 1.4826 * float(np.median(miss)), 0.1)
        ww = np.repeat(w * np.where(miss <= k, 1.0, k / np.maximum(miss, 1e-12)), 2)
    fitted = (A @ sol).reshape(-1, 2)
    miss = np.linalg.norm(fitted - d, axis=1)
    # the motion where it was measured (the boards' centres), not extrapolated to the corners
    return Registration(
        shift_px=sol[:2].copy(),
        rotation_deg=math.degrees(float(sol[3])),
        scale=1.0 + float(sol[2]),
        max_move_px=float(np.max(np.linalg.norm(fitted, axis=1))),
        residual_px=float(np.median(miss)),  # robust: a tile the flash confused is one of 13
        tiles=len(c),
        centre_px=c0,
    )


def camera_moves(
    reference_image: np.ndarray,
    quads_px: list[np.ndarray],
    shots: list[tuple[str, Any]],
    read: Any,
) -> dict[str, dict[str, Any]]:
    """Every shot registered to the marking photo: ``{shot id: registration dict}``.

    Parameters
    ----------
    reference_image : (H, W[, 3])
        The marking photo (linear).
    quads_px : list of (4, 2)
        The boards' corners in it.
    shots : list of (shot id, what ``read`` takes)
        In the order they were taken: a shot counts as moved only when a neighbour in that
        order moved the same way (a knocked tripod stays knocked).
    read : callable
        Returns a shot's linear photo; an exception from it leaves the shot out.

    Returns
    -------
    dict
        Per shot: :meth:`Registration.to_dict` plus ``moved`` (bool) and, when moved,
        ``reason``; shots that could not be registered: ``{"moved": False, "note": ...}``.
    """
    ref = structure_image(reference_image)
    h, w = ref.shape
    tiles = board_tiles(quads_px, (w, h))
    found: list[tuple[str, Registration | None | str]] = []
    for sid, src in shots:
        try:
            img = read(src)
        except Exception as exc:  # an unreadable shot is flagged by the stage that reads it
            found.append((sid, f"not registered: {exc}"))
            continue
        if img.shape[:2] != ref.shape:
            found.append((sid, "not registered: another size"))
            continue
        found.append((sid, register_to_reference(ref, structure_image(img), tiles)))
    return judge_moves(found)


def judge_moves(
    found: list[tuple[str, Registration | None | str]],
) -> dict[str, dict[str, Any]]:
    """Which shots moved, from each shot's registration in capture order.

    Parameters
    ----------
    found : list of (shot id, Registration, None when too few boards aligned, or a note why
        the shot was not registered)

    Returns
    -------
    dict
        As :func:`camera_moves`.
    """
    out: dict[str, dict[str, Any]] = {}
    regs: list[tuple[str, Registration | None]] = []
    for sid, reg in found:
        if isinstance(reg, str):
            out[sid] = {"moved": False, "note": reg}
            continue
        regs.append((sid, reg))
        if reg is None:
            out[sid] = {"moved": False, "note": "not registered: too few boards aligned"}
            continue
        out[sid] = {**reg.to_dict(), "moved": False}
    # A knocked tripod stays knocked: a shot counts as moved when a neighbour in the capture
    # order moved the same way (a flash that confuses one shot's registration does not).
    for i, (sid, reg) in enumerate(regs):
        if reg is None or not reg.moved:
            continue
        for j in (i - 1, i + 1):
            other = regs[j][1] if 0 <= j < len(regs) else None
            if other is not None and other.moved and _same_motion(reg, other):
                out[sid]["moved"] = True
                out[sid]["reason"] = reg.reason()
                break
    # A knock too large to register: consecutive shots none of whose boards align, where the
    # marking photo's shots around them did (an unreadable photo is not one of them).
    unaligned = [sid for sid, reg in regs if reg is None]
    order = [sid for sid, _ in regs]
    for i, sid in enumerate(order):
        if sid not in unaligned:
            continue
        near = [order[j] for j in (i - 1, i + 1) if 0 <= j < len(order)]
        if any(n in unaligned or out[n].get("moved") for n in near):
            out[sid] = {"moved": True, "too_far": True, "reason": TOO_FAR_REASON}
    return out


TOO_FAR_REASON = (
    "the camera moved: this shot cannot be registered to the marking photo (too few boards"
    f" lie within {MAX_SHIFT_PX:.0f} px of where they were marked), nor can the shots beside it"
)


def _same_motion(a: Registration, b: Registration) -> bool:
    """Two shots' motions agree within half a pixel or 30 %."""
    diff = float(np.linalg.norm(a.shift_px - b.shift_px))
    return diff <= max(MOVED_PX, 0.3 * max(a.max_move_px, b.max_move_px))
