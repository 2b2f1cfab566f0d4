"""The virtual rig's rasteriser: textures on quads warped into the ideal canvas, antialiased.

A quad's n × n texture lands in the canvas through a homography planned once per quad and
texture size (:func:`plan_quad`: its region, the warp, an anisotropic prefilter against
aliasing, and the coverage of each pixel); each shot then composites its lit texture
(:func:`composite`). The irradiance a point flash gives a quad's texels, in closed form
(:func:`quad_irradiance`), is here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from processing.synth.geometry import PinholeCamera, Quad


def irradiance(points: np.ndarray, normal: np.ndarray, flash: np.ndarray) -> np.ndarray:
    """cos θ / d² (1/mm²) at ``points`` (N, 3) facing ``normal``; 0 where the flash is behind."""
    d = flash - points
    d2 = np.sum(d * d, axis=-1)
    cos = (d @ normal) / np.sqrt(d2)
    return np.maximum(cos, 0.0) / d2


def quad_texel_points(q: Quad, n: int) -> np.ndarray:
    """World points (n*n, 3) of the texel centres of an n × n texture on ``q`` (row-major)."""
    t = (np.arange(n) + 0.5) / n - 0.5
    xx, yy = np.meshgrid(t * q.w, t * q.h)
    return q.point(xx, yy).reshape(-1, 3)


def tile_order(rows: int, cols: int, tile: int) -> np.ndarray:
    """Indices of a row-major (rows, cols) grid, reordered tile by tile."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    parts = [
        idx[r : r + tile, c : c + tile].ravel()
        for r in range(0, rows, tile)
        for c in range(0, cols, tile)
    ]
    return np.concatenate(parts)


def quad_grid(q: Quad, n: int) -> np.ndarray:
    """:func:`quad_texel_points`."""
    return quad_texel_points(q, n)


def quad_irradiance(q: Quad, n: int, flash: np.ndarray) -> np.ndarray:
    """cos θ / d² (1/mm²) at the texel centres of an n × n texture on ``q``, (n, n) float32.

    The same values as :func:`irradiance` at :func:`quad_texel_points`, in closed form over
    the texel grid: with ``f`` the flash relative to the centre and the texel at ``xX + yY``,
    ``cos θ · d = (f − xX − yY)·n`` and ``d² = |f|² − 2x f·X − 2y f·Y + |xX + yY|²``.
    """
    t = (np.arange(n) + 0.5) / n - 0.5
    x = t * q.w  # along the columns
    y = t * q.h  # along the rows
    f = np.asarray(flash, np.float64) - q.center
    nrm = q.normal
    x_, y_ = np.asarray(q.X, np.float64), np.asarray(q.Y, np.float64)
    d2 = (
        float(f @ f)
        + (y * y * float(y_ @ y_) - 2 * y * float(f @ y_))[:, None]
        + (x * x * float(x_ @ x_) - 2 * x * float(f @ x_))[None, :]
        + 2 * float(x_ @ y_) * np.outer(y, x)
    )
    num = float(f @ nrm) - (y * float(y_ @ nrm))[:, None] - (x * float(x_ @ nrm))[None, :]
    return (np.maximum(num, 0.0) / (d2 * np.sqrt(d2))).astype(np.float32)


@dataclass
class QuadPlan:
    """Where an n × n texture on a quad lands in the ideal canvas (the same every shot)."""

    roi: tuple[int, int, int, int] | None  # x0, y0, x1, y1; None: not in the picture
    hmat: np.ndarray  # (3, 3) texture pixel -> ROI pixel
    kernel: np.ndarray | None  # the anti-aliasing prefilter (see prefilter_kernel)
    keep: np.ndarray  # (h, w, 3) float32: 1 − the quad's coverage of each ROI pixel


def prefilter_kernel(jac: np.ndarray) -> np.ndarray | None:
    """The anisotropic Gaussian that keeps a minified texture free of aliasing (or None).

    ``jac`` (2, 2) maps texture pixels to canvas pixels at the quad's centre. Where the map
    shrinks a direction by s < 1, the texture is blurred along it to a Gaussian of σ = 0.5 / s
    texels (≈ half a photo pixel), less the half texel it already has.
    """
    _, sv, vt = np.linalg.svd(jac)
    var = np.maximum((0.5 / np.maximum(sv, 1e-6)) ** 2 - 0.25, 0.0)
    if var.max() < 0.05:
        return None
    cov = vt.T @ np.diag(var) @ vt
    rad = int(math.ceil(3 * math.sqrt(var.max())))
    g = np.arange(-rad, rad + 1, dtype=np.float64)
    gx, gy = np.meshgrid(g, g)
    pts = np.stack([gx, gy], -1)
    inv = np.linalg.inv(cov + np.eye(2) * 1e-6)
    k = np.exp(-0.5 * np.einsum("...i,ij,...j->...", pts, inv, pts))
    return (k / k.sum()).astype(np.float32)


def prefilter(tex: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """Blur ``tex`` so that its minified image has no aliasing (see :func:`prefilter_kernel`)."""
    k = prefilter_kernel(jac)
    if k is None:
        return tex
    return cv2.filter2D(tex, -1, k, borderType=cv2.BORDER_REFLECT)


def plan_quad(kc: np.ndarray, cam: PinholeCamera, q: Quad, n_rows: int, n_cols: int) -> QuadPlan:
    """The warp of an (n_rows, n_cols) texture of quad ``q`` into the canvas (intrinsics kc)."""
    none = QuadPlan(None, np.eye(3), None, np.zeros((0, 0, 3), np.float32))
    corners_cam = cam.to_camera(q.corners())
    if np.any(corners_cam[:, 2] <= 1.0):
        return none
    proj = corners_cam @ kc.T
    dst = (proj[:, :2] / proj[:, 2:3]).astype(np.float32)
    src = np.array(
        [[-0.5, -0.5], [n_cols - 0.5, -0.5], [n_cols - 0.5, n_rows - 0.5], [-0.5, n_rows - 0.5]],
        np.float32,
    )
    hmat = cv2.getPerspectiveTransform(src, dst)
    _, _, _, (_, _, cw, ch) = cam.ideal_maps()
    x0 = max(0, int(np.floor(dst[:, 0].min())) - 2)
    y0 = max(0, int(np.floor(dst[:, 1].min())) - 2)
    x1 = min(cw, int(np.ceil(dst[:, 0].max())) + 3)
    y1 = min(ch, int(np.ceil(dst[:, 1].max())) + 3)
    if x1 <= x0 or y1 <= y0:
        return none
    # Local Jacobian of the homography at the texture's centre.
    c = np.array([(n_cols - 1) / 2, (n_rows - 1) / 2, 1.0])
    hc = hmat @ c
    jac = (hmat[:2, :2] * hc[2] - np.outer(hc[:2], hmat[2, :2])) / hc[2] ** 2
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    hm = shift @ hmat
    ones = np.ones((n_rows, n_cols), np.float32)
    alpha = cv2.warpPerspective(ones, hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderValue=0)
    keep = cv2.merge([1 - alpha] * 3)
    return QuadPlan((x0, y0, x1, y1), hm, prefilter_kernel(jac), keep)


def composite(canvas: np.ndarray, plan: QuadPlan, tex: np.ndarray) -> None:
    """Warp a quad's texture (n, n, 3 radiance) into the ideal canvas, antialiased."""
    if plan.roi is None:
        return
    x0, y0, x1, y1 = plan.roi
    tex = np.ascontiguousarray(tex, np.float32)
    if plan.kernel is not None:
        tex = cv2.filter2D(tex, -1, plan.kernel, borderType=cv2.BORDER_REFLECT)
    size = (x1 - x0, y1 - y0)
    warped = cv2.warpPerspective(tex, plan.hmat, size, flags=cv2.INTER_LINEAR, borderValue=0)
    roi = canvas[y0:y1, x0:x1]
    cv2.multiply(roi, plan.keep, dst=roi)
    cv2.add(roi, warped, dst=roi)


def composite_quad(
    canvas: np.ndarray, kc: np.ndarray, cam: PinholeCamera, q: Quad, tex: np.ndarray
) -> None:
    """Warp the texture of quad ``q`` (n, n, 3 radiance) into the ideal canvas, antialiased."""
    composite(canvas, plan_quad(kc, cam, q, tex.shape[0], tex.shape[1]), tex)
