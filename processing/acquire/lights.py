"""The flash's position from the mirror highlights on specular spheres.

Per sphere, once: the clicked circle is refined on the sphere's edge (radial profiles, each
compared with a model of a sphere's rim, and the low-order outline they support together: see
:func:`refine_sphere_circle`) and the sphere's 3-D centre follows from its silhouette cone, its
known diameter and the intrinsics (the rim rays make a constant angle α with the centre's
direction; the distance is R / sin α; this is exact for the ellipse that an off-axis sphere
images to).
Per photo: the mirror highlight on each sphere is located (the centroid of the saturated blob
when it is clipped, the intensity-weighted centroid of the peak otherwise; no highlight or
several: that sphere is skipped for the shot, with the reason), the camera ray through it is
intersected with the sphere, reflected about the normal there, and the reflected rays' least-
squares closest point is the flash position; the RMS distance of the point to the rays is its
uncertainty.

:func:`light_direction_from_sphere` gives the direction of a distant light from one sphere, with
an orthographic camera when no intrinsics are given.

Camera frame: OpenCV's (x right, y down, z forward), millimetres.

References
----------
Ngan & Durand, EGSR 2006, Section 2 ("light positions").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing.core.errors import InputError

SATURATION_LEVEL = 0.985  # of the photo's full scale: a pixel at or above it is clipped
DISK_SHRINK = 0.96  # highlights are looked for inside this fraction of the radius
MIN_PEAK_OVER_MEDIAN = 3.0  # a highlight is this many times brighter than the sphere's median
MAX_SATURATED_FRACTION = 0.08  # more of the disk clipped than this: the sphere is overexposed
SECOND_BLOB_FRACTION = 0.25  # another blob this big (of the largest) makes the highlight ambiguous


# --------------------------------------------------------------------------------------------
# Image helpers


def luminance01(image: np.ndarray) -> np.ndarray:
    """Luminance-like values in [0, 1] of the photo's full scale, float32 (H, W).

    uint8 and uint16 are scaled by their maximum; floats are taken as they are (linear, with 1.0
    the full scale). The mean of the channels is used: the highlight is white-ish and clipping
    is per channel.
    """
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[:, :, :3]
    if img.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif img.dtype == np.uint16:
        scale = 1.0 / 65535.0
    else:
        scale = 1.0
    f = img.astype(np.float32)
    if f.ndim == 3:
        f = f.mean(axis=2)
    return f * np.float32(scale)


def _crop(lum: np.ndarray, cx: float, cy: float, half: float) -> tuple[np.ndarray, int, int]:
    h, w = lum.shape[:2]
    x0, y0 = max(0, int(np.floor(cx - half))), max(0, int(np.floor(cy - half)))
    x1, y1 = min(w, int(np.ceil(cx + half)) + 1), min(h, int(np.ceil(cy + half)) + 1)
    if x1 <= x0 or y1 <= y0:
        raise InputError(f"sphere circle ({cx:.0f}, {cy:.0f}) lies outside the {w}x{h} photo")
    return lum[y0:y1, x0:x1], x0, y0


# --------------------------------------------------------------------------------------------
# Sphere outline and 3-D centre


def fit_circle(points: np.ndarray, iterations: int = 5) -> tuple[float, float, float]:
    """Robust least-squares circle (cx, cy, r) through points (N, 2), pixels.

    Algebraic (Kasa) fit, then Huber-reweighted geometric iterations.
    """
    p = np.asarray(points, np.float64)
    if len(p) < 3:
        raise ValueError(f"a circle needs at least 3 points, got {len(p)}")
    w = np.ones(len(p))
    cx = cy = r = 0.0
    for _ in range(iterations):
        A = np.c_[2 * p, np.ones(len(p))] * w[:, None]
        b = np.sum(p**2, axis=1) * w
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        cx, cy = sol[0], sol[1]
        r = float(np.sqrt(max(sol[2] + cx**2 + cy**2, 0.0)))
        res = np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r
        s = 1.4826 * np.median(np.abs(res)) + 1e-6
        k = 1.5 * s
        w = np.where(np.abs(res) <= k, 1.0, k / np.maximum(np.abs(res), 1e-12))
    return float(cx), float(cy), float(r)


@dataclass
class SphereOutline:
    """A sphere's refined image outline.

    Attributes
    ----------
    circle_px : (cx, cy, r)
        Fitted circle, pixels.
    rim_px : (N, 2)
        The edge points it was fitted to (for the silhouette cone).
    notes : list of str
    """

    circle_px: tuple[float, float, float]
    rim_px: np.ndarray
    notes: list[str] = field(default_factory=list)


# Outline: each radial profile is explained by a sphere-edge model (below); the outline is the
# low-order closed curve (an ellipse to first order: the image of a sphere) that the profiles
# support best together.
EDGE_SIGMAS_PX = (0.5, 0.7, 0.9, 1.2, 1.6)  # the edge's blur (lens, demosaicing), per sphere
EDGE_STEP_PX = 0.5  # profile samples along each ray
EDGE_GRID_PX = 0.1  # candidate edge positions
EDGE_MARGIN_PX = 4.0  # profile beyond the candidates on either side
EDGE_COST_CAP = 4.0  # a profile's cost saturates here (a highlight, a shadow's edge: outliers)
EDGE_EVIDENCE = 9.0  # an edge explains a profile this much (χ²) better than a smooth curve
OUTLINE_ORDER = 2  # Fourier orders of the outline's radius about its centre
# A sphere on the table lies where the table says to within this fraction of its distance by
# its outline too (the outline's radius to ~1 px; 0.3 px, 0.6 %, on the virtual rig).
OUTLINE_DEPTH_AGREEMENT = 0.025


def _edge_projectors(s: np.ndarray, e_grid: np.ndarray, sigma: float) -> np.ndarray:
    """Orthonormal bases (M, E, 5) of the edge model at each candidate edge offset.

    The model of a profile across a sphere's rim at offset e (outward): inside, the ball's
    shading ``c + a √(e − s) + b (e − s)`` (a sphere's shading near its limb goes as the root
    of the distance: the normal turns fast there, and a glossy coat's Fresnel term with it);
    outside, the background ``d + g (s − e)``; the whole blurred by a Gaussian of ``sigma``.
    The five amplitudes are linear: a profile's fit at every e is one projection.
    """
    fine = 0.05
    t = np.arange(s[0] - 4 * sigma - 1.0, s[-1] + 4 * sigma + 1.0, fine)
    W = np.exp(-0.5 * ((s[None, :] - t[:, None]) / sigma) ** 2)
    W /= W.sum(axis=0, keepdims=True)
    d = e_grid[:, None] - t[None, :]
    inside = (d > 0).astype(np.float64)
    dd = np.clip(d, 0.0, None)
    basis = np.stack([inside, np.sqrt(dd), dd, 1 - inside, (inside - 1) * d], axis=1)
    Q, _ = np.linalg.qr(np.transpose(basis @ W, (0, 2, 1)))
    return np.ascontiguousarray(np.transpose(Q, (1, 0, 2)))


def edge_costs(profiles: np.ndarray, s: np.ndarray, e_grid: np.ndarray) -> tuple[np.ndarray, float]:
    """Each profile's misfit (P, E) of the edge model at each candidate offset.

    Parameters
    ----------
    profiles : (P, M)
        Samples along P outward rays at offsets ``s`` (M,) px.
    e_grid : (E,)
        Candidate edge offsets, px.

    Returns
    -------
    cost : (P, E)
        The residual's rise above the profile's best fit, in units of that fit's residual
        variance (≈ χ² with one degree of freedom about the true edge).
    sigma : float
        The edge blur (px) that fits the profiles best together.
    """
    y = np.asarray(profiles, np.float64)
    yy = np.sum(y * y, axis=1)
    best: tuple[float, float, np.ndarray] | None = None
    for sigma in EDGE_SIGMAS_PX:
        Q = _edge_projectors(s, e_grid, sigma)  # (M, E, 5)
        proj = (y @ Q.reshape(len(s), -1)).reshape(len(y), len(e_grid), -1)
        R = yy[:, None] - np.sum(proj**2, axis=2)
        total = float(np.sum(R.min(axis=1)))
        if best is None or total < best[0]:
            best = (total, sigma, R)
    assert best is not None
    _, sigma, R = best
    R = np.maximum(R, 0.0)
    r_min = R.min(axis=1, keepdims=True)
    var = np.maximum(r_min / max(len(s) - 5, 1), 1e-12 * (yy[:, None] / len(s) + 1e-12))
    return (R - r_min) / var, sigma


def edge_evidence(profiles: np.ndarray, s: np.ndarray, e_grid: np.ndarray) -> np.ndarray:
    """How much better (P,) the best edge explains each profile than a smooth cubic without an
    edge, in units of the edge fit's residual variance (a flat or merely shaded profile: ~0)."""
    y = np.asarray(profiles, np.float64)
    yy = np.sum(y * y, axis=1)
    t = (s - s.mean()) / max(float(np.ptp(s)) / 2, 1e-9)
    Qs, _ = np.linalg.qr(np.stack([np.ones_like(t), t, t**2, t**3], axis=1))
    r_smooth = yy - np.sum((y @ Qs) ** 2, axis=1)
    best = np.full(len(y), np.inf)
    for sigma in EDGE_SIGMAS_PX:
        Q = _edge_projectors(s, e_grid, sigma)
        proj = (y @ Q.reshape(len(s), -1)).reshape(len(y), len(e_grid), -1)
        best = np.minimum(best, (yy[:, None] - np.sum(proj**2, axis=2)).min(axis=1))
    best = np.maximum(best, 0.0)
    var = np.maximum(best / max(len(s) - 5, 1), 1e-12 * (yy / len(s) + 1e-12))
    return np.maximum(r_smooth - best, 0.0) / var


def _fourier(ang: np.ndarray, order: int) -> np.ndarray:
    cols = [np.ones_like(ang)]
    for k in range(1, order + 1):
        cols += [np.cos(k * ang), np.sin(k * ang)]
    return np.stack(cols, axis=1)


def refine_sphere_circle(
    image: np.ndarray,
    circle_px: tuple[float, float, float] | np.ndarray,
    *,
    search_frac: float = 0.15,
    n_angles: int = 180,
) -> SphereOutline:
    """Refine a clicked sphere circle on the sphere's edge.

    Along ``n_angles`` outward rays, each profile is compared with a model of a sphere's rim at
    every candidate position (:func:`edge_costs`: the ball's shading, which on a dark glossy
    ball falls toward its limb, against the background, blurred). The outline is the closed
    curve ``r(θ)`` of low order (:data:`OUTLINE_ORDER`: centre, radius and the ellipse a
    sphere images to off the axis) that makes the profiles' costs least together, each capped
    (:data:`EDGE_COST_CAP`) so that a profile crossed by a highlight or a shadow's edge cannot
    pull it. The steepest fall of a dark ball lies inside its silhouette: a gradient peak or a
    threshold finds the outline pixels too small; the model does not.

    Parameters
    ----------
    image : (H, W) or (H, W, 3)
        The reference photo.
    circle_px : (cx, cy, r)
        Clicked circle, pixels.
    search_frac : float
        The edge is searched within ±search_frac·r of the clicked radius (at least ±3 px).
    n_angles : int
        Radial profiles around the circle.

    Returns
    -------
    SphereOutline
        ``rim_px``: the fitted outline at ``n_angles`` points (for the silhouette cone);
        ``circle_px``: the circle through them. When fewer than a third of the profiles support
        the outline, the clicked circle is kept with a note.
    """
    from scipy.optimize import minimize

    cx, cy, r = (float(v) for v in circle_px)
    if not r > 2:
        raise InputError(f"sphere radius must be more than 2 px, got {r}")
    lum = luminance01(image)
    ang = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    u = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    A = _fourier(ang, OUTLINE_ORDER)
    params = np.zeros(A.shape[1])
    rows = np.arange(n_angles)
    supported = 0
    for it in range(2):
        half = max(3.0, search_frac * r) if it == 0 else 2.5
        base = r + A @ params
        e_grid = np.arange(-half, half + 1e-9, EDGE_GRID_PX)
        s = np.arange(-half - EDGE_MARGIN_PX, half + EDGE_MARGIN_PX + 1e-9, EDGE_STEP_PX)
        rad = base[:, None] + s[None, :]
        xy = np.array([cx, cy])[None, None, :] + rad[:, :, None] * u[:, None, :]
        prof = cv2.remap(
            lum,
            xy[..., 0].astype(np.float32),
            xy[..., 1].astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        cost_grid, _ = edge_costs(prof, s, e_grid)

        def profile_costs(q: np.ndarray, C: np.ndarray = cost_grid, g: np.ndarray = e_grid) -> Any:
            e = A @ q
            f = np.clip((e - g[0]) / EDGE_GRID_PX, 0.0, len(g) - 1.001)
            i = f.astype(int)
            w = f - i
            c = C[rows, i] * (1 - w) + C[rows, i + 1] * w
            return np.where((e < g[0]) | (e > g[-1]), EDGE_COST_CAP, c)

        def total(q: np.ndarray) -> float:
            c = profile_costs(q)
            return float(np.sum(EDGE_COST_CAP * np.log1p(c / EDGE_COST_CAP)))

        # The sum of sharp, capped wells has many local minima: the curve that the costs favour
        # together is sought from the better of two starts. One: each profile's own best edge,
        # weighted by the sharpness of its cost there, in a Huber-reweighted fit of the curve.
        # Two: about the click, the best circle about its centre; then, the curve found.
        k = np.clip(np.argmin(cost_grid, axis=1), 3, len(e_grid) - 4)
        own = e_grid[k]
        sharp = np.maximum(0.5 * (cost_grid[rows, k - 3] + cost_grid[rows, k + 3]), 1e-9)
        sd = 3 * EDGE_GRID_PX / np.sqrt(sharp)  # the edge's standard error, px
        w = 1.0 / sd**2
        q0 = np.zeros(A.shape[1])
        for _ in range(6):
            q0 = np.linalg.lstsq(A * np.sqrt(w)[:, None], own * np.sqrt(w), rcond=None)[0]
            z = np.abs(own - A @ q0) / sd
            w = np.where(z <= 2.0, 1.0, 2.0 / np.maximum(z, 1e-12)) / sd**2
        if it == 0:
            other = [np.r_[d, np.zeros(A.shape[1] - 1)] for d in e_grid[::5]]
        else:
            other = [np.zeros(A.shape[1])]
        start = min([q0, *other], key=total)
        sol = minimize(total, start, method="Powell", options={"xtol": 1e-2, "ftol": 1e-5})
        # a profile supports the outline when it shows an edge (not a flat or merely shaded
        # profile) and its own best edge lies within a pixel of the outline
        own = e_grid[np.argmin(cost_grid, axis=1)]
        shows = edge_evidence(prof, s, e_grid) > EDGE_EVIDENCE
        supported = int(np.sum(shows & (np.abs(own - A @ sol.x) <= 1.0)))
        params = params + sol.x
    if supported < n_angles // 3:
        return SphereOutline(
            (cx, cy, r),
            circle_rim((cx, cy, r)),
            ["the sphere's edge is not clear; the clicked circle is used"],
        )
    rim = np.array([cx, cy])[None, :] + (r + A @ params)[:, None] * u
    return SphereOutline(fit_circle(rim), rim, [])


def sphere_center_from_rim(
    rim_px: np.ndarray,
    diameter_mm: float,
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> np.ndarray:
    """3-D centre (3,) in mm of a sphere of known diameter from points on its image outline.

    The rim's rays u_k (unit) make the same angle α with the centre direction d: u_k·w = 1 for
    w = d / cos α, a linear least-squares problem; the distance is R / sin α.
    """
    if not diameter_mm > 0:
        raise InputError(f"sphere diameter must be positive, got {diameter_mm}")
    p = np.asarray(rim_px, np.float64).reshape(-1, 1, 2)
    if len(p) < 5:
        raise InputError(f"need at least 5 rim points, got {len(p)}")
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    n = cv2.undistortPoints(p, np.asarray(K, np.float64), dist_arr).reshape(-1, 2)
    u = np.c_[n, np.ones(len(n))]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w, *_ = np.linalg.lstsq(u, np.ones(len(u)), rcond=None)
    cos_a = float(1.0 / np.linalg.norm(w))
    d = w * cos_a
    sin_a = float(np.sqrt(max(1.0 - cos_a**2, 1e-18)))
    return d * (0.5 * diameter_mm / sin_a)


def sphere_center_on_plane(
    rim_px: np.ndarray,
    radius_mm: float,
    K: np.ndarray,
    dist: np.ndarray | None,
    plane_point: np.ndarray,
    plane_normal: np.ndarray,
) -> np.ndarray:
    """3-D centre (3,) in mm of a sphere resting on a known plane (the table), camera frame.

    The direction to the centre is the silhouette cone's axis (insensitive to a rim found a
    little inside or outside the true edge); the distance along it puts the centre ``radius_mm``
    above the plane, on the camera's side. Far more robust than the cone's angle: a 1 px error
    on a 43 px image radius moves the cone's distance by 2.3 %.
    """
    p = np.asarray(rim_px, np.float64).reshape(-1, 1, 2)
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    n = cv2.undistortPoints(p, np.asarray(K, np.float64), dist_arr).reshape(-1, 2)
    u = np.c_[n, np.ones(len(n))]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w, *_ = np.linalg.lstsq(u, np.ones(len(u)), rcond=None)
    d = w / np.linalg.norm(w)
    nrm = np.asarray(plane_normal, np.float64)
    nrm = nrm / np.linalg.norm(nrm)
    p0 = np.asarray(plane_point, np.float64)
    if float(nrm @ (-p0)) < 0:  # make the normal point toward the camera's side
        nrm = -nrm
    den = float(d @ nrm)
    if abs(den) < 1e-6:
        raise InputError("the sphere's direction is parallel to the table plane")
    s = (radius_mm + float(p0 @ nrm)) / den
    return s * d


def circle_rim(circle_px: tuple[float, float, float], n: int = 64) -> np.ndarray:
    """n points (n, 2) on a circle (cx, cy, r)."""
    cx, cy, r = circle_px
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[cx + r * np.cos(t), cy + r * np.sin(t)]


# --------------------------------------------------------------------------------------------
# Highlight


@dataclass
class Highlight:
    """The mirror highlight on one sphere in one photo.

    Attributes
    ----------
    xy_px : (2,) or None
        Its centroid in the photo, pixels; None when skipped.
    saturated : bool
        Whether the highlight was clipped (centroid of the clipped blob).
    reason : str
        Why it was skipped (empty when found).
    """

    xy_px: np.ndarray | None
    saturated: bool = False
    reason: str = ""
    peak: float = 0.0
    blob_px: np.ndarray | None = None  # (M, 2) pixels of the highlight's blob
    blob_w: np.ndarray | None = None  # (M,) their weights


def find_highlight(
    image: np.ndarray,
    circle_px: tuple[float, float, float],
    *,
    lum: np.ndarray | None = None,
) -> Highlight:
    """Locate the mirror highlight inside a sphere's circle.

    Parameters
    ----------
    image : (H, W) or (H, W, 3)
        uint8/uint16 (full scale = saturation) or linear float (1.0 = full scale).
    circle_px : (cx, cy, r)
    lum : (H, W), optional
        :func:`luminance01` of the image, when already computed.

    Returns
    -------
    Highlight
        Skipped with the reason when there is no highlight, several, or the sphere is
        overexposed.
    """
    cx, cy, r = (float(v) for v in circle_px)
    if lum is not None:
        crop, x0, y0 = _crop(lum, cx, cy, r)
    else:  # only the sphere's box is converted: fast on a full-size photo
        img = np.asarray(image)
        box, x0, y0 = _crop(img if img.ndim == 3 else img[..., None], cx, cy, r)
        crop = luminance01(box if img.ndim == 3 else box[..., 0])
    yy, xx = np.mgrid[0 : crop.shape[0], 0 : crop.shape[1]]
    inside = (xx + x0 - cx) ** 2 + (yy + y0 - cy) ** 2 <= (DISK_SHRINK * r) ** 2
    if not np.any(inside):
        return Highlight(None, reason="the sphere's circle holds no pixel of the photo")
    vals = crop[inside]
    peak = float(vals.max())
    med = float(np.median(vals))
    sat = (crop >= SATURATION_LEVEL) & inside
    n_sat = int(sat.sum())
    if n_sat > MAX_SATURATED_FRACTION * inside.sum():
        return Highlight(
            None,
            saturated=True,
            reason=f"sphere overexposed: {100 * n_sat / inside.sum():.0f}% of it is clipped",
            peak=peak,
        )
    if n_sat > 0:
        mask = sat
        saturated = True
    else:
        if peak < MIN_PEAK_OVER_MEDIAN * max(med, 1e-6) or peak <= 0:
            return Highlight(
                None,
                reason=f"no highlight (peak {peak:.3g} is not {MIN_PEAK_OVER_MEDIAN:g}x the"
                f" sphere's median {med:.3g})",
                peak=peak,
            )
        mask = (crop >= 0.5 * peak) & inside
        saturated = False
    n_lab, labels, stats, cents = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    if n_lab <= 1:
        return Highlight(None, reason="no highlight", peak=peak)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(areas)[::-1]
    big = int(order[0]) + 1
    if len(order) > 1 and areas[order[1]] >= max(2, SECOND_BLOB_FRACTION * areas[order[0]]):
        return Highlight(
            None,
            saturated=saturated,
            reason=f"{int(np.sum(areas >= SECOND_BLOB_FRACTION * areas[order[0]]))} highlights"
            " on the sphere: ambiguous",
            peak=peak,
        )
    sel = labels == big
    # Weights: the light above the sphere's own shading, over the blob grown by a margin, so
    # the highlight's soft fringe (and the bloom around a clipped core) counts symmetrically; a
    # thresholded blob alone gives ~0.3 px of scatter on a highlight a few pixels across.
    x, y, bw, bh = stats[big, :4]
    m = int(max(3, round(1.5 * max(bw, bh))))
    win = np.zeros_like(sel)
    win[max(0, y - m) : y + bh + m, max(0, x - m) : x + bw + m] = True
    win &= inside
    # Above the sphere's own shading about the highlight, not its median: the flash's diffuse
    # light on the ball rises toward the normal that faces the flash, beyond the mirror point,
    # and a flat level would pull the centroid that way. The shading is the plane fitted to the
    # window's border pixels on the ball.
    bg = np.full(crop.shape, med, np.float64)
    ring = win & ~cv2.erode(win.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    if ring.sum() >= 12:
        G = np.c_[np.ones(int(ring.sum())), xx[ring], yy[ring]]
        coef, *_ = np.linalg.lstsq(G, crop[ring].astype(np.float64), rcond=None)
        bg = coef[0] + coef[1] * xx + coef[2] * yy
    wgt = np.where(win, np.clip(crop - bg, 0.0, None), 0.0).astype(np.float64)
    if saturated:
        wgt = np.where(sel, wgt.max(), wgt)
    s = wgt.sum()
    x = float((wgt * xx).sum() / s) + x0
    y = float((wgt * yy).sum() / s) + y0
    keep = wgt > 0
    blob = np.c_[xx[keep] + x0, yy[keep] + y0].astype(np.float64)
    return Highlight(
        np.array([x, y]), saturated=saturated, peak=peak, blob_px=blob, blob_w=wgt[keep]
    )


# --------------------------------------------------------------------------------------------
# Reflection and ray intersection


def reflect_ray_on_sphere(
    pixel: np.ndarray,
    center_mm: np.ndarray,
    radius_mm: float,
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The mirror ray (origin (3,), unit direction (3,)) toward the light of a highlight pixel.

    The camera ray through ``pixel`` meets the sphere at P; with the normal N there and v the
    unit vector from P to the camera, the light lies along l = 2 (N·v) N - v from P. None when
    the ray misses the sphere.
    """
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    q = np.asarray(pixel, np.float64).reshape(1, 1, 2)
    n = cv2.undistortPoints(q, np.asarray(K, np.float64), dist_arr).reshape(2)
    ray = np.array([n[0], n[1], 1.0])
    ray /= np.linalg.norm(ray)
    c = np.asarray(center_mm, np.float64)
    b = float(ray @ c)
    disc = b * b - (float(c @ c) - radius_mm**2)
    if disc < 0:
        # Grazing: the nearest point of the ray to the sphere's rim stands in for it.
        disc = 0.0
        if b * b - (float(c @ c) - (1.02 * radius_mm) ** 2) < 0:
            return None
    s = b - np.sqrt(disc)
    P = s * ray
    N = (P - c) / np.linalg.norm(P - c)
    v = -ray
    l_dir = 2 * float(N @ v) * N - v
    return P, l_dir / np.linalg.norm(l_dir)


def reflect_rays_on_sphere(
    pixels: np.ndarray,
    center_mm: np.ndarray,
    radius_mm: float,
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`reflect_ray_on_sphere` for many pixels (M, 2): origins, unit directions, hit mask."""
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    q = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    n = cv2.undistortPoints(q, np.asarray(K, np.float64), dist_arr).reshape(-1, 2)
    ray = np.c_[n, np.ones(len(n))]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    c = np.asarray(center_mm, np.float64)
    b = ray @ c
    disc = b * b - (float(c @ c) - radius_mm**2)
    hit = disc >= 0
    s = b - np.sqrt(np.clip(disc, 0, None))
    P = s[:, None] * ray
    N = (P - c) / radius_mm
    ndv = -np.sum(N * ray, axis=1, keepdims=True)
    ldir = 2 * ndv * N + ray
    ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
    return P, ldir, hit


def closest_point_to_rays(
    origins: np.ndarray, directions: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Least-squares point closest to lines o_k + t d_k, and the RMS distance to them.

    Parameters
    ----------
    origins, directions : (N, 3)
        N ≥ 2 lines; directions need not be unit.

    Raises
    ------
    ValueError
        Fewer than 2 rays, or rays (nearly) parallel.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    if len(o) < 2 or len(d) != len(o):
        raise ValueError(f"need at least 2 rays with origins and directions, got {len(o)}")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    w = np.ones(len(o)) if weights is None else np.asarray(weights, np.float64)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors onto each ray's normal
    A = np.einsum("k,kij->ij", w, P)
    b = np.einsum("k,kij,kj->i", w, P, o)
    if np.linalg.cond(A) > 1e10:
        raise ValueError("the rays are parallel: no closest point")
    x = np.linalg.solve(A, b)
    r = np.einsum("kij,kj->ki", P, x[None] - o)
    return x, float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


RAY_SCALE_FLOOR_MM = 2.0  # the robust scale of the rays' misses is not believed below this
# A mirror ray's direction error from its sphere's centre (a tenth of a mm across the line of
# sight on a 57 mm ball tilts the normal by 3.5 mrad, and twice that the ray): what the virtual
# rig's spheres show after the highlights refined them. With it, a shot's flash error is within
# its stated uncertainty on 83-97 % of the rig's shots and within twice it on 97-100 %.
RAY_ANGLE_SIGMA_RAD = 0.005


def robust_point_to_rays(
    origins: np.ndarray, directions: np.ndarray, *, iterations: int = 6
) -> tuple[np.ndarray, float, np.ndarray]:
    """The point nearest to N ≥ 2 rays by robust (Huber) least squares, and its uncertainty.

    Each ray's miss distance is reweighted (Huber, k = 1.5 × the misses' robust scale, not
    below ``RAY_SCALE_FLOOR_MM``): one sphere whose highlight is off (a reflection of the
    pyramid, a centre a millimetre out) pulls the point less than it would the plain mean.

    Returns
    -------
    point : (3,) mm
    residual_mm : float
        RMS miss distance of the rays (unweighted).
    sigma_mm : (3,) mm
        Standard deviation of the point along the camera's x, y, z, from the misses' variance
        (2 constraints a ray, 3 unknowns) plus each ray's direction error
        (``RAY_ANGLE_SIGMA_RAD`` times its length), through the weighted normal matrix.

    Raises
    ------
    ValueError
        Fewer than 2 rays, or rays (nearly) parallel.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    w = np.ones(len(o))
    x, _ = closest_point_to_rays(o, d)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    for _ in range(iterations):
        miss = np.linalg.norm(np.einsum("kij,kj->ki", P, x[None] - o), axis=1)
        scale = max(1.4826 * float(np.median(miss)), RAY_SCALE_FLOOR_MM)
        k = 1.5 * scale
        w = np.where(miss <= k, 1.0, k / np.maximum(miss, 1e-12))
        x, _ = closest_point_to_rays(o, d, w)
    r = np.einsum("kij,kj->ki", P, x[None] - o)
    miss2 = np.sum(r**2, axis=1)
    dof = max(2 * len(o) - 3, 1)
    s2 = float(np.sum(w * miss2)) / dof
    # Each ray also carries its sphere's centre error, which the misses of one shot cannot
    # show (it is common to every shot): RAY_ANGLE_SIGMA_RAD, times the ray's length.
    length = np.maximum(np.einsum("ki,ki->k", x[None] - o, d), 1.0)
    var = s2 + (RAY_ANGLE_SIGMA_RAD * length) ** 2
    A = np.einsum("k,kij->ij", w / var, P)
    cov = np.linalg.inv(A)
    return x, float(np.sqrt(np.mean(miss2))), np.sqrt(np.clip(np.diag(cov), 0.0, None))


# --------------------------------------------------------------------------------------------
# Per-shot flash estimate


@dataclass
class SphereGeometry:
    """A calibrated sphere: its id, refined circle (px), 3-D centre (mm) and radius (mm)."""

    id: str
    circle_px: tuple[float, float, float]
    center_mm: np.ndarray
    radius_mm: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "circle_px": [float(v) for v in self.circle_px],
            "center_mm": np.asarray(self.center_mm, float).tolist(),
            "radius_mm": float(self.radius_mm),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SphereGeometry:
        c = d["circle_px"]
        return cls(
            d["id"],
            (float(c[0]), float(c[1]), float(c[2])),
            np.asarray(d["center_mm"], np.float64),
            float(d["radius_mm"]),
        )


def locate_sphere(
    image: np.ndarray,
    sphere_id: str,
    circle_px: tuple[float, float, float],
    diameter_mm: float,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    *,
    table: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> tuple[SphereGeometry, list[str]]:
    """Refine a clicked sphere on the reference photo and place it in 3-D (camera frame).

    Parameters
    ----------
    table : (point (3,), normal (3,), offset_mm), optional
        The plane the sphere rests on, and how far below the plane's point the table surface is
        (e.g. a gray card's thickness when the plane comes from the cards); with it the centre
        is placed on the table (:func:`sphere_center_on_plane`), else from the silhouette cone.
    """
    outline = refine_sphere_circle(image, circle_px)
    notes = list(outline.notes)
    if table is not None:
        p0, nrm, offset = table
        center = sphere_center_on_plane(
            outline.rim_px, 0.5 * diameter_mm - offset, K, dist, p0, nrm
        )
        notes.append("centre placed on the table plane of the gray cards")
        if not outline.notes:  # the outline's own depth, as a check of the two
            cone = sphere_center_from_rim(outline.rim_px, diameter_mm, K, dist)
            gap = float(np.linalg.norm(cone) - np.linalg.norm(center))
            if abs(gap) > OUTLINE_DEPTH_AGREEMENT * float(np.linalg.norm(center)):
                notes.append(
                    f"its outline puts it {abs(gap):.0f} mm {'farther' if gap > 0 else 'nearer'}"
                    f" than the table does: is it resting on the table, and is its diameter"
                    f" {diameter_mm:g} mm?"
                )
    else:
        center = sphere_center_from_rim(outline.rim_px, diameter_mm, K, dist)
    return SphereGeometry(sphere_id, outline.circle_px, center, 0.5 * diameter_mm), notes


@dataclass
class FlashEstimate:
    """The flash position in one photo.

    Attributes
    ----------
    position_mm : (3,) or None
        Camera frame; None when fewer than 2 spheres gave a ray.
    residual_mm : float
        RMS distance of the position to the rays (uncertainty); nan when not found.
    spheres : dict
        Per sphere id: the highlight (px) or the reason it was skipped.
    reason : str
        Why no position (empty when found).
    """

    position_mm: np.ndarray | None
    residual_mm: float
    spheres: dict[str, dict[str, Any]]
    reason: str = ""
    sigma_mm: np.ndarray | None = None  # (3,) uncertainty along camera x, y, z

    @property
    def uncertainty_mm(self) -> float:
        """The position's RMS uncertainty (root of the covariance's trace), mm; nan if none."""
        if self.sigma_mm is None:
            return float("nan")
        return float(np.sqrt(np.sum(np.asarray(self.sigma_mm) ** 2)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "position_mm": None if self.position_mm is None else self.position_mm.tolist(),
            "residual_mm": float(self.residual_mm) if np.isfinite(self.residual_mm) else None,
            "sigma_mm": None if self.sigma_mm is None else np.asarray(self.sigma_mm).tolist(),
            "uncertainty_mm": None if self.sigma_mm is None else self.uncertainty_mm,
            "spheres": self.spheres,
            "reason": self.reason,
        }


def estimate_flash(
    image: np.ndarray,
    spheres: list[SphereGeometry],
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> FlashEstimate:
    """Flash position from the highlights on ≥ 2 calibrated spheres in one photo.

    Parameters
    ----------
    image : (H, W) or (H, W, 3)
        The photo, uint8/uint16 or linear float with 1.0 = full scale.
    spheres : list of SphereGeometry
    K, dist
        Intrinsics.
    """
    origins, dirs = [], []
    report: dict[str, dict[str, Any]] = {}
    for sp in spheres:
        try:
            hl = find_highlight(image, sp.circle_px)
        except InputError as exc:
            report[sp.id] = {"used": False, "reason": str(exc)}
            continue
        if hl.xy_px is None:
            report[sp.id] = {"used": False, "reason": hl.reason, "saturated": hl.saturated}
            continue
        ray = reflect_ray_on_sphere(hl.xy_px, sp.center_mm, sp.radius_mm, K, dist)
        if (
            ray is not None
            and hl.blob_px is not None
            and hl.blob_w is not None
            and len(hl.blob_px) > 1
        ):
            # Average in direction space: every pixel of the blob mirrors a point of the flash's
            # window; the mean of their rays points at the window's centre more exactly than the
            # ray through the blob's image centroid (the sphere maps directions nonlinearly).
            P, D, hit = reflect_rays_on_sphere(hl.blob_px, sp.center_mm, sp.radius_mm, K, dist)
            if np.any(hit):
                w = hl.blob_w[hit]
                o = (w[:, None] * P[hit]).sum(0) / w.sum()
                dd = (w[:, None] * D[hit]).sum(0)
                ray = (o, dd / np.linalg.norm(dd))
        if ray is None:
            report[sp.id] = {"used": False, "reason": "the highlight lies off the sphere"}
            continue
        origins.append(ray[0])
        dirs.append(ray[1])
        report[sp.id] = {
            "used": True,
            "highlight_px": hl.xy_px.tolist(),
            "saturated": hl.saturated,
            "ray_origin_mm": ray[0].tolist(),
            "ray_dir": ray[1].tolist(),
        }
    if len(origins) < 2:
        return FlashEstimate(
            None,
            float("nan"),
            report,
            f"only {len(origins)} sphere(s) with a usable highlight; 2 are needed",
        )
    try:
        x, res, sig = robust_point_to_rays(np.array(origins), np.array(dirs))
    except (ValueError, np.linalg.LinAlgError) as exc:
        return FlashEstimate(None, float("nan"), report, str(exc))
    # The flash is in front of the spheres along their rays, not behind them.
    ahead = [float((x - o) @ d) > 0 for o, d in zip(origins, dirs, strict=True)]
    if not all(ahead):
        return FlashEstimate(None, float("nan"), report, "the rays meet behind the spheres")
    return FlashEstimate(x, res, report, sigma_mm=sig)


def flash_from_highlights(
    highlights: dict[str, np.ndarray | None],
    spheres: list[SphereGeometry],
    K: np.ndarray,
    dist: np.ndarray | None = None,
) -> FlashEstimate:
    """Flash position from highlight pixels already found (sphere id -> (x, y) px or None)."""
    origins, dirs = [], []
    report: dict[str, dict[str, Any]] = {}
    for sp in spheres:
        xy = highlights.get(sp.id)
        if xy is None:
            report[sp.id] = {"used": False, "reason": "no highlight"}
            continue
        ray = reflect_ray_on_sphere(np.asarray(xy, float), sp.center_mm, sp.radius_mm, K, dist)
        if ray is None:
            report[sp.id] = {"used": False, "reason": "the highlight lies off the sphere"}
            continue
        origins.append(ray[0])
        dirs.append(ray[1])
        report[sp.id] = {"used": True, "highlight_px": [float(v) for v in xy]}
    if len(origins) < 2:
        return FlashEstimate(
            None, float("nan"), report,
            f"only {len(origins)} sphere(s) with a usable highlight; 2 are needed",
        )  # fmt: skip
    try:
        x, res, sig = robust_point_to_rays(np.array(origins), np.array(dirs))
    except (ValueError, np.linalg.LinAlgError) as exc:
        return FlashEstimate(None, float("nan"), report, str(exc))
    if not all(float((x - o) @ d) > 0 for o, d in zip(origins, dirs, strict=True)):
        return FlashEstimate(None, float("nan"), report, "the rays meet behind the spheres")
    return FlashEstimate(x, res, report, sigma_mm=sig)


LOST_RAY_MM = 30.0
"""What a highlight whose mirror ray is lost costs the sphere refinement, per axis (mm at the
flash; three times the robust loss's scale)."""


def refine_sphere_centers(
    spheres: list[SphereGeometry],
    shots: list[dict[str, np.ndarray | None]],
    K: np.ndarray,
    dist: np.ndarray | None,
    plane_normal: np.ndarray | None = None,
    *,
    prior_mm: float = 3.0,
) -> tuple[list[SphereGeometry], dict[str, Any]]:
    """Refine the spheres' centres so that every shot's mirror rays meet in one point.

    A sphere centre off by 0.5 mm across the line of sight tilts the normal at the highlight by
    1°, the mirror ray by 2°: ~35 mm at the flash. The photos themselves say where the centres
    are: over all shots with ≥ 3 highlights, the centres (each moved within the table plane when
    ``plane_normal`` is given, else in 3-D) minimise the rays' distances to their shot's
    least-squares flash point (robust loss), with a weak prior (σ = ``prior_mm``) on the move.

    Parameters
    ----------
    shots : list of {sphere id: highlight (x, y) px or None}

    Returns
    -------
    spheres : refined copies
    info : dict
        ``shots_used``, ``rms_before_mm``, ``rms_after_mm``, ``moves_mm`` per sphere.
    """
    from scipy.optimize import least_squares

    ids = [s.id for s in spheres]
    use = [h for h in shots if sum(1 for i in ids if h.get(i) is not None) >= 3]
    info: dict[str, Any] = {"shots_used": len(use)}
    if len(use) < 3:
        info["reason"] = "fewer than 3 shots with 3 highlights: centres kept"
        return spheres, info
    if plane_normal is not None:
        n = np.asarray(plane_normal, float) / np.linalg.norm(plane_normal)
        e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        basis = np.stack([e1, np.cross(n, e1)])  # (2, 3)
    else:
        basis = np.eye(3)
    nb = len(basis)
    c0 = [s.center_mm.copy() for s in spheres]

    def residuals(p: np.ndarray) -> np.ndarray:
        # Three residuals per highlight, whatever the centres: the solver needs a fixed length.
        # A highlight whose ray is lost (a centre moved so far that the highlight falls off its
        # sphere) costs a constant miss, beyond the robust loss's scale, so moving there does
        # not pay; a shot left with fewer than 3 rays has every highlight at that cost.
        cs = [c0[j] + p[j * nb : (j + 1) * nb] @ basis for j in range(len(spheres))]
        out = []
        for h in use:
            o, d, got = [], [], []
            for j, sp in enumerate(spheres):
                xy = h.get(sp.id)
                if xy is None:
                    continue
                ray = reflect_ray_on_sphere(np.asarray(xy, float), cs[j], sp.radius_mm, K, dist)
                got.append(ray is not None)
                if ray is not None:
                    o.append(ray[0])
                    d.append(ray[1])
            r = np.full((len(got), 3), LOST_RAY_MM)
            if len(o) >= 3:
                o_a, d_a = np.array(o), np.array(d)
                try:
                    x, _ = closest_point_to_rays(o_a, d_a)
                except ValueError:
                    x = None
                if x is not None:
                    v = x[None] - o_a
                    r[np.array(got)] = v - np.sum(v * d_a, axis=1, keepdims=True) * d_a
            out.append(r.ravel())
        out.append(p / prior_mm * 3.0)  # in units comparable to mm at the flash
        return np.concatenate(out)

    p0 = np.zeros(nb * len(spheres))
    r0 = residuals(p0)
    sol = least_squares(residuals, p0, loss="soft_l1", f_scale=10.0, x_scale=0.5, max_nfev=200)
    r1 = residuals(sol.x)
    k = len(r0) - len(p0)
    for key, r in (("rms_before_mm", r0[:k]), ("rms_after_mm", r1[:k])):
        seen = r[r != LOST_RAY_MM]  # the rays that were found
        info[key] = float(np.sqrt(np.mean(seen**2))) if seen.size else float("nan")
    out_spheres, moves = [], {}
    for j, sp in enumerate(spheres):
        delta = sol.x[j * nb : (j + 1) * nb] @ basis
        moves[sp.id] = delta.tolist()
        out_spheres.append(SphereGeometry(sp.id, sp.circle_px, c0[j] + delta, sp.radius_mm))
    info["moves_mm"] = moves
    return out_spheres, info


# --------------------------------------------------------------------------------------------
# Distant light from one sphere


def light_direction_from_sphere(
    image: np.ndarray,
    center_px: tuple[float, float] | np.ndarray,
    radius_px: float,
    K: np.ndarray | None = None,
) -> np.ndarray:
    """Unit vector toward a distant light from the mirror highlight on a sphere.

    Parameters
    ----------
    image : (H, W) or (H, W, 3)
        uint8/uint16 or linear float (1.0 = full scale).
    center_px : (cx, cy)
        Sphere's image centre, pixels.
    radius_px : float
        Its image radius, pixels.
    K : (3, 3), optional
        Intrinsics; None: orthographic camera looking along +z.

    Returns
    -------
    (3,) float64
        Unit vector toward the light, OpenCV camera frame (x right, y down, z forward).

    Raises
    ------
    InputError
        No highlight, several, or an overexposed sphere (the message says which).
    """
    cx, cy = (float(v) for v in np.asarray(center_px, np.float64).ravel()[:2])
    r = float(radius_px)
    if not r > 0:
        raise InputError(f"sphere radius must be positive, got {radius_px}")
    hl = find_highlight(image, (cx, cy, r))
    if hl.xy_px is None:
        raise InputError(hl.reason)
    if K is None:
        nx, ny = (hl.xy_px[0] - cx) / r, (hl.xy_px[1] - cy) / r
        rho2 = nx * nx + ny * ny
        if rho2 > 1:
            nx, ny = nx / np.sqrt(rho2), ny / np.sqrt(rho2)
            rho2 = 1.0
        N = np.array([nx, ny, -np.sqrt(1 - rho2)])
        v = np.array([0.0, 0.0, -1.0])
        l_dir = 2 * float(N @ v) * N - v
        return l_dir / np.linalg.norm(l_dir)
    # Perspective: any sphere size gives the same direction; take R = 1.
    center = sphere_center_from_rim(circle_rim((cx, cy, r)), 2.0, K)
    ray = reflect_ray_on_sphere(hl.xy_px, center, 1.0, K)
    if ray is None:
        raise InputError("the highlight lies off the sphere")
    return ray[1]
