"""Board poses from the four clicked corners and the board's known size.

The clicks are checked first (a quad that is not convex, or clicked clockwise as seen by the
camera, is reported and not used), then refined to subpixel on the board's outline: each side's
edge is searched along its normal at many points between the corners, in a window that stays
inside the board's own quad (a neighbouring board's edge a few pixels beyond a gap cannot pull
it), the line most profiles agree on is fitted, and adjacent lines intersected (a corner on a
textured material has no clean saddle for a corner detector, but the board's four sides are
long straight edges). The line is placed last by each profile's own half-height crossing
(the material's texture inside the board cannot shift it as it shifts a steepest slope), and
is believed as far as that and the steepest slope agree. A side that too few profiles support
keeps its clicked corners; every corner carries its covariance, which
:mod:`processing.acquire.target_fit` weighs.

A board posed alone: from the four refined corners, undistorted with the calibration, by
``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE`` (the planar solver; both of its solutions are
scored) and a Levenberg-Marquardt refinement. A pose whose board faces away from the camera is
reported, not used.

Conventions (docs/design.md): corners 0, 1, 2, 3 counter-clockwise as seen by the camera, starting
at the board's marked corner; board frame x from corner 0 to corner 1, y from corner 0 to corner 3,
z = x × y the outward normal; origin at the board's centre; millimetres.

References
----------
T. Collins, A. Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014.
Ngan & Durand, EGSR 2006, Section 2.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from processing.core.errors import InputError


@dataclass
class BoardPose:
    """A board's pose in the camera frame (OpenCV: x right, y down, z forward), millimetres.

    Attributes
    ----------
    R : (3, 3) float64
        Board-to-camera rotation: camera = R @ board + t.
    t : (3,) float64
        The board's centre in camera coordinates, mm.
    corners_px : (4, 2) float64
        The corners used (refined when an image was given), pixels.
    rms_px : float
        RMS reprojection error of the four corners, pixels.
    ok : bool
        False when a problem below makes the pose unusable.
    problems : list of str
        Why not ok (empty when ok).
    notes : list of str
        Things worth knowing that do not stop the pose (e.g. a refinement that was not applied).
    """

    R: np.ndarray
    t: np.ndarray
    corners_px: np.ndarray
    rms_px: float
    ok: bool
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def normal(self) -> np.ndarray:
        """The board's outward normal (its +z) in camera coordinates, unit (3,)."""
        return self.R[:, 2].copy()

    @property
    def center(self) -> np.ndarray:
        return self.t.copy()

    def to_dict(self) -> dict[str, Any]:
        return {
            "R": self.R.tolist(),
            "t_mm": self.t.tolist(),
            "corners_px": self.corners_px.tolist(),
            "rms_px": float(self.rms_px),
            "ok": bool(self.ok),
            "problems": list(self.problems),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoardPose:
        return cls(
            R=np.asarray(d["R"], np.float64),
            t=np.asarray(d["t_mm"], np.float64),
            corners_px=np.asarray(d["corners_px"], np.float64),
            rms_px=float(d["rms_px"]),
            ok=bool(d["ok"]),
            problems=list(d.get("problems", [])),
            notes=list(d.get("notes", [])),
        )


def board_corners_3d(size_mm: tuple[float, float] | np.ndarray) -> np.ndarray:
    """The four corners of a board of size (w, h) mm in its own frame, shape (4, 3)."""
    w, h = (float(v) for v in size_mm)
    if not (w > 0 and h > 0):
        raise ValueError(f"board size must be positive, got {size_mm}")
    return np.array(
        [[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]],
        dtype=np.float64,
    )


def signed_area_px(corners_px: np.ndarray) -> float:
    """Shoelace area of a polygon in image coordinates (y down), pixels².

    Negative for corners counter-clockwise as the camera sees them (the docs/design.md order).
    """
    p = np.asarray(corners_px, np.float64)
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def check_quad(corners_px: np.ndarray) -> list[str]:
    """Problems with four clicked corners, in words (empty: fine).

    Reports corners that coincide, a quad that is not convex (or crosses itself: corners clicked
    out of order) and corners clicked clockwise as seen by the camera.
    """
    p = np.asarray(corners_px, np.float64)
    if p.shape != (4, 2) or not np.all(np.isfinite(p)):
        return [f"expected 4 finite corners (x, y), got shape {p.shape}"]
    problems = []
    side = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    if np.min(side) < 2.0:
        return [f"two corners coincide (sides {np.round(side, 1).tolist()} px)"]
    e = np.roll(p, -1, axis=0) - p
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if not (np.all(cross > 0) or np.all(cross < 0)):
        problems.append("the quad is not convex (or crosses itself): corners clicked out of order?")
    elif signed_area_px(p) > 0:
        problems.append(
            "corners are clockwise as seen by the camera; click 0, 1, 2, 3 counter-clockwise"
            " starting at the marked corner"
        )
    return problems


def gray_float32(image: np.ndarray) -> np.ndarray:
    """The mean of a photo's RGB channels (H, W) float32; a 2-D image is returned as is.

    Linear, where a blurred edge's half-height crossing is the edge itself."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[:, :, :3].astype(np.float32).mean(axis=2)
    return np.ascontiguousarray(img, dtype=np.float32)


class EdgeImages:
    """Photos prepared once for :func:`refine_quad` (luma, lightly smoothed), to refine many
    quads on the same photos without converting them again."""

    def __init__(self, images: np.ndarray | Sequence[np.ndarray]) -> None:
        ims = [images] if isinstance(images, np.ndarray) else list(images)
        self.grays = [cv2.GaussianBlur(gray_float32(im), (0, 0), 0.7) for im in ims]


SIDE_STEP_PX = 0.25  # sampling step across a side
SIDE_OUT_PX = 4.0  # the edge is looked for this far outside the clicked side ...
SIDE_IN_PX = 4.0  # ... and this far inside it
SECOND_OUT_PX = 1.5  # the second search, about the line found: outside ...
SECOND_IN_PX = 0.75  # ... and inside, where the texture right inside the edge cannot reach
CROSS_OUT_PX = 1.5  # the third search, about the line found: the floor outside it ...
CROSS_LEVEL_PX = (1.0, 1.5)  # ... and the board's own level, this far inside it
CROSS_STEP_PX = 0.125  # sampling step across the side in the third search
CROSS_REACH_PX = 1.0  # ... which looks for the edge this far either side of the line found
CROSS_AGREE_PX = 0.75  # farther from the steepest-slope line at an end: that line is kept
CROSS_MAX_FLOOR = 0.4  # a floor not this far below the board's level: no gap, not used
CROSS_MIN_STEP = 0.3  # a profile whose step is fainter than this share of the side's: not used
SIDE_SEGMENT_PX = 12.0  # a side is cut into segments about this long, whose profiles average
MIN_SIDE_SUPPORT = 0.35  # a side whose line fewer profiles agree on keeps its clicked corners
MIN_SIDE_CONTRAST = 0.35  # a side's step this much fainter than its board's clearest: no edge
MAX_CORNER_MOVE_PX = 6.0  # a refined corner farther than this from its click is not trusted
CLICK_SIGMA_PX = 0.6  # a careful click: uniform within about ±1 px
EDGE_SIGMA_FLOOR_PX = 0.05  # below this, a line's formal error is not believed (blur, JPEG)
EDGE_BIAS_PX = 0.15  # what the material's texture at a board's edge can shift a stretch of it
EDGE_BIAS_FLOOR_PX = 0.12  # ... at least, where the crossings along a side scatter less


@dataclass
class QuadRefinement:
    """Four board corners refined on the board's outline, and how well each is supported.

    Attributes
    ----------
    corners_px : (4, 2) float64
        Refined corners; a corner keeps its click where a side through it is not supported.
    cov_px2 : (4, 2, 2) float64
        Covariance of each corner, pixels²: from its two edge lines' fits when refined, the
        click's (``CLICK_SIGMA_PX`` per axis) when kept.
    support : (4,) float64
        Per side (corner j → j+1), the fraction of its profiles whose edge lies on its line.
    refined : (4,) bool
        Which corners were moved off their click.
    notes : list of str
    """

    corners_px: np.ndarray
    cov_px2: np.ndarray
    support: np.ndarray
    refined: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def sigma_px(self) -> np.ndarray:
        """Per corner, the RMS of its covariance's two axes, pixels (4,)."""
        return np.sqrt(0.5 * np.trace(self.cov_px2, axis1=1, axis2=2))


@dataclass
class _SideLine:
    n: np.ndarray  # unit normal (2,), pointing into the board
    c: float  # the line n·x = c
    m: np.ndarray  # a point on it: the inliers' centroid
    var_c: float  # variance of c at m, px²
    var_slope: float  # variance of the line's angle, rad²
    support: float
    contrast: float  # the step across the side, relative to the level there


def _side_line(
    grays: list[np.ndarray],
    a: np.ndarray,
    b: np.ndarray,
    inside: np.ndarray,
    out_px: float,
    in_px: float,
) -> _SideLine | None:
    """The board's edge along side a→b, searched only inside the board's own quad.

    The side is cut into segments; in each, the profiles across it (from ``out_px`` outside
    the clicked side to ``in_px`` inside) are averaged along the side and over the photos, so
    the material's texture averages out and the board's edge remains as one clean step. The
    edge is the steepest rise from the darkest point of the window into the board (or fall
    from the brightest, for a board darker than its surround): a neighbouring board beyond the
    gap lies outside the window or on the far side of the gap's minimum, and cannot pull it.
    The segments' edge points make the line (least squares; a segment far off it is dropped).
    """
    d = b - a
    length = float(np.linalg.norm(d))
    u = d / length
    n_in = np.array([-u[1], u[0]])
    if np.dot(inside - a, n_in) < 0:
        n_in = -n_in
    n_seg = int(np.clip(length / SIDE_SEGMENT_PX, 4, 24))
    per = max(4, int(round(0.8 * length / n_seg)))
    ts = np.linspace(0.1, 0.9, n_seg * per)  # clear of the corners, where two edges meet
    offs = np.arange(-out_px, in_px + 1e-9, SIDE_STEP_PX)
    base = a[None, :] + ts[:, None] * d[None, :]
    xy = base[:, None, :] + offs[None, :, None] * n_in[None, None, :]
    mx, my = xy[..., 0].astype(np.float32), xy[..., 1].astype(np.float32)
    mean = np.zeros((n_seg, len(offs)))
    contrast = 0.0
    for g in grays:
        prof = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        seg = prof.reshape(n_seg, per, len(offs)).mean(axis=1).astype(np.float64)
        span = seg.max(axis=1, keepdims=True) - seg.min(axis=1, keepdims=True)
        mean += (seg - seg.min(axis=1, keepdims=True)) / np.maximum(span, 1e-9)
        level = float(np.median(np.abs(seg)))
        contrast += float(np.median(span)) / max(level, 1e-9) / len(grays)
    mean /= len(grays)
    grad = np.gradient(mean, SIDE_STEP_PX, axis=1)
    pts, wts = [], []
    for k in range(n_seg):
        pr, gr = mean[k], grad[k]
        board = pr[-3:].mean()
        if board - pr.min() >= pr.max() - board:
            start, sgn = int(np.argmin(pr)), 1.0  # a board brighter than what lies beyond
        else:
            start, sgn = int(np.argmax(pr)), -1.0
        g = sgn * gr[start:]
        if len(g) < 3:
            continue
        i = int(np.argmax(g))
        if not 0 < i < len(g) - 1 or g[i] <= 0:
            continue
        gm, g0, gp = g[i - 1], g[i], g[i + 1]
        den = gm - 2 * g0 + gp
        frac = 0.5 * (gm - gp) / den if abs(den) > 1e-12 else 0.0
        off = offs[start + i] + SIDE_STEP_PX * float(np.clip(frac, -0.5, 0.5))
        t_mid = ts[k * per : (k + 1) * per].mean()
        pts.append(a + t_mid * d + off * n_in)
        wts.append(float(g0))  # the step's steepness, of the normalised profile
    if len(pts) < 3:
        return None
    P, W = np.array(pts), np.array(wts)
    fit = _robust_line(
        P, W, W > 0.25 * np.median(W), n_in,
        rounds=3, min_points=3, scale_floor_px=0.05, k_sigma=3.0, cut_floor_px=0.3,
    )  # fmt: skip
    if fit is None:
        return None
    m, nn, n, sig, along = fit
    # The texture right at the edge biases whole stretches of it alike, more than the
    # segments' scatter says: each end of the line is taken as uncertain by EDGE_BIAS_PX.
    return _uncertain_line(m, nn, n, sig, along, EDGE_BIAS_PX, n / n_seg, contrast)


def _robust_line(
    P: np.ndarray,
    W: np.ndarray,
    usable: np.ndarray,
    n_in: np.ndarray,
    *,
    rounds: int,
    min_points: int,
    scale_floor_px: float,
    k_sigma: float,
    cut_floor_px: float,
) -> tuple[np.ndarray, np.ndarray, int, float, np.ndarray] | None:
    """A line through edge points ``P`` (N, 2) weighted by ``W``, fitted ``rounds`` times to
    the ``usable`` points within ``k_sigma`` robust scales (no less than ``cut_floor_px``) of
    the last line; None when fewer than ``min_points`` remain.

    Returns the centroid, the normal (turned as ``n_in``), the points used, their scatter
    about the line (no less than EDGE_SIGMA_FLOOR_PX) and their positions along it.
    """
    good = usable
    nn, m = n_in, P[good].mean(axis=0)
    for _ in range(rounds):
        if good.sum() < min_points:
            return None
        p, w = P[good], W[good]
        m = (w[:, None] * p).sum(0) / w.sum()
        cov = ((p - m) * w[:, None]).T @ (p - m) / w.sum()
        nn = np.linalg.eigh(cov)[1][:, 0]
        if nn @ n_in < 0:
            nn = -nn
        r = np.abs((P - m) @ nn)
        sc = max(1.4826 * float(np.median(r[good])), scale_floor_px)
        good = usable & (r < max(k_sigma * sc, cut_floor_px))
    p = P[good]
    res = (p - m) @ nn
    n = len(p)
    sig = max(float(np.sqrt(np.sum(res**2) / max(n - 2, 1))), EDGE_SIGMA_FLOOR_PX)
    return m, nn, n, sig, (p - m) @ np.array([nn[1], -nn[0]])


def _uncertain_line(
    m: np.ndarray,
    nn: np.ndarray,
    n: int,
    sig: float,
    along: np.ndarray,
    bias_px: float,
    support: float,
    contrast: float,
) -> _SideLine:
    """The side line of a fit, each end taken as uncertain by ``bias_px`` besides the scatter."""
    var_c = sig**2 / n + 0.5 * bias_px**2
    var_slope = sig**2 / max(float(np.sum((along - along.mean()) ** 2)), 1e-12)
    var_slope += 2 * bias_px**2 / max(float(np.ptp(along)), 1.0) ** 2
    return _SideLine(nn, float(nn @ m), m, var_c, var_slope, support, contrast)


def _side_line_crossing(
    grays: list[np.ndarray], a: np.ndarray, b: np.ndarray, inside: np.ndarray
) -> _SideLine | None:
    """The board's edge along side a→b, from every profile's own half-height crossing.

    The last, fine search, about a line already found (a→b lies on it). A board's edge in
    the photo is a step from what lies beyond (a dark gap, or the next board) to the board's
    first texels; the material's texture makes a steepest-slope locator follow the stitches
    inside (an error of a few tenths of a pixel that runs along the side, and tilts a line
    fitted over it). Here each profile across the side (one a pixel along it) is cut where it
    crosses half-way from its own floor (the lowest point within ``CROSS_OUT_PX`` outside the
    place tried) to its own level (the mean ``CROSS_LEVEL_PX`` inside it): the texture deeper
    in never enters, each profile's step is measured against its own texels, not an
    average's, and both are taken from the place tried, so the answer does not depend on
    where the window was put. Profiles with a faint step, or with no gap's floor beyond them
    (``CROSS_MAX_FLOOR``), are not used; the line is a robust weighted fit through the
    crossings, and each of its ends is taken as uncertain by their scatter.
    """
    d = b - a
    length = float(np.linalg.norm(d))
    if length < 16.0:
        return None
    u = d / length
    n_in = np.array([-u[1], u[0]])
    if np.dot(inside - a, n_in) < 0:
        n_in = -n_in
    ts = np.arange(0.06 * length, 0.94 * length, 1.0)  # clear of the corners
    step_px = CROSS_STEP_PX
    n_out = int(round(CROSS_OUT_PX / step_px))
    n_lo, n_hi = (int(round(v / step_px)) for v in CROSS_LEVEL_PX)
    n_reach = int(round(CROSS_REACH_PX / step_px))
    # offs[n_out + n_reach] is the line a→b; candidates reach either side of it
    offs = step_px * np.arange(-(n_out + n_reach), n_reach + n_hi + 2)
    xy = a[None, None, :] + ts[:, None, None] * u[None, None, :] + offs[None, :, None] * n_in
    mx, my = xy[..., 0].astype(np.float32), xy[..., 1].astype(np.float32)
    deep = offs >= CROSS_REACH_PX
    prof = np.zeros((len(ts), len(offs)))
    contrast = 0.0
    for g in grays:
        p = np.asarray(
            cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), np.float64
        )
        level = max(float(np.median(p[:, deep])), 1e-9)
        prof += p / level
        span = p.max(axis=1) - p.min(axis=1)
        contrast += float(np.median(span)) / level / len(grays)
    prof /= len(grays)
    # A board brighter than what lies beyond rises into it; a darker one falls.
    inner = prof[:, deep].mean(axis=1)
    outer = prof[:, : n_out + n_reach + 1]
    sgn = np.where(inner - outer.min(axis=1) >= outer.max(axis=1) - inner, 1.0, -1.0)
    q = prof * sgn[:, None]
    # For each candidate place s of the edge: the floor is the lowest point within
    # CROSS_OUT_PX outside s, the board's level the mean CROSS_LEVEL_PX inside s, both
    # measured from s itself (from a fixed window, a misplaced window would bias them).
    cand = np.arange(n_out, n_out + 2 * n_reach + 1)
    floor = sliding_window_view(q, n_out + 1, axis=1).min(axis=2)[:, cand - n_out]
    level = sliding_window_view(q, n_hi - n_lo + 1, axis=1).mean(axis=2)[:, cand + n_lo]
    f = q[:, cand] - 0.5 * (floor + level)
    rise = (f[:, :-1] < 0) & (f[:, 1:] >= 0)
    k = np.argmax(rise, axis=1)
    rows = np.arange(len(ts))
    ok = rise.any(axis=1)
    f0, f1 = f[rows, k], f[rows, k + 1]
    frac = np.clip(f0 / np.where(np.abs(f0 - f1) > 1e-12, f0 - f1, 1.0), 0.0, 1.0)
    off = offs[cand[k]] + step_px * frac
    step = (level - floor)[rows, k]
    ok &= step > 0
    # Where no gap shows (the next board abuts, or shades the first texels), what lies
    # beyond is no floor to measure the step from: those profiles are not used.
    ok &= (sgn < 0) | (floor[rows, k] < CROSS_MAX_FLOOR * level[rows, k])
    if ok.any():
        ok &= step > CROSS_MIN_STEP * float(np.median(step[ok]))
    if ok.sum() < 8:
        return None
    P = a[None, :] + ts[:, None] * u[None, :] + off[:, None] * n_in[None, :]
    fit = _robust_line(
        P, np.maximum(step, 0.0), ok, n_in,
        rounds=4, min_points=8, scale_floor_px=0.03, k_sigma=2.5, cut_floor_px=0.0,
    )  # fmt: skip
    if fit is None:
        return None
    m, nn, n, sig, along = fit
    # The crossings' errors come from the texture, alike over a stretch of it: each end of
    # the line is taken as uncertain by their scatter (no less than EDGE_BIAS_FLOOR_PX).
    return _uncertain_line(
        m, nn, n, sig, along, max(sig, EDGE_BIAS_FLOOR_PX), n / len(ts), contrast
    )  # fmt: skip


def _lines_gap_px(l1: _SideLine, l2: _SideLine, a: np.ndarray, b: np.ndarray) -> float:
    """How far apart two lines found for one side a→b lie at its farther end, pixels."""
    return max(abs(float(p @ l1.n) - l1.c - (float(p @ l2.n) - l2.c)) for p in (a, b))


def _corner_from_lines(l1: _SideLine, l2: _SideLine) -> tuple[np.ndarray, np.ndarray] | None:
    """Intersection of two side lines and its covariance (2, 2), px²."""
    N = np.array([l1.n, l2.n])
    if abs(np.linalg.det(N)) < 0.05:
        return None
    x = np.linalg.solve(N, np.array([l1.c, l2.c]))
    # Each line's offset at x: var_c at its centroid plus the slope's lever arm to x.
    v = []
    for ln in (l1, l2):
        t = float((x - ln.m) @ np.array([ln.n[1], -ln.n[0]]))
        v.append(ln.var_c + t * t * ln.var_slope)
    Ni = np.linalg.inv(N)
    return x, Ni @ np.diag(v) @ Ni.T


def refine_quad(
    image: np.ndarray | Sequence[np.ndarray] | EdgeImages,
    corners_px: np.ndarray,
    *,
    out_px: float = SIDE_OUT_PX,
    in_px: float = SIDE_IN_PX,
    textured: bool = True,
    occluded: Sequence[bool] | np.ndarray | None = None,
) -> QuadRefinement:
    """Refine four clicked board corners on the board's outline, within the board's own quad.

    Each side's edge is searched in a narrow window about the clicked side (``out_px``
    outside, ``in_px`` inside), a second time about the line found, and, for a textured quad,
    a third time by each profile's half-height crossing (:func:`_side_line_crossing`);
    adjacent lines meet at the refined corner. A side that too few profiles agree on (support below
    ``MIN_SIDE_SUPPORT``) is not used: its corners keep their clicks, as does a corner that
    would move more than ``MAX_CORNER_MOVE_PX``.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array, a list of them, or EdgeImages
        Photos of the unmoved target (linear float, or 8/16-bit as encoded); several photos
        pool their edges (a side with no contrast in one photo has some in another).
    corners_px : (4, 2)
        Clicked corners, pixels, in the docs/design.md order.
    textured : bool
        Whether the quad holds a textured material (a board), whose texels right inside its
        edge shift a steepest slope; False for a plain one (a gray card on the cloth), where
        the steepest slope is not shifted and a crossing's floor (the darkest point of the
        cloth beyond) would be too low.
    occluded : sequence of 4 bool, optional
        Per side (corner j → j+1), whether a nearer board covers or touches it in the image
        (:func:`processing.acquire.target_fit.occluded_sides`): the edge seen there is not
        this board's, so the side is not used. A corner on it keeps its click along its other
        side, and is placed across that side by it.

    Returns
    -------
    QuadRefinement
    """
    grays = (image if isinstance(image, EdgeImages) else EdgeImages(image)).grays
    clicked = np.asarray(corners_px, np.float64).reshape(4, 2)
    center = clicked.mean(axis=0)
    hidden = [False] * 4 if occluded is None else [bool(v) for v in occluded]
    lines: list[_SideLine | None] = []
    for j in range(4):
        if hidden[j]:
            lines.append(None)
            continue
        a, b = clicked[j], clicked[(j + 1) % 4]
        ln = _side_line(grays, a, b, center, out_px, in_px)
        if ln is not None and ln.support >= MIN_SIDE_SUPPORT:
            # Once more in a tight window about the line found (its ends from the first pass).
            ta, tb = (ln.c - a @ ln.n), (ln.c - b @ ln.n)
            a2, b2 = a + ta * ln.n, b + tb * ln.n
            ln2 = _side_line(grays, a2, b2, center, SECOND_OUT_PX, SECOND_IN_PX)
            if ln2 is not None and ln2.support >= MIN_SIDE_SUPPORT:
                ln = ln2
            if textured and ln2 is not None and ln2.support >= MIN_SIDE_SUPPORT:
                # Then each profile's own crossing, about it (where it agrees).
                ta, tb = (ln.c - a @ ln.n), (ln.c - b @ ln.n)
                a3, b3 = a + ta * ln.n, b + tb * ln.n
                ln3 = _side_line_crossing(grays, a3, b3, center)
                if ln3 is not None:
                    # The two locators follow the texture differently: where they part, the
                    # side's place is that uncertain (each end by their gap). The side's
                    # support and contrast stay the steepest-slope search's.
                    gap = _lines_gap_px(ln, ln3, a3, b3)
                    length = float(np.linalg.norm(b3 - a3))
                    kept = ln3 if gap <= CROSS_AGREE_PX else ln
                    ln = replace(
                        kept, support=ln.support, contrast=ln.contrast,
                        var_c=kept.var_c + 0.5 * gap**2,
                        var_slope=kept.var_slope + 2 * gap**2 / max(length, 1.0) ** 2,
                    )  # fmt: skip
        lines.append(ln if ln is not None and ln.support >= MIN_SIDE_SUPPORT else None)
    # A side whose step is much fainter than the board's other sides' is the material's own
    # texture (the board melts into its surround there): its corners keep their clicks.
    best = max((ln.contrast for ln in lines if ln is not None), default=0.0)
    lines = [None if ln is None or ln.contrast < MIN_SIDE_CONTRAST * best else ln for ln in lines]
    support = np.array([0.0 if ln is None else ln.support for ln in lines])
    out = clicked.copy()
    cov = np.tile(np.eye(2) * CLICK_SIGMA_PX**2, (4, 1, 1))
    refined = np.zeros(4, bool)
    notes: list[str] = []
    for j in range(4):
        before, after = lines[(j - 1) % 4], lines[j]
        seen = after if hidden[(j - 1) % 4] else before
        if hidden[(j - 1) % 4] != hidden[j] and seen is not None:
            # One side under a nearer board, the other seen: the corner lies on the seen
            # side's line, and along it, where the click says (as uncertain as a click).
            x = clicked[j] - (float(clicked[j] @ seen.n) - seen.c) * seen.n
            along = np.array([seen.n[1], -seen.n[0]])
            t = float((x - seen.m) @ along)
            var_n = seen.var_c + t * t * seen.var_slope
            out[j] = x
            cov[j] = var_n * np.outer(seen.n, seen.n) + CLICK_SIGMA_PX**2 * np.outer(along, along)
            refined[j] = True
            notes.append(
                f"corner {j}: a side through it is under a nearer board; placed by the other"
            )
            continue
        if before is None or after is None:
            why = (
                "a side through it is under a nearer board"
                if hidden[(j - 1) % 4] or hidden[j]
                else "no clear board edge near the click"
            )
            notes.append(f"corner {j}: {why}; the click is used")
            continue
        hit = _corner_from_lines(before, after)
        if hit is None or not np.all(np.isfinite(hit[0])):
            notes.append(f"corner {j}: its sides do not meet clearly; the click is used")
            continue
        x, c = hit
        if np.linalg.norm(x - clicked[j]) > MAX_CORNER_MOVE_PX:
            notes.append(
                f"corner {j}: the edges meet {np.linalg.norm(x - clicked[j]):.1f} px from the"
                " click; the click is used"
            )
            continue
        out[j], cov[j], refined[j] = x, c, True
    return QuadRefinement(out, cov, support, refined, notes)


def refine_corners(
    image: np.ndarray | Sequence[np.ndarray],
    corners_px: np.ndarray,
    *,
    search_px: float = SIDE_IN_PX,
    textured: bool = True,
) -> tuple[np.ndarray, list[str]]:
    """Refine four clicked board corners to subpixel on the board's outline.

    The corners of :func:`refine_quad` (``search_px`` inside the clicked sides, and
    ``SIDE_OUT_PX`` outside them; ``textured`` as there).

    Returns
    -------
    corners : (4, 2) float64
        Refined corners; a corner whose sides have no clear edge keeps its click.
    notes : list of str
        Which corners kept their click, and why.
    """
    r = refine_quad(image, corners_px, in_px=search_px, textured=textured)
    return r.corners_px, r.notes


def _pose_candidates(
    obj: np.ndarray, px: np.ndarray, K: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starting poses (rvec, tvec) for the LM refinement: IPPE's two, and SQPnP's.

    OpenCV 4.14's IPPE returns a wrong pair for some exact double-precision inputs (a square
    board tilted 30° about its y axis: 16 px error) while its single-precision path and SQPnP
    are right; scoring every candidate after refinement makes the result independent of that.
    """
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for dtype in (np.float32, np.float64):
        o: Any = obj.astype(dtype).reshape(-1, 1, 3)
        i: Any = px.astype(dtype).reshape(-1, 1, 2)
        try:
            n, rv, tv, _ = cv2.solvePnPGeneric(o, i, K, None, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            continue
        out.extend(
            (np.asarray(r, np.float64), np.asarray(t, np.float64))
            for r, t in zip(rv, tv, strict=True)
        )
    try:
        ok, r, t = cv2.solvePnP(
            obj.reshape(-1, 1, 3), px.reshape(-1, 1, 2), K, None, flags=cv2.SOLVEPNP_SQPNP
        )
        if ok:
            out.append((r, t))
    except cv2.error:
        pass
    return out


def board_pose(
    corners_px: np.ndarray,
    size_mm: tuple[float, float] | np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    *,
    image: np.ndarray | Sequence[np.ndarray] | None = None,
    search_px: float = SIDE_IN_PX,
    textured: bool = True,
) -> BoardPose:
    """The pose of a board of known size from its four clicked corners.

    Parameters
    ----------
    corners_px : (4, 2)
        Clicked corners in pixels (distorted image), docs/design.md order.
    size_mm : (w, h)
        Side from corner 0 to 1 (w) and from corner 0 to 3 (h), millimetres.
    K : (3, 3)
        Camera matrix, pixels.
    dist : (N,), optional
        OpenCV distortion coefficients.
    image : array or list of arrays, optional
        The photo(s) of the target: when given, the clicks are refined on them first
        (:func:`refine_corners`; ``textured`` as there).

    Returns
    -------
    BoardPose
        ``ok`` False with the reasons when the quad is not convex, clicked clockwise, or the
        solved board faces away from the camera.

    Raises
    ------
    InputError
        For corners or K of the wrong shape.
    """
    p = np.asarray(corners_px, np.float64)
    if p.shape != (4, 2):
        raise InputError(f"a board needs 4 corners (x, y), got shape {p.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K must be 3x3, got shape {K.shape}")
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    problems = check_quad(p)
    notes: list[str] = []
    if problems:
        return BoardPose(np.eye(3), np.zeros(3), p, float("nan"), False, problems, notes)
    if image is not None:
        p, notes = refine_corners(image, p, search_px=search_px, textured=textured)
        again = check_quad(p)
        if again:  # refinement made it worse: fall back to the clicks
            p = np.asarray(corners_px, np.float64)
            notes.append("refined corners were inconsistent; the clicks are used")
    obj = board_corners_3d(size_mm)
    # Undistort once, then solve on the ideal pinhole image.
    und = cv2.undistortPoints(p.reshape(-1, 1, 2), K, dist_arr, P=K).reshape(-1, 2)
    candidates = _pose_candidates(obj, und, K)
    if not candidates:
        return BoardPose(np.eye(3), np.zeros(3), p, float("nan"), False, ["no pose found"], notes)
    best = None
    for r, t in candidates:
        r, t = cv2.solvePnPRefineLM(
            obj.reshape(-1, 1, 3), und.reshape(-1, 1, 2), K, None, r.copy(), t.copy()
        )
        proj, _ = cv2.projectPoints(obj, r, t, K, None)
        e = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - und) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(r)
        facing = float(np.dot(R[:, 2], -t.ravel())) > 0
        key = (not facing, e)
        if best is None or key < best[0]:
            best = (key, R, t.ravel(), e, facing)
    assert best is not None
    _, R, t, e, facing = best
    if not facing:
        problems.append("the board faces away from the camera")
    if t[2] <= 0:
        problems.append("the board is behind the camera")
    return BoardPose(R, t, p, e, not problems, problems, notes)
