"""The average BRDF over all slices, smoothed, and every slice rescaled to agree with it.

Section 2's last step: each slice's mean colour is a sample of the material's average BRDF at
its (ω_i, ω_v); per-shot errors (flash power, a partly shadowed card) scatter those samples. The
smoothed BRDF is a *local linear* kernel regression over the slices' directions: for slice j, the
samples are weighted by a Gaussian of the angular distance between light directions (σ_i) and
between view directions (σ_v), and a weighted plane in the unit-disk coordinates of (ω_i, ω_v) is
fitted per channel; its value at slice j is the smoothed BRDF there. A local plane, unlike a
plain kernel average, has no first-order bias where the BRDF slopes (toward grazing light), and
it keeps anisotropy (φ enters through the full directions, not through Δφ alone). Each slice is
then scaled, per channel, by smoothed / measured, limited to ``max_scale``.

References
----------
Ngan & Durand, EGSR 2006, Section 2 (last paragraph).
"""

from __future__ import annotations

import numpy as np

from processing.core.directions import to_vector

DEFAULT_SIGMA_LIGHT_DEG = 12.0
DEFAULT_SIGMA_VIEW_DEG = 6.0
DEFAULT_MAX_SCALE = 1.3


def smooth_brdf(
    lights: np.ndarray,
    views: np.ndarray,
    means: np.ndarray,
    *,
    sigma_light_deg: float = DEFAULT_SIGMA_LIGHT_DEG,
    sigma_view_deg: float = DEFAULT_SIGMA_VIEW_DEG,
) -> np.ndarray:
    """Smoothed average BRDF at each slice's directions.

    Parameters
    ----------
    lights, views : (N, 2)
        (θ, φ) in degrees of each slice.
    means : (N, C)
        Each slice's mean BTF value per channel.
    sigma_light_deg, sigma_view_deg : float
        Kernel widths, degrees.

    Returns
    -------
    (N, C) float64
    """
    li = to_vector(*np.asarray(lights, np.float64).T)
    vi = to_vector(*np.asarray(views, np.float64).T)
    y = np.asarray(means, np.float64)
    if y.ndim == 1:
        y = y[:, None]
    n = len(y)
    if len(li) != n or len(vi) != n:
        raise ValueError(f"{len(li)} lights, {len(vi)} views and {n} means: must agree")
    cos_l = np.clip(li @ li.T, -1, 1)
    cos_v = np.clip(vi @ vi.T, -1, 1)
    al = np.arccos(cos_l)
    av = np.arccos(cos_v)
    sl, sv = np.radians(sigma_light_deg), np.radians(sigma_view_deg)
    W = np.exp(-0.5 * (al / sl) ** 2 - 0.5 * (av / sv) ** 2)
    X = np.c_[np.ones(n), li[:, :2], vi[:, :2]]
    out = np.empty_like(y)
    for j in range(n):
        w = W[j]
        Xj = X.copy()
        Xj[:, 1:] -= X[j, 1:]
        A = Xj.T @ (w[:, None] * Xj) + 1e-6 * np.eye(X.shape[1])
        if np.sum(w > 0.05) >= 2 * X.shape[1] and np.linalg.cond(A) < 1e8:
            beta = np.linalg.solve(A, Xj.T @ (w[:, None] * y))
            out[j] = beta[0]
        else:  # too few neighbours for a plane: the kernel average
            out[j] = (w @ y) / w.sum()
    return out


def rescale_to_smooth_brdf(
    lights: np.ndarray,
    views: np.ndarray,
    means: np.ndarray,
    *,
    max_scale: float = DEFAULT_MAX_SCALE,
    **kw: float,
) -> np.ndarray:
    """Per-slice, per-channel factors (N, C) that bring each slice's mean onto the smooth BRDF.

    Factors are clipped to [1/max_scale, max_scale]; a slice with a non-positive mean keeps 1.
    """
    y = np.asarray(means, np.float64)
    if y.ndim == 1:
        y = y[:, None]
    s = smooth_brdf(lights, views, y, **kw)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(y > 0, s / y, 1.0)
    return np.clip(np.nan_to_num(f, nan=1.0), 1 / max_scale, max_scale)
