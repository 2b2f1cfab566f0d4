"""The whole target in one fit: one rigid pose of the layout, and small per-board deviations.

A board seen head-on tilts by degrees per pixel of corner error (the top board of ``pyramid13``,
80 mm at 1 m: about 4° a pixel), while the target as a whole, 13 boards spread over 400 mm, is
posed to a few hundredths of a degree by the same corners. So the boards are fitted together:
the target's pose (world → camera) and, per board, a small rotation and shift off its place in
the layout (:mod:`processing.acquire.layout`), held to it by the build tolerance, from every
board's refined corners at once, each weighted by its covariance
(:func:`processing.acquire.poses.refine_quad`). The tolerance is a bound, not a spread: a
built board sits anywhere within it, so each component of a board's turn and shift costs
``(deviation / tolerance)⁴`` (next to nothing well inside it, as much as a one-σ corner at it,
sixteen times that at twice it). A Gaussian about the layout would pull a board that was built
a whole tolerance off back toward its nominal place, most where its corners say least: the top
board, seen head-on. The top board is then held by its neighbours: its tilt is what its
corners say where they say it clearly, and no more than the build allows where they do not.

A board whose corners disagree with the layout beyond what the tolerance explains (freeing it
lowers its χ² by more than ``OFF_LAYOUT_CHI2``: knocked, or built elsewhere) is not bent to the
layout: it is named (``off_layout``), posed from its own corners alone, and left out of the
target's pose.

A side of a board that a nearer board covers or touches in the image (:func:`occluded_sides`,
from the fitted poses, not from the photo) shows the nearer board's edge, not its own: it is
not used as an edge, and the target is fitted again without it, held there by the layout and
the board's other sides.

The gray cards lie on the table, whose height the layout gives (``table_z_mm``): each card's
pose is its place and turn on the table plane (3 unknowns from its 4 corners, instead of 6),
and the table's height and tilt are fitted with all cards at once, held by a tolerance
(``TABLE_TOLERANCE_MM``, ``TABLE_TOLERANCE_DEG``).

Frames: world = the layout's (origin at the top board's centre, z up, mm); camera = OpenCV's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from processing.acquire.layout import (
    DEFAULT_TABLE_Z_MM,
    NominalBoard,
    layout_tolerance,
    load_layout,
    nominal_boards,
)
from processing.acquire.poses import (
    CLICK_SIGMA_PX,
    BoardPose,
    EdgeImages,
    QuadRefinement,
    board_corners_3d,
    board_pose,
    check_quad,
    refine_quad,
)

OFF_LAYOUT_CHI2 = 30.0  # χ² drop (6 dof) from freeing a board beyond which it is named
MIN_BOARDS = 3  # fewer boards placed: each is posed alone
TABLE_TOLERANCE_MM = 2.0  # how far the table may sit from the layout's height ...
TABLE_TOLERANCE_DEG = 1.0  # ... and tilt, as the target stands on it
CARD_THICKNESS_MM = 0.5
CORNER_LOSS_SCALE = 3.0  # whitened corner residuals beyond this many σ count less and less
OCCLUDE_MARGIN_PX = 2.0  # a nearer board's quad this close to a side hides it (or its edge)
OCCLUDE_SAMPLES = 24  # points along a side at which what lies nearest is asked


@dataclass
class BoardFit:
    """One board in the target fit.

    Attributes
    ----------
    id : str
    pose : BoardPose
        Board-to-camera pose (mm), the corners used and their RMS reprojection error.
    residual_px : (4,) float
        Each corner's reprojection error, pixels.
    sigma_px : (4,) float
        Each corner's measurement uncertainty (refined on the outline, or a click's).
    deviation_mm, deviation_deg : float
        How far the fit puts the board from its place in the layout.
    held : bool
        Whether the layout held it (False: posed alone, no layout entry or off the layout).
    off_layout : str
        Empty, or why the board is named as disagreeing with the layout.
    """

    id: str
    pose: BoardPose
    residual_px: np.ndarray
    sigma_px: np.ndarray
    deviation_mm: float = float("nan")
    deviation_deg: float = float("nan")
    held: bool = False
    off_layout: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The board's geometry.json entry: the pose's keys plus ``fit``."""
        return {
            **self.pose.to_dict(),
            "fit": {
                "held_by_layout": self.held,
                "residual_px": [round(float(v), 4) for v in self.residual_px],
                "corner_sigma_px": [round(float(v), 4) for v in self.sigma_px],
                "deviation_mm": _finite_or_none(self.deviation_mm),
                "deviation_deg": _finite_or_none(self.deviation_deg),
                "off_layout": self.off_layout,
            },
        }


def _finite_or_none(v: float) -> float | None:
    return round(float(v), 4) if math.isfinite(v) else None


@dataclass
class TargetFit:
    """The target's pose and its boards.

    Attributes
    ----------
    R, t : (3, 3), (3,)
        World (layout) to camera: ``X_cam = R @ X_world + t``, mm; None when no layout held the
        boards (each posed alone).
    boards : list of BoardFit
        In the order given.
    rms_px : float
        RMS reprojection error over every board held by the layout.
    notes : list of str
    """

    R: np.ndarray | None
    t: np.ndarray | None
    boards: list[BoardFit]
    rms_px: float = float("nan")
    tolerance: tuple[float, float] = (float("nan"), float("nan"))
    notes: list[str] = field(default_factory=list)
    table_z_mm: float | None = None  # the table's height in the layout's frame

    def summary(self) -> dict[str, Any]:
        """What geometry.json and the report say about the fit as a whole."""
        return {
            "held_by_layout": self.R is not None,
            "world_to_camera_R": None if self.R is None else self.R.tolist(),
            "world_to_camera_t_mm": None if self.t is None else self.t.tolist(),
            "rms_px": _finite_or_none(self.rms_px),
            "tolerance": {"position_mm": self.tolerance[0], "angle_deg": self.tolerance[1]},
            "off_layout": [b.id for b in self.boards if b.off_layout],
            "notes": list(self.notes),
        }


def _rot(v: Any) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.asarray(v, np.float64).reshape(3, 1))
    return r


def _whiteners(cov: np.ndarray) -> np.ndarray:
    """Per corner, W (2, 2) with Wᵀ W = cov⁻¹: whitened residual = W @ (proj − obs)."""
    out = np.empty_like(cov)
    for j, c in enumerate(cov):
        c = c + np.eye(2) * 1e-6
        out[j] = np.linalg.cholesky(np.linalg.inv(c)).T
    return out


@dataclass
class _Obs:
    id: str
    nominal: NominalBoard
    corners_px: np.ndarray  # refined, distorted
    ideal_px: np.ndarray  # undistorted (pinhole K)
    white: np.ndarray  # (4, 2, 2)
    sigma_px: np.ndarray  # (4,)
    local: np.ndarray  # (4, 3) corners in the board frame
    notes: list[str]


def _board_pose_from(
    R_T: np.ndarray, t_T: np.ndarray, nom: NominalBoard, dr: np.ndarray, dt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-camera (R, t) of a board moved by (dr rad, dt mm) off its nominal place."""
    Rw = _rot(dr) @ nom.frame
    return R_T @ Rw, R_T @ (nom.center_mm + dt) + t_T


def _project(K: np.ndarray, R: np.ndarray, t: np.ndarray, local: np.ndarray) -> np.ndarray:
    X = local @ R.T + t
    p = X @ K.T
    return p[:, :2] / p[:, 2:3]


def fit_target(
    boards: list[dict[str, Any]],
    nominal: dict[str, NominalBoard] | None,
    K: np.ndarray,
    dist: np.ndarray | None,
    *,
    images: list[np.ndarray] | EdgeImages | None = None,
    tolerance: tuple[float, float] = (1.0, 1.5),
    occluded: Mapping[str, Sequence[bool] | np.ndarray] | None = None,
) -> TargetFit:
    """Pose every board of the target at once, held to the layout by its build tolerance.

    Parameters
    ----------
    boards : list of dict
        The target's boards as marked: ``id``, ``size_mm``, ``corners_px`` (docs/design.md order).
    nominal : dict of NominalBoard, or None
        The layout's boards (:func:`processing.acquire.layout.nominal_boards`); None, or fewer
        than ``MIN_BOARDS`` marked boards in it: each board is posed alone (with a note).
    K, dist
        The calibrated camera.
    images : list of arrays, optional
        Photos of the unmoved target: the corners are refined on them first.
    tolerance : (position_mm, angle_deg)
        How far a board may sit off its place in the layout.
    occluded : dict of 4 bools per board id, optional
        The sides known to lie under a nearer board, not used as edges (``refine_quad``).
        None: found from the fit itself: where its poses put a side under a nearer board's
        quad, or touching it (:func:`occluded_sides`), the corners are refined again without
        that side and the target fitted again.

    Returns
    -------
    TargetFit
    """
    K = np.asarray(K, np.float64)
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    if isinstance(images, EdgeImages):
        edges: EdgeImages | None = images
    else:
        edges = EdgeImages(images) if images else None
    obs: list[_Obs] = []
    alone: dict[str, BoardFit] = {}
    notes: list[str] = []
    hidden = {} if occluded is None else {k: np.asarray(v, bool) for k, v in occluded.items()}
    for b in boards:
        bid = str(b["id"])
        c = np.asarray(b["corners_px"], np.float64)
        problems = check_quad(c)
        nom = None if nominal is None else nominal.get(bid)
        if problems or nom is None:
            alone[bid] = _posed_alone(b, K, dist_arr, edges)
            if nom is None and nominal is not None and not problems:
                alone[bid].pose.notes.append("not in the layout: posed from its own corners")
            continue
        if edges is not None:
            ref: QuadRefinement = refine_quad(edges, c, occluded=hidden.get(bid))
            if check_quad(ref.corners_px):
                ref = QuadRefinement(
                    c, np.tile(np.eye(2) * CLICK_SIGMA_PX**2, (4, 1, 1)), np.zeros(4),
                    np.zeros(4, bool), ["refined corners were inconsistent; the clicks are used"],
                )  # fmt: skip
        else:
            ref = QuadRefinement(
                c, np.tile(np.eye(2) * CLICK_SIGMA_PX**2, (4, 1, 1)), np.zeros(4),
                np.zeros(4, bool), [],
            )  # fmt: skip
        ideal = cv2.undistortPoints(ref.corners_px.reshape(-1, 1, 2), K, dist_arr, P=K)
        w, h = nom.size_mm
        if abs(w - float(b["size_mm"][0])) > 0.5 or abs(h - float(b["size_mm"][1])) > 0.5:
            notes.append(f"board {bid}: marked size {b['size_mm']} differs from the layout's")
        obs.append(
            _Obs(
                bid, nom, ref.corners_px, ideal.reshape(-1, 2), _whiteners(ref.cov_px2),
                ref.sigma_px, board_corners_3d(b["size_mm"]), list(ref.notes),
            )
        )  # fmt: skip
    if len(obs) < MIN_BOARDS:
        if nominal is None:
            notes.append("no layout: each board is posed from its own corners")
        else:
            notes.append(f"fewer than {MIN_BOARDS} boards in the layout: each is posed alone")
        for o in obs:
            alone[o.id] = _posed_alone(
                next(b for b in boards if str(b["id"]) == o.id), K, dist_arr, edges
            )
        return TargetFit(None, None, [alone[str(b["id"])] for b in boards], notes=notes)

    tol_t = float(tolerance[0])
    tol_r = math.radians(float(tolerance[1]))
    R_T, t_T = _initial_target_pose(obs, K)
    free: set[str] = set()
    x = np.zeros(6 + 6 * len(obs))
    x[:3] = cv2.Rodrigues(R_T)[0].ravel()
    x[3:6] = t_T
    # Fit; free the board the layout holds worst, if it cannot hold it; fit again. One at a
    # time: a board far off its place bends the target's pose, and the boards its corners
    # hold least (the head-on top one) then seem off too, until it is freed.
    for _ in range(len(obs)):
        x = _solve(x, obs, K, free, tol_r, tol_t)
        drops = {
            o.id: _chi2_drop_if_freed(x, i, o, K, tol_r, tol_t)
            for i, o in enumerate(obs)
            if o.id not in free
        }
        worst = max(drops, key=lambda k: drops[k], default=None)
        if worst is None or drops[worst] <= OFF_LAYOUT_CHI2:
            break
        free.add(worst)
    R_T, t_T = _rot(x[:3]), x[3:6].copy()
    if occluded is None and edges is not None:
        # A side seen next to a nearer board may be that board's edge, not its own: where the
        # fit's poses put a nearer board's quad on or against a side, it is left out, once.
        quads = {}
        for i, o in enumerate(obs):
            R, t = _board_pose_from(
                R_T, t_T, o.nominal, x[6 + 6 * i : 9 + 6 * i], x[9 + 6 * i : 12 + 6 * i]
            )
            quads[o.id] = o.local @ R.T + t
        under = occluded_sides(quads, K, dist_arr)
        if any(v.any() for v in under.values()):
            return fit_target(
                boards, nominal, K, dist, images=edges, tolerance=tolerance, occluded=under
            )
    fits: dict[str, BoardFit] = {}
    res_all = []
    for i, o in enumerate(obs):
        dr, dt = x[6 + 6 * i : 9 + 6 * i], x[9 + 6 * i : 12 + 6 * i]
        R, t = _board_pose_from(R_T, t_T, o.nominal, dr, dt)
        proj = _project(K, R, t, o.local)
        err = np.linalg.norm(proj - o.ideal_px, axis=1)
        if o.id not in free:
            res_all.append(err)
        rms = float(np.sqrt(np.mean(err**2)))
        facing = float(R[:, 2] @ -t) > 0
        problems = [] if facing else ["the board faces away from the camera"]
        off = ""
        if o.id in free:
            off = (
                f"board {o.id} disagrees with the layout beyond its tolerance"
                f" ({float(np.linalg.norm(dt)):.1f} mm, {math.degrees(np.linalg.norm(dr)):.1f}°"
                " off its place): posed from its own corners"
            )
        pose = BoardPose(R, t, o.corners_px, rms, not problems, problems, list(o.notes))
        fits[o.id] = BoardFit(
            o.id, pose, err, o.sigma_px, float(np.linalg.norm(dt)),
            math.degrees(float(np.linalg.norm(dr))), o.id not in free, off,
        )  # fmt: skip
    fits.update(alone)
    rms_all = float(np.sqrt(np.mean(np.concatenate(res_all) ** 2))) if res_all else float("nan")
    if free:
        notes.append("boards off the layout: " + ", ".join(sorted(free)))
    return TargetFit(
        R_T, t_T, [fits[str(b["id"])] for b in boards], rms_all,
        (float(tolerance[0]), float(tolerance[1])), notes,
    )  # fmt: skip


def occluded_sides(
    quads_mm: dict[str, np.ndarray],
    K: np.ndarray,
    dist: np.ndarray | None,
    *,
    margin_px: float = OCCLUDE_MARGIN_PX,
) -> dict[str, np.ndarray]:
    """Which sides of each board a nearer board covers or touches in the image, from geometry.

    The rig paints, and the world shows, the nearer of two boards where they overlap in the
    image: a side under a nearer board's quad, or within ``margin_px`` of it, has the nearer
    board's edge (or its own cut short) where its own should be, so no edge found there is
    its own. Nearer is along the ray through each point of the side: the other board's plane
    met before the side's own point.

    Parameters
    ----------
    quads_mm : dict of (4, 3) arrays
        Each board's corners in the camera frame (mm), in the docs/design.md order.
    K, dist
        The camera.
    margin_px : float
        How close a nearer board's quad may come to a side before it hides it.

    Returns
    -------
    dict of (4,) bool
        Per board, per side (corner j → j+1), whether it is occluded.
    """
    K = np.asarray(K, np.float64)
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()

    def to_px(X: np.ndarray) -> np.ndarray:
        p, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist_arr)
        return p.reshape(-1, 2)

    quads = {k: np.asarray(v, np.float64).reshape(4, 3) for k, v in quads_mm.items()}
    polys = {k: to_px(q).astype(np.float32).reshape(-1, 1, 2) for k, q in quads.items()}
    planes = {}
    for k, q in quads.items():
        n = np.cross(q[1] - q[0], q[3] - q[0])
        planes[k] = (n / np.linalg.norm(n), q.mean(axis=0))
    s = (np.arange(OCCLUDE_SAMPLES) + 0.5) / OCCLUDE_SAMPLES
    out: dict[str, np.ndarray] = {}
    for k, q in quads.items():
        hidden = np.zeros(4, bool)
        for j in range(4):
            X = q[j] + s[:, None] * (q[(j + 1) % 4] - q[j])
            px = to_px(X)
            for o, (n, c) in planes.items():
                if o == k:
                    continue
                # Where the ray to each point meets the other board's plane, as a share of
                # the point's own distance (< 1: the other board is in front).
                den = X @ n
                ok = np.abs(den) > 1e-9
                ratio = np.where(ok, float(c @ n) / np.where(ok, den, 1.0), np.inf)
                near = ok & (ratio > 0) & (ratio < 1.0 - 1e-6)
                if not near.any():
                    continue
                poly = polys[o]
                touch = [
                    cv2.pointPolygonTest(poly, (float(x), float(y)), True) >= -margin_px
                    for x, y in px[near]
                ]
                if any(touch):
                    hidden[j] = True
                    break
        out[k] = hidden
    return out


def _posed_alone(
    b: dict[str, Any], K: np.ndarray, dist: np.ndarray, edges: EdgeImages | None
) -> BoardFit:
    pose = board_pose(
        np.asarray(b["corners_px"], np.float64), b["size_mm"], K, dist,
        image=None if edges is None else edges.grays,
    )  # fmt: skip
    res = np.full(4, pose.rms_px)
    return BoardFit(str(b["id"]), pose, res, np.full(4, np.nan))


def _initial_target_pose(obs: list[_Obs], K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera pose from all boards' corners at their nominal places (PnP)."""
    world = np.concatenate([o.local @ o.nominal.frame.T + o.nominal.center_mm for o in obs])
    img = np.concatenate([o.ideal_px for o in obs])
    ok, rvec, tvec = cv2.solvePnP(
        world.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, None, flags=cv2.SOLVEPNP_SQPNP
    )
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(world.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, None)
    rvec, tvec = cv2.solvePnPRefineLM(
        world.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, None, rvec, tvec
    )
    return _rot(rvec), np.asarray(tvec, np.float64).ravel()


def _board_residuals(
    R_T: np.ndarray, t_T: np.ndarray, o: _Obs, dr: np.ndarray, dt: np.ndarray, K: np.ndarray
) -> np.ndarray:
    R, t = _board_pose_from(R_T, t_T, o.nominal, dr, dt)
    d = _project(K, R, t, o.local) - o.ideal_px
    return np.einsum("kij,kj->ki", o.white, d).ravel()


def _layout_residuals(dev: np.ndarray, tol_r: float, tol_t: float) -> np.ndarray:
    """The layout's hold on boards' deviations ``dev`` (each board: turn rad (3,), shift mm
    (3,)), as residuals whose squares are ``(deviation / tolerance)⁴``, shape (n, 6)."""
    d = np.asarray(dev, np.float64).reshape(-1, 2, 3)
    z = np.concatenate([d[:, 0] / tol_r, d[:, 1] / tol_t], axis=1)
    return z * z


def _solve(
    x0: np.ndarray,
    obs: list[_Obs],
    K: np.ndarray,
    free: set[str],
    tol_r: float,
    tol_t: float,
) -> np.ndarray:
    held = np.array([o.id not in free for o in obs])

    def residuals(x: np.ndarray) -> np.ndarray:
        R_T, t_T = _rot(x[:3]), x[3:6]
        out = []
        for i, o in enumerate(obs):
            dr, dt = x[6 + 6 * i : 9 + 6 * i], x[9 + 6 * i : 12 + 6 * i]
            out.append(_board_residuals(R_T, t_T, o, dr, dt, K))
        out.append((_layout_residuals(x[6:], tol_r, tol_t) * held[:, None]).ravel())
        return np.concatenate(out)

    # A robust loss on the corners (whitened: 1 = one σ): a corner that a refinement got
    # badly wrong is outvoted by its board's other three and by the layout, not obeyed.
    n = len(obs)
    sparsity = np.zeros((8 * n + 6 * n, 6 + 6 * n), bool)  # each board: the target + its own
    for i in range(n):
        sparsity[8 * i : 8 * i + 8, :6] = True
        sparsity[8 * i : 8 * i + 8, 6 + 6 * i : 12 + 6 * i] = True
        sparsity[8 * n + 6 * i : 8 * n + 6 * i + 6, 6 + 6 * i : 12 + 6 * i] = True
    sol = least_squares(
        residuals, x0, method="trf", loss="soft_l1", f_scale=CORNER_LOSS_SCALE, x_scale="jac",
        jac_sparsity=sparsity, max_nfev=400,
    )  # fmt: skip
    return np.asarray(sol.x)


def _chi2_drop_if_freed(
    x: np.ndarray, i: int, o: _Obs, K: np.ndarray, tol_r: float, tol_t: float
) -> float:
    """How much board i's χ² (corners + prior) falls when its deviation is left free."""
    R_T, t_T = _rot(x[:3]), x[3:6]
    d0 = x[6 + 6 * i : 12 + 6 * i].copy()
    held = _board_residuals(R_T, t_T, o, d0[:3], d0[3:], K)
    prior = _layout_residuals(d0, tol_r, tol_t).ravel()
    chi_held = float(held @ held + prior @ prior)
    sol = least_squares(
        lambda d: _board_residuals(R_T, t_T, o, d[:3], d[3:], K), d0, method="lm", max_nfev=500
    )
    return chi_held - float(2 * sol.cost)


def fit_marked_target(
    target: dict[str, Any],
    K: np.ndarray,
    dist: np.ndarray | None,
    *,
    images: list[np.ndarray] | EdgeImages | None = None,
    tolerance_setting: dict[str, Any] | None = None,
) -> TargetFit:
    """:func:`fit_target` for a session's marked target, with its layout and tolerance.

    The layout is the target's ``layout`` (a name in ``resources/layouts/``); one that cannot
    be found leaves every board posed alone, with a note saying so.

    Raises
    ------
    ValueError
        A tolerance setting that is not two positive numbers.
    """
    name = target.get("layout")
    layout = None
    note = ""
    if name:
        try:
            layout = load_layout(str(name))
        except ValueError as exc:
            note = (
                f"layout {name!r} cannot be used ({exc}): each board is posed from its own corners"
            )
    nominal = None
    if layout is not None:
        try:
            nominal = nominal_boards(layout)
        except ValueError as exc:
            note = f"{exc}: each board is posed from its own corners"
    tol = layout_tolerance(layout, tolerance_setting)
    fit = fit_target(target["boards"], nominal, K, dist, images=images, tolerance=tol)
    if note:
        fit.notes.insert(0, note)
    if layout is not None and fit.R is not None:
        fit.table_z_mm = float(layout.get("table_z_mm", DEFAULT_TABLE_Z_MM))
    return fit


# --------------------------------------------------------------------------------------------
# Gray cards on the table


@dataclass
class CardFit:
    """A gray card placed on the table plane: its pose (camera frame) and fit diagnostics."""

    id: str
    pose: BoardPose
    residual_px: np.ndarray
    sigma_px: np.ndarray
    on_table: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            **self.pose.to_dict(),
            "fit": {
                "on_table": self.on_table,
                "residual_px": [round(float(v), 4) for v in self.residual_px],
                "corner_sigma_px": [round(float(v), 4) for v in self.sigma_px],
            },
        }


@dataclass
class TableFit:
    """The table plane (camera frame) and the cards on it.

    ``point_mm`` lies on the table's surface; ``normal`` points up, toward the camera.
    """

    point_mm: np.ndarray
    normal: np.ndarray
    height_offset_mm: float  # the fitted table height less the layout's
    tilt_deg: float
    cards: list[CardFit]
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {
            "point_mm": self.point_mm.tolist(),
            "normal": self.normal.tolist(),
            "height_offset_mm": round(float(self.height_offset_mm), 4),
            "tilt_deg": round(float(self.tilt_deg), 4),
            "cards_on_table": [c.id for c in self.cards if c.on_table],
            "notes": list(self.notes),
        }


def fit_cards_on_table(
    cards: list[dict[str, Any]],
    target_fit: TargetFit,
    K: np.ndarray,
    dist: np.ndarray | None,
    *,
    table_z_mm: float,
    card_thickness_mm: float = CARD_THICKNESS_MM,
    images: list[np.ndarray] | EdgeImages | None = None,
) -> TableFit | None:
    """Gray cards posed on the table, whose height the layout gives, with the table's plane.

    A card's size says its depth only to a percent or so (a 50 mm card 1.1 m away is ~95 px:
    0.2 px is 2.5 mm); lying flat on the table at a known height below the target, its pose
    has three unknowns (place and turn in the plane), and the table's height and tilt are
    fitted with every card at once, held to the layout by ``TABLE_TOLERANCE_MM`` and
    ``TABLE_TOLERANCE_DEG``.

    Returns
    -------
    TableFit, or None when the target's pose is unknown (no layout) or no card is marked.
    A card whose own pose is not flat on the table (more than 10° off) is posed alone.
    """
    if target_fit.R is None or target_fit.t is None:
        return None
    R_T, t_T = target_fit.R, target_fit.t
    K = np.asarray(K, np.float64)
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    edges = images if isinstance(images, EdgeImages) or images is None else EdgeImages(images)
    marked = [
        c for c in cards if c.get("corners_px") and not check_quad(np.asarray(c["corners_px"]))
    ]
    if not marked:
        return None
    obs, init, alone, notes = [], [], {}, []
    up = np.array([0.0, 0.0, 1.0])
    for c in marked:
        corners = np.asarray(c["corners_px"], np.float64)
        if edges is not None:
            ref = refine_quad(edges, corners, textured=False)  # a plain gray card
        else:
            ref = QuadRefinement(
                corners, np.tile(np.eye(2) * CLICK_SIGMA_PX**2, (4, 1, 1)), np.zeros(4),
                np.zeros(4, bool), [],
            )  # fmt: skip
        own = board_pose(ref.corners_px, c["size_mm"], K, dist_arr)
        Rw = R_T.T @ own.R
        cw = R_T.T @ (own.t - t_T)
        if not own.ok or float(Rw[:, 2] @ up) < math.cos(math.radians(10.0)):
            alone[c["id"]] = CardFit(str(c["id"]), own, np.full(4, own.rms_px), ref.sigma_px, False)
            notes.append(f"card {c['id']} is not flat on the table: posed from its own corners")
            continue
        ideal = cv2.undistortPoints(ref.corners_px.reshape(-1, 1, 2), K, dist_arr, P=K)
        obs.append(
            (c, ideal.reshape(-1, 2), _whiteners(ref.cov_px2), ref, board_corners_3d(c["size_mm"]))
        )
        init.append([cw[0], cw[1], math.atan2(Rw[1, 0], Rw[0, 0])])
    if not obs:
        return TableFit(
            R_T @ np.array([0, 0, table_z_mm]) + t_T, R_T @ up, 0.0, 0.0,
            [alone[str(c["id"])] for c in marked], notes,
        )  # fmt: skip
    sig_z = TABLE_TOLERANCE_MM
    sig_a = math.radians(TABLE_TOLERANCE_DEG)

    def card_pose(x: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        dz, ax, ay = x[:3]
        tilt = _rot([ax, ay, 0.0])
        cx, cy, yaw = x[3 + 3 * i : 6 + 3 * i]
        Rz = _rot([0.0, 0.0, yaw])
        origin = np.array([0.0, 0.0, table_z_mm + dz])
        cw = origin + tilt @ np.array([cx, cy, card_thickness_mm])
        return R_T @ tilt @ Rz, R_T @ cw + t_T

    def residuals(x: np.ndarray) -> np.ndarray:
        out = []
        for i, (_, ideal, white, _, local) in enumerate(obs):
            R, t = card_pose(x, i)
            d = _project(K, R, t, local) - ideal
            out.append(np.einsum("kij,kj->ki", white, d).ravel())
        out.append(np.array([x[0] / sig_z, x[1] / sig_a, x[2] / sig_a]))
        return np.concatenate(out)

    x0 = np.concatenate([[0.0, 0.0, 0.0], np.ravel(init)])
    sol = least_squares(
        residuals, x0, method="trf", loss="soft_l1", f_scale=CORNER_LOSS_SCALE, x_scale="jac"
    )
    x = sol.x
    fits: dict[str, CardFit] = dict(alone)
    for i, (c, ideal, _, ref, local) in enumerate(obs):
        R, t = card_pose(x, i)
        err = np.linalg.norm(_project(K, R, t, local) - ideal, axis=1)
        pose = BoardPose(R, t, ref.corners_px, float(np.sqrt(np.mean(err**2))), True, [],
                         list(ref.notes))  # fmt: skip
        fits[str(c["id"])] = CardFit(str(c["id"]), pose, err, ref.sigma_px, True)
    tilt = _rot([x[1], x[2], 0.0])
    point = R_T @ np.array([0.0, 0.0, table_z_mm + x[0]]) + t_T
    normal = R_T @ tilt @ up
    return TableFit(
        point, normal, float(x[0]), math.degrees(float(np.hypot(x[1], x[2]))),
        [fits[str(c["id"])] for c in marked], notes,
    )  # fmt: skip


def place_gray_cards(
    cards: list[dict[str, Any]],
    target_fit: TargetFit,
    K: np.ndarray,
    dist: np.ndarray | None,
    *,
    card_thickness_mm: float = CARD_THICKNESS_MM,
    images: list[np.ndarray] | EdgeImages | None = None,
) -> tuple[list[dict[str, Any]], tuple[np.ndarray, np.ndarray, float] | None, dict[str, Any]]:
    """The gray cards' geometry.json entries and the table plane the spheres rest on.

    On the table of the layout when the target's pose is known (:func:`fit_cards_on_table`);
    else each card from its own corners, and the table through the cards (at least 3).

    Returns
    -------
    cards : list of dict
        Per marked card the pose's keys (``R``, ``t_mm``, ``ok`` ...), ``size_mm``,
        ``reflectance``; unmarked cards ``ok`` False.
    table : (point (3,), normal (3,), offset_mm) or None
        A point of the plane, its normal, and how far below the point the table's surface
        lies (:func:`processing.acquire.lights.locate_sphere`).
    summary : dict
        What geometry.json records of the table.
    """
    edges = images if isinstance(images, EdgeImages) or images is None else EdgeImages(images)
    table_fit = None
    if target_fit.table_z_mm is not None:
        table_fit = fit_cards_on_table(
            cards, target_fit, K, dist, table_z_mm=target_fit.table_z_mm,
            card_thickness_mm=card_thickness_mm, images=edges,
        )  # fmt: skip
    placed = {} if table_fit is None else {c.id: c for c in table_fit.cards}
    out: list[dict[str, Any]] = []
    for g in cards:
        if not g.get("corners_px"):
            out.append({"id": g["id"], "ok": False, "problems": ["not marked"]})
            continue
        entry: dict[str, Any]
        if str(g["id"]) in placed:
            entry = placed[str(g["id"])].to_dict()
        else:
            corners = np.asarray(g["corners_px"], float)
            entry = board_pose(
                corners, g["size_mm"], K, dist, image=None if edges is None else edges.grays,
                textured=False,
            ).to_dict()  # fmt: skip
        out.append(
            {
                "id": g["id"], "size_mm": list(g["size_mm"]),
                "reflectance": float(g.get("reflectance", 0.18)), **entry,
            }
        )  # fmt: skip
    if table_fit is not None:
        return out, (table_fit.point_mm, table_fit.normal, 0.0), table_fit.summary()
    ok_cards = [c for c in out if c.get("ok")]
    if len(ok_cards) < 3:
        return out, None, {"notes": ["fewer than 3 cards placed: the spheres from their outline"]}
    pts = np.array([c["t_mm"] for c in ok_cards])
    nrm = np.mean([np.asarray(c["R"])[:, 2] for c in ok_cards], axis=0)
    nrm = nrm / np.linalg.norm(nrm)
    summary = {
        "point_mm": pts.mean(axis=0).tolist(), "normal": nrm.tolist(),
        "notes": ["the table through the cards' own poses (no layout held the target)"],
    }  # fmt: skip
    return out, (pts.mean(axis=0), nrm, card_thickness_mm), summary
