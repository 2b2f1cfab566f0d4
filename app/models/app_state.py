"""The application's state behind the GUI (Qt-free): session, camera, calibration, target, capture.

Every GUI slot is one call into this module. Calls that can take long (connecting, a test shot,
detecting checkerboards, calibrating, estimating a shot) are plain blocking functions here; the GUI
runs them on a worker thread. The cheap ones (a click on the photo, binning a shot into the
coverage plot) run on the GUI thread.

Events: :class:`Events` is a tiny publish/subscribe hub. The capture runner calls its observers on
its own thread; the GUI forwards those to its thread through a signal before calling
:meth:`CaptureModel.on_run_event`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from app.models.coverage import RINGS, BoardFrame, CoverageModel, ring_of_tilt
from app.models.marking import TargetMarking
from app.models.qa import (
    SessionReference,
    ShotMetrics,
    decode_photo_file,
    flags_for,
    measure_shot,
)
from processing.core.directions import angular_distance_deg
from processing.core.errors import BtfcapError, InputError, SessionError
from processing.core.pool import available_cores
from processing.core.progress import CancelToken, Progress
from processing.core.resources import layout_resource, read_layout
from processing.core.rotations import rotation_between
from processing.store.durable import write_bytes_durably
from processing.store.plain_json import is_number
from processing.store.records import Target

Listener = Callable[[Any], None]

MEASURE_THREADS = 4  # photos a reopened session's capture page measures at once


class AppEvent(StrEnum):
    """What the application state announces; the payload each event carries is named here."""

    CAMERA = "camera"  # the camera's state text
    CALIBRATION = "calibration"  # a calibration photo (or None: the list changed)
    CALIBRATION_SAVED = "calibration_saved"  # the calibration result dict
    CAPTURE = "capture"  # None: the series state changed
    SHOT = "shot"  # a shot's QA result (or None)
    SESSION = "session"  # the session now open (or None)
    REFERENCE = "reference"  # the reference photo's path
    MARKING = "marking"  # the marking model
    TARGET_SAVED = "target_saved"  # the target dict stored in the session
    PROCESSED = "processed"  # the process stages' results


class Events:
    """Publish/subscribe by :class:`AppEvent`; listeners get one payload argument.

    A name that is not an :class:`AppEvent` is refused where it is written (``ValueError``), so a
    misspelt subscription fails at once instead of never firing.
    """

    def __init__(self) -> None:
        self._listeners: dict[AppEvent, list[Listener]] = {}
        self._lock = threading.Lock()

    def subscribe(self, name: AppEvent | str, listener: Listener) -> Callable[[], None]:
        """Call ``listener(payload)`` on every ``emit(name, payload)``; returns the unsubscribe."""
        name = AppEvent(name)
        with self._lock:
            self._listeners.setdefault(name, []).append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners.get(name, []):
                    self._listeners[name].remove(listener)

        return unsubscribe

    def emit(self, name: AppEvent | str, payload: Any = None) -> None:
        """Call every listener of ``name`` with ``payload``, in the calling thread."""
        name = AppEvent(name)
        with self._lock:
            listeners = list(self._listeners.get(name, []))
        for cb in listeners:
            cb(payload)


def load_layout(name: str = "pyramid13") -> dict[str, Any]:
    """The target layout ``name``: a shipped one (package data,
    :mod:`processing.core.resources`) or a layout file's path, as processing reads a target's
    layout (:func:`processing.acquire.layout.load_layout`), checked by :func:`check_layout`."""
    from processing.acquire.layout import load_layout as read_any
    from processing.acquire.layout import names_a_file

    if names_a_file(name):
        return check_layout(read_any(name), Path(name))
    return check_layout(read_layout(name), layout_resource(name))


def check_layout(layout: Any, path: Any = None) -> dict[str, Any]:
    """A layout, checked for what the application reads of it: ``boards`` (each an ``id`` and
    a ``size_mm``, maybe a ``tilt_deg`` or ``view_deg``), ``spheres`` (``id``, ``diameter_mm``)
    and ``gray_cards`` (``id``, ``size_mm``, maybe a ``reflectance``).

    Raises
    ------
    InputError
        Naming the file (``path``) and the first field that is not so.
    """

    def positive(v: Any) -> bool:
        return is_number(v) and v > 0

    if not isinstance(layout, dict):
        raise InputError(f"a layout must be a JSON object, got {type(layout).__name__}", path)
    if "boards" not in layout:
        raise InputError("the layout has no boards", path)
    for group in ("boards", "spheres", "gray_cards"):
        items = layout.get(group, [])
        if not isinstance(items, list):
            raise InputError(f"{group} must be a list, got {type(items).__name__}", path)
        for i, item in enumerate(items):
            where = f"{group}[{i}]"
            if not isinstance(item, dict):
                raise InputError(f"{where} must be an object, got {item!r}", path)
            if not (isinstance(item.get("id"), str) and item["id"]):
                raise InputError(f"{where}.id must be a non-empty string", path)
            if group == "spheres":
                if not positive(item.get("diameter_mm")):
                    raise InputError(f"{where}.diameter_mm must be a positive number", path)
                continue
            size = item.get("size_mm")
            if not (isinstance(size, list) and len(size) == 2 and all(map(positive, size))):
                raise InputError(f"{where}.size_mm must be [width, height] in mm, got {size!r}",
                                 path)  # fmt: skip
            view = item.get("view_deg")
            if "tilt_deg" in item and not is_number(item["tilt_deg"]):
                raise InputError(f"{where}.tilt_deg must be a number", path)
            if view is not None and not (isinstance(view, list) and view and is_number(view[0])):
                raise InputError(f"{where}.view_deg must be [theta, phi] in degrees", path)
            refl = item.get("reflectance")
            if refl is not None and not (positive(refl) and refl <= 1):
                raise InputError(f"{where}.reflectance must be within (0, 1]", path)
    return layout


def target_from_layout(layout: dict[str, Any]) -> dict[str, Any]:
    """An unmarked target dict (docs/INTERFACES.md schema) from a layout."""
    return {
        "layout": layout.get("name", layout.get("layout", "pyramid13")),
        "boards": [
            {"id": b["id"], "size_mm": list(b["size_mm"]), "corners_px": None}
            for b in layout["boards"]
        ],
        "spheres": [
            {"id": s["id"], "diameter_mm": s["diameter_mm"], "circle_px": None}
            for s in layout.get("spheres", [])
        ],
        "gray_cards": [
            {
                "id": c["id"],
                "reflectance": c.get("reflectance", 0.18),
                "size_mm": list(c["size_mm"]),
                "corners_px": None,
            }
            for c in layout.get("gray_cards", [])
        ],
        # a ColorChecker Classic, if one is in the scene (optional: found when not clicked)
        "color_chart": {"corners_px": None},
    }


def nominal_tilts(layout: dict[str, Any] | None) -> dict[str, float]:
    """Board id → nominal tilt in degrees from a layout.

    ``tilt_deg`` when a board has one, else the θ of its ``view_deg`` (the pyramid's boards are
    aimed so the camera above sees each from that direction, so θ_v is the tilt from the top).
    """
    out: dict[str, float] = {}
    for b in (layout or {}).get("boards", []):
        if "tilt_deg" in b:
            out[b["id"]] = float(b["tilt_deg"])
        elif "view_deg" in b:
            out[b["id"]] = float(b["view_deg"][0])
    return out


def list_cameras() -> list[tuple[str, str]]:
    """(URI, description) of the cameras that can be used now; the simulated rig is always there.

    Uses the rig package's device listing when it is available (what ``btfcap devices`` shows).
    """
    found: list[tuple[str, str]] = [("sim://", "Simulated rig (virtual camera, for a dry run)")]
    try:
        from rig import devices  # type: ignore[attr-defined]

        for d in devices.list_devices():
            uri = d.get("uri") if isinstance(d, dict) else getattr(d, "uri", None)
            if uri and uri != "sim://":
                desc = d.get("description", "") if isinstance(d, dict) else str(d)
                found.append((uri, desc))
    except Exception:  # no listing yet, or a backend failing to enumerate: keep what we have
        pass
    return found


# ---------------------------------------------------------------------------------------------
# Camera


class CameraModel:
    """The connected camera: connect, describe, test shot. All calls block (run in a worker)."""

    def __init__(self, events: Events) -> None:
        self.events = events
        self.uri = ""
        self.camera: Any = None
        self.state = "not connected"
        self.description: dict[str, Any] = {}
        self._lock = threading.Lock()

    def _set(self, state: str) -> None:
        self.state = state
        self.events.emit(AppEvent.CAMERA, state)

    def connect(self, uri: str, timeout_s: float = 5.0) -> dict[str, Any]:
        """Open and connect the camera a URI names; returns its description."""
        from rig.uri import open_camera

        uri = uri.strip()
        if not uri:
            raise InputError("type a camera URI (e.g. sim://) or pick one from the list")
        self.disconnect()
        self._set(f"connecting to {uri}")
        try:
            cam = open_camera(uri)
            cam.connect(timeout_s=timeout_s)
        except Exception as exc:
            self._set("not connected")
            if isinstance(exc, BtfcapError):
                raise
            raise InputError(f"cannot connect: {exc}", uri) from exc
        with self._lock:
            self.camera, self.uri = cam, uri
            self.description = dict(cam.describe())
        self._set("connected")
        return self.description

    @property
    def connected(self) -> bool:
        return self.camera is not None

    def note(self, state: str) -> None:
        """Show what the capture runner is doing with the camera (it owns it during a run)."""
        if self.camera is not None:
            self._set(state)

    def disconnect(self) -> None:
        with self._lock:
            cam, self.camera = self.camera, None
        if cam is not None:
            try:
                cam.close()
            finally:
                self._set("not connected")

    def _require(self) -> Any:
        cam = self.camera
        if cam is None:
            raise InputError("connect a camera first")
        return cam

    def read_controls(self) -> tuple[dict[str, Any], Any]:
        """The camera's settings (``rig.controls.CameraSetting`` by name) and its battery and
        card (``rig.controls.CameraState``)."""
        cam = self._require()
        return cam.settings(), cam.camera_state()

    def set_setting(self, name: str, value: str) -> tuple[dict[str, Any], Any]:
        """Set one setting, then read every setting back (what the camera now says)."""
        cam = self._require()
        cam.set_setting(name, value)
        return self.read_controls()

    def test_shot(self, timeout_s: float = 15.0) -> tuple[bytes, str]:
        """Fire once and return the photo's bytes and name (not stored as a shot)."""
        cam = self.camera
        if cam is None:
            raise InputError("connect a camera first")
        self._set("test shot")
        try:
            status = cam.fire(press_s=0.1)
            status.wait(timeout_s=timeout_s)
            delivery = cam.receive(timeout_s=timeout_s)
            return delivery.read_bytes(), delivery.name
        finally:
            self._set("connected" if self.camera is not None else "not connected")


# ---------------------------------------------------------------------------------------------
# Calibration


@dataclass
class CalPhoto:
    name: str
    path: Path
    corners: np.ndarray | None = None  # detected inner corners (N, 2), px
    detected: bool | None = None  # None: not looked at yet
    rejected: bool = False
    error_px: float | None = None
    reason: str = ""


class CalibrationModel:
    """Checkerboard photos, their detections, rejections and the calibration result."""

    def __init__(self, events: Events) -> None:
        self.events = events
        self.session: Any = None
        self.pattern_size: tuple[int, int] = (9, 6)
        self.square_mm: float = 25.0
        self.photos: list[CalPhoto] = []
        self.result: Any = None  # processing.acquire.calibration.CalibrationResult

    def bind(self, session: Any) -> None:
        self.session = session
        self.photos = [CalPhoto(p.name, p) for p in session.calibration_photos] if session else []
        pattern = ((session.calibration or {}).get("pattern") if session else None) or {}
        if pattern.get("inner_corners"):
            self.pattern_size = tuple(pattern["inner_corners"])  # type: ignore[assignment]
            self.square_mm = float(pattern.get("square_mm", self.square_mm))
        self.result = None
        self.events.emit(AppEvent.CALIBRATION, None)

    def set_pattern(self, cols: int, rows: int, square_mm: float) -> None:
        if cols < 2 or rows < 2 or square_mm <= 0:
            raise ValueError(f"bad chessboard: {cols}×{rows} inner corners, {square_mm} mm squares")
        if (cols, rows) != self.pattern_size:
            for p in self.photos:
                p.corners, p.detected = None, None
        self.pattern_size, self.square_mm = (int(cols), int(rows)), float(square_mm)

    def add_photo(self, data: bytes | Path, name: str) -> CalPhoto:
        """Store a checkerboard photo in the session's ``calibration/``."""
        if self.session is None:
            raise SessionError("open or create a session first")
        path = Path(self.session.add_calibration_photo(data, name))
        photo = CalPhoto(path.name, path)
        self.photos.append(photo)
        self.events.emit(AppEvent.CALIBRATION, photo)
        return photo

    def photo(self, name: str) -> CalPhoto:
        for p in self.photos:
            if p.name == name:
                return p
        raise KeyError(name)

    def detect(self, name: str) -> CalPhoto:
        """Find the chessboard's corners in one photo (blocking: about 0.1–1 s)."""
        import cv2

        from processing.acquire.calibration import detect_chessboard

        p = self.photo(name)
        img = cv2.imread(str(p.path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            p.detected, p.reason = False, "cannot be read as an image"
            return p
        p.corners = detect_chessboard(img, self.pattern_size)
        p.detected = p.corners is not None
        c, r = self.pattern_size
        p.reason = "" if p.detected else f"no {c}×{r} chessboard found"
        return p

    def set_rejected(self, name: str, rejected: bool) -> None:
        self.photo(name).rejected = rejected
        self.events.emit(AppEvent.CALIBRATION, self.photo(name))

    def calibrate(
        self, progress: Callable[[Progress], None] | None = None, cancel: CancelToken | None = None
    ) -> Any:
        """Detect what is not yet detected, then calibrate from the photos not rejected."""
        from processing.acquire.calibration import calibrate_points

        todo = [p for p in self.photos if not p.rejected]
        for i, p in enumerate(todo):
            if cancel is not None:
                cancel.raise_if_cancelled()
            if p.detected is None:
                self.detect(p.name)
            if progress:
                progress(Progress("detecting", i + 1, len(todo), p.name))
        used = [(p, p.corners) for p in todo if p.detected and p.corners is not None]
        if len(used) < 3:
            raise InputError(
                f"calibration needs at least 3 photos with a detected chessboard, got {len(used)}"
            )
        import cv2

        from processing.acquire.calibration import board_object_points

        first_path = used[0][0].path
        first = cv2.imread(str(first_path), cv2.IMREAD_GRAYSCALE)
        if first is None:  # removed or damaged since its corners were found
            raise InputError("cannot be read as an image", first_path)
        size = (first.shape[1], first.shape[0])
        template = board_object_points(self.pattern_size, self.square_mm)
        res = calibrate_points(
            [template] * len(used),
            [corners for _, corners in used],
            size,
            names=[p.name for p, _ in used],
        )
        res.pattern = {"inner_corners": list(self.pattern_size), "square_mm": self.square_mm}
        by_name = {r.name: r for r in res.images}
        for p in self.photos:
            r = by_name.get(p.name)
            p.error_px = r.error_px if r else None
            if r is not None and not r.used:
                p.reason = r.reason
        self.result = res
        if progress:
            progress(Progress("calibrating", 1, 1, f"RMS {res.rms_px:.3f} px"))
        return res

    def save(self) -> None:
        if self.session is None or self.result is None:
            raise SessionError("calibrate first")
        self.session.set_calibration(self.result.to_dict())
        self.events.emit(AppEvent.CALIBRATION_SAVED, self.result)


# ---------------------------------------------------------------------------------------------
# Capture


@dataclass
class ShotResult:
    """What the Capture page shows of one shot."""

    shot_id: str
    path: Path
    flags: dict[str, str] = field(default_factory=dict)
    highlights: list[tuple[str, float, float]] = field(default_factory=list)
    cards: dict[str, float] = field(default_factory=dict)
    flash_mm: list[float] | None = None
    directions: dict[str, tuple[float, float]] = field(default_factory=dict)
    rejected: bool = False


LEVEL_TOP_ABOVE_DEG = 4.0


def level_top_board(poses: dict[str, Any], top_id: str, tilts: dict[str, float]) -> np.ndarray:
    """The top board's rotation (3, 3), levelled on the rest of the pyramid when it can be.

    A board seen face-on has a poorly conditioned tilt: on the virtual rig at 900×600, half a
    pixel on its corners tilts its pose by up to 8°, and every light direction of the top plot
    with it. The tilted boards are well conditioned, and the pyramid's rings are symmetric, so the
    sum of their normals points along the top board's normal. With every tilted board of a ring
    placed, the top board's normal is turned onto that direction (its in-plane rotation kept)
    when the two disagree by more than ``LEVEL_TOP_ABOVE_DEG``: real boards sit a degree or two
    off their nominal angles, so a good top pose is better than the levelled one.
    """
    R = poses[top_id].R
    rings: dict[str, list[str]] = {}
    for bid, t in tilts.items():
        if t > 0:
            rings.setdefault(ring_of_tilt(t), []).append(bid)
    full = [ids for ids in rings.values() if len(ids) >= 4 and all(b in poses for b in ids)]
    if not full:
        return R
    up = np.sum([poses[b].R[:, 2] for ids in full for b in ids], axis=0)
    up /= np.linalg.norm(up)
    n = R[:, 2]
    if float(angular_distance_deg(n, up)) <= LEVEL_TOP_ABOVE_DEG:
        return R  # its own pose agrees with the pyramid: keep it (the boards are not perfect)
    return rotation_between(n, up) @ R


def board_frames(target: Target, calibration: dict[str, Any], layout: dict | None):
    """Board poses in the world frame (the top board's: origin at its centre, z its normal).

    Returns (frames, poses_cam): ``frames`` for the coverage model, ``poses_cam`` board id →
    :class:`processing.acquire.poses.BoardPose` in the camera frame. Boards not marked or not
    solvable are left out.
    """
    from processing.acquire.calibration import intrinsics_from_dict
    from processing.acquire.poses import board_pose

    K, dist, _ = intrinsics_from_dict(calibration)
    tilts = nominal_tilts(layout)
    poses = {}
    for b in target.boards:
        if b.corners_px is None or b.size_mm is None:
            continue
        pose = board_pose(np.asarray(b.corners_px), b.size_mm, K, dist)
        if pose.ok:
            poses[b.id] = pose
    if not poses:
        raise InputError("no board could be placed: mark the boards' corners first")
    top_id = next((b for b, t in tilts.items() if t == 0 and b in poses), None)
    top_id = top_id or ("top" if "top" in poses else next(iter(poses)))
    R0, t0 = level_top_board(poses, top_id, tilts), poses[top_id].t
    frames = []
    for bid, pose in poses.items():
        R_w = R0.T @ (R0 if bid == top_id else pose.R)
        c_w = R0.T @ (pose.t - t0)
        if bid in tilts:
            ring = ring_of_tilt(tilts[bid])
        else:
            tilt = float(np.degrees(np.arccos(np.clip(R_w[2, 2], -1, 1))))
            ring = ring_of_tilt(tilt)
        frames.append(BoardFrame(bid, ring, R_w, c_w))
    return frames, poses, (R0, t0)


PAUSE_S = 300.0  # a gap longer than this between shots is a break, not the pace


def pace_s(arrivals: list[float], recent: int = 10) -> float | None:
    """Seconds per shot from the arrival times (monotonic s) of the last ``recent`` shots.

    The median gap, breaks (gaps over ``PAUSE_S``) left out; None with fewer than 2 gaps. Works
    for a series and for an operator who fires one shot at a time.
    """
    gaps = np.diff(np.asarray(arrivals[-(recent + 1) :], dtype=np.float64))
    gaps = gaps[(gaps > 0) & (gaps <= PAUSE_S)]
    return float(np.median(gaps)) if len(gaps) >= 2 else None


class CaptureModel:
    """Shots of this session with their flags, estimates and the coverage per ring."""

    def __init__(self, events: Events) -> None:
        self.events = events
        self.session: Any = None
        self.layout: dict | None = None
        self.coverage = CoverageModel()
        self.results: dict[str, ShotResult] = {}
        self.unreadable: list[str] = []  # stored photos prepare could not read, with why
        self.reference = SessionReference()
        self.runner: Any = None
        self.target_count = 100
        self.interval_s = 0.0
        self._world: tuple[np.ndarray, np.ndarray] | None = None
        self._frames: list[BoardFrame] = []
        self._times: list[float] = []
        self._spheres: list[Any] = []  # processing.acquire.lights.SphereGeometry
        self._K: np.ndarray | None = None
        self._dist: np.ndarray | None = None
        self._lock = threading.Lock()

    def bind(self, session: Any, layout: dict | None) -> None:
        self.session, self.layout = session, layout
        self.results.clear()
        self.unreadable = []
        self.reference = SessionReference()
        self.coverage = CoverageModel()
        self._frames, self._world = [], None
        self.events.emit(AppEvent.CAPTURE, None)

    def prepare(self, reference: Path | None = None) -> list[str]:
        """Place the boards from the marks and the calibration, locate the spheres on the
        reference photo; returns what is missing (blocking: run it in a worker). A stored photo
        that cannot be read is left out (a reference photo: the spheres are placed from their
        marked rims) and listed in :attr:`unreadable`."""
        missing = []
        self.unreadable = []
        s = self.session
        if s is None:
            return ["a session"]
        if not s.calibration:
            missing.append("the camera calibration (Calibrate page)")
        marks = Target.read(s.target or {}, Path(s.path) / "session.json")  # names a bad field
        if not any(b.corners_px for b in marks.boards):
            missing.append("the board corners (Target page)")
        if missing:
            return missing
        frames, _, world = board_frames(marks, s.calibration, self.layout)
        self._frames, self._world = frames, world
        self._locate_spheres(marks, reference)
        self.coverage = CoverageModel.from_poses(frames)
        # Shots already in the session count too (a reopened session, a resumed capture): those
        # of this run are binned again, the others estimated again (the estimate is not stored):
        # their photos measured side by side, then judged in capture order, as they came
        todo = [sh for sh in s.shots if sh.id not in self.results and not sh.rejected]
        measured = dict(zip([sh.id for sh in todo], self._measure_many(todo), strict=True))
        for shot in s.shots:
            res = self.results.get(shot.id)
            if res is None:
                flags = dict(shot.flags)
                got = measured.get(shot.id)  # None: rejected, not measured
                est: dict[str, Any] = {}
                if isinstance(got, InputError):  # damaged since it was stored: the others count
                    flags["light_estimate"] = str(got)
                    self.unreadable.append(str(got))
                elif got is not None:
                    est = self._judge(*got)
                res = ShotResult(
                    shot.id,
                    Path(shot.path),
                    flags,
                    [tuple(h) for h in est.get("highlights", [])],
                    dict(est.get("cards", {})),
                    est.get("flash_mm"),
                    rejected=shot.rejected,
                )
                self.results[shot.id] = res
            if res.flash_mm is not None and not res.rejected:
                pts = self.coverage.add_flash(shot.id, np.asarray(res.flash_mm))
                res.directions = {p.board_id: (p.theta_deg, p.phi_deg) for p in pts}
        self.events.emit(AppEvent.CAPTURE, None)
        return []

    # -- per shot (runs on the runner's thread) ---------------------------------------------
    def _locate_spheres(self, marks: Target, reference: Path | None) -> None:
        """3-D centres of the marked spheres (on the reference photo when there is one)."""
        from processing.acquire.calibration import intrinsics_from_dict
        from processing.acquire.lights import (
            SphereGeometry,
            circle_rim,
            locate_sphere,
            sphere_center_from_rim,
        )

        s = self.session
        K, dist, _ = intrinsics_from_dict(s.calibration)
        self._K, self._dist = K, dist
        rgb = None
        if reference is not None and Path(reference).is_file():
            try:
                rgb = decode_photo_file(reference)
            except InputError as exc:  # then placed from their marked rims, as without one
                self.unreadable.append(str(exc))
        # The balls rest on the table beside the cards: the cards' plane fixes their depth (as
        # processing.acquire.pipeline does, so the live plot and the processed lights agree).
        from processing.acquire.pipeline import CARD_THICKNESS_MM
        from processing.acquire.poses import board_pose

        cards = []
        for g in marks.gray_cards:
            if g.corners_px and g.size_mm is not None:
                pose = board_pose(np.asarray(g.corners_px, float), g.size_mm, K, dist)
                if pose.ok:
                    cards.append(pose)
        table = None
        if len(cards) >= 3:
            nrm = np.mean([c.R[:, 2] for c in cards], axis=0)
            thick = float(s.settings.get("card_thickness_mm", CARD_THICKNESS_MM))
            table = (np.mean([c.t for c in cards], axis=0), nrm / np.linalg.norm(nrm), thick)
        spheres = []
        for sp in marks.spheres:
            c, diameter_mm = sp.circle_px, sp.diameter_mm
            if c is None or diameter_mm is None:
                continue
            if rgb is not None:
                geo, _notes = locate_sphere(rgb, sp.id, c, diameter_mm, K, dist, table=table)
            else:
                centre = sphere_center_from_rim(circle_rim(c), diameter_mm, K, dist)
                geo = SphereGeometry(sp.id, c, centre, 0.5 * diameter_mm)
            spheres.append(geo)
        self._spheres = spheres

    def estimate(self, shot_path: Path) -> dict[str, Any]:
        """The per-shot work: quality flags, highlights, card readings and the flash position.

        Called by :class:`app.runner.CaptureRunner` on its thread; returns a JSON-able dict
        whose ``flags`` the runner journals.
        """
        return self._judge(*self._measure(Path(shot_path)))

    def _measure(self, shot_path: Path) -> tuple[ShotMetrics, np.ndarray | None]:
        """A photo's metrics and its flash position (None without one): what depends on the
        photo alone (the flags also depend on the shots before it, :meth:`_judge`)."""
        rgb = decode_photo_file(shot_path)
        target = self.session.target if self.session is not None else None
        metrics = measure_shot(rgb, target)
        return metrics, self.estimate_flash(rgb, metrics)

    def _measure_many(
        self, shots: Sequence[Any]
    ) -> list[tuple[ShotMetrics, np.ndarray | None] | InputError]:
        """:meth:`_measure` of each shot's photo, in threads (decoding and measuring a 24 MP
        photo take about half a second, mostly outside the interpreter lock, so a reopened
        100-shot session waits a fraction of that per shot); the error naming the file for a
        photo that cannot be read."""

        def one(shot: Any) -> tuple[ShotMetrics, np.ndarray | None] | InputError:
            try:
                return self._measure(Path(shot.path))
            except InputError as exc:
                return exc

        # at most 4 photos in memory at once (about 300 MB each at 24 MP, with their planes)
        threads = max(1, min(available_cores(), MEASURE_THREADS, len(shots)))
        if threads == 1:
            return [one(shot) for shot in shots]
        with ThreadPoolExecutor(threads, thread_name_prefix="btfcap-measure") as pool:
            return list(pool.map(one, shots))

    def _judge(self, metrics: ShotMetrics, flash: np.ndarray | None) -> dict[str, Any]:
        """A measured shot's flags against the session's shots so far (which it then joins),
        with its highlights, card readings and flash position (none for a misfire)."""
        with self._lock:
            flags = flags_for(metrics, self.reference)
            self.reference.add(metrics, flags)
        out: dict[str, Any] = {
            "flags": flags,
            "highlights": [[h.sphere_id, h.x, h.y] for h in metrics.highlights if h.found],
            "cards": metrics.card_levels,
        }
        if "misfire" not in flags and flash is not None:
            out["flash_mm"] = [float(v) for v in flash]
        return out

    def estimate_flash(self, rgb: np.ndarray, metrics: Any) -> np.ndarray | None:
        """The flash position in world millimetres from the spheres' highlights, or None.

        :func:`processing.acquire.lights.estimate_flash`: the least-squares intersection of the
        mirror rays of the spheres located by :meth:`prepare`; None with fewer than 2 usable
        spheres.
        """
        from processing.acquire.lights import estimate_flash

        if self._world is None or len(self._spheres) < 2 or self._K is None:
            return None
        # the luminance around the spheres (what the highlights need) stands in for the photo
        image = metrics.lum if getattr(metrics, "lum", None) is not None else rgb
        est = estimate_flash(image, self._spheres, self._K, self._dist)
        if est.position_mm is None:
            return None
        R0, t0 = self._world
        return R0.T @ (np.asarray(est.position_mm, dtype=np.float64) - t0)

    # -- runner events (on the GUI thread) ------------------------------------------------
    def on_run_event(self, event: Any) -> ShotResult | None:
        """Bin a stored shot into the coverage plot and keep its flags; cheap (< 5 ms)."""
        if event.kind != "shot" or event.shot is None:
            return None
        rec = event.shot
        est = rec.estimate or {}
        res = ShotResult(
            rec.shot_id,
            Path(rec.path),
            dict(rec.flags),
            [tuple(h) for h in est.get("highlights", [])],
            dict(est.get("cards", {})),
            est.get("flash_mm"),
        )
        self.results[rec.shot_id] = res
        self._times.append(time.monotonic())
        if res.flash_mm is not None and self.coverage.boards:
            pts = self.coverage.add_flash(rec.shot_id, np.asarray(res.flash_mm))
            res.directions = {p.board_id: (p.theta_deg, p.phi_deg) for p in pts}
        self.events.emit(AppEvent.SHOT, res)
        return res

    def add_directions(self, shot_id: str, per_board: dict[str, tuple[float, float]]) -> None:
        """Bin a shot whose per-board light directions are known from elsewhere."""
        self.coverage.add_directions(shot_id, per_board)
        if shot_id in self.results:
            self.results[shot_id].directions = dict(per_board)
        self.events.emit(AppEvent.SHOT, self.results.get(shot_id))

    # -- control ----------------------------------------------------------------------------
    def make_runner(self, camera: Any, count: int, **kw: Any) -> Any:
        """A capture runner for ``count`` more shots, with the per-shot estimate."""
        from app.runner import CaptureRunner

        if self.session is None:
            raise SessionError("open or create a session first")
        if camera is None:
            raise InputError("connect a camera first (Setup page)")
        self.runner = CaptureRunner(
            camera,
            self.session,
            count=count,
            interval_s=self.interval_s,
            estimate=self.estimate,
            **kw,
        )
        return self.runner

    @property
    def running(self) -> bool:
        """A run was made and has not reported yet."""
        return self.runner is not None and self.runner.report is None

    def delete_shot(self, shot_id: str, reason: str = "deleted by the operator") -> None:
        """Reject a shot (the file stays on disk, processing leaves it out) and unplot it."""
        self.session.reject_shot(shot_id, reason)
        self.coverage.remove(shot_id)
        if shot_id in self.results:
            self.results[shot_id].rejected = True
        self.events.emit(AppEvent.SHOT, self.results.get(shot_id))

    def counters(self) -> dict[str, Any]:
        """Stored, flagged, rejected, left to take, and the time left (s) at the current pace."""
        kept = [r for r in self.results.values() if not r.rejected]
        flagged = sum(1 for r in kept if r.flags)
        left = max(0, self.target_count - len(kept))
        per_shot = pace_s(self._times)
        return {
            "stored": len(kept),
            "flagged": flagged,
            "rejected": sum(1 for r in self.results.values() if r.rejected),
            "left": left,
            "target": self.target_count,
            "eta_s": None if per_shot is None else per_shot * left,
        }

    def ring_snapshots(self) -> dict[str, Any]:
        return {r: self.coverage.ring(r) for r in RINGS}


# ---------------------------------------------------------------------------------------------
# The whole application


class AppState:
    """Session, camera, calibration, target marking and capture, with events for the views."""

    def __init__(self) -> None:
        self.events = Events()
        self.session: Any = None
        self.camera = CameraModel(self.events)
        self.calibration = CalibrationModel(self.events)
        self.capture = CaptureModel(self.events)
        self.layout: dict | None = None
        self.marking: TargetMarking | None = None
        self.reference_photo: Path | None = None

    # -- sessions ---------------------------------------------------------------------------
    def new_session(self, path: str | Path, target: dict | None = None) -> Any:
        from processing.store.session import Session

        if target is None:
            try:
                self.layout = load_layout()
                target = target_from_layout(self.layout)
            except InputError:
                target = None
        s = Session.create(Path(path), camera=self.camera.uri, target=target)
        self._bind(s)
        return s

    def open_session(self, path: str | Path) -> Any:
        from processing.store.session import Session

        s = Session.open(Path(path))
        self.layout = None  # the session's own (its target's), not the last session's
        self._bind(s)
        return s

    def close_session(self) -> None:
        if self.session is not None:
            self.session.close()
        self.session = None
        self.layout = None
        self.events.emit(AppEvent.SESSION, None)

    def _bind(self, session: Any) -> None:
        if self.session is not None and self.session is not session:
            self.session.close()
        self.session = session
        if self.layout is None:
            try:
                self.layout = load_layout((session.target or {}).get("layout", "pyramid13"))
            except InputError:
                self.layout = None
        ref = session.settings.get("reference_photo")
        self.reference_photo = Path(session.path) / ref if ref else None
        self.calibration.bind(session)
        self.capture.bind(session, self.layout)
        self.marking = None
        self.events.emit(AppEvent.SESSION, session)

    def require_session(self) -> Any:
        if self.session is None:
            raise SessionError("open or create a session first (File ▸ New session)")
        return self.session

    # -- reference photo and marking ---------------------------------------------------------
    def keep_reference_photo(self, data: bytes, name: str) -> Path:
        """Keep a photo (a test shot) as the session's reference photo for marking the target."""
        s = self.require_session()
        dest = Path(s.derived_dir) / f"reference_{Path(name).name}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_durably(dest, data)
        s.set_setting("reference_photo", str(dest.relative_to(s.path)))
        self.reference_photo = dest
        self.marking = None
        self.events.emit(AppEvent.REFERENCE, dest)
        return dest

    def reference_candidates(self) -> Iterator[Path]:
        if self.reference_photo is not None and self.reference_photo.is_file():
            yield self.reference_photo
        if self.session is not None:
            for shot in self.session.shots:
                if not shot.rejected and "misfire" not in shot.flags:
                    yield Path(shot.path)

    def marks_and_photo_size(self) -> tuple[dict[str, Any] | None, tuple[int, int] | None]:
        """The session's marks and the size of the photo they were clicked on (for drawing the
        boards over live view); the size is read from the photo's header once."""
        from app.models.live_view import photo_size_of

        target = self.session.target if self.session is not None else None
        if not target:
            return None, None
        ref = next(self.reference_candidates(), None)
        cached = getattr(self, "_ref_size", None)
        if cached is None or cached[0] != ref:
            cached = (ref, photo_size_of(ref))
            self._ref_size = cached
        return target, cached[1]

    def start_marking(self) -> TargetMarking:
        """A marking model on the reference photo (blocking: decodes it)."""
        import cv2

        s = self.require_session()
        target = s.target
        if target is None:
            if self.layout is None:
                self.layout = load_layout()
            target = target_from_layout(self.layout)
        photo = next(self.reference_candidates(), None)
        if photo is None:
            raise InputError("take a test shot first (Setup page): the target is marked on it")
        rgb = decode_photo_file(photo)
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        K = None
        if s.calibration:
            from processing.acquire.calibration import intrinsics_from_dict

            K = intrinsics_from_dict(s.calibration)[0]

        # Not refined on the board's outline (processing.acquire.poses.refine_corners) at click
        # time: on the virtual rig it takes 1 px clicks to within 0.7 px but moves exact clicks by
        # up to 0.9 px, which tilts the face-on top board by 8°. The per-click snap only takes
        # corners that stand out.
        self.marking = TargetMarking(
            target,
            gray=gray,
            K=K,
            nominal_tilt_deg=nominal_tilts(self.layout),
        )
        self.marking_rgb = rgb
        self.events.emit(AppEvent.MARKING, self.marking)
        return self.marking

    def save_marks(self) -> None:
        s = self.require_session()
        if self.marking is None:
            raise InputError("nothing marked yet")
        s.set_target(self.marking.target)
        self.events.emit(AppEvent.TARGET_SAVED, s.target)

    def copy_marks_from(self, other_session: str | Path) -> list[str]:
        """Copy marks from an earlier session with the same rig (read-only open)."""
        from processing.store.session import Session

        if self.marking is None:
            raise InputError("open the reference photo first")
        other = Session.open(Path(other_session), readonly=True)
        try:
            if not other.target:
                raise SessionError("that session has no marked target", other.path)
            return self.marking.copy_from(other.target)
        finally:
            other.close()
