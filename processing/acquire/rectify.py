"""Rectified, radiometrically normalised BTF slices from lit boards.

Each board seen in a photo is resampled to a square texture (512² by default) in the board's
texture convention (docs/design.md, the virtual rig): texel ``[row, col]`` of an N × N texture is
the board point ``((col + ½)/N · w, (row + ½)/N · h)`` from corner 0 along x (corner 0 → 1) and y
(corner 0 → 3).

Antialiasing: the texture is rendered ``ss`` × ``ss`` supersampled, each sub-texel sampled
bicubically from the photo, then box-averaged. ``ss`` is chosen per board from the mapping's
Jacobian so that sub-texels are at most ~0.7 photo pixels apart: a board seen obliquely, or at a
texture size smaller than its image, is averaged over every photo pixel it covers (a 60° board is
foreshortened ~2× along one axis: there it is *magnified*, and bilinear interpolation is what is
needed; across the other axis the supersampling does the averaging).

Edges: a sub-texel is never sampled nearer than ``INSIDE_MARGIN_PX`` photo pixels to the board's
outline. The bicubic kernel reads two pixels either side of a sample, and the photo pixels on the
outline mix the board with what lies beyond it (the gaps between boards, the background), so
sampling the outermost sub-texels where the convention puts them darkened the edge rows (0.20
against 0.33 inside on the virtual knit) and drew a grid of seams across tiled renders. Those
sub-texels take the value at the margin instead, along the board's axes; the interior keeps the
convention exactly.

Radiometry (docs/INTERFACES.md): a slice holds π L / E. E is computed *per sub-texel* from the
flash position and its per-channel intensity: E = I·c · cos θ_p / d_p², with the sub-texel's own
distance and incidence (better than the paper's one constant per patch: across a 80 mm board 1 m
from the flash the irradiance varies by several percent). Optionally the lens's relative
illumination (vignetting) is divided out first. The light and view directions of the slice are
those at the board's centre, in the board's frame (z the outward normal, x corner 0 → 1,
y corner 0 → 3), pointing from the board toward the flash and the camera.

References
----------
Ngan & Durand, EGSR 2006, Section 2 ("BTF slices").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from processing.core.directions import from_vector
from processing.core.errors import InputError

DEFAULT_SIZE = 512
MAX_SUPERSAMPLE = 4
INSIDE_MARGIN_PX = 2.5
"""Nearest a sample comes to the board's outline, in photo pixels: the bicubic kernel's reach
(2 px) plus the half-pixel footprint of a photo pixel on the outline (up to √2/2 diagonally)."""


@dataclass
class RectifiedSlice:
    """One board under one flash.

    Attributes
    ----------
    image : (N, N, 3) float32
        BTF values π L / E (linear).
    light, view : (θ, φ) degrees
        Directions at the board's centre, in the board's frame.
    supersample : int
        Sub-texels per texel side used.
    min_cos_i : float
        The smallest cos θ of the flash over the board (grazing light where near 0).
    """

    image: np.ndarray
    light: tuple[float, float]
    view: tuple[float, float]
    supersample: int
    min_cos_i: float


def board_directions(
    R: np.ndarray, t: np.ndarray, flash_mm: np.ndarray
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Light and view (θ, φ) in degrees at a board's centre, in the board's frame.

    Parameters
    ----------
    R, t
        Board-to-camera pose (camera = R @ board + t), mm.
    flash_mm : (3,)
        Flash position, camera frame, mm.
    """
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).ravel()
    lt, lp = from_vector(R.T @ (np.asarray(flash_mm, np.float64) - t))
    vt, vp = from_vector(R.T @ (-t))
    return (float(lt), float(lp)), (float(vt), float(vp))


def _pixels_per_mm(
    R: np.ndarray,
    t: np.ndarray,
    size_mm: tuple[float, float],
    K: np.ndarray,
    dist: np.ndarray | None,
) -> tuple[float, float]:
    """The fewest photo pixels per mm along the board's x and y axes, over its outline."""
    w, h = size_mm
    eps = 0.01 * min(w, h)
    pts = [(-w / 2, -h / 2), (0, -h / 2), (w / 2, -h / 2), (w / 2, 0), (w / 2, h / 2), (0, h / 2)]
    pts += [(-w / 2, h / 2), (-w / 2, 0)]
    base = np.array([[x, y, 0.0] for x, y in pts])
    stack = np.concatenate([base, base + [eps, 0, 0], base + [0, eps, 0]])
    px = project_points(stack @ np.asarray(R).T + np.asarray(t).ravel(), K, dist).reshape(3, -1, 2)
    ppm_x = np.linalg.norm(px[1] - px[0], axis=1) / eps
    ppm_y = np.linalg.norm(px[2] - px[0], axis=1) / eps
    return float(ppm_x.min()), float(ppm_y.min())


def board_sample_mm(
    size_mm: tuple[float, float],
    m: int,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Board coordinates (mm from the centre) of the ``m`` sub-texel columns and rows.

    The texture convention's points ``(i + ½)/m · side − side/2``, those nearer than
    ``INSIDE_MARGIN_PX`` photo pixels to the outline moved onto the margin (at most a quarter
    of the board's side in).

    Returns
    -------
    x_mm, y_mm : (m,) float64
    """
    w, h = size_mm
    s = (np.arange(m) + 0.5) / m
    x_mm, y_mm = s * w - w / 2, s * h - h / 2
    ppm_x, ppm_y = _pixels_per_mm(R, t, size_mm, K, dist)
    mx = min(INSIDE_MARGIN_PX / max(ppm_x, 1e-9), w / 4)
    my = min(INSIDE_MARGIN_PX / max(ppm_y, 1e-9), h / 4)
    return np.clip(x_mm, -w / 2 + mx, w / 2 - mx), np.clip(y_mm, -h / 2 + my, h / 2 - my)


def texel_jacobian_px(
    R: np.ndarray,
    t: np.ndarray,
    size_mm: tuple[float, float],
    K: np.ndarray,
    dist: np.ndarray | None,
    n: int,
) -> float:
    """Largest photo-pixel step per texel over the board (at its corners and centre)."""
    w, h = size_mm
    pts = []
    for x, y in ((0, 0), (-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)):
        x = float(np.clip(x, -w / 2 + w / n, w / 2 - w / n))
        y = float(np.clip(y, -h / 2 + h / n, h / 2 - h / n))
        pts += [[x, y, 0], [x + w / n, y, 0], [x, y + h / n, 0]]
    P = np.asarray(pts, np.float64) @ np.asarray(R).T + np.asarray(t).ravel()
    px = project_points(P, K, dist).reshape(-1, 3, 2)
    dx = np.linalg.norm(px[:, 1] - px[:, 0], axis=1)
    dy = np.linalg.norm(px[:, 2] - px[:, 0], axis=1)
    return float(max(dx.max(), dy.max()))


def project_points(P: np.ndarray, K: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Camera-frame points (N, 3) mm to photo pixels (N, 2) through the lens model."""
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    px, _ = cv2.projectPoints(
        np.asarray(P, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist_arr
    )
    return px.reshape(-1, 2)


def rectify_board(
    image: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    size_mm: tuple[float, float],
    K: np.ndarray,
    dist: np.ndarray | None,
    flash_mm: np.ndarray,
    intensity_rgb: np.ndarray,
    *,
    size: int = DEFAULT_SIZE,
    vignetting: np.ndarray | None = None,
    supersample: int | None = None,
) -> RectifiedSlice:
    """Resample a lit board to a square texture of BTF values.

    Parameters
    ----------
    image : (H, W, 3) float32
        Linear photo.
    R, t
        Board-to-camera pose, mm.
    size_mm : (w, h)
        Board sides (corner 0 → 1, corner 0 → 3), mm.
    K, dist
        Intrinsics.
    flash_mm : (3,)
        Flash position, camera frame, mm.
    intensity_rgb : (3,)
        Flash intensity per channel (power × colour), linear pixel × mm².
    size : int
        Texture side, texels.
    vignetting : (H, W), optional
        Relative illumination of the lens; the photo is divided by it.
    supersample : int, optional
        Force ``ss`` (default: from the Jacobian, 2 to 4).

    Raises
    ------
    InputError
        When the board falls (partly) outside the photo, or the flash is behind it.
    """
    if size < 4:
        raise ValueError(f"texture size must be at least 4, got {size}")
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"expected an (H, W, 3) photo, got shape {img.shape}")
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64).ravel()
    K = np.asarray(K, np.float64)
    intensity = np.asarray(intensity_rgb, np.float64).ravel()
    if intensity.shape != (3,) or not np.all(intensity > 0):
        raise InputError(f"flash intensity must be 3 positive values, got {intensity_rgb}")
    if supersample is None:
        jac = texel_jacobian_px(R, t, size_mm, K, dist, size)
        ss = int(np.clip(np.ceil(jac / 0.7), 2, MAX_SUPERSAMPLE))
    else:
        ss = int(supersample)
    m = size * ss
    bx, by = np.meshgrid(*board_sample_mm(size_mm, m, R, t, K, dist))
    P = (
        bx[..., None] * R[:, 0] + by[..., None] * R[:, 1] + t[None, None, :]
    )  # (m, m, 3) camera frame
    px = project_points(P.reshape(-1, 3), K, dist).reshape(m, m, 2).astype(np.float32)
    h, w = img.shape[:2]
    if (
        px[..., 0].min() < -0.5
        or px[..., 1].min() < -0.5
        or px[..., 0].max() > w - 0.5
        or px[..., 1].max() > h - 0.5
    ):
        raise InputError("the board lies partly outside the photo")
    # Crop to the board's bounding box so that the remap reads a small region.
    x0, y0 = (
        max(0, int(np.floor(px[..., 0].min())) - 1),
        max(0, int(np.floor(px[..., 1].min())) - 1),
    )
    x1, y1 = min(w, int(np.ceil(px[..., 0].max())) + 2), min(h, int(np.ceil(px[..., 1].max())) + 2)
    crop = np.ascontiguousarray(img[y0:y1, x0:x1])
    mx = px[..., 0] - x0
    my = px[..., 1] - y0
    # Bicubic: at about one photo pixel per texel it keeps ~0.5 dB more detail than bilinear.
    L = cv2.remap(crop, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    if vignetting is not None:
        vcrop = np.ascontiguousarray(np.asarray(vignetting, np.float32)[y0:y1, x0:x1])
        V = cv2.remap(vcrop, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        L = L / np.maximum(V, 1e-3)[..., None]
    to_f = np.asarray(flash_mm, np.float64)[None, None, :] - P
    d2 = np.sum(to_f**2, axis=-1)
    cos_i = (to_f @ R[:, 2]) / np.sqrt(d2)
    min_cos = float(cos_i.min())
    if np.median(cos_i) <= 0:
        raise InputError("the flash is behind the board")
    geom = (np.pi * d2 / np.maximum(cos_i, 1e-3)).astype(np.float32)  # π / (cos θ / d²)
    btf = L * geom[..., None] / intensity.astype(np.float32)[None, None, :]
    btf = btf.reshape(size, ss, size, ss, 3).mean(axis=(1, 3)).astype(np.float32)
    light, view = board_directions(R, t, flash_mm)
    return RectifiedSlice(btf, light, view, ss, min_cos)


def psnr_db(a: np.ndarray, b: np.ndarray, peak: float | None = None) -> float:
    """PSNR in dB of ``a`` against reference ``b``; peak defaults to b's maximum."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    mse = float(np.mean((a - b) ** 2))
    pk = float(b.max()) if peak is None else float(peak)
    return float("inf") if mse == 0 else 10 * np.log10(pk * pk / mse)
