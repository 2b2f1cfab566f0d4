"""Interpolation weights over measured light and view directions (Section 3.2 of the paper).

Three kinds of weights, each a short list of (index, weight) pairs that sum to 1:

* **Light weights** (:class:`LightInterpolator`): the light directions of a set of slices are
  projected onto the unit disk (or the stereographic plane, :data:`LIGHT_PLANES`), triangulated
  (Delaunay, :mod:`scipy.spatial`), and a target direction gets the barycentric weights of the
  triangle that holds it. A target outside the convex hull of the samples is first moved
  radially onto the hull (from the disk centre when the hull holds it, else from the samples'
  centroid), so its weights are those of the nearest border point along that ray. All light
  weights are non-negative.
* **View weights** (:class:`ViewInterpolator`): view directions are grouped into rings of similar
  θ (the top view is a ring of one); each ring is a closed polyline ordered by φ. A target gets
  linear weights in φ along each of the two rings around its θ, and linear weights across the two
  rings in θ (bilinear). The ring's θ at the target's φ is interpolated along the polyline too, so a
  view is reproduced exactly at its own direction even when the members of a ring do not share one
  θ (real captures). Beyond the outermost ring the weights extrapolate linearly from the two
  outermost rings (negative weights that still sum to 1), as the paper does past 60°; inside the
  innermost ring they are clamped to that ring. The extrapolation is linear in θ (the paper's,
  ``past_rim="theta"``) or in the squared stereographic radius tan²(θ/2)
  (``past_rim="stereographic"``, what ``ours`` uses): see :data:`PAST_RIM`. Along a ring the
  weights are linear in φ (the paper) or a periodic cubic spline's (``along="spline"``, what
  ``ours``'s statistics use): see :data:`ALONG_RING`.
* **Two-level weights** (:class:`TwoLevelInterpolator`): view weights first, then for each
  neighbouring view the light weights among that view's own slices (views need not share light
  directions).

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 3.2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import ConvexHull, Delaunay, QhullError

from processing.core.directions import to_disk

# Relative tolerance for "on the hull" after a radial projection.
_HULL_EPS = 1e-9

PAST_RIM: tuple[str, ...] = ("theta", "stereographic")
"""How view weights extrapolate past the outermost ring of views, from the two outermost rings.

``"theta"``: linearly in θ (the paper). ``"stereographic"``: linearly in tan²(θ/2), the squared
radius of the view's stereographic point (the point the tone model of :mod:`processing.btf.tone`
uses for lights). A slice's tone changes with the view's tilt through masking and
foreshortening, even functions of the tilt about the zenith, so to first order it follows the
square of the radius rather than the angle. From rings at 30° and 60°, a view at 75° gets the
outer ring's weight 1.98 instead of 1.5. On the virtual materials (32 px, views paper13 plus 9
others, 81 lights), the pixel W1 of the target statistics at the three views at θ 75° fell by
4 % (corduroy, all lights) to 36 % (plaster, 20 lights a view). It depends on the light: on the
knit, under the zenith light the paper's extrapolation is the nearer, under lights at 60° and
75° this one by more (over bonn81's lights 5 % nearer). Between the rings, interpolating in
tan²(θ/2) instead of θ did worse (carpet), so there the weights stay linear in θ, and the two
agree at the outermost ring (continuous).
"""

ALONG_RING: tuple[str, ...] = ("linear", "spline")
"""How view weights interpolate in φ along a ring of views.

``"linear"``: between the two ring members around the target's φ (the paper). ``"spline"``: a
periodic cubic spline in φ through every member of the ring (rings of 3 or more; a ring of one
or two stays linear), the weights its basis gives, summing to 1, exact at each member, twice
continuously differentiable in φ. A slice's statistics vary smoothly with the view's azimuth
(a rib's or a pile's side turning into view), which a polyline of 4 or 8 members cuts into
corners: on the virtual materials (32 px, views paper13, 81 lights a view) the pixel W1 of the
target statistics at the views between the members of the 30° ring fell by a fifth to a half.
Past the outermost ring the spline's weights fade linearly into the linear ones over
:data:`SPLINE_FADE` of the spacing of the two outermost rings (a view at 75° from rings at 30°
and 60° is extrapolated from the linear weights alone): extrapolated by factors near 2, the
spline's negative lobes on the inner ring amplify more than its smoothness gains (the knit's
views at 75°, all lights: 0.022 → 0.026). The fade keeps the weights continuous.
"""

SPLINE_FADE = 0.5
"""Past the outermost ring, the fraction of the two outermost rings' spacing in θ over which
:data:`ALONG_RING`'s ``"spline"`` fades into the linear weights."""

LIGHT_PLANES: tuple[str, ...] = ("disk", "stereographic")
"""Where :class:`LightInterpolator` triangulates the light directions.

``"disk"``: the unit-disk point ``sin θ (cos φ, sin φ)`` (the paper). ``"stereographic"``: the
stereographic point ``tan(θ/2) (cos φ, sin φ)``, the plane of the tone model
(:mod:`processing.btf.tone`). Both are radial maps of the hemisphere, so the hull's projection
is along the same azimuth in either. The disk crowds the lights from θ 45° on (sin θ: 0.71 to
0.97 up to 75°): a target at θ 60° between lights at 45° and 75° gets 0.61 of its weight from
the 75° ones on the disk, 0.46 in the stereographic plane, nearer its angular position (0.5);
shadows and masking change fastest there. And where the tone model corrects the blend, its
affine part is then exact, so the correction is the model's curvature alone.
"""


def _as_directions(dirs: np.ndarray | Sequence[Sequence[float]], what: str) -> np.ndarray:
    arr = np.asarray(dirs, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise ValueError(
            f"{what} must be a non-empty (N, 2) array of (θ, φ) degrees, got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} hold non-finite angles")
    if np.any(arr[:, 0] < 0) or np.any(arr[:, 0] > 90):
        bad = arr[(arr[:, 0] < 0) | (arr[:, 0] > 90)][0]
        raise ValueError(f"{what}: θ must lie in [0, 90] degrees, got {bad[0]:g}")
    return arr


def light_points(
    theta_deg: np.ndarray | float, phi_deg: np.ndarray | float, plane: str = "disk"
) -> np.ndarray:
    """The points (..., 2) of light directions in a plane of :data:`LIGHT_PLANES`."""
    if plane == "disk":
        return to_disk(theta_deg, phi_deg)
    if plane == "stereographic":
        rho = np.tan(np.radians(np.asarray(theta_deg, dtype=np.float64)) / 2.0)
        phi = np.radians(np.asarray(phi_deg, dtype=np.float64))
        return np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=-1)
    raise ValueError(f"unknown light plane {plane!r} (known: {', '.join(LIGHT_PLANES)})")


def _check_target(theta_deg: float, phi_deg: float) -> None:
    if not (np.isfinite(theta_deg) and np.isfinite(phi_deg)) or not 0.0 <= theta_deg <= 90.0:
        raise ValueError(f"target direction ({theta_deg}, {phi_deg}) is not θ ∈ [0, 90] degrees")


def _merge(idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum the weights of repeated indices, drop exact zeros, sort by index."""
    order = np.argsort(idx, kind="stable")
    idx, w = idx[order], w[order]
    uniq, start = np.unique(idx, return_index=True)
    summed = np.add.reduceat(w, start) if len(w) else w
    keep = summed != 0.0
    if not np.any(keep):  # cannot happen for weights summing to 1; keep the shape sane anyway
        keep[:] = True
    return uniq[keep].astype(np.int64), summed[keep]


WEIGHTS_MEMO = 4096
"""Targets whose weights a :class:`LightInterpolator` or a :class:`ViewInterpolator` keeps
(then starts afresh)."""


def _kept(
    memo: dict[Any, tuple[np.ndarray, np.ndarray]],
    key: Any,
    compute: Callable[[], tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """The weights ``memo`` keeps for ``key``, or ``compute()``'s, made read-only and kept
    (:data:`WEIGHTS_MEMO` targets at most)."""
    hit = memo.get(key)
    if hit is not None:
        return hit
    idx, w = compute()
    idx.setflags(write=False)
    w.setflags(write=False)
    if len(memo) >= WEIGHTS_MEMO:
        memo.clear()
    memo[key] = (idx, w)
    return idx, w


class LightInterpolator:
    """Barycentric light weights over a set of light directions, on the unit disk.

    Parameters
    ----------
    lights_deg : array (N, 2)
        The (θ, φ) light directions in degrees of the slices, in one view's board frame.
    plane : str
        Where the directions are triangulated (:data:`LIGHT_PLANES`; default the paper's disk).
        :meth:`weights_xy` and :meth:`weights_many` take points of that plane.

    Notes
    -----
    With one light every target gets weight 1 on it; with two lights, or lights whose disk points
    are collinear, the target's disk point is projected orthogonally onto their line and
    interpolated linearly between its two neighbours (clamped at the ends).
    """

    def __init__(
        self, lights_deg: np.ndarray | Sequence[Sequence[float]], plane: str = "disk"
    ) -> None:
        self.lights_deg = _as_directions(lights_deg, "light directions")
        self.plane = plane
        self.points = light_points(self.lights_deg[:, 0], self.lights_deg[:, 1], plane)
        n = len(self.points)
        d = np.linalg.norm(self.points[:, None, :] - self.points[None, :, :], axis=-1)
        d[np.arange(n), np.arange(n)] = np.inf
        if n > 1 and d.min() < 1e-9:
            i, j = np.unravel_index(np.argmin(d), d.shape)
            raise ValueError(
                f"light directions {i} and {j} coincide: "
                f"{self.lights_deg[i].tolist()} and {self.lights_deg[j].tolist()}"
            )
        self._tri: Delaunay | None = None
        self._line: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._memo: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        if n >= 3:
            try:
                self._tri = Delaunay(self.points)
                hull = ConvexHull(self.points)
                self._normals = hull.equations[:, :2]
                self._offsets = hull.equations[:, 2]
            except QhullError:
                self._tri = None
        if self._tri is None and n >= 2:
            origin = self.points.mean(axis=0)
            _, _, vt = np.linalg.svd(self.points - origin)
            axis = vt[0]
            s = (self.points - origin) @ axis
            order = np.argsort(s)
            self._line = (origin, axis, s[order], order)
        if self._tri is not None:
            simplices = self._tri.simplices.astype(np.int64)
            corner = self.points[simplices[:, 0]]
            edges = np.stack(
                [self.points[simplices[:, 1]] - corner, self.points[simplices[:, 2]] - corner],
                axis=-1,
            )  # (T, 2, 2): columns are the two edge vectors
            det = np.linalg.det(edges)
            ok = np.abs(det) > 1e-14
            inv = np.zeros_like(edges)
            inv[ok] = np.linalg.inv(edges[ok])
            self._bary = (corner, inv, simplices, ok)
            inside = self._inside(np.zeros(2))
            self.center = np.zeros(2) if inside else self.points[hull.vertices].mean(axis=0)

    def __len__(self) -> int:
        return len(self.points)

    def _inside(self, xy: np.ndarray) -> bool:
        return bool(np.all(self._normals @ xy + self._offsets <= _HULL_EPS))

    def project_onto_hull(self, xy: np.ndarray) -> np.ndarray:
        """Move a disk point (2,) that lies outside the samples' convex hull radially onto it.

        Points inside the hull are returned unchanged. The ray starts at the disk centre when the
        hull holds it, else at the centroid of the hull's vertices.
        """
        xy = np.asarray(xy, dtype=np.float64)
        if self._tri is None or self._inside(xy):
            return xy
        c = self.center
        d = xy - c
        s = self._normals @ d
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(self._normals @ c + self._offsets) / s
        t = np.where(s > 0, t, np.inf)
        t_exit = float(np.clip(t.min(), 0.0, 1.0))
        return c + t_exit * d

    def weights_xy(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights for a target given as a point (2,) of the plane: (indices, weights)."""
        xy = np.asarray(xy, dtype=np.float64)
        n = len(self.points)
        if n == 1:
            return np.zeros(1, dtype=np.int64), np.ones(1)
        if self._tri is None:
            assert self._line is not None
            origin, axis, s_sorted, order = self._line
            s = float(np.clip((xy - origin) @ axis, s_sorted[0], s_sorted[-1]))
            j = int(np.clip(np.searchsorted(s_sorted, s, side="right"), 1, n - 1))
            a, b = j - 1, j
            f = (s - s_sorted[a]) / (s_sorted[b] - s_sorted[a])
            return _merge(np.array([order[a], order[b]]), np.array([1.0 - f, f]))
        p = self.project_onto_hull(xy)
        # point location by brute force over the triangles' barycentric coordinates: a few
        # dozen triangles, so one vectorised pass beats qhull's walk (and its ~30 ms first call)
        corner, inv, simplices, ok = self._bary
        b12 = np.einsum("kij,kj->ki", inv, p - corner)
        bary_all = np.column_stack([1.0 - b12.sum(axis=1), b12])
        simplex = int(np.argmax(np.where(ok, bary_all.min(axis=1), -np.inf)))
        bary = bary_all[simplex]
        # rounding leaves ~1e-17 on vertices that carry nothing: snap them to 0 so the slice
        # that is measured at the target's direction is reproduced by itself
        bary = np.where(bary < 1e-12, 0.0, bary)
        bary /= bary.sum()
        return _merge(simplices[simplex], bary)

    def weights_many(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`weights_xy` for many points (M, 2) at once (renders: one per pixel).

        Returns
        -------
        indices : int array (M, 3)
            Rows of ``lights_deg`` (a vertex repeated, weight 0, where fewer than 3 carry any).
        weights : float64 array (M, 3)
            Non-negative, each row summing to 1; the same as :meth:`weights_xy` gives.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        m = len(xy)
        if self._tri is None:
            idx = np.zeros((m, 3), dtype=np.int64)
            w = np.zeros((m, 3))
            for k, p in enumerate(xy):
                i, wk = self.weights_xy(p)
                idx[k, : len(i)], w[k, : len(i)] = i, wk
                idx[k, len(i) :] = i[0]
            return idx, w
        # radial projection onto the hull of the points outside it (see project_onto_hull)
        side = xy @ self._normals.T + self._offsets  # (M, F)
        out = np.any(side > _HULL_EPS, axis=1)
        p = xy.copy()
        if np.any(out):
            c = self.center
            d = xy[out] - c
            s = d @ self._normals.T
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -(self._normals @ c + self._offsets)[None, :] / s
            t = np.where(s > 0, t, np.inf)
            p[out] = c + np.clip(t.min(axis=1), 0.0, 1.0)[:, None] * d
        corner, inv, simplices, ok = self._bary
        # point location: the triangle whose smallest barycentric coordinate is largest (the
        # one holding the point; the nearest one for a point a rounding error outside)
        simplex = self._tri.find_simplex(p)
        lost = simplex < 0
        if np.any(lost):
            b12 = np.einsum("kij,mkj->mki", inv, p[lost, None, :] - corner[None])
            worst = np.minimum(1.0 - b12.sum(axis=2), b12.min(axis=2))
            simplex[lost] = np.argmax(np.where(ok[None], worst, -np.inf), axis=1)
        b12 = np.einsum("mij,mj->mi", inv[simplex], p - corner[simplex])
        bary = np.column_stack([1.0 - b12.sum(axis=1), b12])
        bary = np.where(bary < 1e-12, 0.0, bary)
        bary /= bary.sum(axis=1, keepdims=True)
        return simplices[simplex], bary

    def weights(self, theta_deg: float, phi_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Weights for a target light direction (θ, φ) in degrees: (indices, weights).

        Returns
        -------
        indices : int array (k,), k ≤ 3
            Rows of ``lights_deg``.
        weights : float64 array (k,)
            Non-negative, summing to 1.
        """
        # kept (read-only): every target view of a light asks each of its views for the same
        # light's weights again
        return _kept(
            self._memo,
            (float(theta_deg), float(phi_deg)),
            partial(self._weights, theta_deg, phi_deg),
        )

    def _weights(self, theta_deg: float, phi_deg: float) -> tuple[np.ndarray, np.ndarray]:
        _check_target(theta_deg, phi_deg)
        return self.weights_xy(light_points(theta_deg, phi_deg, self.plane))

    def dense(self, theta_deg: float, phi_deg: float) -> np.ndarray:
        """The weights as a dense (N,) vector over all lights."""
        idx, w = self.weights(theta_deg, phi_deg)
        out = np.zeros(len(self.points))
        out[idx] = w
        return out


@dataclass(frozen=True)
class Ring:
    """One ring of views of similar θ, as a closed polyline ordered by φ.

    Attributes
    ----------
    members : int array (k,)
        Rows of the view set, ordered by φ.
    theta_deg, phi_deg : float arrays (k,)
        Their directions in degrees, φ in [0, 360) increasing.
    """

    members: np.ndarray
    theta_deg: np.ndarray
    phi_deg: np.ndarray

    @property
    def mean_theta_deg(self) -> float:
        return float(self.theta_deg.mean())

    @cached_property
    def _spline(self) -> CubicSpline | None:
        # the periodic cubic spline through the unit vectors of the members: its value at φ is
        # the members' weights (the spline is linear in the values it passes through)
        k = len(self.members)
        if k < 3:
            return None
        knots = np.concatenate([self.phi_deg, [self.phi_deg[0] + 360.0]])
        unit = np.eye(k)
        return CubicSpline(knots, np.concatenate([unit, unit[:1]]), bc_type="periodic")

    def spline_at(self, phi_deg: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Like :meth:`at`, the weights of a periodic cubic spline in φ through every member
        (:data:`ALONG_RING`; linear on a ring of fewer than 3): (members, weights, θ_ring)."""
        spline = self._spline
        if spline is None:
            return self.at(phi_deg)
        phi = float(phi_deg) % 360.0
        if phi < self.phi_deg[0]:
            phi += 360.0
        # the piece that holds φ, by Horner's rule (scipy's evaluation costs ten times more)
        i = min(max(int(np.searchsorted(spline.x, phi, side="right")) - 1, 0), len(spline.x) - 2)
        dx = phi - spline.x[i]
        c = spline.c[:, i]
        w = ((c[0] * dx + c[1]) * dx + c[2]) * dx + c[3]
        w /= w.sum()  # 1 up to rounding: the spline reproduces constants
        theta = self.theta_deg
        # a ring of one θ keeps it exactly (a rounding above it would reach the next ring)
        ring_theta = float(theta[0]) if np.ptp(theta) == 0.0 else float(w @ theta)
        return self.members.copy(), w, ring_theta

    def at(self, phi_deg: float) -> tuple[np.ndarray, np.ndarray, float]:
        """Weights along the ring at φ and the ring's θ there: (members, weights, θ_ring)."""
        k = len(self.members)
        if k == 1:
            return self.members.copy(), np.ones(1), float(self.theta_deg[0])
        phi = float(phi_deg) % 360.0
        j = int(np.searchsorted(self.phi_deg, phi, side="right"))
        a, b = (j - 1) % k, j % k
        span = (self.phi_deg[b] - self.phi_deg[a]) % 360.0
        if span == 0.0:  # only when k == 1, handled above
            span = 360.0
        f = ((phi - self.phi_deg[a]) % 360.0) / span
        f = min(max(f, 0.0), 1.0)
        theta = (1.0 - f) * self.theta_deg[a] + f * self.theta_deg[b]
        return np.array([self.members[a], self.members[b]]), np.array([1.0 - f, f]), float(theta)


def group_rings(views_deg: np.ndarray, ring_gap_deg: float = 7.5) -> list[Ring]:
    """Group view directions into rings of similar θ, innermost first.

    Views sorted by θ start a new ring wherever θ jumps by more than ``ring_gap_deg``.

    Raises
    ------
    ValueError
        If two views of one ring share a φ (within 0.01°) and are not the only member.
    """
    views = _as_directions(views_deg, "view directions")
    order = np.argsort(views[:, 0], kind="stable")
    groups: list[list[int]] = [[int(order[0])]]
    for prev, cur in zip(order[:-1], order[1:], strict=True):
        if views[cur, 0] - views[prev, 0] > ring_gap_deg:
            groups.append([])
        groups[-1].append(int(cur))
    rings = []
    for g in groups:
        members = np.asarray(g, dtype=np.int64)
        phi = views[members, 1] % 360.0
        if len(members) > 1:
            o = np.argsort(phi, kind="stable")
            members, phi = members[o], phi[o]
            gaps = np.diff(np.concatenate([phi, [phi[0] + 360.0]]))
            if gaps.min() < 0.01:
                i = int(np.argmin(gaps))
                raise ValueError(
                    f"views {members[i]} and {members[(i + 1) % len(members)]} have the same φ "
                    f"({phi[i]:g}°) in the ring near θ={views[members, 0].mean():.1f}°"
                )
        rings.append(Ring(members, views[members, 0].copy(), phi))
    return rings


def _faded(
    spline: tuple[np.ndarray, np.ndarray, float],
    linear: tuple[np.ndarray, np.ndarray, float],
    fade: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """``fade`` of a ring's spline weights plus ``1 - fade`` of its linear ones (and θ_ring)."""
    if fade >= 1.0:
        return spline
    if fade <= 0.0:
        return linear
    members, ws, ts = spline
    wl = np.zeros(len(members))
    for m, w in zip(linear[0].tolist(), linear[1].tolist(), strict=True):
        wl[int(np.flatnonzero(members == m)[0])] += w
    return members, fade * ws + (1.0 - fade) * wl, fade * ts + (1.0 - fade) * linear[2]


class ViewInterpolator:
    """Bilinear view weights over rings of similar θ, with linear extrapolation past the last ring.

    Parameters
    ----------
    views_deg : array (M, 2)
        The (θ, φ) view directions in degrees.
    ring_gap_deg : float
        A jump in sorted θ larger than this starts a new ring.
    """

    def __init__(
        self, views_deg: np.ndarray | Sequence[Sequence[float]], ring_gap_deg: float = 7.5
    ) -> None:
        self.views_deg = _as_directions(views_deg, "view directions")
        self.rings = group_rings(self.views_deg, ring_gap_deg)
        # kept (read-only): a BTF asks for each of its views' weights once a light
        self._memo: dict[tuple[float, float, str, str], tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.views_deg)

    def weights(
        self, theta_deg: float, phi_deg: float, past_rim: str = "theta", along: str = "linear"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Weights for a target view direction (θ, φ) in degrees: (indices, weights).

        Parameters
        ----------
        theta_deg, phi_deg : float
            The target view direction, degrees.
        past_rim : str
            How the weights extrapolate past the outermost ring (:data:`PAST_RIM`).
        along : str
            How the weights interpolate along a ring (:data:`ALONG_RING`).

        Returns
        -------
        indices : int array (k,)
            Rows of ``views_deg`` (k ≤ 4 with ``along="linear"``; with ``"spline"`` up to
            the members of two rings).
        weights : float64 array (k,)
            Summing to 1; negative ones past the outermost ring and, with ``"spline"``, along
            a ring.

        Both arrays are read-only: a target's weights are computed once and kept
        (:data:`WEIGHTS_MEMO` targets at most).
        """
        key = (float(theta_deg), float(phi_deg), past_rim, along)
        return _kept(self._memo, key, partial(self._weights, theta_deg, phi_deg, past_rim, along))

    def _weights(
        self, theta_deg: float, phi_deg: float, past_rim: str, along: str
    ) -> tuple[np.ndarray, np.ndarray]:
        _check_target(theta_deg, phi_deg)
        if past_rim not in PAST_RIM:
            raise ValueError(f"unknown extrapolation {past_rim!r} (known: {', '.join(PAST_RIM)})")
        if along not in ALONG_RING:
            raise ValueError(f"unknown interpolation {along!r} (known: {', '.join(ALONG_RING)})")
        at = [r.at(phi_deg) for r in self.rings]
        linear = at
        if along == "spline":
            at = [r.spline_at(phi_deg) for r in self.rings]
        if len(at) == 1:
            return _merge(at[0][0], at[0][1])
        thetas = [a[2] for a in at]
        if theta_deg <= thetas[0]:
            return _merge(at[0][0], at[0][1])
        r = next((k for k in range(1, len(at)) if theta_deg <= thetas[k]), len(at) - 1)
        (ia, wa, ta), (ib, wb, tb) = at[r - 1], at[r]
        past = theta_deg > tb
        if past and along == "spline":
            # fade the spline into the linear weights, continuous at the ring and at the end
            fade = 1.0 - (theta_deg - tb) / (SPLINE_FADE * (tb - ta))
            (ia, wa, ta), (ib, wb, tb) = (
                _faded(at[k], linear[k], min(max(fade, 0.0), 1.0)) for k in (r - 1, r)
            )
        if past and past_rim == "stereographic":
            ra, rb, rt = (np.tan(np.radians(x) / 2.0) ** 2 for x in (ta, tb, theta_deg))
            t = (rt - ra) / (rb - ra)
        else:
            t = (theta_deg - ta) / (tb - ta)
        return _merge(np.concatenate([ia, ib]), np.concatenate([(1.0 - t) * wa, t * wb]))

    def rim_theta_deg(self, phi_deg: float) -> float:
        """θ (degrees) of the outermost ring of views at azimuth φ (along its polyline, as
        :meth:`weights` takes it): targets above it are extrapolated."""
        return float(self.rings[-1].at(phi_deg)[2])

    def dense(
        self, theta_deg: float, phi_deg: float, past_rim: str = "theta", along: str = "linear"
    ) -> np.ndarray:
        """The weights as a dense (M,) vector over all views."""
        idx, w = self.weights(theta_deg, phi_deg, past_rim, along)
        out = np.zeros(len(self.views_deg))
        out[idx] = w
        return out


class TwoLevelInterpolator:
    """View weights, then per neighbouring view the light weights among its own slices.

    Parameters
    ----------
    views_deg : array (M, 2)
        One (θ, φ) per view, degrees.
    lights_per_view : sequence of M arrays (n_v, 2)
        The light directions of each view's slices, degrees, in that view's board frame.
    ring_gap_deg : float
        See :class:`ViewInterpolator`.
    light_plane : str
        Where each view's lights are triangulated (:data:`LIGHT_PLANES`; default the paper's
        disk).
    """

    def __init__(
        self,
        views_deg: np.ndarray | Sequence[Sequence[float]],
        lights_per_view: Sequence[np.ndarray | Sequence[Sequence[float]]],
        ring_gap_deg: float = 7.5,
        light_plane: str = "disk",
    ) -> None:
        self.view = ViewInterpolator(views_deg, ring_gap_deg)
        if len(lights_per_view) != len(self.view):
            raise ValueError(f"{len(lights_per_view)} light sets given for {len(self.view)} views")
        self.lights = [LightInterpolator(lv, light_plane) for lv in lights_per_view]

    def weights(
        self,
        light: tuple[float, float],
        view: tuple[float, float],
        past_rim: str = "theta",
        along: str = "linear",
    ) -> list[tuple[int, int, float]]:
        """Weights for a target (light, view) pair, both (θ, φ) in degrees (``past_rim``: how
        the view weights extrapolate past the outermost ring, :data:`PAST_RIM`; ``along``: how
        they interpolate along a ring, :data:`ALONG_RING`).

        Returns
        -------
        list of (view index, light index within that view, weight)
            The weights sum to 1 (up to rounding); negative ones only past the outermost ring.
        """
        out: list[tuple[int, int, float]] = []
        vidx, vw = self.view.weights(*view, past_rim=past_rim, along=along)
        for v, wv in zip(vidx.tolist(), vw.tolist(), strict=True):
            lidx, lw = self.lights[v].weights(*light)
            out.extend((v, li, wv * wl) for li, wl in zip(lidx.tolist(), lw.tolist(), strict=True))
        return out
