"""Board poses from the four clicked corners and the board's known size.

The clicks are checked first (a quad that is not convex, or clicked clockwise as seen by the
camera, is reported and not used), then refined to subpixel on the board's outline: each side's
edge is located along its normal at many points between the corners, a robust line fitted to
them, and adjacent lines intersected (a corner on a textured material has no clean saddle for a
corner detector, but the board's four sides are long straight edges). The pose follows from the
four refined corners, undistorted with the calibration, by ``cv2.solvePnPGeneric`` with
``SOLVEPNP_IPPE`` (the planar solver; both of its solutions are scored) and a Levenberg-Marquardt
refinement. A pose whose board faces away from the camera is reported, not used.

Conventions (DESIGN.md): corners 0, 1, 2, 3 counter-clockwise as seen by the camera, starting at
the board's marked corner; board frame x from corner 0 to corner 1, y from corner 0 to corner 3,
z = x × y the outward normal; origin at the board's centre; millimetres.

References
----------
T. Collins, A. Bartoli, "Infinitesimal Plane-Based Pose Estimation", IJCV 109(3), 2014.
Ngan & Durand, EGSR 2006, Section 2.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing.core.errors import InputError

DEFAULT_SEARCH_PX = 6.0  # how far from a clicked side its edge is looked for, pixels
MAX_EDGE_SCATTER_PX = 1.0  # robust scatter of a side's edge points about their line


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

    Negative for corners counter-clockwise as the camera sees them (the DESIGN.md order).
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
    """The mean of a photo's RGB channels (H, W) float32; a 2-D image is returned as is."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[:, :, :3].astype(np.float32).mean(axis=2)
    return np.ascontiguousarray(img, dtype=np.float32)


def _edge_points(
    gray: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    inside: np.ndarray,
    search_px: float,
    method: str = "area",
) -> np.ndarray:
    """Subpixel edge positions along side a→b, searched along its normal (K, 2)."""
    d = b - a
    length = float(np.linalg.norm(d))
    u = d / length
    n = np.array([-u[1], u[0]])
    if np.dot(inside - a, n) < 0:
        n = -n  # n points into the board
    count = int(np.clip(length / 3, 8, 400))
    ts = np.linspace(0.12, 0.88, count)  # stay clear of the corners
    offs = np.arange(-search_px, search_px + 0.5, 0.5)
    base = a[None, :] + ts[:, None] * d[None, :]
    xy = base[:, None, :] + offs[None, :, None] * n[None, None, :]
    prof = cv2.remap(
        gray,
        xy[..., 0].astype(np.float32),
        xy[..., 1].astype(np.float32),
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    if method == "peak":
        return _edge_by_peak(prof, offs, base, n)
    # Area method: with inside level a and outside level b, the fraction of the profile that is
    # "inside" gives the edge's offset exactly for a pixel-integrated (antialiased) step,
    # without the bias that a derivative peak has on a sharp edge.
    end = max(2, int(round(1.5 / 0.5)))
    outside = prof[:, :end].mean(axis=1)
    inside = prof[:, -end:].mean(axis=1)
    contrast = inside - outside
    typical = np.median(np.abs(contrast))
    level = np.maximum(np.abs(inside), np.abs(outside))
    ok = (
        (np.abs(contrast) > 0.5 * typical)
        & (np.abs(contrast) > 0.12 * level)
        & (np.sign(contrast) == np.sign(np.median(contrast)))
    )
    if typical <= 0 or not np.any(ok):
        return np.zeros((0, 2))
    cov = (prof[ok] - outside[ok, None]) / contrast[ok, None]
    cov = np.clip(cov, -0.25, 1.25)
    span = offs[-1] - offs[0]
    integral = np.trapezoid(cov, offs, axis=1)
    off = offs[0] + (span - integral)
    inside_window = (off > offs[0] + 1.0) & (off < offs[-1] - 1.0)
    pts = base[ok] + off[:, None] * n[None, :]
    return pts[inside_window]


def _edge_by_peak(
    prof: np.ndarray, offs: np.ndarray, base: np.ndarray, n: np.ndarray
) -> np.ndarray:
    """Edge offsets from the peak of the signed profile derivative (parabola-refined).

    Tolerates a narrow dark gap and a neighbouring board beyond it (where the area method's
    outside level would be wrong); the sign is the majority's along the side.
    """
    d = np.gradient(prof, axis=1)
    near = slice(len(offs) // 2 - 2, len(offs) // 2 + 3)
    sgn = np.sign(np.median(d[:, near].sum(axis=1))) or 1.0
    g = d * sgn
    k = np.argmax(g, axis=1)
    rows = np.nonzero((k > 0) & (k < g.shape[1] - 1))[0]
    if len(rows) == 0:
        return np.zeros((0, 2))
    kk = k[rows]
    gm, g0, gp = g[rows, kk - 1], g[rows, kk], g[rows, kk + 1]
    strong = g0 > 0.3 * np.median(g0)
    den = gm - 2 * g0 + gp
    frac = np.where(np.abs(den) > 1e-12, 0.5 * (gm - gp) / np.where(den == 0, 1, den), 0.0)
    off = offs[kk] + (offs[1] - offs[0]) * np.clip(frac, -0.5, 0.5)
    pts = base[rows] + off[:, None] * n[None, :]
    return pts[strong]


def _fit_line(pts: np.ndarray, min_points: int = 6) -> tuple[np.ndarray, np.ndarray] | None:
    """Robust line (point, unit direction) through edge points; None when too few or scattered."""
    if len(pts) < max(6, min_points):
        return None
    line = cv2.fitLine(pts.astype(np.float32), cv2.DIST_HUBER, 0, 0.01, 0.01).ravel()
    d = line[:2].astype(np.float64)
    p0 = line[2:].astype(np.float64)
    res = (pts - p0) @ np.array([-d[1], d[0]])
    if 1.4826 * np.median(np.abs(res - np.median(res))) > MAX_EDGE_SCATTER_PX:
        return None  # not one straight edge: texture, a neighbouring board, a shadow
    return p0, d


def _intersect(l1: tuple[np.ndarray, np.ndarray], l2: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    (p1, d1), (p2, d2) = l1, l2
    A = np.array([d1, -d2]).T
    s = np.linalg.solve(A, p2 - p1)
    return p1 + s[0] * d1


def refine_corners(
    image: np.ndarray | Sequence[np.ndarray],
    corners_px: np.ndarray,
    *,
    search_px: float = DEFAULT_SEARCH_PX,
    iterations: int = 2,
    method: str = "peak",
) -> tuple[np.ndarray, list[str]]:
    """Refine four clicked board corners to subpixel on the board's outline.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array, or a list of them
        The photo (any linear or display scale); several photos of the unmoved target (under
        different flashes) pool their edge points: a side that has no contrast against a
        neighbouring board in one photo usually has some in another.
    corners_px : (4, 2)
        Clicked corners, pixels, in the DESIGN.md order.
    search_px : float
        How far from the clicked side its edge is looked for, pixels.
    method : {"peak", "area"}
        Edge locator: the peak of the profile's derivative (robust to a neighbouring board
        beyond a narrow gap), or the area of the step (unbiased on an isolated sharp edge).

    Returns
    -------
    corners : (4, 2) float64
        Refined corners; a corner whose sides have no clear edge, or that would move farther
        than ``2 * search_px``, keeps its click.
    notes : list of str
        Which corners kept their click, and why.
    """
    images = [image] if isinstance(image, np.ndarray) else list(image)
    grays = [cv2.GaussianBlur(gray_float32(im), (0, 0), 0.8) for im in images]
    clicked = np.asarray(corners_px, np.float64).reshape(4, 2)
    cur = clicked.copy()
    notes: list[str] = []
    for it in range(iterations):
        center = cur.mean(axis=0)
        lines = []
        for j in range(4):
            a, b = cur[j], cur[(j + 1) % 4]
            pts = np.concatenate(
                [_edge_points(g, a, b, center, search_px / (1 + it), method) for g in grays]
            )
            expected = int(np.clip(np.linalg.norm(b - a) / 3, 8, 400)) * len(grays)
            lines.append(_fit_line(pts, min_points=int(0.3 * expected)))
        new = cur.copy()
        for j in range(4):
            before, after = lines[(j - 1) % 4], lines[j]
            if before is None or after is None:
                continue
            try:
                new[j] = _intersect(before, after)
            except np.linalg.LinAlgError:
                continue
        cur = new
    notes = []
    moved = np.linalg.norm(cur - clicked, axis=1)
    for j in range(4):
        if not np.all(np.isfinite(cur[j])) or moved[j] > 2 * search_px:
            cur[j] = clicked[j]
            notes.append(f"corner {j}: no clear board edge near the click; the click is used")
    return cur, notes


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
    search_px: float = DEFAULT_SEARCH_PX,
) -> BoardPose:
    """The pose of a board of known size from its four clicked corners.

    Parameters
    ----------
    corners_px : (4, 2)
        Clicked corners in pixels (distorted image), DESIGN.md order.
    size_mm : (w, h)
        Side from corner 0 to 1 (w) and from corner 0 to 3 (h), millimetres.
    K : (3, 3)
        Camera matrix, pixels.
    dist : (N,), optional
        OpenCV distortion coefficients.
    image : array or list of arrays, optional
        The photo(s) of the target: when given, the clicks are refined on them first
        (:func:`refine_corners`).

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
        p, notes = refine_corners(image, p, search_px=search_px)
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
