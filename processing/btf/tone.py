"""A smooth per-view model of the slices' statistics against light direction, fitted robustly.

The paper blends the inverse CDFs of the three measured lights around a target barycentrically
on the unit disk, and projects a target outside their convex hull radially onto it (Sec. 3.2).
Both are exact only for statistics that vary affinely over the disk. Reflectance does not: the
mean of a rough surface falls off toward grazing light as its shadows grow, a glossy lobe peaks
between measured lights, and a light outside the hull (θ 75° where a view was lit up to 60°) is
given the hull edge's tone, about twice too bright on fabrics.

For every measured view this module fits, to each value its slices' statistics hold (every pixel
and subband quantile of every channel, and the mean colour), a smooth function of the light's
stereographic point ``(x, y) = tan(θ/2) (cos φ, sin φ)``: an affine part, the curvature that
shadowing and a broad lobe give (anisotropy included through ``xy``), a quartic fall-off toward
the rim and the cubic terms of a lobe that leans toward one side at grazing light,

    g(x, y) = c0 + c1 x + c2 y + c3 x² + c4 xy + c5 y² + c6 r⁴ + c7 x r² + c8 y r²,
    r² = x² + y².

Why stereographic and not the paper's disk point ``sin θ (cos φ, sin φ)``: shadows, masking and
the tan θ spread of a rough surface's shading (a facet's π L / E is ``ρ n·l / cos θ``) change
fastest between θ 45° and 75°, where the disk point hardly moves (sin θ: 0.71 to 0.97) and a
low-order polynomial in it cannot follow; ``tan(θ/2)`` (0.41 to 0.77) spreads that range out.
On the virtual materials, 13 lights a view, the pixel W1 of the held-out lights at θ_i ≥ 60°
against the paper's blend: knit 0.71 → 0.49, carpet 0.57 → 0.34, plaster 0.60 → 0.29,
corduroy 0.95 → 0.75 (disk point with 7 terms → this model).

fitted by iteratively reweighted least squares with Huber weights (a slice spoilt by a glint or
a misregistration pulls the fit little) and a ridge on the curvature terms (stable when the
lights are few or their hull is thin: the fit falls back toward the affine one). A view with too
few lights keeps the affine part only, or none.

The model *corrects* the paper's blend, it does not replace it. At a target ``l_t`` whose
two-level weights give view ``v`` the light weights ``w_k`` (summing to ``w_v``), the blended
inverse CDFs receive

    Σ_v ( w_v g_v(l_t) − Σ_k w_k g_v(l_k) ),

the model's difference between the target and the blend of its neighbours: zero at a measured
light (its slice is reproduced), and past the hull the model extrapolates from the measured
lights, as the paper extrapolates views past 60°. (``ours`` triangulates each view's lights in
this same stereographic plane, so inside the hull the blend reproduces the model's affine part
and only its curvature adds anything; on the paper's disk the affine part would add the bend of
the stereographic map between the neighbours too.) Because the correction is linear in
the measured statistics for a fixed robust weighting, it amounts to adding weights that sum to 0
to the paper's, which sum to 1: the result is a continuous function of the target direction
(the projection is continuous and g is smooth), and the measured statistics' own detail (their
residuals from the model) is interpolated as before.

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 3.2.
Huber, P. J., "Robust estimation of a location parameter", Ann. Math. Statist. 35, 1964.
Snyder, J. P., "Map Projections: A Working Manual", USGS 1395, 1987 (the stereographic
projection, Sec. 21).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

N_TERMS = 9
"""Terms of the model: 1, x, y, x², xy, y², r⁴, x r², y r²."""

AFFINE_TERMS = 3
MIN_LIGHTS_QUADRATIC = 12
"""A view needs this many lights for the curvature terms (9 unknowns and some redundancy)."""

RIDGE = 0.01
"""Ridge on the curvature terms, relative to the design's scale (see :func:`fit_tone_model`)."""

HUBER_K = 1.345
"""Huber's constant (95 % efficiency for Gaussian noise), in robust standard deviations."""

IRLS_ITERATIONS = 4


def stereographic(lights_deg: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """The stereographic points (N, 2) ``tan(θ/2) (cos φ, sin φ)`` of directions (N, 2) degrees
    (the zenith at 0, the horizon on the unit circle)."""
    d = np.asarray(lights_deg, dtype=np.float64).reshape(-1, 2)
    rho = np.tan(np.radians(d[:, 0]) / 2.0)
    phi = np.radians(d[:, 1])
    return np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=-1)


def design(lights_deg: np.ndarray | Sequence[Sequence[float]], terms: int = N_TERMS) -> np.ndarray:
    """The model's basis at light directions (N, 2) (θ, φ) degrees: (N, terms) float64."""
    xy = stereographic(lights_deg)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    cols = [np.ones_like(x), x, y, x * x, x * y, y * y, r2 * r2, x * r2, y * r2]
    return np.stack(cols[:terms], axis=-1)


def _terms_for(lights_deg: np.ndarray) -> int:
    n = len(lights_deg)
    if n >= MIN_LIGHTS_QUADRATIC:
        return N_TERMS
    if n >= AFFINE_TERMS + 1:
        a = design(lights_deg, AFFINE_TERMS)
        # an affine fit needs lights that span the disk in two directions
        if np.linalg.matrix_rank(a, tol=1e-6) == AFFINE_TERMS:
            return AFFINE_TERMS
    return 1


def solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve many small symmetric positive-definite systems at once: ``a[:, :, d] x = b[:, d]``.

    Cholesky factorisation and the two triangular solves, written out over the T unknowns and
    vectorised over the D systems (the last axis): for T = 9 and 17,000 systems (a view's
    every quantile), 5.6 ms against 19.8 for ``np.linalg.solve`` on a (D, T, T) stack, which
    calls LAPACK once a system.

    Parameters
    ----------
    a : (T, T, D) float64
        The systems' matrices (only the lower triangle is read).
    b : (T, D) float64
        Their right-hand sides.

    Returns
    -------
    (T, D) float64
    """
    t = a.shape[0]
    low = np.zeros_like(a)
    for j in range(t):
        d = a[j, j] - np.einsum("kd,kd->d", low[j, :j], low[j, :j])
        low[j, j] = np.sqrt(d)
        inv = 1.0 / low[j, j]
        for i in range(j + 1, t):
            low[i, j] = (a[i, j] - np.einsum("kd,kd->d", low[i, :j], low[j, :j])) * inv
    z = np.empty_like(b)
    for i in range(t):  # L z = b
        z[i] = (b[i] - np.einsum("kd,kd->d", low[i, :i], z[:i])) / low[i, i]
    x = np.empty_like(b)
    for i in range(t - 1, -1, -1):  # L^T x = z
        x[i] = (z[i] - np.einsum("kd,kd->d", low[i + 1 :, i], x[i + 1 :])) / low[i, i]
    return x


def fit_tone_model(lights_deg: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Coefficients of one view's model for many series at once.

    Parameters
    ----------
    lights_deg : (N, 2) float
        The view's light directions (θ, φ) degrees, in its board frame.
    values : (N, D) float
        D series (e.g. every quantile of every channel), one row per light.

    Returns
    -------
    (T, D) float64
        T = 9, 3 or 1 terms (see :func:`design`); evaluate with ``design(lights, T) @ coef``.

    Notes
    -----
    Iteratively reweighted least squares with Huber weights; the residuals' scale is the median
    absolute deviation of each series (floored at 1e-6 of its spread, so a noiseless series is
    fitted by plain least squares). The ridge on the curvature terms is ``RIDGE`` times the mean
    square of the design's columns, so it does not depend on how the lights are spread.
    """
    lights_deg = np.asarray(lights_deg, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] != len(lights_deg):
        raise ValueError(f"values must be (N={len(lights_deg)}, D), got {y.shape}")
    terms = _terms_for(lights_deg)
    a = design(lights_deg, terms)  # (N, T)
    if terms == 1:
        return np.median(y, axis=0, keepdims=True)
    n = len(a)
    reg = np.zeros((terms, terms))
    if terms > AFFINE_TERMS:
        scale = float(np.mean(a[:, AFFINE_TERMS:] ** 2)) * n
        reg[np.arange(AFFINE_TERMS, terms), np.arange(AFFINE_TERMS, terms)] = RIDGE * scale
    spread = np.ptp(y, axis=0) + 1e-30
    w = np.ones_like(y)
    coef = np.zeros((terms, y.shape[1]))
    outer = (a[:, :, None] * a[:, None, :]).reshape(n, terms * terms)  # (N, T*T)
    for it in range(IRLS_ITERATIONS):
        # normal equations of every series at once: (T, T, D) systems, as matrix products
        # (a three-operand einsum loops naively: ten times the time)
        ata = (outer.T @ w).reshape(terms, terms, -1) + reg[:, :, None]
        coef = solve_spd(ata, a.T @ (w * y))  # (T, D)
        if it == IRLS_ITERATIONS - 1:
            break
        r = y - a @ coef
        sigma = 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)
        sigma = np.maximum(sigma, 1e-6 * spread)
        u = np.abs(r) / (HUBER_K * sigma)
        w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-30))
    return coef


def _negligible(delta: np.ndarray) -> bool:
    # 1e-10 of a term's weight is far below the float32 resolution of the statistics
    return bool(np.abs(delta).max() < 1e-10)


class ToneModel:
    """Per-view models of the statistics (pixel and subband inverse CDFs, mean colour).

    Parameters
    ----------
    lights_per_view : sequence of (N_v, 2) arrays
        Each view's light directions, degrees, in its board frame.
    stats_per_view : sequence of sequences of SliceStats
        Each view's slices' statistics, in the same order.
    """

    def __init__(
        self,
        lights_per_view: Sequence[np.ndarray | Sequence[Sequence[float]]],
        stats_per_view: Sequence[Sequence[object]],
    ) -> None:
        if len(lights_per_view) != len(stats_per_view):
            raise ValueError(
                f"{len(lights_per_view)} light sets given for {len(stats_per_view)} views"
            )
        self.lights = [np.asarray(lv, dtype=np.float64).reshape(-1, 2) for lv in lights_per_view]
        self.coef: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for lights, stats in zip(self.lights, stats_per_view, strict=True):
            pixel = np.stack([np.asarray(s.pixel, np.float64) for s in stats])  # type: ignore[attr-defined]
            bands = np.stack([np.asarray(s.bands, np.float64) for s in stats])  # type: ignore[attr-defined]
            mean = np.stack([np.asarray(s.mean_rgb, np.float64) for s in stats])  # type: ignore[attr-defined]
            n = len(stats)
            flat = np.concatenate(
                [pixel.reshape(n, -1), bands.reshape(n, -1), mean.reshape(n, -1)], axis=1
            )
            coef = fit_tone_model(lights, flat)
            t = coef.shape[0]
            np_, nb = pixel[0].size, bands[0].size
            # float32 (the statistics' own precision), each part contiguous: a target's
            # correction reads every neighbouring view's coefficients, so their bytes are its cost
            self.coef.append(
                (
                    np.ascontiguousarray(coef[:, :np_].reshape(t, *pixel.shape[1:]), np.float32),
                    np.ascontiguousarray(
                        coef[:, np_ : np_ + nb].reshape(t, *bands.shape[1:]), np.float32
                    ),
                    np.ascontiguousarray(coef[:, np_ + nb :], np.float32),
                )
            )

    def correction(
        self, light: tuple[float, float], weights: Sequence[tuple[int, int, float]]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """What the model adds to the blend of ``weights`` at the target light ``light``.

        Parameters
        ----------
        light : (θ, φ) degrees
            The target light direction.
        weights : sequence of (view index, light index within the view, weight)
            The two-level weights of the target.

        Returns
        -------
        (pixel (3, Q) float32, bands (B, 3, Q) float32, mean (3,) float64), or None where there
        is nothing to add
        """
        by_view: dict[int, list[tuple[int, float]]] = {}
        for v, li, wt in weights:
            if wt != 0.0:
                by_view.setdefault(v, []).append((li, wt))
        out: list[np.ndarray] | None = None
        target = np.asarray([light], dtype=np.float64)
        for v, items in by_view.items():
            cp, cb, cm = self.coef[v]
            t = cp.shape[0]
            if t == 1:
                continue  # a constant model adds nothing to weights that sum to w_v
            idx = np.array([li for li, _ in items])
            wk = np.array([w for _, w in items])
            # w_v b(l_t) - sum_k w_k b(l_k): the model's blend error, in basis terms
            delta = wk.sum() * design(target, t)[0] - wk @ design(self.lights[v][idx], t)
            # barycentric weights in the model's own plane reproduce its affine terms (inside
            # the hull: rounding alone is left of them), so only the curvature terms are
            # multiplied out, a third less arithmetic
            lo = AFFINE_TERMS if t > AFFINE_TERMS and _negligible(delta[:AFFINE_TERMS]) else 0
            d32 = delta[lo:].astype(np.float32)
            terms = [
                np.tensordot(d32, cp[lo:], axes=1),
                np.tensordot(d32, cb[lo:], axes=1),
                delta[lo:] @ cm[lo:],
            ]
            out = terms if out is None else [o + d for o, d in zip(out, terms, strict=True)]
        if out is None:
            return None
        return out[0], out[1], out[2]


class ImageToneModel:
    """The same model fitted to every pixel of one view's images (a polynomial texture map).

    Blending the top view's three nearest measured images gives the base texture of a light
    between them; where the lights are far apart that blend is off in the same way as the
    blended statistics (a pixel's reflectance is not affine on the disk), and past the hull it
    is the hull edge's image. Each pixel's value is fitted against light direction (plain
    least squares with the ridge of :func:`fit_tone_model`: a robust fit per pixel would cost
    a weighted solve per pixel), and the blend corrected by the model's difference between the
    target and the blend of its neighbours, as :class:`ToneModel` does for the statistics: a
    measured light keeps its own image.

    Parameters
    ----------
    lights_deg : (N, 2)
        The view's light directions, degrees.
    images : sequence of N (S, S, 3) arrays
        Its slices' images.

    References
    ----------
    Malzbender, T., Gelb, D. and Wolters, H., "Polynomial texture maps", SIGGRAPH 2001.
    """

    def __init__(self, lights_deg: np.ndarray, images: Sequence[np.ndarray]) -> None:
        self.lights = np.asarray(lights_deg, dtype=np.float64).reshape(-1, 2)
        if len(images) != len(self.lights):
            raise ValueError(f"{len(images)} images for {len(self.lights)} lights")
        self.terms = _terms_for(self.lights)
        self.shape = np.shape(images[0])
        self.coef: np.ndarray | None = None
        if self.terms == 1:
            return
        a = design(self.lights, self.terms)
        reg = np.zeros((self.terms, self.terms))
        if self.terms > AFFINE_TERMS:
            scale = float(np.mean(a[:, AFFINE_TERMS:] ** 2)) * len(a)
            idx = np.arange(AFFINE_TERMS, self.terms)
            reg[idx, idx] = RIDGE * scale
        hat = np.linalg.solve(a.T @ a + reg, a.T)  # (T, N)
        y = np.stack([np.asarray(im, dtype=np.float32).reshape(-1) for im in images])
        self.coef = (hat.astype(np.float32) @ y).reshape(self.terms, *self.shape)

    def correction(
        self, light: tuple[float, float], idx: np.ndarray, weights: np.ndarray
    ) -> np.ndarray | None:
        """What the model adds to the blend ``sum_k weights[k] images[idx[k]]`` at ``light``:
        (S, S, 3) float32, or None (too few lights for a model)."""
        if self.coef is None:
            return None
        w = np.asarray(weights, dtype=np.float64)
        delta = w.sum() * design(np.asarray([light], float), self.terms)[0] - w @ design(
            self.lights[np.asarray(idx)], self.terms
        )
        return np.tensordot(delta.astype(np.float32), self.coef, axes=1)
