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

import cv2
import numpy as np

from processing.core.directions import to_vector

PS_MAX_THETA_DEG = 60.0
"""Lights used for photometric stereo: above the zenith, up to this elevation."""

MAX_VIEW_THETA_DEG = 80.0
"""tan θ_v is taken at most at this elevation (beyond, the displacement would run away)."""

MIN_SHIFT_TEXELS = 0.05
"""Below this largest displacement a view is left as it is (the top view, flat materials)."""

_LUMA = np.array([0.2126, 0.7152, 0.0722])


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
    # I_k cos θ_k = ρ n · l_k: one least-squares solve for every texel at once
    g = np.linalg.lstsq(lv, (lum * lv[:, 2, None, None]).reshape(len(keep), -1), rcond=None)[0]
    norm = np.linalg.norm(g, axis=0)
    n = g / np.maximum(norm, 1e-12)
    nz = np.maximum(n[2], 0.2)  # slopes beyond ~78° are noise of dark texels
    p = (-n[0] / nz).reshape(s, s)  # dh/dx: x is the column direction (corner 0 -> 1)
    q = (-n[1] / nz).reshape(s, s)  # dh/dy: y is the row direction (corner 0 -> 3)
    wx = 2.0 * np.pi * np.fft.fftfreq(s)[None, :]
    wy = 2.0 * np.pi * np.fft.fftfreq(s)[:, None]
    den = wx * wx + wy * wy
    den[0, 0] = 1.0
    spec = (-1j * wx * np.fft.fft2(p) - 1j * wy * np.fft.fft2(q)) / den
    spec[0, 0] = 0.0  # zero mean: the reference plane
    return np.real(np.fft.ifft2(spec)).astype(np.float32)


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
    theta, phi = float(view_deg[0]), float(view_deg[1])
    tan_t = float(np.tan(np.radians(min(theta, MAX_VIEW_THETA_DEG))))
    h = np.ascontiguousarray(height, dtype=np.float32)
    hmax, hmin = float(h.max()), float(h.min())
    if tan_t * max(abs(hmax), abs(hmin)) < MIN_SHIFT_TEXELS:
        return image
    dx = tan_t * float(np.cos(np.radians(phi)))
    dy = tan_t * float(np.sin(np.radians(phi)))
    s = h.shape[0]
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32)

    def h_at(tau: np.ndarray | float) -> np.ndarray:
        mx = (xx + np.float32(dx) * tau).astype(np.float32)
        my = (yy + np.float32(dy) * tau).astype(np.float32)
        return cv2.remap(h, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    steps = max(2, int(np.ceil((hmax - hmin) * tan_t / 0.5)) + 1)
    taus = np.linspace(hmax, hmin, steps, dtype=np.float32)
    hit = np.full((s, s), hmin, dtype=np.float32)
    prev_tau = np.float32(taus[0])
    prev_gap = taus[0] - h_at(taus[0])  # > 0: the ray is above the surface
    # a texel whose ray meets the highest point at once (it is sampled between texels, so
    # the march may start at or below the surface there) hits at the first step
    found = prev_gap <= 0
    hit[found] = taus[0]
    for tau in taus[1:]:
        gap = tau - h_at(tau)
        new = ~found & (gap <= 0)
        if np.any(new):
            # linear refinement between the last step above the surface and this one
            f = prev_gap[new] / np.maximum(prev_gap[new] - gap[new], 1e-12)
            hit[new] = prev_tau + (tau - prev_tau) * np.clip(f, 0.0, 1.0)
            found |= new
        if found.all():
            break
        prev_tau, prev_gap = tau, gap
    mx = (xx + np.float32(dx) * hit).astype(np.float32)
    my = (yy + np.float32(dy) * hit).astype(np.float32)
    img = np.ascontiguousarray(image, dtype=np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
