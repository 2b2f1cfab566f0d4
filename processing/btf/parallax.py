"""Parallax: a height field from the top view's slices, and the texture displaced per view.

The paper's base texture is the top view, undisplaced, so a reconstructed oblique view shows
the relief where the top view does: a fabric's loops and ribs, seen at θ_v 60°, are in the
wrong place by up to several texels (its Sec. 5 names parallax as a failure case). Position-blind
distances (W1) do not see it; RMSE and SSIM do.

1. **Height field** (:func:`height_field`): the top view's slices are images of one surface under
   several lights. A slice holds π L / E, so a Lambertian texel gives ``I_k cos θ_k = ρ n·l_k``;
   the least-squares ``g = ρ n`` over the lights up to ``PS_MAX_THETA_DEG`` (grazing lights
   shadow the surface, which photometric stereo does not model) gives each texel's normal,
   hence the slopes ``p = -n_x / n_z``, ``q = -n_y / n_z`` (in texels per texel: heights come
   out in texels). The slopes are integrated by Frankot–Chellappa: the periodic surface whose
   gradient is nearest to them in the least-squares sense, one FFT (slices tile).
2. **Displacement** (:func:`displace`): a camera ray toward view ``(θ_v, φ_v)`` crosses the
   reference plane (the mean height) at texel ``(u, v)``; it meets the surface at the highest
   τ with ``τ <= h(u + τ tan θ_v cos φ_v, v + τ tan θ_v sin φ_v)``, found by marching τ from
   the highest point down (so nearer relief occludes what lies behind it), half a texel of
   horizontal travel a step, then refined linearly. The texture is resampled there, wrapped.

References
----------
Woodham, R. J., "Photometric method for determining surface orientation from multiple images",
Optical Engineering 19(1), 1980.
Frankot, R. T. and Chellappa, R., "A method for enforcing integrability in shape from shading
algorithms", IEEE PAMI 10(4), 1988.
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 5.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from processing.core.directions import to_vector

PS_MAX_THETA_DEG = 60.0
"""Lights used for photometric stereo: above the zenith, up to this elevation."""

PS_IRLS_ITERATIONS = 3
PS_TUKEY_C = 4.685
"""Tukey's biweight constant (95 % efficiency for Gaussian noise), in robust deviations."""

MAX_VIEW_THETA_DEG = 80.0
"""tan θ_v is taken at most at this elevation (beyond, the displacement would run away)."""

MIN_SHIFT_TEXELS = 0.05
"""Below this largest displacement a view is left as it is (the top view, flat materials)."""

_LUMA = np.array([0.2126, 0.7152, 0.0722])


def _normals_robust(lv: np.ndarray, lum: np.ndarray) -> np.ndarray:
    """Scaled normals ``g = ρ n`` (3, P) from observations ``lum`` (K, P) under lights ``lv``
    (K, 3), dropping each texel's shadowed and glinting observations.

    Plain least squares over ``I_k cos θ_k = g · l_k`` is pulled down by the texels a light
    does not reach: a cast shadow is darker than ``g · l_k``, an attached one (``g · l_k < 0``)
    is clamped at the shadow floor, and both flatten the normal toward the light-facing side's
    opposite, so the integrated relief comes out too low. Each texel is solved again by
    iteratively reweighted least squares with Tukey's biweight on its residuals (scale: the
    median absolute residual over every texel and light), observations where the current
    normal faces away from the light weighted 0; a texel left with fewer than 3 usable lights
    keeps its plain solution.
    """
    k = len(lv)
    b = lum * lv[:, 2, None]  # (K, P): I_k cos θ_k
    g = np.linalg.lstsq(lv, b, rcond=None)[0]  # (3, P)
    if k <= 3:
        return g
    for _ in range(PS_IRLS_ITERATIONS):
        pred = lv @ g  # (K, P)
        r = b - pred
        sigma = 1.4826 * float(np.median(np.abs(r))) + 1e-12
        u = r / (PS_TUKEY_C * sigma)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        w[pred <= 0.0] = 0.0  # attached shadow: the observation says nothing about n
        usable = (w > 1e-3).sum(axis=0) >= 3
        ata = np.einsum("kp,ki,kj->pij", w, lv, lv)
        atb = np.einsum("kp,ki,kp->pi", w, lv, b)
        ok = usable & (np.linalg.cond(ata) < 1e6)
        if not ok.any():
            break
        g[:, ok] = np.linalg.solve(ata[ok], atb[ok][..., None])[..., 0].T
    return g


def height_field(images: Sequence[np.ndarray], lights_deg: np.ndarray) -> np.ndarray | None:
    """Heights (S, S) float32 in texels, zero mean, from one view's slices by photometric stereo.

    Parameters
    ----------
    images : sequence of (S, S, 3)
        The top view's slices (BTF values, registered: the same texels under every light).
    lights_deg : (N, 2)
        Their light directions (θ, φ) degrees, in the board frame.

    Returns
    -------
    (S, S) float32, or None when fewer than three lights (with θ in (0, PS_MAX_THETA_DEG])
    span the space of directions.
    """
    lights = np.asarray(lights_deg, dtype=np.float64).reshape(-1, 2)
    keep = np.flatnonzero(lights[:, 0] <= PS_MAX_THETA_DEG)
    if len(keep) < 3:
        return None
    lv = to_vector(lights[keep, 0], lights[keep, 1])  # (K, 3)
    if np.linalg.matrix_rank(lv, tol=1e-3) < 3:
        return None
    s = np.shape(images[0])[0]
    lum = np.stack([np.asarray(images[int(k)], np.float64) @ _LUMA for k in keep])  # (K, S, S)
    g = _normals_robust(lv, lum.reshape(len(keep), -1))
    norm = np.linalg.norm(g, axis=0)
    n = g / np.maximum(norm, 1e-12)
    nz = np.maximum(n[2], 0.2)  # slopes beyond ~78° are noise of dark texels
    p = (-n[0] / nz).reshape(s, s)  # dh/dx: x is the column direction (corner 0 -> 1)
    q = (-n[1] / nz).reshape(s, s)  # dh/dy: y is the row direction (corner 0 -> 3)
    return integrate_slopes(p, q)


def integrate_slopes(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Frankot–Chellappa: the zero-mean periodic surface (S, S) float32 whose gradient is nearest
    to the slopes ``p = dh/dx`` (along columns) and ``q = dh/dy`` (along rows)."""
    s = p.shape[0]
    wx = 2.0 * np.pi * np.fft.fftfreq(s)[None, :]
    wy = 2.0 * np.pi * np.fft.fftfreq(s)[:, None]
    den = wx * wx + wy * wy
    den[0, 0] = 1.0
    spec = (-1j * wx * np.fft.fft2(p) - 1j * wy * np.fft.fft2(q)) / den
    spec[0, 0] = 0.0  # zero mean: the reference plane
    return np.real(np.fft.ifft2(spec)).astype(np.float32)


def surface_points(
    height: np.ndarray, view_deg: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray] | None:
    """Where each texel's ray toward ``view_deg`` meets the relief (see the module docstring).

    Parameters
    ----------
    height : (S, S) float32
        Texels, zero mean (:func:`height_field`).
    view_deg : (θ, φ) degrees

    Returns
    -------
    (mx, my), each (S, S) float32: the texture coordinates (column, row) to sample for every
    texel; None where the largest displacement is below ``MIN_SHIFT_TEXELS``.
    """
    theta, phi = float(view_deg[0]), float(view_deg[1])
    tan_t = float(np.tan(np.radians(min(theta, MAX_VIEW_THETA_DEG))))
    h = np.ascontiguousarray(height, dtype=np.float32)
    hmax, hmin = float(h.max()), float(h.min())
    if tan_t * max(abs(hmax), abs(hmin)) < MIN_SHIFT_TEXELS:
        return None
    dx = np.float32(tan_t * float(np.cos(np.radians(phi))))
    dy = np.float32(tan_t * float(np.sin(np.radians(phi))))
    s = h.shape[0]
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)
    steps = max(2, int(np.ceil((hmax - hmin) * tan_t / 0.5)) + 1)
    taus = np.linspace(hmax, hmin, steps, dtype=np.float32)
    hit = np.full(s * s, hmin, dtype=np.float32)
    # the march runs on the texels whose ray has not met the surface yet, packed again whenever
    # a quarter of them has: each texel's arithmetic is the one on the whole grid
    left = np.arange(s * s)
    x, y = xx.ravel(), yy.ravel()
    prev_tau = np.float32(taus[0])
    prev_gap = taus[0] - _height_at(h, x, y, dx, dy, taus[0])  # > 0: the ray is above it
    # a texel whose ray meets the highest point at once (it is sampled between texels, so
    # the march may start at or below the surface there) hits at the first step
    done = prev_gap <= 0
    hit[done] = taus[0]
    for tau in taus[1:]:
        n_done = int(np.count_nonzero(done))
        if n_done == done.size:
            break
        if 4 * n_done >= done.size:
            keep = np.flatnonzero(~done)
            left, x, y, prev_gap = left[keep], x[keep], y[keep], prev_gap[keep]
            done = np.zeros(keep.size, dtype=bool)
        gap = tau - _height_at(h, x, y, dx, dy, tau)
        new = ~done & (gap <= 0)
        if np.any(new):
            # linear refinement between the last step above the surface and this one
            f = prev_gap[new] / np.maximum(prev_gap[new] - gap[new], 1e-12)
            hit[left[new]] = prev_tau + (tau - prev_tau) * np.clip(f, 0.0, 1.0)
            done |= new
        prev_tau, prev_gap = tau, gap
    hit = hit.reshape(s, s)
    mx = (xx + dx * hit).astype(np.float32)
    my = (yy + dy * hit).astype(np.float32)
    return mx, my


_SAMPLE_ROW = 1024  # cv2.remap takes maps narrower than 32767 columns: packed points in rows


def _height_at(
    h: np.ndarray, x: np.ndarray, y: np.ndarray, dx: np.float32, dy: np.float32, tau: np.float32
) -> np.ndarray:
    """The relief at the points (x + τ dx, y + τ dy) (1-D float32), bilinear, wrapped."""
    n = x.size
    rows = -(-n // _SAMPLE_ROW)
    mx = np.zeros(rows * _SAMPLE_ROW, dtype=np.float32)
    my = np.zeros(rows * _SAMPLE_ROW, dtype=np.float32)
    mx[:n] = x + dx * tau
    my[:n] = y + dy * tau
    out = cv2.remap(
        h,
        mx.reshape(rows, _SAMPLE_ROW),
        my.reshape(rows, _SAMPLE_ROW),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return out.ravel()[:n]


def remap_tables(height: np.ndarray, view_deg: tuple[float, float]) -> tuple[Any, Any] | None:
    """:func:`surface_points` as OpenCV's fixed-point remap tables (``cv2.convertMaps``).

    They depend on the view and the relief only, so one pair serves every light of a view;
    :func:`cv2.remap` converts float maps to the same fixed-point form on every call, so
    sampling with the tables gives the same values, at about a third of the memory.
    """
    pts = surface_points(height, view_deg)
    if pts is None:
        return None
    return tuple(cv2.convertMaps(pts[0], pts[1], cv2.CV_16SC2))  # type: ignore[return-value]


def apply_tables(
    image: np.ndarray, tables: tuple[Any, Any], interpolation: int = cv2.INTER_LINEAR
) -> np.ndarray:
    """``image`` (S, S, C) resampled with :func:`remap_tables`' tables: (S, S, C) float32.

    ``interpolation`` is OpenCV's (``cv2.INTER_LINEAR``, ``cv2.INTER_CUBIC``), wrapped at the
    edges (slices tile).
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    return cv2.remap(img, tables[0], tables[1], interpolation, borderMode=cv2.BORDER_WRAP)


def displace(image: np.ndarray, height: np.ndarray, view_deg: tuple[float, float]) -> np.ndarray:
    """The texture seen from ``view_deg`` over the relief ``height`` (see the module docstring).

    Parameters
    ----------
    image : (S, S, C) float32
    height : (S, S) float32
        Texels, zero mean (:func:`height_field`).
    view_deg : (θ, φ) degrees

    Returns
    -------
    (S, S, C) float32; ``image`` itself where the largest displacement is below
    ``MIN_SHIFT_TEXELS``.
    """
    tables = remap_tables(height, view_deg)
    if tables is None:
        return image
    return apply_tables(image, tables)


def _luma_ncc(a: np.ndarray, b: np.ndarray) -> float:
    x = np.asarray(a, np.float64) @ _LUMA
    y = np.asarray(b, np.float64) @ _LUMA
    x = x - x.mean()
    y = y - y.mean()
    den = float(np.sqrt((x * x).sum() * (y * y).sum()))
    return float((x * y).sum() / den) if den > 0 else 0.0


def relief_scale(
    height: np.ndarray,
    pairs: Sequence[tuple[np.ndarray, np.ndarray, tuple[float, float]]],
    scales: np.ndarray | None = None,
) -> float:
    """The factor that brings the photometric relief to the parallax the views show.

    Photometric stereo gives the relief's shape well but its height only as well as the
    normals, and those are flattened by everything Lambertian shading does not model (texels
    smaller than a pixel, translucency filling the shadows, a soft flash): on the virtual knit
    at 32 px the recovered relief is about half the true one. The measured oblique views show
    the true parallax: the top view's image under a light, displaced for an oblique view with
    the right heights, lines up with that view's own image under the same light (the same
    cast shadows, the same texels). The factor maximising the mean normalised cross-correlation
    of the two (luminance) over the pairs is found on a geometric grid and refined by a
    parabola through the best grid point and its neighbours (in log scale).

    Parameters
    ----------
    height : (S, S)
        The relief from :func:`height_field`, texels.
    pairs : sequence of (top image, view image, view direction)
        (S, S, 3) images under the same light: the top view's, and an oblique view's
        (rectified, so that the reference plane is registered), and that view's (θ, φ) degrees.
    scales : array, optional
        The grid, increasing (default 0, then 1/4 to 4 in 17 geometric steps): 0 stands for
        no displacement at all, which a view whose masking hides the relief's parallax (only
        the tops of a pile seen at grazing views) may match best.

    Returns
    -------
    float
        The factor (0: leave the texture undisplaced); 1.0 where there are no pairs.
    """
    if not pairs:
        return 1.0
    grid = (
        np.concatenate([[0.0], np.geomspace(0.25, 4.0, 17)])
        if scales is None
        else np.asarray(scales, np.float64)
    )
    h = np.asarray(height, np.float32)
    score = np.array(
        [np.mean([_luma_ncc(displace(top, np.float32(f) * h, view), obs)
                  for top, obs, view in pairs]) for f in grid]
    )  # fmt: skip
    k = int(np.argmax(score))
    if not np.isfinite(score[k]) or np.ptp(score) < 1e-6:
        return 1.0
    if 0 < k < len(grid) - 1 and grid[k - 1] > 0:
        lg = np.log(grid[k - 1 : k + 2])
        y0, y1, y2 = score[k - 1 : k + 2]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            # vertex of the parabola through the three points (equally spaced in log scale)
            off = 0.5 * (y0 - y2) / den
            return float(np.exp(lg[1] + np.clip(off, -1.0, 1.0) * (lg[2] - lg[1])))
    return float(grid[k])
