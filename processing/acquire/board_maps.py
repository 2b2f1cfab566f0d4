"""What the tripod fixes, computed once: where each board's texels fall in every photo.

The camera stands on a tripod and the boards do not move, so the photo coordinates of a board's
supersampled texels (:func:`processing.acquire.rectify.rectify_board` projects them for every
shot), the crop of the photo they read, the lens's vignetting there, and the texels' positions
on the board are the same for every shot of a session. A :class:`BoardMap` holds them for one
board, one pose and one texture size, as the fixed-point remap tables that ``cv2.remap`` would
otherwise build from float maps on every call (``cv2.convertMaps``: the same rounding, so the
resampled values are bit for bit those of the float maps).

Per shot only what the flash changes is left (:func:`rectify_mapped`): the irradiance of every
sub-texel. It needs no per-texel table: a board is planar, so a sub-texel at board coordinates
(x, y) lies at squared distance ``(x − f_x)² + (y − f_y)² + f_z²`` from a flash at ``f`` in the
board's frame, and ``cos θ = f_z / d``: two vectors of the texture's side and one number.

Memory: at a 512-texel slice with 2 × 2 supersampling a map holds 1024² sub-texels at 6 bytes
(7 MB; 13 boards ≈ 80 MB a process), 10 bytes with a vignetting map.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from processing.acquire.rectify import (
    DEFAULT_SIZE,
    MAX_SUPERSAMPLE,
    RectifiedSlice,
    board_directions,
    board_sample_mm,
    project_points,
    texel_jacobian_px,
)
from processing.core.errors import InputError

BAND_SUBTEXELS = 1 << 16
"""Sub-texels :func:`rectify_mapped` resamples and weighs at a time (a band of texel rows):
a colour plane of them in float32 and their float64 weights, ~1.3 MB, stay in a core's cache."""


@dataclass(frozen=True)
class BoardMap:
    """One board's texels in the photo, for one pose, texture size and photo size.

    Attributes
    ----------
    board_id : str
    size : int
        Texture side, texels.
    supersample : int
        Sub-texels per texel side (from the mapping's Jacobian, 2 to 4).
    R, t : np.ndarray
        Board-to-camera pose (camera = R @ board + t), mm.
    box_px : (x0, y0, x1, y1)
        The photo's crop that the sub-texels read (half-open, pixels).
    map_xy, map_frac : np.ndarray
        ``cv2.convertMaps`` fixed-point tables, (m, m, 2) int16 and (m, m) uint16, m = size ×
        supersample, relative to the crop.
    x_mm, y_mm : np.ndarray
        (m,) board coordinates of the sub-texel columns (x) and rows (y), mm, centred.
    vignetting : np.ndarray or None
        (m, m) float32 relative illumination at the sub-texels (clamped at 1e-3); None without.
    """

    board_id: str
    size: int
    supersample: int
    R: np.ndarray
    t: np.ndarray
    box_px: tuple[int, int, int, int]
    map_xy: np.ndarray
    map_frac: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    vignetting: np.ndarray | None

    @property
    def nbytes(self) -> int:
        """Memory held by the tables, bytes."""
        v = 0 if self.vignetting is None else self.vignetting.nbytes
        return int(self.map_xy.nbytes + self.map_frac.nbytes + v)


def build_board_map(
    board_id: str,
    R: np.ndarray,
    t: np.ndarray,
    size_mm: tuple[float, float],
    K: np.ndarray,
    dist: np.ndarray | None,
    image_size: tuple[int, int],
    *,
    size: int = DEFAULT_SIZE,
    vignetting: np.ndarray | None = None,
    supersample: int | None = None,
) -> BoardMap:
    """The :class:`BoardMap` of a board seen in photos of ``image_size`` (w, h) pixels.

    Same sampling as :func:`processing.acquire.rectify.rectify_board` (its texture convention,
    supersampling and crop).

    Raises
    ------
    InputError
        When the board falls (partly) outside the photo.
    ValueError
        A texture size below 4.
    """
    if size < 4:
        raise ValueError(f"texture size must be at least 4, got {size}")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).ravel()
    K = np.asarray(K, np.float64)
    if supersample is None:
        jac = texel_jacobian_px(R, t, size_mm, K, dist, size)
        ss = int(np.clip(np.ceil(jac / 0.7), 2, MAX_SUPERSAMPLE))
    else:
        ss = int(supersample)
    m = size * ss
    x_mm, y_mm = board_sample_mm(size_mm, m, R, t, K, dist)
    bx, by = np.meshgrid(x_mm, y_mm)
    P = bx[..., None] * R[:, 0] + by[..., None] * R[:, 1] + t[None, None, :]
    px = project_points(P.reshape(-1, 3), K, dist).reshape(m, m, 2).astype(np.float32)
    del P, bx, by
    w, h = int(image_size[0]), int(image_size[1])
    if (
        px[..., 0].min() < -0.5
        or px[..., 1].min() < -0.5
        or px[..., 0].max() > w - 0.5
        or px[..., 1].max() > h - 0.5
    ):
        raise InputError("the board lies partly outside the photo")
    x0 = max(0, int(np.floor(px[..., 0].min())) - 1)
    y0 = max(0, int(np.floor(px[..., 1].min())) - 1)
    x1 = min(w, int(np.ceil(px[..., 0].max())) + 2)
    y1 = min(h, int(np.ceil(px[..., 1].max())) + 2)
    mx = px[..., 0] - x0
    my = px[..., 1] - y0
    map_xy, map_frac = cv2.convertMaps(mx, my, cv2.CV_16SC2)
    vig = None
    if vignetting is not None:
        vcrop = np.ascontiguousarray(np.asarray(vignetting, np.float32)[y0:y1, x0:x1])
        V = cv2.remap(vcrop, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vig = np.maximum(V, np.float32(1e-3))
    return BoardMap(
        str(board_id), int(size), ss, R, t, (x0, y0, x1, y1), map_xy, map_frac,
        x_mm, y_mm, vig,
    )  # fmt: skip


def rectify_mapped(
    linear_crop: Callable[[tuple[int, int, int, int]], np.ndarray],
    bmap: BoardMap,
    flash_mm: np.ndarray,
    intensity_rgb: np.ndarray,
) -> RectifiedSlice:
    """:func:`processing.acquire.rectify.rectify_board` with the board's tables computed already.

    Parameters
    ----------
    linear_crop : callable
        ``linear_crop((x0, y0, x1, y1))`` → the photo's linear float32 RGB pixels in that box
        (e.g. :meth:`processing.formats.photos.PhotoSamples.linear`).
    bmap : BoardMap
    flash_mm : (3,)
        Flash position, camera frame, mm.
    intensity_rgb : (3,)
        Flash intensity per channel (power × colour), linear pixel × mm².

    Returns
    -------
    RectifiedSlice
        The values of :func:`rectify_board` to float32 rounding of the irradiance (its distance
        is summed in the board's frame here, in the camera's there): relative differences of
        ~1e-7, below the half floats the slices are stored in.

    Raises
    ------
    InputError
        When the flash is behind the board, or the intensity is not 3 positive values.
    """
    intensity = np.asarray(intensity_rgb, np.float64).ravel()
    if intensity.shape != (3,) or not np.all(intensity > 0):
        raise InputError(f"flash intensity must be 3 positive values, got {intensity_rgb}")
    flash = np.asarray(flash_mm, np.float64).ravel()
    f_board = bmap.R.T @ (flash - bmap.t)
    height = float(f_board[2])
    if height <= 0:
        raise InputError("the flash is behind the board")
    crop = np.ascontiguousarray(linear_crop(bmap.box_px), dtype=np.float32)
    n, ss = bmap.size, bmap.supersample
    m = n * ss
    # The arithmetic of rectify_board, operation for operation (so the same float32 values), a
    # band of texel rows at a time (its sub-texels stay in the cache while they are remapped,
    # weighted and averaged), with no numpy loop over the three values of a pixel: on (m, m, 3)
    # arrays broadcast against (m, m, 1) or (3,) such loops were most of a board's time.
    dy2 = (bmap.y_mm - f_board[1]) ** 2
    dx2 = (bmap.x_mm - f_board[0]) ** 2
    hh = height * height
    # the largest d² of the board (rounding is monotone: the largest terms give the largest sum)
    min_cos = float(height / np.sqrt((dy2.max() + dx2.max()) + hh))
    flash_row = np.tile(intensity.astype(np.float32), m)
    rows = max(1, BAND_SUBTEXELS // (m * ss)) * ss  # sub-texel rows a band, whole texels
    btf = np.empty((3, n, n), np.float32)
    d2 = np.empty((rows, m), np.float64)
    cos_i = np.empty((rows, m), np.float64)
    for r0 in range(0, m, rows):
        r1 = min(m, r0 + rows)
        k = r1 - r0
        g, c = d2[:k], cos_i[:k]
        np.add(dy2[r0:r1, None], dx2[None, :], out=g)
        g += hh
        np.sqrt(g, out=c)
        np.divide(height, c, out=c)
        np.maximum(c, 1e-3, out=c)
        np.multiply(g, np.pi, out=g)
        np.divide(g, c, out=g)
        # Bicubic: at about one photo pixel per texel it keeps ~0.5 dB more detail than
        # bilinear. RGB at once: a plane at a time, OpenCV rounds differently.
        rgb = cv2.remap(
            crop, bmap.map_xy[r0:r1], bmap.map_frac[r0:r1], cv2.INTER_CUBIC,
            borderMode=cv2.BORDER_REPLICATE,
        )  # fmt: skip
        flat = rgb.reshape(k, 3 * m)  # the factors spread to RGB: numpy's loops run a row long
        if bmap.vignetting is not None:
            vig = bmap.vignetting[r0:r1]
            np.divide(flat, cv2.merge([vig, vig, vig]).reshape(k, 3 * m), out=flat)
        geom = g.astype(np.float32)  # π / (cos θ / d²)
        np.multiply(flat, cv2.merge([geom, geom, geom]).reshape(k, 3 * m), out=flat)
        np.divide(flat, flash_row, out=flat)
        for ch in range(3):
            L = cv2.extractChannel(rgb, ch)
            # the box average of the ss × ss sub-texels, summed in the order numpy's mean over
            # axes (1, 3) sums them (bit for bit), ~2.5× faster than that strided reduction
            v = L.reshape(k // ss, ss, n, ss)
            out = btf[ch, r0 // ss : r1 // ss]
            np.copyto(out, v[:, 0, :, 0])
            for i in range(ss):
                for j in range(ss):
                    if i or j:
                        np.add(out, v[:, i, :, j], out=out)
    np.divide(btf, np.float32(ss * ss), out=btf)
    image = cv2.merge([btf[0], btf[1], btf[2]])
    light, view = board_directions(bmap.R, bmap.t, flash)
    return RectifiedSlice(image, light, view, ss, min_cos)
