"""Re-posing the target for the shots taken after a knock of the tripod.

The bump guard (:mod:`processing.acquire.bump`) finds the shots whose camera is not where the
target was marked. A knock moves the camera rigidly and the target does not move, so for the
shots after it every board, card and sphere has the marked pose composed with one rigid motion
of the camera, ``X_moved = R @ X_marked + t``: six numbers, not a new pose per board.

Those shots are grouped (a run of moved shots in the capture order whose image motions agree:
one knock, one group; a second knock starts another), and each group's motion is measured from
the registrations the guard made, no photo read again: every board's corners in the marking
frame (the whole-target fit's poses, projected) are carried into each of the group's shots by
that shot's image motion (shift, turn and scale over the boards' outlines and relief), and the
camera's motion is the rigid transform that carries the marked 3-D corners onto all of those
points at once (``cv2.solvePnP``; pooling the group's shots averages out what a grazing flash
does to one shot's registration). On the virtual rig the corners then fall 0.2-0.3 px RMS from
where the moved camera sees them, the boards' normals 0.1° off. (Locating the boards' outlines
again in the moved photos did worse there: the flash, different in every shot, moves an edge's
located position by up to 3 px on a shot or two.)

A group whose shots cannot be registered at all (a knock beyond the registration's reach), or
whose shots' image motions no single rigid motion explains within ``MAX_REPOSE_RMS_PX``, is not
re-posed: its shots stay flagged ``camera_moved`` with the reason, give no slices, and stay in
the session.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing.acquire.graycards import CardGeometry
from processing.acquire.lights import SphereGeometry, closest_point_to_rays, reflect_ray_on_sphere
from processing.acquire.poses import board_corners_3d
from processing.acquire.rectify import project_points

MAX_REPOSE_RMS_PX = 1.0  # one rigid camera motion must explain the shots' image motions
MIN_REPOSE_BOARDS = 4  # boards posed on the marking photo
SAME_MOTION_PX = 1.0  # a shot this close to a group's median shift (or 35 % of it) ...
SAME_MOTION_FRACTION = 0.35
SAME_TURN_DEG = 0.15  # ... and turned alike was taken after the same knock


@dataclass
class PoseGroup:
    """Shots taken from one camera position that is not the marking photo's.

    Attributes
    ----------
    id : str
        ``"pose1"``, ``"pose2"``, ... in capture order.
    shot_ids : list of str
        Its shots, in capture order.
    R, t_mm : (3, 3), (3,) or None
        The camera's motion: marked camera frame to this group's, ``X = R @ X_marked + t``
        (mm); None when the group could not be re-posed.
    rms_px : float
        RMS of the located corners about the motion (NaN when not re-posed).
    corners_used : int
    photos : list of str
        The shots whose registrations posed it (a shot whose registration a grazing flash
        confused, far from the others' motion, is left out).
    reason : str
        Empty when re-posed, else why not (one sentence).
    key : str
        A hash of what the motion was computed from (cache key of everything downstream).
    registered : (R, t) or None
        The motion as the registrations gave it, before the highlights refined it.
    """

    id: str
    shot_ids: list[str]
    R: np.ndarray | None = None
    t_mm: np.ndarray | None = None
    rms_px: float = float("nan")
    corners_used: int = 0
    photos: list[str] = field(default_factory=list)
    reason: str = ""
    key: str = ""
    registered: tuple[np.ndarray, np.ndarray] | None = None  # the motion before any refinement

    @property
    def ok(self) -> bool:
        return self.R is not None and self.t_mm is not None and not self.reason

    @property
    def rotation_deg(self) -> float:
        if self.R is None:
            return float("nan")
        return math.degrees(float(np.linalg.norm(cv2.Rodrigues(self.R)[0])))

    def describe(self) -> str:
        """One sentence for the shot's ``camera_moved`` flag."""
        span = _span(self.shot_ids)
        if self.ok:
            assert self.t_mm is not None
            return (
                f"re-posed: shots {span} were taken from one moved camera position (turned"
                f" {self.rotation_deg:.2f}°, moved {float(np.linalg.norm(self.t_mm)):.1f} mm),"
                f" fitted on their own photos (corners within {self.rms_px:.2f} px RMS); their"
                " slices use that pose"
            )
        return (
            f"not re-posed ({self.reason}): shots {span} give no slices; they stay in the session"
        )

    def to_dict(self) -> dict[str, Any]:
        """``R``, ``t_mm``: the motion used (refined on the highlights when it was);
        ``from_registration``: as the registrations gave it."""
        return {
            "id": self.id,
            "shot_ids": list(self.shot_ids),
            "ok": self.ok,
            "R": None if self.R is None else self.R.tolist(),
            "t_mm": None if self.t_mm is None else self.t_mm.tolist(),
            "rotation_deg": None if self.R is None else round(self.rotation_deg, 4),
            "rms_px": None if not math.isfinite(self.rms_px) else round(self.rms_px, 4),
            "corners_used": self.corners_used,
            "photos": list(self.photos),
            "reason": self.reason,
            "key": self.key,
            "from_registration": None
            if self.registered is None
            else {"R": self.registered[0].tolist(), "t_mm": self.registered[1].tolist()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PoseGroup:
        """The group as the registrations posed it (a refinement is made again from there)."""
        reg = d.get("from_registration")
        if reg:
            d = {**d, "R": reg["R"], "t_mm": reg["t_mm"]}
        g = cls(
            str(d["id"]),
            [str(s) for s in d["shot_ids"]],
            None if d.get("R") is None else np.asarray(d["R"], np.float64),
            None if d.get("t_mm") is None else np.asarray(d["t_mm"], np.float64),
            float("nan") if d.get("rms_px") is None else float(d["rms_px"]),
            int(d.get("corners_used", 0)),
            [str(s) for s in d.get("photos", [])],
            str(d.get("reason", "")),
            str(d.get("key", "")),
        )
        if g.R is not None and g.t_mm is not None:
            g.registered = (g.R.copy(), g.t_mm.copy())
        return g

    # ---- the marked geometry as this group's camera sees it
    def board(self, b: dict[str, Any]) -> dict[str, Any]:
        """A geometry.json board entry moved into this group's camera frame."""
        assert self.R is not None and self.t_mm is not None
        R = self.R @ np.asarray(b["R"], np.float64)
        t = self.R @ np.asarray(b["t_mm"], np.float64) + self.t_mm
        return {**b, "R": R.tolist(), "t_mm": t.tolist(), "pose": self.id}

    def card(self, c: CardGeometry) -> CardGeometry:
        assert self.R is not None and self.t_mm is not None
        return CardGeometry(c.id, self.R @ c.R, self.R @ c.t + self.t_mm, c.size_mm,
                            c.reflectance)  # fmt: skip

    def sphere(self, s: SphereGeometry, K: np.ndarray, dist: np.ndarray | None) -> SphereGeometry:
        """The sphere moved, its circle in the photo carried along (centre projected, radius
        scaled by the change of depth)."""
        assert self.R is not None and self.t_mm is not None
        c = self.R @ np.asarray(s.center_mm, np.float64) + self.t_mm
        uv = project_points(c[None], K, dist)[0]
        r = float(s.circle_px[2]) * float(s.center_mm[2]) / max(float(c[2]), 1e-9)
        return SphereGeometry(s.id, (float(uv[0]), float(uv[1]), r), c, s.radius_mm)


def _span(ids: Sequence[str]) -> str:
    if not ids:
        return "none"
    return ids[0] if len(ids) == 1 else f"{ids[0]}–{ids[-1]} ({len(ids)})"


def _same(group: list[dict[str, Any]], b: dict[str, Any]) -> bool:
    """Whether shot ``b`` moved as the group's shots did (their median motion): a shot's
    registration scatters by about half a pixel and a tenth of a degree (a grazing flash)."""
    shift = np.median([np.asarray(a["shift_px"], float) for a in group], axis=0)
    rot = float(np.median([float(a.get("rotation_deg", 0.0)) for a in group]))
    move = max(float(b.get("max_move_px", 0.0)), float(np.linalg.norm(shift)))
    near = float(np.linalg.norm(np.asarray(b["shift_px"], float) - shift))
    return (
        near <= max(SAME_MOTION_PX, SAME_MOTION_FRACTION * move)
        and abs(float(b.get("rotation_deg", 0.0)) - rot) <= SAME_TURN_DEG
    )


def group_moved_shots(moves: dict[str, dict[str, Any]], order: Sequence[str]) -> list[list[str]]:
    """Runs of moved shots, in capture order, one run a camera position.

    Parameters
    ----------
    moves : {shot id: registration dict}
        :func:`processing.acquire.bump.camera_moves` (``moved``, ``shift_px``, ...).
    order : shot ids in capture order

    Returns
    -------
    list of lists of shot ids
        Consecutive moved shots whose motions agree make one group; a shot that could not be
        registered (``too_far``) between or after moved ones does not break a run, and a run
        of such shots alone is a group of its own (a knock too large to register).
    """
    groups: list[list[str]] = []
    current: list[str] = []
    motions: list[dict[str, Any]] = []  # the current group's registrations (none: too far)
    far = False
    for sid in order:
        mv = moves.get(sid)
        if mv is None:
            continue
        if mv.get("too_far"):
            if not far and current:
                groups.append(current)
                current, motions = [], []
            far = True
            current.append(sid)
            continue
        if not mv.get("moved"):
            if "shift_px" in mv and current:  # registered, not moved: back where it was marked
                groups.append(current)
                current, motions, far = [], [], False
            continue
        if current and (far or not _same(motions, mv)):
            groups.append(current)
            current, motions = [], []
        far = False
        current.append(sid)
        motions.append(mv)
    if current:
        groups.append(current)
    return groups


def image_motion(
    reg: dict[str, Any], fallback_centre: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """The registration's image motion as a map of pixels (N, 2) → (N, 2)."""
    shift = np.asarray(reg["shift_px"], np.float64)
    c0 = np.asarray(reg.get("centre_px", fallback_centre), np.float64)
    s = float(reg.get("scale", 1.0)) - 1.0
    a = math.radians(float(reg.get("rotation_deg", 0.0)))
    M = np.array([[s, -a], [a, s]])

    def move(p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float64).reshape(-1, 2)
        return p + shift + (p - c0) @ M.T

    return move


def _marked_corners(
    boards: list[dict[str, Any]], K: np.ndarray, dist: np.ndarray | None
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each board's four corners in the marking camera's frame (4, 3) and their pixels (4, 2)."""
    xyz, px = [], []
    for b in boards:
        local = board_corners_3d(tuple(b["size_mm"]))
        P = local @ np.asarray(b["R"], np.float64).T + np.asarray(b["t_mm"], np.float64)
        xyz.append(P)
        px.append(project_points(P, K, dist))
    return xyz, px


def repose_group(
    group: PoseGroup,
    boards: list[dict[str, Any]],
    registrations: Sequence[dict[str, Any]],
    K: np.ndarray,
    dist: np.ndarray | None,
) -> PoseGroup:
    """Measure a group's camera motion (see the module's description); the group, filled in.

    Parameters
    ----------
    group : PoseGroup
        Its ``shot_ids`` set; ``R``, ``t_mm``, ``rms_px``, ``corners_used`` and ``photos`` (or
        ``reason``) are filled in.
    boards : geometry.json board entries (``R``, ``t_mm``, ``size_mm``), marked frame
    registrations : list of dict
        The group's shots' registrations to the marking photo (``shift_px``, ``rotation_deg``,
        ``scale``, ``centre_px``: :func:`processing.acquire.bump.camera_moves`), with
        ``shot_id``.
    K, dist
        The calibration.
    """
    regs = [r for r in registrations if "shift_px" in r]
    if not regs:
        group.reason = "none of its shots could be registered to the marking photo"
        return group
    if len(boards) < MIN_REPOSE_BOARDS:
        group.reason = f"only {len(boards)} boards are posed (at least {MIN_REPOSE_BOARDS})"
        return group
    xyz, px = _marked_corners(boards, K, dist)
    marked = np.concatenate(xyz)
    at_mark = np.concatenate(px)
    centre = at_mark.mean(axis=0)
    per_shot = [image_motion(r, centre)(at_mark) for r in regs]
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    keep = np.ones(len(regs), bool)
    rvec: Any = np.zeros((3, 1))
    tvec: Any = np.zeros((3, 1))
    for _ in range(2):  # fit; leave out the shots a grazing flash confused; fit again
        obj = np.concatenate([marked] * int(keep.sum()))
        img = np.concatenate([q for q, k in zip(per_shot, keep, strict=True) if k])
        ok, rvec, tvec = cv2.solvePnP(
            obj, img, K, dist_arr, rvec, tvec, useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )  # fmt: skip
        if not ok:
            group.reason = "its image motion admits no rigid motion of the camera"
            return group
        proj, _ = cv2.projectPoints(marked, rvec, tvec, K, dist_arr)
        shot_rms = np.array(
            [float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - q) ** 2, axis=1))))
             for q in per_shot]
        )  # fmt: skip
        median = float(np.median(shot_rms))
        keep = shot_rms <= max(2.5 * median, 0.3)
        if keep.sum() < max(1, len(regs) // 2):
            keep = shot_rms <= np.median(shot_rms)
    miss = shot_rms[keep]
    rms = float(np.sqrt(np.mean(miss**2)))
    group.rms_px = rms
    group.corners_used = len(marked)
    group.photos = [str(r.get("shot_id", "")) for r, k in zip(regs, keep, strict=True) if k]
    if rms > MAX_REPOSE_RMS_PX:
        group.reason = (
            f"its shots' image motions fit one rigid motion of the camera only to {rms:.2f} px"
            f" RMS (at most {MAX_REPOSE_RMS_PX} px): the target or the camera moved other than"
            " in one knock"
        )
        return group
    group.R = cv2.Rodrigues(rvec)[0]
    group.t_mm = tvec.ravel().astype(np.float64)
    group.registered = (group.R.copy(), group.t_mm.copy())
    return group


# How well one shot's registration fixes a knock's image motion (a grazing flash moves it by
# a few tenths of a pixel: 0.2-0.6 px RMS about the group's median on the virtual rig); a
# camera position's motion pools its shots, σ = ANCHOR_SHOT_SIGMA_PX / √shots.
ANCHOR_SHOT_SIGMA_PX = 0.5
ANCHOR_MISS_MM = 8.0  # what a mirror ray typically misses its shot's flash point by


def refine_spheres_and_motions(
    spheres: list[SphereGeometry],
    shots: list[dict[str, np.ndarray | None]],
    frames: Sequence[int],
    motions: Sequence[tuple[np.ndarray, np.ndarray]],
    anchors_mm: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    plane_normal: np.ndarray | None = None,
    *,
    prior_mm: float = 3.0,
) -> tuple[list[SphereGeometry], list[tuple[np.ndarray, np.ndarray]], dict[str, Any]]:
    """The spheres' centres and the knocks' camera motions refined together on every shot's
    highlights.

    :func:`processing.acquire.lights.refine_sphere_centers` for a session taken from more than
    one camera position. What a knock's image motion leaves uncertain (its turn against its
    shift: at the target's depth they look alike) moves the spheres, which stand elsewhere, by
    about half a millimetre: enough to turn a mirror ray by 2°. The highlights tell: over all
    shots, the centres (in the marking camera's frame, moved within the table plane) and each
    moved camera's motion minimise the mirror rays' distances to their shot's flash point
    (robust loss), each motion held to what the registrations measured by the image of the
    ``anchors_mm`` (σ ``ANCHOR_SHOT_SIGMA_PX`` over the root of the position's shots: held
    loosely, a knock's motion trades with the spheres' centres, and the shots before it pay),
    the centres by a weak prior (σ ``prior_mm``).

    Parameters
    ----------
    shots : list of {sphere id: highlight (x, y) px or None}
    frames : per shot, 0 (the marking camera) or k ≥ 1 (``motions[k - 1]``)
    motions : (R, t) per moved camera position: ``X = R @ X_marked + t`` (mm)
    anchors_mm : (N, 3)
        Points of the target, marking frame (e.g. the boards' centres).

    Returns
    -------
    spheres : refined copies (marking frame)
    motions : refined (R, t)
    info : dict
        ``shots_used``, ``rms_before_mm``, ``rms_after_mm``, ``moves_mm`` per sphere,
        ``motion_changes`` (turn degrees, shift mm) per position.
    """
    from scipy.optimize import least_squares

    if len(frames) != len(shots):
        raise ValueError(f"{len(frames)} frames for {len(shots)} shots")
    ids = [sp.id for sp in spheres]
    use = [j for j, h in enumerate(shots) if sum(1 for i in ids if h.get(i) is not None) >= 3]
    info: dict[str, Any] = {"shots_used": len(use)}
    if len(use) < 3:
        info["reason"] = "fewer than 3 shots with 3 highlights: centres and motions kept"
        return spheres, list(motions), info
    if plane_normal is not None:
        n = np.asarray(plane_normal, float) / np.linalg.norm(plane_normal)
        e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        basis = np.stack([e1, np.cross(n, e1)])
    else:
        basis = np.eye(3)
    nb, ns, nm = len(basis), len(spheres), len(motions)
    c0 = [np.asarray(sp.center_mm, np.float64) for sp in spheres]
    R0 = [np.asarray(m[0], np.float64) for m in motions]
    t0 = [np.asarray(m[1], np.float64) for m in motions]
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    anchors = np.asarray(anchors_mm, np.float64).reshape(-1, 3)
    seen0 = [project_points(anchors @ R.T + t, K, dist_arr) for R, t in zip(R0, t0, strict=True)]
    anchor_sigma = [
        ANCHOR_SHOT_SIGMA_PX / math.sqrt(max(1, sum(1 for f in frames if f == k + 1)))
        for k in range(nm)
    ]

    def unpack(p: np.ndarray) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
        cs = [c0[j] + p[j * nb : (j + 1) * nb] @ basis for j in range(ns)]
        ms = []
        for k in range(nm):
            q = p[nb * ns + 6 * k : nb * ns + 6 * k + 6]
            turn = cv2.Rodrigues(q[:3].reshape(3, 1))[0]
            ms.append((turn @ R0[k], t0[k] + q[3:]))
        return cs, ms

    def residuals(p: np.ndarray) -> np.ndarray:
        cs, ms = unpack(p)
        out = []
        for j in use:
            h, f = shots[j], frames[j]
            o, d = [], []
            for c, sp in zip(cs, spheres, strict=True):
                xy = h.get(sp.id)
                if xy is None:
                    continue
                cc = c if f == 0 else ms[f - 1][0] @ c + ms[f - 1][1]
                ray = reflect_ray_on_sphere(np.asarray(xy, float), cc, sp.radius_mm, K, dist)
                if ray is not None:
                    o.append(ray[0])
                    d.append(ray[1])
            if len(o) < 3:
                out.append(np.zeros(3 * ns))
                continue
            o_a, d_a = np.array(o), np.array(d)
            try:
                x, _ = closest_point_to_rays(o_a, d_a)
            except ValueError:
                out.append(np.zeros(3 * ns))
                continue
            v = x[None] - o_a
            r = v - np.sum(v * d_a, axis=1, keepdims=True) * d_a
            out.append(np.pad(r.ravel(), (0, 3 * ns - r.size)))
        out.append(p[: nb * ns] / prior_mm * 3.0)
        for k, (R, t) in enumerate(ms):
            seen = project_points(anchors @ R.T + t, K, dist_arr)
            out.append(((seen - seen0[k]) / anchor_sigma[k] * ANCHOR_MISS_MM).ravel())
        return np.concatenate(out)

    p0 = np.zeros(nb * ns + 6 * nm)
    scale = np.concatenate([np.full(nb * ns, 0.5), np.tile([1e-3] * 3 + [0.5] * 3, nm)])
    r0 = residuals(p0)
    sol = least_squares(residuals, p0, loss="soft_l1", f_scale=10.0, x_scale=scale,
                        max_nfev=400)  # fmt: skip
    r1 = residuals(sol.x)
    k_rays = 3 * ns * len(use)
    info["rms_before_mm"] = float(np.sqrt(np.mean(r0[:k_rays] ** 2)))
    info["rms_after_mm"] = float(np.sqrt(np.mean(r1[:k_rays] ** 2)))
    cs, ms = unpack(sol.x)
    info["moves_mm"] = {
        sp.id: (c - c0[j]).tolist() for j, (sp, c) in enumerate(zip(spheres, cs, strict=True))
    }
    info["motion_changes"] = [
        {
            "turn_deg": math.degrees(
                float(np.linalg.norm(sol.x[nb * ns + 6 * k : nb * ns + 6 * k + 3]))
            ),
            "shift_mm": float(np.linalg.norm(sol.x[nb * ns + 6 * k + 3 : nb * ns + 6 * k + 6])),
        }
        for k in range(nm)
    ]
    refined = [
        SphereGeometry(sp.id, sp.circle_px, c, sp.radius_mm)
        for sp, c in zip(spheres, cs, strict=True)
    ]
    return refined, ms, info


__all__ = [
    "MAX_REPOSE_RMS_PX",
    "PoseGroup",
    "group_moved_shots",
    "refine_spheres_and_motions",
    "image_motion",
    "repose_group",
]
