"""From a session's photos to calibrated, normalised BTF slices and their statistics.

:func:`calibrate` solves the camera from the session's checkerboard photos and stores the result
in the session. :func:`process` then writes ``derived/``::

    derived/
      geometry.json        board, gray-card and sphere geometry (camera frame, mm) + diagnostics:
                           the whole-target fit, the table (docs/acquisition.md)
      registration.json    per shot: its image motion against the marking photo (bump guard)
      shots/<id>.json      per shot: flash position, highlights, card estimates, input hash
      lights.json          per shot: flash position and uncertainty, power, colour, flags
      qa.json              per shot QA flags with reasons (also journalled in the session)
      maps/<board>.npz     per board: where its texels fall in the photos (remap tables), once
                           per calibration, pose and slice size (``maps/index.json``: summary)
      slices/<id>_<board>.exr   each lit board, rectified, π L / E (half-float RGB, before the
                                BRDF rescale; ``index.json`` gives the factor)
      slices/index.json    per slice: shot, board, light and view (θ, φ) degrees, scale, hash
      stats/<id>_<board>.npz    per slice statistics (after the rescale)
      measured.npz         the :class:`~processing.btf.measured.MeasuredSet` reconstruction consumes

Every stage skips what is up to date: a per-shot file records the hash of its inputs (the photo's
SHA-256, the geometry's hash, the settings it used), and files are written atomically (temp file
+ rename), so an interrupted run resumes where it stopped. The per-shot and per-slice work runs
in worker processes (``workers``; :mod:`processing.acquire.process_work`), its results stored
in order, so ``derived/`` is byte-identical whatever their number. A photo that cannot be read,
of another size, with no usable highlight, or a misfire is flagged with the reason and
processing goes on with the rest.

Choices (Section 2 of the paper, where it leaves room):

* Irradiance per texel from the flash position and power (``processing.acquire.rectify``), rather
than
  one constant per board.
* A misfire (no lit card and no highlight) gives no slice; every card shadowed while the flash
  fired: the session's mean power is used and the shot flagged.
* Slices whose light is more grazing than ``MAX_THETA_I_DEG`` are left out (E → 0 there).
* The lens's vignetting, when known (setting ``vignetting_strength`` s of the natural
  ``1 − s (1 − cos⁴ α)`` model), is divided out of every photo; default 0 (none).

References
----------
Ngan & Durand, "Statistical Acquisition of Texture Appearance", EGSR 2006, Section 2.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.brdf import rescale_to_smooth_brdf
from processing.acquire.bump import camera_moves
from processing.acquire.calibration import calibrate_images, intrinsics_from_dict
from processing.acquire.derived_records import geometry_is_sound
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
    ShotSlices,
    SliceItem,
    SlicesContext,
    StatsContext,
    analyze_slice,
    build_map_file,
    map_file_key,
    measure_shot,
    rectify_shot,
)
from processing.acquire.rectify import DEFAULT_SIZE, board_directions
from processing.acquire.target_fit import fit_marked_target, place_gray_cards
from processing.btf.measured import MeasuredSet, MeasuredSlice, load_measured_npz, save_measured
from processing.core.errors import InputError, SessionError
from processing.core.pool import available_cores, ordered_map
from processing.core.progress import CancelToken, Progress, ProgressCallback, no_progress
from processing.formats.btf_io import decode_exr
from processing.formats.photos import read_photo
from processing.store.durable import write_bytes_durably, write_error
from processing.store.records import Calibration, Settings, Target
from processing.store.session import CHANGED_FLAG

PIPELINE_VERSION = 2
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


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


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
    w, h = size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, K, dist).reshape(h, w, 2)
    cos2 = 1.0 / (1.0 + n[..., 0] ** 2 + n[..., 1] ** 2)
    return (1.0 - strength * (1.0 - cos2**2)).astype(np.float32)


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
# Geometry: boards, cards, spheres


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


def _geometry(
    session: Any,
    K: np.ndarray,
    dist: np.ndarray,
    size: tuple[int, int],
    target: dict[str, Any],
    shots: Sequence[Any],
    report: ProgressCallback,
) -> dict[str, Any]:
    typed = Settings.read(session.settings, _manifest_path(session))
    settings: dict[str, Any] = {
        "vignetting_strength": typed.vignetting_strength,
        "card_thickness_mm": typed.card_thickness_mm,
        "target_tolerance": typed.target_tolerance.to_dict(),
    }
    ref_shots = []
    refs: list[np.ndarray] = []
    for shot in shots:
        if len(refs) >= REFERENCE_SHOTS:
            break
        try:
            refs.append(read_linear(shot.path, size))
            ref_shots.append(shot.id)
        except InputError:
            continue
    key = _sha(
        {
            "v": PIPELINE_VERSION,
            "cal": session.calibration,
            "target": target,
            "refs": ref_shots,
            "settings": settings,
        }
    )
    path = Path(session.derived_dir) / "geometry.json"
    old = _read_json(path)
    if old and old.get("hash") == key and geometry_is_sound(old):  # else recomputed
        return old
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
    return out


# --------------------------------------------------------------------------------------------
# Per-shot light and card measurement (the per-shot work itself: processing.acquire.process_work)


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


def _camera_moves(
    derived: Path,
    geo: dict[str, Any],
    shots: Sequence[Any],
    size: tuple[int, int],
    current_sha: dict[str, Any],
) -> dict[str, dict[str, Any]]:
    """Every shot registered to the marking photo (processing.acquire.bump), cached in
    ``derived/registration.json``."""
    refs = geo.get("reference_shots") or []
    ref = next((s for s in shots if refs and s.id == refs[0]), None)
    quads = [np.asarray(b["corners_px"], float) for b in geo["boards"] if b.get("ok")]
    if ref is None or len(quads) < 3:
        return {}
    keys = {s.id: _sha([current_sha.get(s.id) or s.sha256 or s.size, s.filename]) for s in shots}
    path = derived / "registration.json"
    old = _read_json(path) or {}
    have = old.get("shots", {}) if old.get("geo") == geo["hash"] else {}
    if set(have) == set(keys) and all(have[sid].get("key") == k for sid, k in keys.items()):
        return dict(have)
    # all shots again: whether a shot moved depends on its neighbours in the capture order
    try:
        ref_img = read_linear(ref.path, size)
    except InputError:
        return {}
    found = camera_moves(ref_img, quads, [(s.id, s.path) for s in shots],
                         lambda p: read_linear(p, size))  # fmt: skip
    out = {sid: {**e, "key": keys[sid]} for sid, e in found.items()}
    _write_json(path, {"geo": geo["hash"], "reference_shot": ref.id, "shots": out})
    return out


def _refined_spheres(
    derived: Path,
    geo: dict[str, Any],
    recs: list[dict[str, Any]],
    spheres: list[SphereGeometry],
    K: np.ndarray,
    dist: np.ndarray,
) -> tuple[list[SphereGeometry], dict[str, Any]]:
    """Sphere centres refined on every shot's highlights (cached in derived/spheres.json)."""
    hls = [_shot_highlights(r) for r in recs if "highlights" in r]
    key = _sha({"geo": geo["hash"], "hl": [r.get("hash") for r in recs]})
    path = derived / "spheres.json"
    old = _read_json(path)
    if old and old.get("hash") == key:
        return [SphereGeometry.from_dict(s) for s in old["spheres"]], old["info"]
    normal = np.asarray(geo["table_normal"]) if geo.get("table_normal") is not None else None
    refined, info = refine_sphere_centers(spheres, hls, K, dist, normal)
    _write_json(path, {"hash": key, "spheres": [s.to_dict() for s in refined], "info": info})
    return refined, info


# --------------------------------------------------------------------------------------------
# The whole run


def process(
    session: Any,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    *,
    size: int = DEFAULT_SIZE,
    brdf_rescale: bool = True,
    workers: int | None = None,
) -> dict[str, Any]:
    """Lights, flash power, rectification, slices and statistics of a session into ``derived/``.

    Parameters
    ----------
    session : processing.store.session.Session
        Open for writing (QA flags are journalled).
    progress, cancel
        Progress snapshots (stages ``geometry``, ``lights``, ``maps``, ``slices``,
        ``statistics``) and a token polled between shots; what is done stays done.
    size : int
        Slice texture side, texels.
    brdf_rescale : bool
        Rescale every slice to agree with the smoothed average BRDF (Section 2's last step).
    workers : int, optional
        Processes that decode, rectify and analyse shots side by side (1: all in this
        process). Default: one per available core, or 1 for a session so small that starting
        processes would not pay. ``derived/`` is byte-identical whatever the number.

    Returns
    -------
    dict
        A summary: counts of shots, slices, flags, and where things were written.

    Raises
    ------
    SessionError
        No calibration yet, unmarked boards, or no readable shot.
    """
    report = progress or no_progress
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
    geo = _geometry(session, K, dist, img_size, target, shots, report)
    vig = vignetting_map(K, dist, img_size, geo["settings"]["vignetting_strength"])
    spheres = [SphereGeometry.from_dict(s) for s in geo["spheres"] if s.get("ok")]
    cards = [
        CardGeometry(c["id"], np.asarray(c["R"]), np.asarray(c["t_mm"]), tuple(c["size_mm"]),
                     c["reflectance"])
        for c in geo["gray_cards"]
        if c.get("ok")
    ]  # fmt: skip
    boards = [b for b in geo["boards"] if b.get("ok")]

    # ---- per shot: highlights and card samples (cached per shot)
    n_workers = _worker_count(workers, len(shots), img_size)
    raw: list[dict[str, Any] | None] = []
    todo = []
    for shot in shots:
        sha = current_sha.get(shot.id) or shot.sha256 or shot.size
        key = _sha({"geo": geo["hash"], "sha": sha, "file": shot.filename})
        rec = _read_json(derived / "shots" / f"{shot.id}.json")
        if rec and rec.get("hash") == key:
            raw.append(rec)
        else:
            raw.append(None)
            todo.append((len(raw) - 1, shot, key))
    lights_ctx = LightsContext(K, dist, img_size, vig, spheres, cards)
    done = len(shots) - len(todo)
    measured_recs = ordered_map(
        measure_shot, [shot for _, shot, _ in todo], lights_ctx,
        workers=min(n_workers, max(1, len(todo))), cancel=cancel,
    )  # fmt: skip
    for (j, shot, key), rec in zip(todo, measured_recs, strict=True):
        if shot.id in changed or CHANGED_FLAG in shot.flags:
            rec["flags"][CHANGED_FLAG] = shot.flags.get(
                CHANGED_FLAG, "the file's bytes differ from those stored; re-read"
            )
        rec["hash"] = key
        _write_json(derived / "shots" / f"{shot.id}.json", rec)
        raw[j] = rec
        done += 1
        report(Progress("lights", done, len(shots), shot.filename))
    report(Progress("lights", len(shots), len(shots), "done"))
    raw_recs = [r for r in raw if r is not None]
    # ---- the camera-bump guard: a shot not taken from where the target was marked is
    # flagged, and feeds neither the spheres, nor the flash power, nor slices
    moves = _camera_moves(derived, geo, shots, img_size, current_sha)
    for rec in raw_recs:
        mv = moves.get(rec["shot_id"]) or {}
        if mv.get("moved"):
            rec["flags"]["camera_moved"] = mv["reason"]
    steady = [r for r in raw_recs if "camera_moved" not in r["flags"]]
    # ---- sphere centres refined on all shots, then each shot's flash and card intensities
    spheres, sphere_info = _refined_spheres(derived, geo, steady, spheres, K, dist)
    recs = []
    for rec in raw_recs:
        m = _flash_and_cards(rec, spheres, cards, K, dist)
        recs.append({**rec, **m, "hash": _sha({"raw": rec["hash"], "sph": sphere_info})})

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
    measurable = [
        j for j, r in enumerate(recs) if r.get("cards") and "camera_moved" not in r["flags"]
    ]
    if not measurable:
        raise SessionError(
            "no shot gave a flash position (are the spheres marked and lit?)", session.path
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
            }
        )
        qa[rec["shot_id"]] = flags
    _write_json(
        derived / "lights.json",
        {
            "frame": "camera (OpenCV: x right, y down, z forward), mm",
            "typical_power": judged.typical_power,
            "mean_power": judged.mean_power,
            "flash_colour": judged.colour.tolist(),
            "spheres_refined": sphere_info,
            "shots": lights,
        },
    )
    _write_json(derived / "qa.json", qa)
    _journal_flags(session, qa)

    # ---- the boards' maps (what the tripod fixes), then the slices, then their statistics
    usable = [
        (rec, lt)
        for rec, lt in zip(recs, lights, strict=True)
        if lt["flash_camera_mm"] is not None
        and lt["power"] is not None
        and "misfire" not in lt["flags"]
        and "unreadable" not in lt["flags"]
        and "camera_moved" not in lt["flags"]
    ]
    map_keys = _maps_stage(derived, geo, boards, K, dist, img_size, size, vig, n_workers, report)
    entries = _slices_stage(
        derived, usable, shots, [b for b in boards if b["id"] in map_keys], map_keys, judged,
        img_size, size, n_workers, report, cancel,
    )  # fmt: skip
    if not entries:
        raise SessionError("no slice could be made from any shot", session.path)

    # ---- BRDF rescale and statistics
    lights_arr = np.array([[e["theta_i"], e["phi_i"]] for e in entries])
    views_arr = np.array([[e["theta_v"], e["phi_v"]] for e in entries])
    means = np.array([e["mean_rgb"] for e in entries])
    scales = (
        rescale_to_smooth_brdf(lights_arr, views_arr, means)
        if brdf_rescale and len(entries) > 1
        else np.ones_like(means)
    )
    for e, s in zip(entries, scales, strict=True):
        e["scale_rgb"] = [float(v) for v in s]
    slice_dir = derived / "slices"
    _write_json(
        slice_dir / "index.json",
        {
            "convention": "directions (theta, phi) degrees in the board frame (DESIGN.md);"
            " values pi*L/E before the BRDF rescale; multiply by scale_rgb",
            "size": size,
            "slices": entries,
        },
    )
    stats_dir = derived / "stats"
    stats_dir.mkdir(parents=True, exist_ok=True)
    items = [
        SliceItem(
            e["name"], tuple(e["scale_rgb"]),  # type: ignore[arg-type]
            _sha({"slice": e["hash"], "scale": e["scale_rgb"]}),
        )
        for e in entries
    ]  # fmt: skip
    measured = []
    analysed = ordered_map(
        analyze_slice, items, StatsContext(str(slice_dir), str(stats_dir), size),
        workers=min(n_workers, len(items)), cancel=cancel,
    )  # fmt: skip
    for j, (e, (stats, image)) in enumerate(zip(entries, analysed, strict=True)):
        measured.append(
            MeasuredSlice(
                e["theta_i"], e["phi_i"], e["theta_v"], e["phi_v"], stats, image, e["board"],
                e["shot_id"],
            )
        )  # fmt: skip
        report(Progress("statistics", j + 1, len(entries), e["name"]))
    mset = MeasuredSet(
        measured,
        size,
        {
            "source": "btfcap process",
            "session": session.id,
            "flash_colour": judged.colour.tolist(),
        },
    )
    save_measured(mset, derived / MEASURED_FILE)
    n_flagged = sum(1 for f in qa.values() if f)
    return {
        "shots": len(shots),
        "shots_flagged": n_flagged,
        "slices": len(entries),
        "views": len({e["board"] for e in entries}),
        "derived": str(derived),
        "flags": {k: v for k, v in qa.items() if v},
    }


# --------------------------------------------------------------------------------------------
# Stages run by worker processes (the work itself: processing.acquire.process_work)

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


def _maps_stage(
    derived: Path,
    geo: dict[str, Any],
    boards: list[dict[str, Any]],
    K: np.ndarray,
    dist: np.ndarray,
    img_size: tuple[int, int],
    size: int,
    vig: np.ndarray | None,
    n_workers: int,
    report: ProgressCallback,
) -> dict[str, str]:
    """Each board's map into ``derived/maps/`` (once per calibration, pose and slice size).

    Returns the map key of every board whose texels all fall inside the photo.
    """
    folder = derived / MAPS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    index_path = folder / "index.json"
    old = {m["board"]: m for m in (_read_json(index_path) or {}).get("boards", [])}
    summary: list[dict[str, Any] | None] = []
    todo: list[tuple[int, MapItem]] = []
    for b in boards:
        key = _sha({"geo": geo["hash"], "board": b["id"], "size": size})
        prev = old.get(b["id"])
        fresh = prev is not None and prev.get("key") == key
        if fresh and prev is not None and prev.get("ok"):
            fresh = map_file_key(folder / f"{b['id']}.npz") == key
        if fresh:
            summary.append(prev)
            continue
        summary.append(None)
        item = MapItem(b["id"], b["R"], b["t_mm"], tuple(b["size_mm"]), key)  # type: ignore[arg-type]
        todo.append((len(summary) - 1, item))
    ctx = MapsContext(K, dist, img_size, size, vig, str(folder))
    built = ordered_map(
        build_map_file, [it for _, it in todo], ctx, workers=min(n_workers, max(1, len(todo)))
    )
    for n, ((j, item), res) in enumerate(zip(todo, built, strict=True)):
        summary[j] = res
        report(Progress("maps", n + 1, len(todo), item.board_id))
    _write_json(index_path, {"size": size, "boards": summary})
    return {m["board"]: m["key"] for m in summary if m is not None and m.get("ok")}


def _slices_stage(
    derived: Path,
    usable: list[tuple[dict[str, Any], dict[str, Any]]],
    shots: Sequence[Any],
    boards: list[dict[str, Any]],
    map_keys: dict[str, str],
    judged: Any,
    img_size: tuple[int, int],
    size: int,
    n_workers: int,
    report: ProgressCallback,
    cancel: CancelToken | None,
) -> list[dict[str, Any]]:
    """Every lit board of every usable shot as a slice in ``derived/slices/``; their entries.

    A shot is decoded once, by one worker, for all of its boards whose slice is not up to
    date; the entries come in shot order, then board order, whatever the workers.
    """
    slice_dir = derived / "slices"
    slice_dir.mkdir(parents=True, exist_ok=True)
    old_index = {
        e["name"]: e for e in (_read_json(slice_dir / "index.json") or {}).get("slices", [])
    }
    path_of = {s.id: s.path for s in shots}
    colour = judged.colour
    plans: list[tuple[dict[str, Any], list[tuple[str, dict[str, Any] | None]], bool]] = []
    items: list[ShotSlices] = []
    for rec, lt in usable:
        flash = np.asarray(lt["flash_camera_mm"], float)
        intensity = float(lt["power"]) * colour
        row: list[tuple[str, dict[str, Any] | None]] = []
        todo: list[BoardTodo] = []
        for b in boards:
            # too grazing (or behind the board: θ > 90°): no slice, so nothing to decode
            if board_directions(b["R"], b["t_mm"], flash)[0][0] > MAX_THETA_I_DEG:
                continue
            name = f"{rec['shot_id']}_{b['id']}"
            key = _sha({"rec": rec["hash"], "I": intensity.tolist(), "size": size, "b": b["R"]})
            e = old_index.get(name)
            if e and e.get("hash") == key and _slice_file_ok(slice_dir / f"{name}.exr", e, size):
                row.append((name, e))
            else:
                row.append((name, None))
                todo.append(BoardTodo(b["id"], name, key))
        plans.append((rec, row, bool(todo)))
        if todo:
            items.append(
                ShotSlices(
                    rec["shot_id"], path_of[rec["shot_id"]],
                    tuple(flash.tolist()), tuple(intensity.tolist()), todo,  # type: ignore[arg-type]
                )
            )  # fmt: skip
    ctx = SlicesContext(img_size, str(derived / MAPS_DIR), map_keys, str(slice_dir))
    results = ordered_map(
        rectify_shot, items, ctx, workers=min(n_workers, max(1, len(items))), cancel=cancel
    )
    entries: list[dict[str, Any]] = []
    for j, (rec, row, computed) in enumerate(plans):
        new = {e["name"]: e for e in next(results)["entries"]} if computed else {}
        for name, e in row:
            got = e if e is not None else new.get(name)
            if got is not None:
                entries.append(got)
        report(Progress("slices", j + 1, len(plans), rec["file"]))
    return entries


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


def load_measured(session: Any) -> Any:
    """The :class:`~processing.btf.measured.MeasuredSet` that :func:`process` wrote for a session.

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
    return load_measured_npz(path)
