"""Interpolation weights over measured light and view directions (Section 3.2 of the paper).

Three kinds of weights, each a short list of (index, weight) pairs that sum to 1:

* **Light weights** (:class:`LightInterpolator`): the light directions of a set of slices are
  projected onto the unit disk, triangulated (Delaunay, :mod:`scipy.spatial`), and a target
  direction gets the barycentric weights of the triangle that holds it. A target outside the
  convex hull of the samples is first moved radially onto the hull (from the disk centre when the
  hull holds it, else from the samples' centroid), so its weights are those of the nearest border
  point along that ray. All light weights are non-negative.
* **View weights** (:class:`ViewInterpolator`): view directions are grouped into rings of similar
  θ (the top view is a ring of one); each ring is a closed polyline ordered by φ. A target gets
  linear weights in φ along each of the two rings around its θ, and linear weights across the two
  rings in θ (bilinear). The ring's θ at the target's φ is interpolated along the polyline too, so a
  view is reproduced exactly at its own direction even when the members of a ring do not share one
  θ (real captures). Beyond the outermost ring the weights extrapolate linearly from the two
  outermost rings (negative weights that still sum to 1), as the paper does past 60°; inside the
  innermost ring they are clamped to that ring. The extrapolation is linear in θ (the paper's,
  ``past_rim="theta"``) or in the squared stereographic radius tan²(θ/2)
  (``past_rim="stereographic"``, what ``ours`` uses): see :data:`PAST_RIM`.
* **Two-level weights** (:class:`TwoLevelInterpolator`): view weights first, then for each
  neighbouring view the light weights among that view's own slices (views need not share light
  directions).

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 3.2.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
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


class LightInterpolator:
    """Barycentric light weights over a set of light directions, on the unit disk.

    Parameters
    ----------
    lights_deg : array (N, 2)
        The (θ, φ) light directions in degrees of the slices, in one view's board frame.

    Notes
    -----
    With one light every target gets weight 1 on it; with two lights, or lights whose disk points
    are collinear, the target's disk point is projected orthogonally onto their line and
    interpolated linearly between its two neighbours (clamped at the ends).
    """

    def __init__(self, lights_deg: np.ndarray | Sequence[Sequence[float]]) -> None:
        self.lights_deg = _as_directions(lights_deg, "light directions")
        self.points = to_disk(self.lights_deg[:, 0], self.lights_deg[:, 1])
        n = len(self.points)
        d = np.linalg.norm(self.points[:, None, :] - self.points[None, :, :], axis=-1)
        d[np.arange(n), np.arange(n)] = np.inf
        if n > 1 and d.min() < 1e-9:
            i, j = np.unravel_index(np.argmin(d), d.shape)
            raise ValueError(
                f"light directions {i} and {j} coincide on the unit disk: "
                f"{self.lights_deg[i].tolist()} and {self.lights_deg[j].tolist()}"
            )
        self._tri: Delaunay | None = None
        self._line: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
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
        """Weights for a target given as a unit-disk point (2,): (indices, weights)."""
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
        """:meth:`weights_xy` for many disk points (M, 2) at once (renders: one per pixel).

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
        _check_target(theta_deg, phi_deg)
        return self.weights_xy(to_disk(theta_deg, phi_deg))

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

    def __len__(self) -> int:
        return len(self.views_deg)

    def weights(
        self, theta_deg: float, phi_deg: float, past_rim: str = "theta"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Weights for a target view direction (θ, φ) in degrees: (indices, weights).

        Parameters
        ----------
        theta_deg, phi_deg : float
            The target view direction, degrees.
        past_rim : str
            How the weights extrapolate past the outermost ring (:data:`PAST_RIM`).

        Returns
        -------
        indices : int array (k,), k ≤ 4
            Rows of ``views_deg``.
        weights : float64 array (k,)
            Summing to 1; negative ones only past the outermost ring.
        """
        _check_target(theta_deg, phi_deg)
        if past_rim not in PAST_RIM:
            raise ValueError(f"unknown extrapolation {past_rim!r} (known: {', '.join(PAST_RIM)})")
        at = [r.at(phi_deg) for r in self.rings]
        if len(at) == 1:
            return _merge(at[0][0], at[0][1])
        thetas = [a[2] for a in at]
        if theta_deg <= thetas[0]:
            return _merge(at[0][0], at[0][1])
        r = next((k for k in range(1, len(at)) if theta_deg <= thetas[k]), len(at) - 1)
        (ia, wa, ta), (ib, wb, tb) = at[r - 1], at[r]
        if theta_deg > tb and past_rim == "stereographic":
            ra, rb, rt = (np.tan(np.radians(x) / 2.0) ** 2 for x in (ta, tb, theta_deg))
            t = (rt - ra) / (rb - ra)
        else:
            t = (theta_deg - ta) / (tb - ta)
        return _merge(np.concatenate([ia, ib]), np.concatenate([(1.0 - t) * wa, t * wb]))

    def dense(self, theta_deg: float, phi_deg: float, past_rim: str = "theta") -> np.ndarray:
        """The weights as a dense (M,) vector over all views."""
        idx, w = self.weights(theta_deg, phi_deg, past_rim)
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
    """

    def __init__(
        self,
        views_deg: np.ndarray | Sequence[Sequence[float]],
        lights_per_view: Sequence[np.ndarray | Sequence[Sequence[float]]],
        ring_gap_deg: float = 7.5,
    ) -> None:
        self.view = ViewInterpolator(views_deg, ring_gap_deg)
        if len(lights_per_view) != len(self.view):
            raise ValueError(f"{len(lights_per_view)} light sets given for {len(self.view)} views")
        self.lights = [LightInterpolator(lv) for lv in lights_per_view]

    def weights(
        self, light: tuple[float, float], view: tuple[float, float], past_rim: str = "theta"
    ) -> list[tuple[int, int, float]]:
        """Weights for a target (light, view) pair, both (θ, φ) in degrees (``past_rim``: how
        the view weights extrapolate past the outermost ring, :data:`PAST_RIM`).

        Returns
        -------
        list of (view index, light index within that view, weight)
            The weights sum to 1 (up to rounding); negative ones only past the outermost ring.
        """
        out: list[tuple[int, int, float]] = []
        vidx, vw = self.view.weights(*view, past_rim=past_rim)
        for v, wv in zip(vidx.tolist(), vw.tolist(), strict=True):
            lidx, lw = self.lights[v].weights(*light)
            out.extend((v, li, wv * wl) for li, wl in zip(lidx.tolist(), lw.tolist(), strict=True))
        return out
