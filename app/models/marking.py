"""Marking the target on a reference photo: corners, circles, undo/redo (Qt-free).

The Target page forwards mouse events in *image* pixel coordinates to :class:`TargetMarking`;
everything the operator can do (click the 4 corners of a board in order, snap to the true corner,
drag a corner, undo/redo, a sphere from 3 rim clicks or centre-and-drag, a gray card's quad) is
decided here, so tests drive it without a window.

Corner order (docs/design.md): 0, 1, 2, 3 counter-clockwise *as seen by the camera*, starting at the
board's marked corner. Image y points down, so a counter-clockwise quad has a negative shoelace
sum in image coordinates.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from processing.acquire.derived_records import BoardFitRecord
from processing.core.errors import InputError

# ---------------------------------------------------------------------------------------------
# Geometry (pure functions)


def signed_area(quad: np.ndarray) -> float:
    """Shoelace sum / 2 of a polygon (N, 2) in image pixels; < 0 is counter-clockwise on screen."""
    q = np.asarray(quad, dtype=np.float64)
    x, y = q[:, 0], q[:, 1]
    return float(0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def is_convex(quad: np.ndarray) -> bool:
    """True when the polygon (N, 2) is strictly convex (all turns the same way, none straight)."""
    q = np.asarray(quad, dtype=np.float64)
    d1 = np.roll(q, -1, axis=0) - q
    d2 = np.roll(q, -2, axis=0) - np.roll(q, -1, axis=0)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    scale = np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1) + 1e-12
    s = cross / scale
    return bool(np.all(s > 1e-3) or np.all(s < -1e-3))


def circle_from_3_points(p1, p2, p3) -> tuple[float, float, float]:
    """The circle (cx, cy, r) in pixels through 3 rim points; ValueError when they are collinear."""
    a = np.asarray([p1, p2, p3], dtype=np.float64)
    (x1, y1), (x2, y2), (x3, y3) = a
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    span = np.ptp(a, axis=0).max()
    if abs(d) < 1e-6 * max(span, 1.0) ** 2:
        raise ValueError(f"the 3 rim points {a.tolist()} are (nearly) on one line")
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / d
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / d
    return float(cx), float(cy), float(np.hypot(x1 - cx, y1 - cy))


def approximate_camera_matrix(image_size: tuple[int, int]) -> np.ndarray:
    """A 3×3 K for an uncalibrated photo (width, height): f = 1.2 × width, centred."""
    w, h = image_size
    f = 1.2 * w
    return np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])


def rectangle_fit_error(
    quad_px: np.ndarray, size_mm: tuple[float, float], K: np.ndarray
) -> tuple[float, float, np.ndarray]:
    """How well 4 image corners fit a rectangle of the given size seen by a camera K.

    Parameters
    ----------
    quad_px : (4, 2) float
        Corners 0..3 in pixels, in the DESIGN order.
    size_mm : (w, h)
        The rectangle's width (corner 0 → 1) and height (corner 0 → 3) in millimetres.
    K : (3, 3) float
        Camera matrix (no distortion is applied here).

    Returns
    -------
    rel_error : float
        RMS reprojection error of the best pose, divided by the quad's mean side in pixels
        (about 0 for a true rectangle of that aspect; the aspect or a wrong corner shows up here).
    distance_mm : float
        Distance from the camera to the rectangle's centre for that pose.
    normal : (3,) float
        The rectangle's normal (its z axis) in the camera frame for that pose.

    Notes
    -----
    Perspective alone barely constrains the aspect: a 100×60 quad seen face-on fits a 100×100
    square tilted by 53°. The size check of :class:`TargetMarking` therefore compares the tilt
    this pose implies with the board's nominal tilt relative to the top board.
    """
    w, h = float(size_mm[0]), float(size_mm[1])
    obj = np.array(
        [[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]],
        dtype=np.float64,
    )
    img = np.asarray(quad_px, dtype=np.float64).reshape(4, 1, 2)
    best: tuple[float, float, np.ndarray] = (float("inf"), float("nan"), np.full(3, np.nan))
    # IPPE's two solutions, plus SQPnP: IPPE alone can return the mirrored pose of a board seen
    # exactly face-on.
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=flag)
        except cv2.error:
            continue
        for rvec, tvec in zip(rvecs[:n], tvecs[:n], strict=True):
            proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
            d = proj.reshape(4, 2) - img.reshape(4, 2)
            e = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
            if e < best[0] and float(tvec.ravel()[2]) > 0:
                R, _ = cv2.Rodrigues(rvec)
                best = (e, float(np.linalg.norm(tvec)), R[:, 2].copy())
    err, dist, normal = best
    q = img.reshape(4, 2)
    side = np.mean(np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1))
    return float(err / max(side, 1e-9)), dist, normal


SNAP_DISTINCTNESS = 4.0  # the corner's response over the next strongest one near the click


def snap_to_corner(
    gray: np.ndarray | None, x: float, y: float, radius_px: float = 12.0
) -> tuple[float, float]:
    """The true corner near a click: the strongest corner within ``radius_px``, sub-pixel refined.

    Parameters
    ----------
    gray : (H, W) uint8 or float array, or None
        The reference photo in gray; None returns the click unchanged.
    x, y : float
        The click in image pixels.
    radius_px : float
        Search radius in image pixels (the view passes a few screen pixels divided by the zoom).

    Returns
    -------
    (x, y) : the snapped corner, or the click where no corner stands out within the radius
        (its corner response at least ``SNAP_DISTINCTNESS`` times any other's there).
    """
    if gray is None:
        return float(x), float(y)
    h, w = gray.shape[:2]
    r = int(max(5, round(radius_px)))
    x0, y0 = int(round(x)) - 2 * r, int(round(y)) - 2 * r
    x1, y1 = int(round(x)) + 2 * r + 1, int(round(y)) + 2 * r + 1
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        return float(x), float(y)
    x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    patch = np.asarray(gray[y0c:y1c, x0c:x1c], dtype=np.float32)
    if patch.max() - patch.min() < 8.0 * (1.0 if gray.dtype == np.uint8 else 1 / 255.0):
        return float(x), float(y)
    full = cv2.cornerMinEigenVal(patch, blockSize=5, ksize=3)
    yy, xx = np.mgrid[y0c:y1c, x0c:x1c]
    near = (xx - x) ** 2 + (yy - y) ** 2 <= r * r
    resp = np.where(near, full, 0.0)
    if resp.max() <= 0:
        return float(x), float(y)
    iy, ix = np.unravel_index(int(np.argmax(resp)), resp.shape)
    # Snap only to a corner that stands out in the whole patch (twice the radius): on a textured
    # material, or where boards abut, the strongest response near a click is often texture, and
    # a wrong snap is worse than none.
    peaks = (full == cv2.dilate(full, np.ones((5, 5), np.uint8))) & (full > 0)
    far = (xx - (ix + x0c)) ** 2 + (yy - (iy + y0c)) ** 2 > 9
    others = full[peaks & far]
    if others.size and others.max() * SNAP_DISTINCTNESS > resp[iy, ix]:
        return float(x), float(y)
    pt = np.array([[[float(ix + x0c), float(iy + y0c)]]], dtype=np.float32)
    g8 = gray if gray.dtype == np.uint8 else np.clip(gray * 255.0, 0, 255).astype(np.uint8)
    win = max(2, min(r // 2, 6))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    refined = cv2.cornerSubPix(g8, pt, (win, win), (-1, -1), crit).reshape(2)
    # cornerSubPix can wander on an L-shaped corner; keep it only if it stays near the peak.
    if np.hypot(*(refined - pt.reshape(2))) > win:
        refined = pt.reshape(2)
    # Where three or more regions meet (boards of the pyramid with thin gaps between them and
    # the background), the strongest corner is the meeting point of the gaps, up to a gap's
    # width from each board's own corner: the click is the better guess there.
    if _ring_crossings(gray, float(refined[0]), float(refined[1])) > JUNCTION_CROSSINGS:
        return float(x), float(y)
    return float(refined[0]), float(refined[1])


JUNCTION_CROSSINGS = 4  # an L-shaped corner crosses its ring twice, two abutting boards 4 times


def _ring_crossings(gray: np.ndarray, x: float, y: float, radius: float = 4.0) -> int:
    """How often a ring of ``radius`` px about (x, y) crosses its own mid-grey level."""
    a = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    mx = (x + radius * np.cos(a)).astype(np.float32)[None, :]
    my = (y + radius * np.sin(a)).astype(np.float32)[None, :]
    ring = cv2.remap(np.asarray(gray, dtype=np.float32), mx, my, cv2.INTER_LINEAR)[0]
    above = ring > 0.5 * (float(ring.max()) + float(ring.min()))
    return int(np.count_nonzero(above != np.roll(above, 1)))


# ---------------------------------------------------------------------------------------------
# The marking state machine


@dataclass(frozen=True)
class Element:
    """A thing to mark: a board or a gray card (a quad), or a sphere (a circle)."""

    kind: str  # "board" | "card" | "sphere" | "chart" (the optional colour chart)
    id: str
    index: int  # index into the target dict's list of that kind

    @property
    def key(self) -> str:
        return f"{self.kind}:{self.id}"


@dataclass(frozen=True)
class Warning_:
    """A problem with one element's marks, drawn at once beside it."""

    element: str
    code: str  # "not_convex" | "clockwise" | "size" | "distance"
    message: str


_LIST = {"board": "boards", "card": "gray_cards", "sphere": "spheres"}
CHART_ID = "color_chart"

Listener = Callable[[], None]


class TargetMarking:
    """The operator's marks on one reference photo, with undo/redo and validity warnings.

    Parameters
    ----------
    target : dict
        A target dict (docs/INTERFACES.md schema); copied, marks already in it are kept.
    gray : (H, W) array or None
        The reference photo in gray, for snapping; None disables snapping.
    image_size : (width, height)
        Pixel size of the reference photo.
    K : (3, 3) array or None
        The calibrated camera matrix; an approximate one is used without it.
    nominal_tilt_deg : dict or None
        Board id → nominal tilt from the top board in degrees (from the layout), for the size
        check.
    refine_quad : callable or None
        ``refine_quad(corners (4, 2)) -> (4, 2)``, applied to a board's quad once its 4th corner
        is clicked (e.g. :func:`processing.acquire.poses.refine_corners` on the photo, which finds
        the board's straight outline where the material's texture defeats a corner detector).
    """

    SIZE_TOLERANCE = 0.04  # relative RMS misfit of a rectangle of the board's aspect
    DISTANCE_TOLERANCE = 0.25  # relative spread of board distances from their median
    TILT_TOLERANCE_DEG = 15.0  # implied tilt vs the board's nominal tilt

    def __init__(
        self,
        target: dict[str, Any],
        *,
        gray: np.ndarray | None = None,
        image_size: tuple[int, int] | None = None,
        K: np.ndarray | None = None,
        nominal_tilt_deg: dict[str, float] | None = None,
        refine_quad: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        if "boards" not in target:
            raise InputError("the target has no 'boards' list")
        self._target = copy.deepcopy(target)
        for key in ("spheres", "gray_cards"):
            self._target.setdefault(key, [])
        self.gray = gray
        if image_size is None:
            image_size = (gray.shape[1], gray.shape[0]) if gray is not None else (2400, 1600)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.K = np.asarray(K, dtype=np.float64) if K is not None else None
        self.nominal_tilt_deg = dict(nominal_tilt_deg or {})
        self.refine_quad = refine_quad
        self.snap = gray is not None
        self.sphere_mode = "rim"  # "rim" (3 clicks) or "centre" (press at centre, drag)
        self._undo: list[dict] = []
        self._redo: list[dict] = []
        self._pending: list[list[float]] = []  # clicks of the element being marked
        self._drag: tuple[int, int] | None = None  # (corner index, pending?) while dragging
        self._drag_start: dict | None = None
        self._centre_drag: tuple[float, float] | None = None
        self._listeners: list[Listener] = []
        self.elements: list[Element] = (
            [Element("board", b["id"], i) for i, b in enumerate(self._target["boards"])]
            + [Element("sphere", s["id"], i) for i, s in enumerate(self._target["spheres"])]
            + [Element("card", c["id"], i) for i, c in enumerate(self._target["gray_cards"])]
        )
        if isinstance(self._target.get("color_chart"), dict):
            # optional: unclicked, processing looks for it (OpenCV's mcc detector)
            self.elements.append(Element("chart", CHART_ID, 0))
        if not self.elements:
            raise InputError("the target lists nothing to mark")
        self.current = self._first_unmarked() or self.elements[0]

    # -- events ----------------------------------------------------------------------------
    def subscribe(self, listener: Listener) -> Callable[[], None]:
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener) if listener in self._listeners else None

    def _emit(self) -> None:
        for cb in list(self._listeners):
            cb()

    # -- state -----------------------------------------------------------------------------
    @property
    def target(self) -> dict[str, Any]:
        """A copy of the target dict with every committed mark."""
        return copy.deepcopy(self._target)

    def _entry(self, el: Element) -> dict:
        if el.kind == "chart":
            return self._target["color_chart"]
        return self._target[_LIST[el.kind]][el.index]

    def marks(self, el: Element) -> list[list[float]] | None:
        """The element's committed corners (4×[x, y]) or circle ([cx, cy, r]); None if unmarked."""
        e = self._entry(el)
        return copy.deepcopy(e.get("circle_px") if el.kind == "sphere" else e.get("corners_px"))

    @property
    def pending(self) -> list[list[float]]:
        """Clicks of the current element not yet committed (fewer than its count)."""
        return [list(p) for p in self._pending]

    def is_marked(self, el: Element) -> bool:
        return self.marks(el) is not None

    @property
    def complete(self) -> bool:
        """Every element marked (the colour chart is optional)."""
        return all(self.is_marked(el) for el in self.elements if el.kind != "chart")

    def _first_unmarked(self) -> Element | None:
        return next((el for el in self.elements if not self.is_marked(el)), None)

    def element(self, key: str) -> Element:
        for el in self.elements:
            if el.key == key or el.id == key:
                return el
        raise KeyError(f"no board, sphere or card {key!r}")

    def select(self, key: str | Element) -> None:
        """Make an element current (drops unfinished clicks of the previous one)."""
        self.current = key if isinstance(key, Element) else self.element(key)
        self._pending = []
        self._emit()

    # -- undo ------------------------------------------------------------------------------
    def _snapshot(self) -> dict:
        return {
            "target": copy.deepcopy(self._target),
            "pending": copy.deepcopy(self._pending),
            "current": self.current,
        }

    def _restore(self, snap: dict) -> None:
        self._target = copy.deepcopy(snap["target"])
        self._pending = copy.deepcopy(snap["pending"])
        self.current = snap["current"]

    def _push_undo(self, snap: dict | None = None) -> None:
        self._undo.append(snap if snap is not None else self._snapshot())
        self._redo.clear()

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def undo(self) -> None:
        if self._undo:
            self._redo.append(self._snapshot())
            self._restore(self._undo.pop())
            self._emit()

    def redo(self) -> None:
        if self._redo:
            self._undo.append(self._snapshot())
            self._restore(self._redo.pop())
            self._emit()

    # -- mouse -----------------------------------------------------------------------------
    def _snap(self, x: float, y: float, radius_px: float) -> list[float]:
        if self.snap and self.current.kind != "sphere":
            x, y = snap_to_corner(self.gray, x, y, radius_px)
        return [float(x), float(y)]

    def _grab(self, x: float, y: float, grab_px: float) -> int | None:
        """Index of the current element's corner under the cursor (committed or pending)."""
        pts = self.marks(self.current) if self.current.kind != "sphere" else None
        pts = pts if pts is not None else self._pending
        if self.current.kind == "sphere":
            return None
        for i, (px, py) in enumerate(pts):
            if np.hypot(px - x, py - y) <= grab_px:
                return i
        return None

    def press(self, x: float, y: float, *, grab_px: float = 8.0, snap_px: float = 12.0) -> None:
        """A mouse press at image (x, y). ``grab_px``/``snap_px`` are in image pixels."""
        self._check_inside(x, y)
        el = self.current
        i = self._grab(x, y, grab_px)
        if i is not None:
            self._drag = (i, 0 if self.is_marked(el) else 1)
            self._drag_start = self._snapshot()
            return
        if el.kind == "sphere" and self.sphere_mode == "centre":
            self._drag_start = self._snapshot()
            self._centre_drag = (float(x), float(y))
            return
        if el.kind != "sphere" and self.is_marked(el):
            # a fifth click on a finished quad starts it over (undoable)
            self._push_undo()
            self._entry(el)["corners_px"] = None
            self._pending = []
        else:
            self._push_undo()
        self._pending.append(self._snap(x, y, snap_px))
        need = 3 if el.kind == "sphere" else 4
        if len(self._pending) == need:
            self._commit_pending()
        self._emit()

    def move(self, x: float, y: float) -> None:
        """The mouse moved with the button down (drags a corner or a circle's radius)."""
        if self._drag is not None:
            i, pending = self._drag
            if pending:
                self._pending[i] = [float(x), float(y)]
            else:
                self._entry(self.current)["corners_px"][i] = [float(x), float(y)]
            self._emit()
        elif self._centre_drag is not None:
            cx, cy = self._centre_drag
            r = float(np.hypot(x - cx, y - cy))
            if r > 0:
                self._entry(self.current)["circle_px"] = [cx, cy, r]
                self._emit()

    def release(self, x: float, y: float, *, snap_px: float = 12.0) -> None:
        """The button was released: a dragged corner snaps; a centre-drag circle is committed."""
        if self._drag is not None:
            i, pending = self._drag
            p = self._snap(x, y, snap_px)
            if pending:
                self._pending[i] = p
            else:
                self._entry(self.current)["corners_px"][i] = p
            self._drag = None
            if self._drag_start is not None:
                self._push_undo(self._drag_start)
            self._drag_start = None
            self._emit()
        elif self._centre_drag is not None:
            self.move(x, y)
            start = self._drag_start
            self._centre_drag = None
            self._drag_start = None
            if self.is_marked(self.current) and start is not None:
                self._push_undo(start)
                self._advance()
            self._emit()

    def click(self, x: float, y: float, **kw: float) -> None:
        """Press and release at one place (what a test or a quick click does)."""
        self.press(x, y, **{k: v for k, v in kw.items() if k in ("grab_px", "snap_px")})
        self.release(x, y, **{k: v for k, v in kw.items() if k == "snap_px"})

    def _check_inside(self, x: float, y: float) -> None:
        w, h = self.image_size
        if not (-0.5 <= x <= w + 0.5 and -0.5 <= y <= h + 0.5):
            raise ValueError(f"click ({x:.1f}, {y:.1f}) is outside the {w}×{h} photo")

    def _commit_pending(self) -> None:
        el = self.current
        if el.kind == "sphere":
            try:
                self._entry(el)["circle_px"] = list(circle_from_3_points(*self._pending))
            except ValueError:
                self._pending = self._pending[:2]  # the third click was in line: ask again
                return
        else:
            quad = np.asarray(self._pending, dtype=np.float64)
            if self.refine_quad is not None and el.kind == "board" and is_convex(quad):
                refined = np.asarray(self.refine_quad(quad), dtype=np.float64)
                if refined.shape == (4, 2) and np.all(np.isfinite(refined)):
                    quad = refined
            self._entry(el)["corners_px"] = quad.tolist()
        self._pending = []
        self._advance()

    def _advance(self) -> None:
        nxt = self._first_unmarked()
        if nxt is not None:
            self.current = nxt

    def set_marks(self, key: str, marks: list | None) -> None:
        """Set an element's marks directly (typed in, or copied); undoable."""
        el = self.element(key)
        self._push_undo()
        field_ = "circle_px" if el.kind == "sphere" else "corners_px"
        self._entry(el)[field_] = copy.deepcopy(marks)
        self._emit()

    def clear(self, key: str | None = None) -> None:
        """Remove an element's marks (the current one by default); undoable."""
        el = self.current if key is None else self.element(key)
        self.set_marks(el.key, None)
        self.current = el
        self._pending = []

    def copy_from(self, other_target: dict[str, Any]) -> list[str]:
        """Copy the marks of an earlier session's target (same rig: same ids); undoable.

        Returns the keys of the elements copied. Elements of this target that the other does not
        have, or has unmarked, are left as they are.
        """
        self._push_undo()
        copied = []
        for el in self.elements:
            if el.kind == "chart":
                continue  # a chart lies where it was put this time
            for other in other_target.get(_LIST[el.kind], []) or []:
                if other.get("id") != el.id:
                    continue
                field_ = "circle_px" if el.kind == "sphere" else "corners_px"
                if other.get(field_) is not None:
                    self._entry(el)[field_] = copy.deepcopy(other[field_])
                    copied.append(el.key)
        if not copied:
            self._undo.pop()
        self._pending = []
        self._advance()
        self._emit()
        return copied

    # -- validity --------------------------------------------------------------------------
    def warnings(self) -> list[Warning_]:
        """Every problem with the marks so far: not convex, clockwise order, size mismatch.

        The size check: each quad must fit a rectangle of its element's ``size_mm`` seen by the
        camera; for boards with a nominal tilt (``nominal_tilt_deg``) the tilt that fit implies,
        relative to the top board's, must agree within ``TILT_TOLERANCE_DEG``; and the boards'
        implied distances from the camera must agree within ``DISTANCE_TOLERANCE``.
        """
        out: list[Warning_] = []
        K = self.K if self.K is not None else approximate_camera_matrix(self.image_size)
        fits: dict[str, tuple[float, np.ndarray]] = {}
        for el in self.elements:
            if el.kind == "sphere":
                continue
            quad = self.marks(el)
            if quad is None:
                continue
            q = np.asarray(quad, dtype=np.float64)
            if not is_convex(q):
                msg = f"{el.id}: the 4 corners do not make a convex shape"
                out.append(Warning_(el.key, "not_convex", msg))
                continue
            if el.kind == "chart":
                continue  # its corners follow its patches (dark skin, bluish green, black, white)
            if signed_area(q) > 0:
                msg = (
                    f"{el.id}: corners go clockwise; click them counter-clockwise from the"
                    " marked corner"
                )
                out.append(Warning_(el.key, "clockwise", msg))
                continue
            size = self._entry(el).get("size_mm")
            if not size:
                continue
            rel, dist, normal = rectangle_fit_error(q, (size[0], size[1]), K)
            if rel > self.SIZE_TOLERANCE:
                msg = (
                    f"{el.id}: does not match a {size[0]:g}×{size[1]:g} mm rectangle"
                    f" (misfit {100 * rel:.0f}%)"
                )
                out.append(Warning_(el.key, "size", msg))
            elif el.kind == "board":
                fits[el.id] = (dist, normal)
        ref = next((b for b, t in self.nominal_tilt_deg.items() if t == 0 and b in fits), None)
        boards = [el.id for el in self.elements if el.kind == "board"]
        n0 = None
        if len(boards) >= 5 and all(b in fits for b in boards):
            # Every board placed: the pyramid is symmetric, so the sum of the normals points up;
            # far steadier than the top board alone, whose face-on pose is poorly conditioned
            # (0.5 px on its corners tilts it by several degrees).
            up = np.sum([fits[b][1] for b in boards], axis=0)
            n0 = up / np.linalg.norm(up)
        elif ref is not None:
            n0 = fits[ref][1]
        if n0 is not None:
            for bid, (_, n) in fits.items():
                if bid not in self.nominal_tilt_deg or (bid == ref and n0 is fits[ref][1]):
                    continue
                tilt = float(np.degrees(np.arccos(np.clip(abs(float(n @ n0)), 0.0, 1.0))))
                nominal = self.nominal_tilt_deg[bid]
                if abs(tilt - nominal) > self.TILT_TOLERANCE_DEG:
                    size = self._entry(self.element(bid))["size_mm"]
                    msg = (
                        f"{bid}: as a {size[0]:g}×{size[1]:g} mm board it would be tilted"
                        f" {tilt:.0f}° from the top board, not {nominal:g}°: check its corners"
                    )
                    out.append(Warning_(f"board:{bid}", "size", msg))
        if len(fits) >= 3:
            med = float(np.median([d for d, _ in fits.values()]))
            for bid, (d, _) in fits.items():
                if abs(d - med) > self.DISTANCE_TOLERANCE * med:
                    msg = (
                        f"{bid}: its size implies {d:.0f} mm from the camera, the other boards"
                        f" {med:.0f} mm: check its corners"
                    )
                    out.append(Warning_(f"board:{bid}", "distance", msg))
        return out

    def warnings_for(self, el: Element) -> list[Warning_]:
        return [w for w in self.warnings() if w.element == el.key]


# ---------------------------------------------------------------------------------------------
# The last processing's fit of each board, beside its marks


@dataclass(frozen=True)
class BoardFitNote:
    """What the last ``process`` said of a board's marks: a short label, a sentence, and
    whether it needs the operator's eye (a large residual, off the layout, not posed)."""

    short: str
    detail: str
    bad: bool


FIT_RESIDUAL_WARN_PX = 2.0  # a corner this far from the fitted pose: look at the marks again


def board_fit_notes(
    fits: dict[str, BoardFitRecord],
    processed_target: dict[str, Any] | None,
    marked_target: dict[str, Any],
) -> dict[str, BoardFitNote]:
    """Per board id, its note from the whole-target fit (``derived/geometry.json``).

    Parameters
    ----------
    fits : :func:`processing.acquire.derived_records.read_board_fits`
    processed_target : the session's saved target (the marks that processing used)
    marked_target : the marks on the page now; a board whose marks differ from the saved ones
        says so instead of showing a residual that no longer applies.
    """
    saved = {b.get("id"): b.get("corners_px") for b in (processed_target or {}).get("boards", [])}
    out = {}
    for b in marked_target.get("boards", []):
        bid = b.get("id")
        fit = fits.get(bid)
        if fit is None:
            continue
        if saved.get(bid) != b.get("corners_px"):
            out[bid] = BoardFitNote("marks changed", "marked again since the last processing:"
                                    " process again to see its fit", False)  # fmt: skip
            continue
        if not fit.ok:
            why = "; ".join(fit.problems) or "no pose"
            out[bid] = BoardFitNote("not posed", f"not posed by the last processing: {why}", True)
            continue
        res = "?" if fit.worst_residual_px is None else f"{fit.worst_residual_px:.2f} px"
        dev = (
            ""
            if fit.deviation_mm is None or fit.deviation_deg is None
            else f"; {fit.deviation_mm:.2f} mm, {fit.deviation_deg:.2f}° off its place in the"
            f" layout{' (held by it)' if fit.held_by_layout else ''}"
        )
        detail = f"last processing: worst corner {res} from the fitted pose{dev}"
        bad = bool(fit.off_layout) or (
            fit.worst_residual_px is not None and fit.worst_residual_px > FIT_RESIDUAL_WARN_PX
        )
        if fit.off_layout:
            detail += f"; named off the layout: {fit.off_layout}"
        out[bid] = BoardFitNote(res, detail, bad)
    return out
