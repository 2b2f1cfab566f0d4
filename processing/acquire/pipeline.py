"""From a session's photos to calibrated, normalised BTF slices and their statistics.

:func:`calibrate` solves the camera from the session's checkerboard photos and stores the result
in the session. :func:`process` then writes ``derived/``::

    derived/
      geometry.json        board, gray-card and sphere geometry (camera frame, mm) + diagnostics:
                           the whole-target fit, the table (docs/acquisition.md)
      registration.json    per shot: its image motion against the marking photo (bump guard)
      poses.json           after a knock of the tripod: each moved camera position's rigid
                           motion, or why it could not be re-posed (processing.acquire.repose)
      shots/<id>.json      per shot: flash position, highlights, card estimates, input hash
      spheres.json         the sphere centres refined on every shot's highlights
      lights.json          per shot: flash position and uncertainty, power, colour, flags
      vignetting.json      the lens's vignetting divided out, and where it came from
      color.json           the colour chart's 3 x 3 matrix and each patch's ΔE2000
      qa.json              per shot QA flags with reasons (also journalled in the session)
      maps/<board>.npz     per board: where its texels fall in the photos (remap tables), once
                           per calibration, pose and slice size (``maps/index.json``: summary;
                           ``maps/<pose>/``: a re-posed camera position's)
      slices/<id>_<board>.exr   each lit board, rectified, π L / E (half-float RGB, before the
                                BRDF rescale; ``index.json`` gives the factor)
      slices/index.json    per slice: shot, board, light and view (θ, φ) degrees, scale, hash
      stats/<id>_<board>.npz    per slice statistics (after the rescale)
      measured.npz         the :class:`~processing.btf.measured.MeasuredSet` reconstruction
                           consumes: every slice's statistics, the top view's images; the other
                           views' images by reference (their slices/*.exr, sha256, scale_rgb)

The work runs as named stages (:data:`PIPELINE`: ``geometry``, ``lights``, ``colour``, ``maps``,
``slices``, ``statistics``), each reading the session and the ``derived/`` files of the stages
before it and writing its own; ``process(..., stages=[NAME])`` runs one again alone. Every stage
skips what is up to date: a per-shot file records the hash of its inputs (the photo's SHA-256,
the geometry's hash, the settings it used), and files are written atomically (temp file +
rename), so an interrupted run resumes where it stopped. The per-shot and per-slice work runs in
worker processes (``workers``; :mod:`processing.acquire.process_work`), its results stored in
order, so ``derived/`` is byte-identical whatever their number. A photo that cannot be read, of
another size, with no usable highlight, or a misfire is flagged with the reason and processing
goes on with the rest.

Choices (Section 2 of the paper, where it leaves room):

* Irradiance per texel from the flash position and power (``processing.acquire.rectify``), rather
than
  one constant per board.
* A misfire (no lit card and no highlight) gives no slice; every card shadowed while the flash
  fired: the session's mean power is used and the shot flagged.
* Slices whose light is more grazing than ``MAX_THETA_I_DEG`` are left out (E → 0 there).
* The lens's vignetting is divided out of every photo: from the session's flat-field photo,
  else the typed ``vignetting_strength`` s of the natural ``1 − s (1 − cos⁴ α)``, else
  lensfun's profile of the lens the EXIF names (the ``lens`` extra), else none
  (:mod:`processing.acquire.flatfield`).
* A ColorChecker Classic in the scene (clicked, or found by OpenCV's ``mcc``) gives a 3 × 3
  colour matrix, applied to every slice, so slices are linear Rec.709
  (:mod:`processing.acquire.color`); without one the matrix is the identity and the summary
  notes ``no_color_chart``.

References
----------
Ngan & Durand, "Statistical Acquisition of Texture Appearance", EGSR 2006, Section 2.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.brdf import rescale_to_smooth_brdf
from processing.acquire.bump import Registration, board_tiles, judge_moves, structure_tiles
from processing.acquire.calibration import calibrate_images, intrinsics_from_dict
from processing.acquire.color import (
    COLOR_FILE,
    NO_CHART_FLAG,
    ColorCorrection,
    color_key,
    color_stage,
)
from processing.acquire.derived_records import geometry_is_sound, read_object
from processing.acquire.flatfield import LensVignetting, natural_vignetting, vignetting_for
from processing.acquire.graycards import (
    CardGeometry,
    intensity_from_samples,
    judge_session,
)
from processing.acquire.lights import (
    SphereGeometry,
    flash_from_highlights,
    locate_sphere,
    refine_sphere_centers,
)
from processing.acquire.poses import EdgeImages, gray_float32
from processing.acquire.process_work import (
    MAPS_DIR,
    BoardTodo,
    LightsContext,
    MapItem,
    MapsContext,
    RegistrationContext,
    ShotSlices,
    SliceItem,
    SlicesContext,
    StatsContext,
    analyze_slices,
    build_map_file,
    map_file_key,
    measure_shot,
    pose_map_key,
    rectify_shot,
)
from processing.acquire.rectify import DEFAULT_SIZE, board_directions, texel_jacobian_px
from processing.acquire.repose import (
    PoseGroup,
    group_moved_shots,
    refine_spheres_and_motions,
    repose_group,
)
from processing.acquire.target_fit import fit_marked_target, place_gray_cards
from processing.btf.footprint import with_footprint
from processing.btf.measured import (
    ImageRef,
    MeasuredSet,
    MeasuredSlice,
    load_measured_npz,
    save_measured,
    top_view_id,
    view_directions,
)
from processing.btf.reconstruct import with_relief_scale
from processing.core.errors import InputError, SessionError
from processing.core.pool import available_cores, ordered_map
from processing.core.progress import CancelToken, Progress, ProgressCallback, no_progress
from processing.formats.btf_io import decode_exr
from processing.formats.photos import read_metadata, read_photo, read_photo_samples
from processing.store.durable import write_bytes_durably, write_error
from processing.store.records import Calibration, Settings, Target
from processing.store.session import CHANGED_FLAG

PIPELINE_VERSION = 5
MAX_THETA_I_DEG = 80.0
REFERENCE_SHOTS = 3  # photos whose edges refine the clicked marks
DEFAULT_PATTERN = (9, 6)
DEFAULT_SQUARE_MM = 25.0
MEASURED_FILE = "measured.npz"
CARD_THICKNESS_MM = 0.5
# Lens models: Zhang's (radial k1, k2: his paper's model; stable with a dozen photos) or OpenCV's
# five coefficients (k1, k2, p1, p2, k3).
CALIBRATION_MODELS = {
    "zhang": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "full": 0,
}  # the gray cards' plane lies this far above the table


# --------------------------------------------------------------------------------------------
# Small helpers


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise write_error(exc, path.parent) from exc
    write_bytes_durably(path, data)  # a full disk names the file


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_durably(path, json.dumps(obj, indent=1, default=_json_default).encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer | np.bool_):
        return o.item()
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def _manifest_path(session: Any) -> Path:
    return Path(session.path) / "session.json"


def read_linear(path: Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """A photo as linear float32 RGB (H, W, 3); InputError naming the file when it cannot be."""
    return read_photo(path, expected_size=expected_size).pixels


def vignetting_map(
    K: np.ndarray, dist: np.ndarray, size: tuple[int, int], strength: float
) -> np.ndarray | None:
    """Relative illumination ``1 − s (1 − cos⁴ α)`` (H, W) float32 per photo pixel; None if s=0."""
    if not strength:
        return None
    return natural_vignetting(K, dist, size, strength)


def _lens_vignetting(
    session: Any, K: np.ndarray, dist: np.ndarray, size: tuple[int, int], shots: Sequence[Any]
) -> tuple[LensVignetting, str]:
    """The vignetting divided out of every photo (processing.acquire.flatfield) and a key that
    changes when it does."""
    typed = Settings.read(session.settings, _manifest_path(session))
    meta: dict[str, Any] = {"exif": {}, "exposure": {}}
    for shot in shots[:1]:
        try:
            with open(shot.path, "rb") as f:
                meta = read_metadata(f.read(1 << 20))
        except OSError:
            pass
    ff = typed.extra.get("flat_field_photo")
    lens = vignetting_for(
        Path(session.path), ff if isinstance(ff, str) else None, K, dist, size,
        typed.vignetting_strength, meta["exif"], meta["exposure"],
    )  # fmt: skip
    digest = None if lens.map is None else hashlib.sha256(lens.map.tobytes()).hexdigest()
    return lens, _sha({"summary": lens.summary(), "map": digest})


# --------------------------------------------------------------------------------------------
# Calibration


def calibrate(
    session: Any,
    *,
    pattern: tuple[int, int] | None = None,
    square_mm: float | None = None,
    progress: ProgressCallback | None = None,
) -> dict[str, Any]:
    """Calibrate the camera from the session's checkerboard photos; store and return the result.

    The chessboard's inner corners and square size come from the arguments, else the session
    setting ``calibration_pattern`` (``{"inner_corners": [9, 6], "square_mm": 25}``), else
    9 × 6 and 25 mm. The lens model is the setting ``calibration_model``: ``"zhang"`` (radial
    k1, k2; the default) or ``"full"`` (k1, k2, p1, p2, k3).

    Raises
    ------
    SessionError
        No checkerboard photos in the session.
    InputError
        Fewer than 3 photos with a detected board (the message lists why each failed).
    """
    report = progress or no_progress
    settings = Settings.read(session.settings, _manifest_path(session))
    cols, rows = pattern or settings.pattern or DEFAULT_PATTERN
    sq = float(square_mm or settings.square_mm or DEFAULT_SQUARE_MM)
    photos = list(session.calibration_photos)
    if not photos:
        raise SessionError(
            "no checkerboard photos in calibration/: add some (the GUI's Calibrate page or"
            " 'btfcap shoot') before calibrating",
            session.path,
        )
    report(Progress("calibrate", 0, len(photos), "detecting corners"))
    model = settings.calibration_model
    if model not in CALIBRATION_MODELS:
        raise SessionError(
            f"setting calibration_model {model!r} is not one of {', '.join(CALIBRATION_MODELS)}",
            session.path,
        )
    res = calibrate_images(
        [(p.name, p) for p in photos], (int(cols), int(rows)), sq,
        flags=CALIBRATION_MODELS[model], max_pixels=settings.max_pixels,
    )  # fmt: skip
    report(Progress("calibrate", len(photos), len(photos), f"RMS {res.rms_px:.3f} px"))
    d = res.to_dict()
    session.set_calibration(d)
    return d


# --------------------------------------------------------------------------------------------
# The inputs every stage shares


def _require_inputs(session: Any) -> tuple[np.ndarray, np.ndarray, tuple[int, int], dict]:
    cal = session.calibration
    if not cal:
        raise SessionError(
            f"no calibration yet: run 'btfcap calibrate {session.path}' first", session.path
        )
    Calibration.read(cal, _manifest_path(session))  # every field checked, naming it
    K, dist, size = intrinsics_from_dict(cal)
    target = session.target
    if not target or not target.get("boards"):
        raise SessionError("no target marks: click the boards' corners first", session.path)
    Target.read(target, _manifest_path(session))
    missing = [b["id"] for b in target["boards"] if not b.get("corners_px")]
    if missing:
        raise SessionError(f"boards not marked yet: {', '.join(missing)}", session.path)
    return K, dist, size, target


# Below this many photo pixels in all (shots x pixels) one process does the work: starting
# worker processes (~1 s each stage) would cost more than it saves.
_SMALL_SESSION_PIXELS = 32_000_000


def _worker_count(workers: int | None, n_shots: int, image_size: tuple[int, int]) -> int:
    if workers is not None:
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        return int(workers)
    if n_shots * image_size[0] * image_size[1] < _SMALL_SESSION_PIXELS:
        return 1
    return available_cores()


@dataclass
class StageRun:
    """What the stages of one :func:`process` call read from the session (read once).

    Attributes
    ----------
    session : processing.store.session.Session
        The session being processed.
    K, dist, image_size
        The camera's intrinsics and the photos' size (width, height) px, from the calibration.
    target : dict
        The manifest's target (validated).
    derived : Path
        The session's ``derived/`` folder.
    shots : list
        The shots that are not rejected, in capture order.
    current_sha : dict
        Each shot's SHA-256 as its bytes are now (not as the journal remembers them).
    changed : set of str
        Shots whose file changed on disk since it was stored.
    size : int
        Slice texture side, texels.
    brdf_rescale : bool
        Rescale the slices to the smoothed average BRDF.
    workers : int
        Worker processes per stage.
    report, cancel
        Progress callback and cancel token.
    """

    session: Any
    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    target: dict[str, Any]
    derived: Path
    shots: list[Any]
    current_sha: dict[str, Any]
    changed: set[str]
    size: int
    brdf_rescale: bool
    workers: int
    report: ProgressCallback
    cancel: CancelToken | None
    _lens: list[tuple[LensVignetting, str]] = field(default_factory=list)

    def shot_sha(self, shot: Any) -> Any:
        """What identifies a shot's bytes in the cache keys."""
        return self.current_sha.get(shot.id) or shot.sha256 or shot.size

    def lens(self) -> tuple[LensVignetting, str]:
        """The lens's vignetting (flat field, typed strength, lensfun or none) and its key
        (computed once; the geometry's key holds it, so every stage after follows it)."""
        if not self._lens:
            self._lens.append(
                _lens_vignetting(self.session, self.K, self.dist, self.image_size, self.shots)
            )
        return self._lens[0]

    def vignetting(self, geo: dict[str, Any]) -> np.ndarray | None:
        """The lens's relative illumination divided out of every photo."""
        return self.lens()[0].map

    def photo_of(self) -> dict[str, Path]:
        """Shot id → its photo."""
        return {s.id: Path(s.path) for s in self.shots}


def _stage_input(run: StageRun, stage: str, name: str) -> Any:
    """A ``derived/`` file an earlier stage wrote; naming that stage when it is missing."""
    path = run.derived / name
    doc = read_object(path)
    if not isinstance(doc, dict):
        raise SessionError(
            f"{name} is missing or unreadable: run 'btfcap process {run.session.path}"
            f" --stage {stage}' first",
            path,
        )
    return doc


def _json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, indent=1, default=_json_default).encode()


def _holds(path: Path, obj: Any) -> bool:
    """Whether a file holds exactly what writing ``obj`` would write."""
    try:
        return path.read_bytes() == _json_bytes(obj)
    except OSError:
        return False


# --------------------------------------------------------------------------------------------
# Stage "geometry": boards, cards, spheres -> geometry.json


def _geometry_inputs(run: StageRun) -> tuple[str, dict[str, Any], list[str], list[np.ndarray]]:
    """The geometry's cache key, its settings, and the reference shots (ids and photos)."""
    session = run.session
    typed = Settings.read(session.settings, _manifest_path(session))
    settings: dict[str, Any] = {
        "vignetting_strength": typed.vignetting_strength,
        "vignetting": run.lens()[1],  # every per-shot result after depends on it
        "card_thickness_mm": typed.card_thickness_mm,
        "target_tolerance": typed.target_tolerance.to_dict(),
    }
    ref_shots = []
    refs: list[np.ndarray] = []
    for shot in run.shots:
        if len(refs) >= REFERENCE_SHOTS:
            break
        try:
            refs.append(read_linear(shot.path, run.image_size))
            ref_shots.append(shot.id)
        except InputError:
            continue
    key = _sha(
        {
            "v": PIPELINE_VERSION,
            "cal": session.calibration,
            # the colour chart's marks are the colour stage's, not the geometry's
            "target": {k: v for k, v in run.target.items() if k != "color_chart"},
            "refs": ref_shots,
            "settings": settings,
        }
    )
    return key, settings, ref_shots, refs


def geometry_current(run: StageRun) -> bool:
    """Whether ``derived/geometry.json`` is what the geometry stage would write now."""
    old = read_object(run.derived / "geometry.json")
    return bool(old and old.get("hash") == _geometry_inputs(run)[0] and geometry_is_sound(old))


def geometry_stage(run: StageRun, force: bool = False) -> None:
    """Board poses, gray cards and spheres into ``derived/geometry.json``.

    Reads the session's calibration, target marks, settings and its first readable shots
    (whose edges refine the clicked marks). Skipped when up to date, unless ``force``.
    """
    session, K, dist, size, target = run.session, run.K, run.dist, run.image_size, run.target
    report = run.report
    key, settings, ref_shots, refs = _geometry_inputs(run)
    lens, lens_key = run.lens()
    vig_doc = {"hash": lens_key, **lens.summary()}
    if force or not _holds(run.derived / "vignetting.json", vig_doc):
        _write_json(run.derived / "vignetting.json", vig_doc)
    path = run.derived / "geometry.json"
    old = read_object(path)
    if not force and old and old.get("hash") == key and geometry_is_sound(old):  # else again
        return
    if not refs:
        raise SessionError("no shot could be read: nothing to process", session.path)
    report(Progress("geometry", 0, 3, "board poses"))
    # the corner refinement works on gray photos: convert each once, not once per board
    edges = EdgeImages([gray_float32(r) for r in refs])
    try:  # every board at once, held to the layout (processing.acquire.target_fit)
        tolerance = settings["target_tolerance"]
        if not isinstance(tolerance, dict):
            raise ValueError(f"must be an object {{position_mm, angle_deg}}, got {tolerance!r}")
        fit = fit_marked_target(target, K, dist, images=edges, tolerance_setting=tolerance)
    except ValueError as exc:
        raise SessionError(f"settings.target_tolerance: {exc}", _manifest_path(session)) from None
    boards = [
        {"id": b["id"], "size_mm": list(b["size_mm"]), **f.to_dict()}
        for b, f in zip(target["boards"], fit.boards, strict=True)
    ]
    report(Progress("geometry", 1, 3, "gray cards"))
    # On the layout's table when the target's pose is known (processing.acquire.target_fit).
    cards, table, table_summary = place_gray_cards(
        target.get("gray_cards", []), fit, K, dist, images=edges,
        card_thickness_mm=settings["card_thickness_mm"],
    )  # fmt: skip
    report(Progress("geometry", 2, 3, "spheres"))
    spheres = []
    for s in target.get("spheres", []):
        if not s.get("circle_px"):
            spheres.append({"id": s["id"], "ok": False, "problems": ["not marked"]})
            continue
        try:
            geo, notes = locate_sphere(
                refs[0], s["id"], tuple(s["circle_px"]), float(s["diameter_mm"]), K, dist,
                table=table,
            )  # fmt: skip
            spheres.append({**geo.to_dict(), "ok": True, "notes": notes})
        except InputError as exc:
            spheres.append({"id": s["id"], "ok": False, "problems": [str(exc)]})
    out = {
        "hash": key,
        "version": PIPELINE_VERSION,
        "reference_shots": ref_shots,
        "settings": settings,
        "image_size": list(size),
        "boards": boards,
        "target_fit": fit.summary(),
        "gray_cards": cards,
        "spheres": spheres,
        "table_normal": None if table is None else table[1].tolist(),
        "table": table_summary,
    }
    _write_json(path, out)
    report(Progress("geometry", 3, 3, "done"))


def _read_geometry(run: StageRun) -> dict[str, Any]:
    geo = _stage_input(run, "geometry", "geometry.json")
    if not geometry_is_sound(geo):
        raise SessionError(
            f"geometry.json is not sound: run 'btfcap process {run.session.path}"
            " --stage geometry' first",
            run.derived / "geometry.json",
        )
    return geo  # type: ignore[no-any-return]


# --------------------------------------------------------------------------------------------
# Stage "lights": per-shot light and card measurement (the per-shot work itself:
# processing.acquire.process_work) -> shots/<id>.json, registration.json, spheres.json,
# lights.json, qa.json


def _shot_highlights(rec: dict[str, Any]) -> dict[str, np.ndarray | None]:
    return {
        k: (None if v.get("xy_px") is None else np.asarray(v["xy_px"], float))
        for k, v in (rec.get("highlights") or {}).items()
    }


def _flash_and_cards(
    rec: dict[str, Any],
    spheres: list[SphereGeometry],
    cards: list[CardGeometry],
    K: np.ndarray,
    dist: np.ndarray,
) -> dict[str, Any]:
    """A shot's flash position (from its highlights) and the intensities its cards imply."""
    out: dict[str, Any] = {"flags": dict(rec.get("flags", {}))}
    if "highlights" not in rec:
        return out
    hl = _shot_highlights(rec)
    fl = flash_from_highlights(hl, spheres, K, dist)
    for sid, v in (rec.get("highlights") or {}).items():
        if v.get("xy_px") is None and sid in fl.spheres:
            fl.spheres[sid]["reason"] = v.get("reason") or "no highlight"
    out["flash"] = fl.to_dict()
    out["highlights_seen"] = sum(1 for v in hl.values() if v is not None)
    if fl.position_mm is None:
        out["flags"]["no_flash_position"] = fl.reason
        out["cards"] = {}
        return out
    est: dict[str, dict[str, Any]] = {}
    for c in cards:
        L = (rec.get("card_samples") or {}).get(c.id)
        if L is None:
            est[c.id] = {"intensity": None}
            continue
        I, lit = intensity_from_samples(np.asarray(L), c, fl.position_mm)
        est[c.id] = {"intensity": I.tolist(), "lit_fraction": lit}
    out["cards"] = est
    return out


def _registration_context(run: StageRun, geo: dict[str, Any]) -> RegistrationContext | None:
    """The marking photo's boards' tiles for the bump guard (processing.acquire.bump), or None
    when it cannot be read or too few boards are posed."""
    refs = geo.get("reference_shots") or []
    ref = next((s for s in run.shots if refs and s.id == refs[0]), None)
    quads = [np.asarray(b["corners_px"], float) for b in geo["boards"] if b.get("ok")]
    if ref is None or len(quads) < 3:
        return None
    try:
        photo = read_photo_samples(ref.path, expected_size=run.image_size)
    except InputError:
        return None
    tiles = board_tiles(quads, run.image_size)
    return RegistrationContext(tiles, structure_tiles(photo.linear, tiles, run.image_size))


def _camera_moves(
    run: StageRun, geo: dict[str, Any], raw: list[dict[str, Any] | None], dry: bool
) -> dict[str, dict[str, Any]]:
    """Which shots moved, from the registration each shot's measurement made
    (processing.acquire.bump), written to ``derived/registration.json`` (unless ``dry``)."""
    if not any(r is not None and "registration" in r for r in raw):
        return {}
    found: list[tuple[str, Registration | None | str]] = []
    keys = {}
    for shot, rec in zip(run.shots, raw, strict=True):
        if rec is None:
            continue
        keys[shot.id] = rec.get("base_hash") or rec.get("hash")
        if "unreadable" in rec["flags"]:
            found.append((shot.id, f"not registered: {rec['flags']['unreadable']}"))
        elif "registration" not in rec:
            found.append((shot.id, "not registered"))
        else:
            reg = rec["registration"]
            found.append((shot.id, None if reg is None else Registration.from_dict(reg)))
    out = {sid: {**e, "key": keys[sid]} for sid, e in judge_moves(found).items()}
    if not dry:
        refs = geo.get("reference_shots") or [None]
        _write_json(
            run.derived / "registration.json",
            {"geo": geo["hash"], "reference_shot": refs[0], "shots": out},
        )
    return out


def _shot_key(run: StageRun, shot: Any, geo: dict[str, Any]) -> str:
    """The cache key of a shot's measurement on the marked geometry (with its registration)."""
    return _sha({"geo": geo["hash"], "sha": run.shot_sha(shot), "file": shot.filename,
                 "registered": 1})  # fmt: skip


def _posed(rec: dict[str, Any]) -> bool:
    """Whether a shot's geometry is known: taken from where the target was marked, or
    re-posed after a knock."""
    return "camera_moved" not in rec["flags"] or bool(rec.get("pose"))


def _pose_groups(
    run: StageRun, geo: dict[str, Any], moves: dict[str, dict[str, Any]]
) -> list[PoseGroup]:
    """The moved shots' camera positions, each re-posed from its shots' registrations when it
    can be (processing.acquire.repose); ``derived/poses.json`` holds them (written once the
    spheres have refined the motions)."""
    runs = group_moved_shots(moves, [s.id for s in run.shots])
    if not runs:
        return []
    boards = [b for b in geo["boards"] if b.get("ok")]
    old = {
        g.get("key"): g for g in (read_object(run.derived / "poses.json") or {}).get("groups", [])
    }
    out: list[PoseGroup] = []
    for n, shots in enumerate(runs, 1):
        key = _sha({"geo": geo["hash"], "shots": shots,
                    "reg": [moves[s].get("key") for s in shots]})  # fmt: skip
        if key in old:
            out.append(PoseGroup.from_dict({**old[key], "id": f"pose{n}"}))
            continue
        g = PoseGroup(f"pose{n}", list(shots), key=key)
        out.append(g)
        if moves[shots[0]].get("too_far"):
            g.reason = "the knock moved the target beyond where its boards can be found again"
            continue
        regs = [{**moves[sid], "shot_id": sid} for sid in shots if moves[sid].get("moved")]
        repose_group(g, boards, regs, run.K, run.dist)
    return out


def _measure_posed(
    run: StageRun,
    geo: dict[str, Any],
    raw: list[dict[str, Any] | None],
    groups: list[PoseGroup],
    marked: LightsContext,
    dry: bool,
) -> list[dict[str, Any] | None] | None:
    """Each re-posed shot's highlights and card samples measured on its own camera position's
    geometry (and a shot re-posed before but not now, on the marked one again); None when
    ``dry`` and one needs measuring."""
    group_of = {sid: g for g in groups if g.ok for sid in g.shot_ids}
    todo: dict[str, list[tuple[int, Any, str, str]]] = {}
    for j, shot in enumerate(run.shots):
        rec = raw[j]
        if rec is None:
            continue
        base = _shot_key(run, shot, geo)
        g = group_of.get(shot.id)
        if g is not None:
            key = _sha({"marked": base, "pose": g.key})
            if rec.get("hash") != key or rec.get("pose") != g.id:
                todo.setdefault(g.id, []).append((j, shot, key, base))
        elif rec.get("pose"):
            todo.setdefault("", []).append((j, shot, base, base))
    if not todo:
        return raw
    if dry:
        return None
    K, dist = run.K, run.dist
    contexts = {
        g.id: dataclasses.replace(
            marked,
            spheres=[g.sphere(sp, K, dist) for sp in marked.spheres],
            cards=[g.card(c) for c in marked.cards],
        )
        for g in groups
        if g.ok
    }
    contexts[""] = marked
    for pose, items in todo.items():
        measured = ordered_map(
            measure_shot, [shot for _, shot, _, _ in items], contexts[pose],
            workers=min(run.workers, len(items)), cancel=run.cancel,
        )  # fmt: skip
        for (j, shot, key, base), rec in zip(items, measured, strict=True):
            before = raw[j] or {}
            if "registration" in before and "registration" not in rec:  # measured without it
                rec["registration"] = before["registration"]
            if CHANGED_FLAG in before.get("flags", {}):
                rec["flags"][CHANGED_FLAG] = before["flags"][CHANGED_FLAG]
            rec["hash"] = key
            if pose:
                rec["base_hash"], rec["pose"] = base, pose
            _write_json(run.derived / "shots" / f"{shot.id}.json", rec)
            raw[j] = rec
    return raw


def _refined_spheres(
    run: StageRun,
    geo: dict[str, Any],
    recs: list[dict[str, Any]],
    spheres: list[SphereGeometry],
    groups: Sequence[PoseGroup] = (),
    *,
    force: bool = False,
    dry: bool = False,
) -> tuple[list[SphereGeometry], dict[str, Any]] | None:
    """Sphere centres refined on every shot's highlights (cached in derived/spheres.json);
    None when ``dry`` and that file is not up to date.

    With re-posed camera positions (``groups``), their motions are refined with the centres
    (processing.acquire.repose.refine_spheres_and_motions) and updated in place.
    """
    moved = [g for g in groups if g.ok]
    with_hl = [r for r in recs if "highlights" in r]
    hls = [_shot_highlights(r) for r in with_hl]
    key = _sha({"geo": geo["hash"], "hl": [r.get("hash") for r in recs]})
    if moved:
        key = _sha({"marked": key, "poses": [g.key for g in moved]})
    path = run.derived / "spheres.json"
    old = read_object(path)
    normal = np.asarray(geo["table_normal"]) if geo.get("table_normal") is not None else None
    if old and old.get("hash") == key and not force:
        refined = [SphereGeometry.from_dict(s) for s in old["spheres"]]
        info = old["info"]
    elif dry:
        return None
    elif not moved:
        refined, info = refine_sphere_centers(spheres, hls, run.K, run.dist, normal)
    else:
        index = {g.id: k + 1 for k, g in enumerate(moved)}
        frames = [index.get(str(r.get("pose") or ""), 0) for r in with_hl]
        anchors = np.array([b["t_mm"] for b in geo["boards"] if b.get("ok")], np.float64)
        motions = [(g.R, g.t_mm) for g in moved]
        refined, refined_motions, info = refine_spheres_and_motions(
            spheres, hls, frames, motions, anchors, run.K, run.dist, normal,  # type: ignore[arg-type]
        )  # fmt: skip
        info["motions"] = {
            g.id: {"R": R.tolist(), "t_mm": t.tolist()}
            for g, (R, t) in zip(moved, refined_motions, strict=True)
        }
    if not dry and not (old and old.get("hash") == key and not force):
        _write_json(path, {"hash": key, "spheres": [s.to_dict() for s in refined], "info": info})
    for g in moved:  # the knocks' motions as the highlights refined them
        m = (info.get("motions") or {}).get(g.id)
        if m is not None:
            g.R, g.t_mm = np.asarray(m["R"], np.float64), np.asarray(m["t_mm"], np.float64)
    return refined, info


def _read_poses(run: StageRun) -> list[PoseGroup]:
    """The camera positions the lights stage re-posed (``poses.json``), as it refined them."""
    doc = read_object(run.derived / "poses.json") or {}
    out = []
    for d in doc.get("groups", []) if isinstance(doc, dict) else []:
        try:
            g = PoseGroup.from_dict(d)
        except (KeyError, TypeError, ValueError):
            continue
        if d.get("R") is not None and d.get("t_mm") is not None:  # the refined motion
            g.R, g.t_mm = np.asarray(d["R"], np.float64), np.asarray(d["t_mm"], np.float64)
        out.append(g)
    return out


def _lights(
    run: StageRun, geo: dict[str, Any], *, force: bool = False, dry: bool = False
) -> tuple[dict[str, Any], dict[str, dict[str, str]]] | None:
    """The contents of ``lights.json`` and ``qa.json``, measuring what is not up to date.

    With ``dry``, nothing is measured or written: None when a per-shot record, the
    registration or the refined spheres are not up to date.
    """
    derived, K, dist = run.derived, run.K, run.dist
    shots = run.shots
    report = no_progress if dry else run.report
    spheres = [SphereGeometry.from_dict(s) for s in geo["spheres"] if s.get("ok")]
    cards = [
        CardGeometry(c["id"], np.asarray(c["R"]), np.asarray(c["t_mm"]), tuple(c["size_mm"]),
                     c["reflectance"])
        for c in geo["gray_cards"]
        if c.get("ok")
    ]  # fmt: skip

    # ---- per shot: highlights and card samples (cached per shot)
    raw: list[dict[str, Any] | None] = []
    todo = []
    for shot in shots:
        key = _shot_key(run, shot, geo)
        rec = None if force else read_object(derived / "shots" / f"{shot.id}.json")
        if rec and key in (rec.get("hash"), rec.get("base_hash")):  # as marked, or re-posed
            raw.append(rec)
        else:
            raw.append(None)
            todo.append((len(raw) - 1, shot, key))
    if dry and todo:
        return None
    # the marking photo's tiles, for the shots measured now (the others hold their registration)
    reg_ctx = _registration_context(run, geo) if todo else None
    lights_ctx = LightsContext(K, dist, run.image_size, run.vignetting(geo), spheres, cards,
                               reg_ctx)  # fmt: skip
    done = len(shots) - len(todo)
    measured_recs = ordered_map(
        measure_shot, [shot for _, shot, _ in todo], lights_ctx,
        workers=min(run.workers, max(1, len(todo))), cancel=run.cancel,
    )  # fmt: skip
    for (j, shot, key), rec in zip(todo, measured_recs, strict=True):
        if shot.id in run.changed or CHANGED_FLAG in shot.flags:
            rec["flags"][CHANGED_FLAG] = shot.flags.get(
                CHANGED_FLAG, "the file's bytes differ from those stored; re-read"
            )
        rec["hash"] = key
        _write_json(derived / "shots" / f"{shot.id}.json", rec)
        raw[j] = rec
        done += 1
        report(Progress("lights", done, len(shots), shot.filename))
    report(Progress("lights", len(shots), len(shots), "done"))
    # ---- the camera-bump guard: a shot not taken from where the target was marked is
    # flagged; after a small rigid knock the target is re-posed for the shots after it
    # (processing.acquire.repose), else they feed neither the spheres, nor the flash power,
    # nor slices
    moves = _camera_moves(run, geo, raw, dry)
    groups = _pose_groups(run, geo, moves)
    group_of = {sid: g for g in groups for sid in g.shot_ids}
    posed_raw = _measure_posed(run, geo, raw, groups, lights_ctx, dry)
    if posed_raw is None:
        return None
    raw_recs = [r for r in posed_raw if r is not None]
    for rec in raw_recs:
        mv = moves.get(rec["shot_id"]) or {}
        if mv.get("moved"):
            g = group_of.get(rec["shot_id"])
            rec["flags"]["camera_moved"] = mv["reason"] + ("" if g is None else f"; {g.describe()}")
    # ---- sphere centres refined on all shots (and the knocks' motions with them), then each
    # shot's flash and card intensities
    posed = [r for r in raw_recs if _posed(r)]
    refined = _refined_spheres(run, geo, posed, spheres, groups, force=force, dry=dry)
    if refined is None:
        return None
    spheres, sphere_info = refined
    if groups and not dry:
        _write_json(derived / "poses.json", {"groups": [g.to_dict() for g in groups]})
    elif not groups and not dry and (derived / "poses.json").exists():
        _write_json(derived / "poses.json", {"groups": []})
    recs = []
    for rec in raw_recs:
        g = group_of.get(rec["shot_id"]) if rec.get("pose") else None
        if g is not None and g.ok:
            m = _flash_and_cards(rec, [g.sphere(sp, K, dist) for sp in spheres],
                                 [g.card(c) for c in cards], K, dist)  # fmt: skip
        else:
            m = _flash_and_cards(rec, spheres, cards, K, dist)
        recs.append({**rec, **m})

    # ---- the session's judgement of the flash power
    card_est = []
    fired: list[bool | None] = []
    for rec in recs:
        cards_rec = rec.get("cards") or {}
        card_est.append(
            {
                k: (None if v.get("intensity") is None else np.asarray(v["intensity"]))
                for k, v in cards_rec.items()
            }
        )
        fired.append(rec.get("highlights_seen", 0) > 0 if "flash" in rec else None)
    measurable = [j for j, r in enumerate(recs) if r.get("cards") and _posed(r)]
    if not measurable:
        raise SessionError(
            "no shot gave a flash position (are the spheres marked and lit?)", run.session.path
        )
    judged = judge_session([card_est[j] for j in measurable], [fired[j] for j in measurable])
    power_of = {recs[j]["shot_id"]: judged.shots[i] for i, j in enumerate(measurable)}

    lights = []
    qa: dict[str, dict[str, str]] = {}
    for rec in recs:
        flags = dict(rec.get("flags", {}))
        sp = power_of.get(rec["shot_id"])
        if sp is not None:
            flags.update(sp.flags)
        if rec.get("highlights_seen", 0) == 0 and "flash" in rec and sp is None:
            flags.setdefault("misfire", "no highlight on any sphere")
        fl = rec.get("flash") or {}
        lights.append(
            {
                "shot_id": rec["shot_id"],
                "file": rec["file"],
                "flash_camera_mm": fl.get("position_mm"),
                "residual_mm": fl.get("residual_mm"),
                "position_sigma_mm": fl.get("sigma_mm"),
                "uncertainty_mm": fl.get("uncertainty_mm"),
                "power": None if sp is None else sp.power,
                "power_rgb": None if sp is None or sp.rgb is None else list(sp.rgb),
                "power_from_session_mean": bool(sp and sp.from_session_mean),
                "cards_used": [] if sp is None else sp.used_cards,
                "spheres": fl.get("spheres", {}),
                "flags": flags,
                # re-posed after a knock: the flash is in that camera position's frame
                **({"pose": rec["pose"]} if rec.get("pose") else {}),
            }
        )
        qa[rec["shot_id"]] = flags
    doc = {
        "frame": "camera (OpenCV: x right, y down, z forward), mm",
        "typical_power": judged.typical_power,
        "mean_power": judged.mean_power,
        "flash_colour": judged.colour.tolist(),
        "spheres_refined": sphere_info,
        "shots": lights,
    }
    return doc, qa


def lights_current(run: StageRun) -> bool:
    """Whether the lights stage's files are what it would write now."""
    try:
        got = _lights(run, _read_geometry(run), dry=True)
    except (SessionError, InputError):  # what running the stage would say, it will say then
        return False
    return (
        got is not None
        and _holds(run.derived / "lights.json", got[0])
        and _holds(run.derived / "qa.json", got[1])
    )


def lights_stage(run: StageRun, force: bool = False) -> None:
    """Each shot's flash position, power and QA flags into ``derived/lights.json``.

    Reads ``geometry.json`` and the shots; writes the per-shot records ``shots/<id>.json``,
    ``registration.json`` (the camera-bump guard), ``poses.json`` (after a knock: the moved
    camera positions), ``spheres.json`` (refined centres),
    ``lights.json`` and ``qa.json``, and journals new QA flags in the session. What is up to date
    is kept, unless ``force``.
    """
    got = _lights(run, _read_geometry(run), force=force)
    assert got is not None  # only a dry run gives None
    doc, qa = got
    _write_json(run.derived / "lights.json", doc)
    _write_json(run.derived / "qa.json", qa)
    _journal_flags(run.session, qa)


# --------------------------------------------------------------------------------------------
# Stage "colour": the colour chart's matrix (processing.acquire.color) -> color.json


def colour_current(run: StageRun) -> bool:
    """Whether ``derived/color.json`` is what the colour stage would write now."""
    try:
        geo = _read_geometry(run)
        lights = _stage_input(run, "lights", "lights.json")
    except SessionError:
        return False
    key = color_key(run.target, geo, lights["shots"], run.photo_of(), lights["flash_colour"],
                    run.lens()[1])  # fmt: skip
    doc = read_object(run.derived / COLOR_FILE)
    return isinstance(doc, dict) and doc.get("hash") == key


def colour_stage(run: StageRun, force: bool = False) -> None:
    """The colour chart's 3 × 3 matrix and each patch's ΔE2000 into ``derived/color.json``.

    Reads ``geometry.json`` (the marking photo, the table's plane) and ``lights.json`` (the
    flash positions and colour) and a dozen lit shots; no usable chart: the identity, and why.
    """
    geo = _read_geometry(run)
    lights = _stage_input(run, "lights", "lights.json")
    run.report(Progress("colour", 0, 1, "colour chart"))
    res = color_stage(
        run.derived, run.target, geo, lights["shots"], run.photo_of(),
        np.asarray(lights["flash_colour"], float), run.K, run.dist,
        lambda p: read_linear(p, run.image_size), run.vignetting(geo), run.lens()[1],
        force=force,
    )  # fmt: skip
    run.report(Progress("colour", 1, 1, "found" if res.found else "none"))


def _colour_matrix(run: StageRun) -> tuple[float, ...] | None:
    """The colour stage's matrix (None: the identity, no chart)."""
    doc = _stage_input(run, "colour", COLOR_FILE)
    try:
        res = ColorCorrection.from_dict(doc)
    except (ValueError, KeyError, TypeError) as exc:
        raise SessionError(
            f"{COLOR_FILE} is unreadable ({exc}): run 'btfcap process"
            f" {run.session.path} --stage colour'",
            run.derived / COLOR_FILE,
        ) from None
    if not res.found:
        return None
    return tuple(float(v) for v in np.asarray(res.matrix).ravel())


# --------------------------------------------------------------------------------------------
# Stage "maps": where each board's texels fall in the photos -> maps/<board>.npz, maps/index.json


def _pose_folder(run: StageRun, pose: PoseGroup | None) -> Path:
    """Where a camera position's maps live (``maps/``; a re-posed one's ``maps/<pose id>/``)."""
    return run.derived / MAPS_DIR if pose is None else run.derived / MAPS_DIR / pose.id


def _map_positions(run: StageRun) -> list[PoseGroup | None]:
    """The camera positions that need maps: the marking one, and each re-posed one."""
    return [None, *(g for g in _read_poses(run) if g.ok)]


def _maps_plan(
    run: StageRun, geo: dict[str, Any], force: bool, pose: PoseGroup | None = None
) -> tuple[list[dict[str, Any] | None], list[tuple[int, MapItem]]]:
    """Each board's summary when its map is up to date, and the maps to build (``pose``: as a
    re-posed camera position sees the boards)."""
    folder = _pose_folder(run, pose)
    old = {m["board"]: m for m in (read_object(folder / "index.json") or {}).get("boards", [])}
    summary: list[dict[str, Any] | None] = []
    todo: list[tuple[int, MapItem]] = []
    for b in (b for b in geo["boards"] if b.get("ok")):
        key = _sha({"geo": geo["hash"], "board": b["id"], "size": run.size})
        if pose is not None and pose.R is not None and pose.t_mm is not None:
            key = _sha({"marked": key, "R": pose.R.tolist(), "t": pose.t_mm.tolist()})
            b = pose.board(b)
        prev = old.get(b["id"])
        fresh = prev is not None and prev.get("key") == key and not force
        if fresh and prev is not None and prev.get("ok"):
            fresh = map_file_key(folder / f"{b['id']}.npz") == key
        if fresh:
            summary.append(prev)
            continue
        summary.append(None)
        item = MapItem(b["id"], b["R"], b["t_mm"], tuple(b["size_mm"]), key)  # type: ignore[arg-type]
        todo.append((len(summary) - 1, item))
    return summary, todo


def maps_current(run: StageRun) -> bool:
    """Whether every board's map and ``maps/index.json`` are what the maps stage would write."""
    try:
        geo = _read_geometry(run)
        for pose in _map_positions(run):
            summary, todo = _maps_plan(run, geo, False, pose)
            index = {"size": run.size, "boards": summary}
            if todo or not _holds(_pose_folder(run, pose) / "index.json", index):
                return False
    except SessionError:
        return False
    return True


def maps_stage(run: StageRun, force: bool = False) -> None:
    """Each board's map into ``derived/maps/`` (once per calibration, pose and slice size).

    Reads ``geometry.json`` and the calibration; what the tripod fixes is computed once here,
    not once per shot. Up-to-date maps are kept, unless ``force``.
    """
    geo = _read_geometry(run)
    for pose in _map_positions(run):  # a re-posed camera position's too (poses.json)
        folder = _pose_folder(run, pose)
        folder.mkdir(parents=True, exist_ok=True)
        summary, todo = _maps_plan(run, geo, force, pose)
        ctx = MapsContext(run.K, run.dist, run.image_size, run.size, run.vignetting(geo),
                          str(folder))  # fmt: skip
        built = ordered_map(
            build_map_file, [it for _, it in todo], ctx,
            workers=min(run.workers, max(1, len(todo))),
        )  # fmt: skip
        for n, ((j, item), res) in enumerate(zip(todo, built, strict=True)):
            summary[j] = res
            run.report(Progress("maps", n + 1, len(todo), item.board_id))
        _write_json(folder / "index.json", {"size": run.size, "boards": summary})


# --------------------------------------------------------------------------------------------
# Stage "slices": each lit board rectified, and the BRDF rescale -> slices/*.exr, slices/index.json


@dataclass(frozen=True)
class _LitShot:
    """A shot the slices stage uses, as ``lights.json`` and its per-shot record give it."""

    shot_id: str
    file: str
    key: str  # the shot's measurement and the refined spheres
    flash_mm: np.ndarray
    power: float
    pose: str = ""  # a re-posed camera position's id ("": where the target was marked)


def _slices_inputs(
    run: StageRun,
) -> tuple[list[_LitShot], dict[str, list[dict[str, Any]]], dict[str, str], np.ndarray]:
    """The lit shots, the mapped boards as each camera position sees them ("": where the
    target was marked; a re-posed position's id), their map keys (by ``pose_map_key``) and
    the flash colour (the colour matrix: :func:`_colour_matrix`)."""
    geo = _read_geometry(run)
    lights = _stage_input(run, "lights", "lights.json")
    map_keys: dict[str, str] = {}
    boards_at: dict[str, list[dict[str, Any]]] = {}
    for pose in _map_positions(run):
        pid = "" if pose is None else pose.id
        maps = _stage_input(run, "maps", f"{MAPS_DIR}/{pid + '/' if pid else ''}index.json")
        keys = {
            m["board"]: m["key"] for m in maps.get("boards", []) if m is not None and m.get("ok")
        }
        want, _ = _maps_plan(run, geo, False, pose)
        if pose is not None and [m and m.get("key") for m in want] != [
            m and m.get("key") for m in maps.get("boards", [])
        ]:
            raise SessionError(
                f"the maps of camera position {pid} are out of date: run 'btfcap process"
                f" {run.session.path} --stage maps' first",
                run.derived / MAPS_DIR / pid,
            )
        map_keys.update({pose_map_key(pid, b): k for b, k in keys.items()})
        ok = [b for b in geo["boards"] if b.get("ok") and b["id"] in keys]
        boards_at[pid] = ok if pose is None else [pose.board(b) for b in ok]
    lit: list[_LitShot] = []
    for lt in lights["shots"]:
        flags = lt["flags"]
        pose_id = str(lt.get("pose") or "")
        if (
            lt["flash_camera_mm"] is None
            or lt["power"] is None
            or any(f in flags for f in ("misfire", "unreadable"))
            or ("camera_moved" in flags and not pose_id)  # moved, and not re-posed
            or pose_id not in boards_at
        ):
            continue
        rec = _stage_input(run, "lights", f"shots/{lt['shot_id']}.json")
        key = _sha({"raw": rec["hash"], "sph": lights["spheres_refined"]})
        lit.append(
            _LitShot(
                lt["shot_id"], lt["file"], key, np.asarray(lt["flash_camera_mm"], float),
                float(lt["power"]), pose_id,
            )
        )  # fmt: skip
    return lit, boards_at, map_keys, np.asarray(lights["flash_colour"])


def _slices_plan(
    run: StageRun,
    lit: list[_LitShot],
    boards_at: dict[str, list[dict[str, Any]]],
    colour: np.ndarray,
    force: bool,
    matrix: tuple[float, ...] | None = None,
    map_keys: dict[str, str] | None = None,
) -> tuple[list[tuple[_LitShot, list[tuple[str, dict[str, Any] | None]]]], list[ShotSlices]]:
    """Per lit shot, its slices (the index entry when up to date), and the shots to rectify."""
    slice_dir = run.derived / "slices"
    old_index = {
        e["name"]: e for e in (read_object(slice_dir / "index.json") or {}).get("slices", [])
    }
    path_of = {s.id: s.path for s in run.shots}
    size = run.size
    plans: list[tuple[_LitShot, list[tuple[str, dict[str, Any] | None]]]] = []
    items: list[ShotSlices] = []
    for shot in lit:
        intensity = shot.power * colour
        row: list[tuple[str, dict[str, Any] | None]] = []
        todo: list[BoardTodo] = []
        for b in boards_at.get(shot.pose, []):
            # too grazing (or behind the board: θ > 90°): no slice, so nothing to decode
            if board_directions(b["R"], b["t_mm"], shot.flash_mm)[0][0] > MAX_THETA_I_DEG:
                continue
            name = f"{shot.shot_id}_{b['id']}"
            key = _sha({"rec": shot.key, "I": intensity.tolist(), "size": size, "b": b["R"],
                        **({"M": matrix} if matrix is not None else {})})  # fmt: skip
            if shot.pose:  # the moved camera's map of the board
                moved_map = (map_keys or {}).get(pose_map_key(shot.pose, b["id"]))
                key = _sha({"marked": key, "map": moved_map})
            e = None if force else old_index.get(name)
            if e and e.get("hash") == key and _slice_file_ok(slice_dir / f"{name}.exr", e, size):
                row.append((name, e))
            else:
                row.append((name, None))
                todo.append(BoardTodo(b["id"], name, key))
        plans.append((shot, row))
        if todo:
            items.append(
                ShotSlices(
                    shot.shot_id, path_of[shot.shot_id],
                    tuple(shot.flash_mm.tolist()), tuple(intensity.tolist()), todo,  # type: ignore[arg-type]
                    shot.pose,
                )
            )  # fmt: skip
    return plans, items


def _slices_index(run: StageRun, entries: list[dict[str, Any]]) -> dict[str, Any]:
    """``slices/index.json``: the entries with their BRDF rescale (Section 2's last step)."""
    lights_arr = np.array([[e["theta_i"], e["phi_i"]] for e in entries])
    views_arr = np.array([[e["theta_v"], e["phi_v"]] for e in entries])
    means = np.array([e["mean_rgb"] for e in entries])
    scales = (
        rescale_to_smooth_brdf(lights_arr, views_arr, means)
        if run.brdf_rescale and len(entries) > 1
        else np.ones_like(means)
    )
    for e, s in zip(entries, scales, strict=True):
        e["scale_rgb"] = [float(v) for v in s]
    return {
        "convention": "directions (theta, phi) degrees in the board frame (docs/design.md);"
        " values pi*L/E before the BRDF rescale; multiply by scale_rgb",
        "size": run.size,
        "slices": entries,
    }


def slices_current(run: StageRun) -> bool:
    """Whether every slice and ``slices/index.json`` are what the slices stage would write."""
    try:
        lit, boards_at, map_keys, colour = _slices_inputs(run)
        matrix = _colour_matrix(run)
    except SessionError:
        return False
    plans, items = _slices_plan(run, lit, boards_at, colour, False, matrix, map_keys)
    entries = [e for _, row in plans for _, e in row if e is not None]
    return (
        not items
        and bool(entries)
        and _holds(run.derived / "slices" / "index.json", _slices_index(run, entries))
    )


def slices_stage(run: StageRun, force: bool = False) -> None:
    """Every lit board of every usable shot as a slice in ``derived/slices/``, and their index.

    Reads ``geometry.json``, ``lights.json`` (with each shot's record in ``shots/``) and
    ``maps/index.json``. A shot is decoded once, by one worker, for all of its boards whose
    slice is not up to date (all of them with ``force``); the entries come in shot order, then
    board order, whatever the workers. The index carries each slice's BRDF rescale.
    """
    slice_dir = run.derived / "slices"
    slice_dir.mkdir(parents=True, exist_ok=True)
    lit, boards_at, map_keys, colour = _slices_inputs(run)
    matrix = _colour_matrix(run)  # slices in linear Rec.709 (processing.acquire.color)
    plans, items = _slices_plan(run, lit, boards_at, colour, force, matrix, map_keys)
    ctx = SlicesContext(
        run.image_size, str(run.derived / MAPS_DIR), map_keys, str(slice_dir), matrix
    )
    results = ordered_map(
        rectify_shot, items, ctx, workers=min(run.workers, max(1, len(items))), cancel=run.cancel
    )
    computed = {it.shot_id for it in items}
    entries: list[dict[str, Any]] = []
    for j, (shot, row) in enumerate(plans):
        new = {e["name"]: e for e in next(results)["entries"]} if shot.shot_id in computed else {}
        for name, e in row:
            got = e if e is not None else new.get(name)
            if got is not None:
                entries.append(got)
        run.report(Progress("slices", j + 1, len(plans), shot.file))
    if not entries:
        raise SessionError("no slice could be made from any shot", run.session.path)
    _write_json(slice_dir / "index.json", _slices_index(run, entries))


# --------------------------------------------------------------------------------------------
# Stage "statistics": each slice's pyramid statistics -> stats/*.npz, measured.npz


def _top_footprint(run: StageRun, top: str) -> float | None:
    """Texels one photo pixel covers on the top view's board, seen about square on (the
    rectification's sampling there): what :mod:`processing.btf.footprint` needs to know of the
    camera. None where the geometry does not hold the board."""
    geo = _read_geometry(run)
    board = next((b for b in geo["boards"] if b.get("ok") and b["id"] == top), None)
    if board is None:
        return None
    px_per_texel = texel_jacobian_px(
        np.asarray(board["R"], np.float64), np.asarray(board["t_mm"], np.float64),
        tuple(board["size_mm"]), run.K, run.dist, run.size,
    )  # fmt: skip
    return 1.0 / px_per_texel if px_per_texel > 0.0 else None


def statistics_stage(run: StageRun, force: bool = False) -> None:
    """Every slice's statistics (after its BRDF rescale) and the measured set.

    Reads ``slices/index.json`` and the slices, and ``lights.json`` (the flash colour); writes
    ``stats/<slice>.npz`` and ``measured.npz``. Up-to-date statistics are read back, unless
    ``force``.
    """
    entries = _stage_input(run, "slices", "slices/index.json")["slices"]
    colour = _stage_input(run, "lights", "lights.json")["flash_colour"]
    slice_dir, stats_dir = run.derived / "slices", run.derived / "stats"
    stats_dir.mkdir(parents=True, exist_ok=True)
    # measured.npz holds the top view's images (the base textures); the others' are their EXR
    # slices times scale_rgb, read from there when asked for (processing.btf.measured.ImageRef)
    top = top_view_id(view_directions([(e["board"], e["theta_v"], e["phi_v"]) for e in entries]))
    held = [e["board"] == top or not isinstance(e.get("sha256"), str) for e in entries]
    items = [
        SliceItem(
            e["name"], tuple(e["scale_rgb"]),  # type: ignore[arg-type]
            _sha({"slice": e["hash"], "scale": e["scale_rgb"]}), keep,
        )
        for e, keep in zip(entries, held, strict=True)
    ]  # fmt: skip
    measured = []
    # a shot's slices a work item: one round trip and one fsync of stats/ for the group
    groups: list[list[SliceItem]] = []
    for j, (e, item) in enumerate(zip(entries, items, strict=True)):
        if j and e["shot_id"] == entries[j - 1]["shot_id"] and len(groups[-1]) < 16:
            groups[-1].append(item)
        else:
            groups.append([item])
    analysed = (
        pair
        for group in ordered_map(
            analyze_slices, groups, StatsContext(str(slice_dir), str(stats_dir), run.size, force),
            workers=min(run.workers, max(1, len(groups))), cancel=run.cancel,
        )  # fmt: skip
        for pair in group
    )
    for j, (e, (stats, image)) in enumerate(zip(entries, analysed, strict=True)):
        measured.append(
            MeasuredSlice(
                e["theta_i"], e["phi_i"], e["theta_v"], e["phi_v"], stats, image, e["board"],
                e["shot_id"],
            )
        )  # fmt: skip
        run.report(Progress("statistics", j + 1, len(entries), e["name"]))
    meta = {"source": "btfcap process", "session": run.session.id, "flash_colour": colour}
    meta = with_footprint(meta, _top_footprint(run, top))
    refs = [
        None if keep else ImageRef(f"slices/{e['name']}.exr", e["sha256"],
                                   tuple(e["scale_rgb"]))  # type: ignore[arg-type]
        for e, keep in zip(entries, held, strict=True)
    ]  # fmt: skip
    # the relief's calibration reads a few oblique slices' images, which the set refers to
    # rather than holds: computed here once, it travels with the set to every engine
    ms = with_relief_scale(
        MeasuredSet(measured, run.size, meta),
        lambda i: refs[i].read(run.derived),  # type: ignore[union-attr]
    )
    save_measured(ms, run.derived / MEASURED_FILE, image_refs=refs)


# --------------------------------------------------------------------------------------------
# The whole run


@dataclass(frozen=True)
class Stage:
    """A named stage of :func:`process`: what it runs and how it knows it is up to date.

    Attributes
    ----------
    name : str
        Its name (``btfcap process --stage NAME``; also its progress snapshots' stage).
    run : callable
        ``run(stage_run, force)``: reads the session and the ``derived/`` files of the stages
        before it, writes its own; with ``force`` it recomputes what is up to date too.
    current : callable or None
        ``current(stage_run) -> bool``: whether its files are what it would write now (None for
        the last stage, which no stage reads).
    needs : tuple of str
        The stages whose ``derived/`` files it reads (they must be up to date when it runs
        alone).
    """

    name: str
    run: Callable[[StageRun, bool], None]
    current: Callable[[StageRun], bool] | None
    needs: tuple[str, ...] = ()


PIPELINE: tuple[Stage, ...] = (
    Stage("geometry", geometry_stage, geometry_current),
    Stage("lights", lights_stage, lights_current, ("geometry",)),
    Stage("colour", colour_stage, colour_current, ("geometry", "lights")),
    Stage("maps", maps_stage, maps_current, ("geometry",)),
    Stage("slices", slices_stage, slices_current, ("geometry", "lights", "colour", "maps")),
    Stage("statistics", statistics_stage, None, ("lights", "slices")),
)
STAGES = tuple(st.name for st in PIPELINE)


def _needed(chosen: set[str]) -> set[str]:
    """Every stage whose files the chosen stages read, directly or through another."""
    by_name = {st.name: st for st in PIPELINE}
    need: set[str] = set()
    todo = list(chosen)
    while todo:
        for dep in by_name[todo.pop()].needs:
            if dep not in need:
                need.add(dep)
                todo.append(dep)
    return need - chosen


def process(
    session: Any,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    *,
    size: int = DEFAULT_SIZE,
    brdf_rescale: bool = True,
    workers: int | None = None,
    stages: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Lights, flash power, rectification, slices and statistics of a session into ``derived/``.

    Parameters
    ----------
    session : processing.store.session.Session
        Open for writing (QA flags are journalled).
    progress, cancel
        Progress snapshots (stages ``geometry``, ``lights``, ``colour``, ``maps``, ``slices``,
        ``statistics``) and a token polled between shots; what is done stays done.
    size : int
        Slice texture side, texels.
    brdf_rescale : bool
        Rescale every slice to agree with the smoothed average BRDF (Section 2's last step).
    workers : int, optional
        Processes that decode, rectify and analyse shots side by side (1: all in this
        process). Default: one per available core, or 1 for a session so small that starting
        processes would not pay. ``derived/`` is byte-identical whatever the number.
    stages : sequence of str, optional
        Re-run only these stages (names from :data:`STAGES`), recomputing their files even when
        up to date, from the stored files of the stages before them; those must be up to date.
        Default: every stage, each skipping what is up to date.

    Returns
    -------
    dict
        A summary: counts of shots, slices, flags, and where things were written (as
        ``derived/`` holds them after the run).

    Raises
    ------
    SessionError
        No calibration yet, unmarked boards, or no readable shot; with ``stages``, an earlier
        stage whose files are missing or out of date (the message names it).
    ValueError
        A stage name that is not one of :data:`STAGES`.
    """
    chosen = set(STAGES if stages is None else [stages] if isinstance(stages, str) else stages)
    unknown = sorted(chosen - set(STAGES))
    if unknown or not chosen:
        raise ValueError(
            f"stages must be among {', '.join(STAGES)}, got {', '.join(unknown) or 'none'}"
        )
    K, dist, img_size, target = _require_inputs(session)
    derived = Path(session.derived_dir)
    derived.mkdir(parents=True, exist_ok=True)
    # The photos' bytes as they are now, not as the journal remembers them: a file changed on
    # disk is flagged and re-read (its cache key changes), never silently trusted.
    current_sha = session.check_files() if hasattr(session, "check_files") else {}
    changed = set(getattr(getattr(session, "reconcile_report", None), "changed", []))
    shots = [s for s in session.shots if not s.rejected]
    if not shots:
        raise SessionError("the session has no shots to process", session.path)
    run = StageRun(
        session, K, dist, img_size, target, derived, shots, current_sha, changed, size,
        brdf_rescale, _worker_count(workers, len(shots), img_size), progress or no_progress,
        cancel,
    )  # fmt: skip
    needed = _needed(chosen)
    for stage in PIPELINE:
        if stages is None:
            stage.run(run, False)
        elif stage.name in chosen:
            stage.run(run, True)
        elif stage.name in needed and stage.current is not None and not stage.current(run):
            raise SessionError(
                f"stage {stage.name} is missing or out of date: run 'btfcap process"
                f" {session.path} --stage {stage.name}' first (or all stages: 'btfcap process"
                f" {session.path}')",
                derived,
            )
    return _summary(run)


def _summary(run: StageRun) -> dict[str, Any]:
    """What ``derived/`` holds: counts of shots, slices, flags."""
    qa = read_object(run.derived / "qa.json") or {}
    entries = (read_object(run.derived / "slices" / "index.json") or {}).get("slices", [])
    colour = read_object(run.derived / COLOR_FILE) or {}
    vig = read_object(run.derived / "vignetting.json") or {}
    notes = {}
    if isinstance(colour, dict) and colour and not colour.get("found"):
        notes[NO_CHART_FLAG] = str(colour.get("note") or "no colour chart")
    return {
        "camera_moves": [g.describe() for g in _read_poses(run)],
        "shots": len(run.shots),
        "shots_flagged": sum(1 for f in qa.values() if f),
        "slices": len(entries),
        "views": len({e["board"] for e in entries}),
        "derived": str(run.derived),
        "flags": {k: v for k, v in qa.items() if v},
        "colour": colour.get("summary") if isinstance(colour, dict) else None,
        "vignetting": {k: v for k, v in vig.items() if k != "hash"}
        if isinstance(vig, dict)
        else None,
        "notes": notes,
    }


# --------------------------------------------------------------------------------------------
# Helpers of the stages


def _slice_file_ok(path: Path, entry: dict[str, Any], size: int) -> bool:
    """A derived slice may be reused: the bytes written (sha256 in the index), else a file that
    decodes to ``size`` x ``size`` RGB. A truncated, replaced or wrong-sized file is recomputed."""
    try:
        data = path.read_bytes()
    except OSError:
        return False
    if isinstance(entry.get("sha256"), str):
        return hashlib.sha256(data).hexdigest() == entry["sha256"]
    try:
        return decode_exr(data, path).shape == (size, size, 3)
    except (InputError, ValueError):
        return False


def _journal_flags(session: Any, qa: dict[str, dict[str, str]]) -> None:
    """Record new QA flags in the session's journal (once: an existing flag is not repeated)."""
    if getattr(session, "readonly", False):
        return
    current = {s.id: s.flags for s in session.shots}
    for sid, flags in qa.items():
        have = current.get(sid, {})
        for flag, reason in flags.items():
            if have.get(flag) != reason:
                session.flag_shot(sid, flag, reason)


def load_measured(session: Any, *, images: bool | str = True) -> Any:
    """The :class:`~processing.btf.measured.MeasuredSet` that :func:`process` wrote for a session.

    ``images``: every slice's image (the default), ``"stored"``: only the top view's (the base
    textures: all that a reconstruction at the processed size reads), or none
    (:func:`~processing.btf.measured.load_measured_npz`).

    Raises
    ------
    SessionError
        When the session has not been processed yet.
    """
    path = Path(session.derived_dir) / MEASURED_FILE
    if not path.is_file():
        raise SessionError(
            f"the session has not been processed: run 'btfcap process {session.path}' first",
            path,
        )
    return load_measured_npz(path, images=images)
