"""Colour: a 3 × 3 matrix fitted on a ColorChecker Classic, so that slices are linear Rec.709.

The gray cards white-balance every slice (the flash's colour per channel, divided out:
:mod:`processing.acquire.graycards`); what they cannot undo is the camera's own colour
response, whose channels overlap (saturated colours come out dull and shifted) and which no
per-channel gain corrects. A ColorChecker Classic in the scene can. It is found by four clicks
(``target.color_chart.corners_px``) or by OpenCV contrib's ``mcc`` detector on the marking photo
(:mod:`processing.acquire.colorchecker`), its 24 patches are sampled on the linear photos of
several shots, white-balanced the same way as the slices, and the matrix ``M`` that takes them
to the patches' published colours is fitted: first weighted least squares in linear light, then
refined to the least CIEDE2000 differences. Slices become ``M @`` (white-balanced camera RGB).

Each shot's samples are brought to reflectance by the chart's own neutral patches (the
irradiance over the chart differs from shot to shot), and the per-patch median over the shots
keeps a shot in which the pyramid's shadow falls on part of the chart from counting. A patch's
ΔE2000 is reported before (the slices as the gray cards leave them) and after the matrix.

No chart (none marked, none found, or one that does not read as a ColorChecker): the matrix is
the identity, ``derived/color.json`` says why, and the session's QA notes ``no_color_chart``.

References
----------
G. Sharma, W. Wu, E. N. Dalal, "The CIEDE2000 color-difference formula", Color Research &
Application 30 (1), 2005 (the difference minimised and reported).
G. D. Finlayson, M. Mackiewicz, A. Hurlbert, "Color Correction Using Root-Polynomial
Regression", IEEE TIP 24 (5), 2015, Section II (the linear 3 × 3 correction and its fit).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares

from processing.acquire import colorchecker as cc
from processing.core.colorimetry import ciede2000, rec709_to_lab_d50
from processing.core.errors import InputError
from processing.store.durable import write_bytes_durably

NO_CHART_FLAG = "no_color_chart"
MAX_SHOTS = 16  # shots sampled for the chart (spread over the session)
MIN_SHOTS = 1
MIN_PATCH_PX = 4.0  # a patch narrower than this is too small to sample
_Y709 = np.array([0.2126729, 0.7151522, 0.0721750])  # luminance of linear Rec.709


@dataclass
class ColorCorrection:
    """The session's colour correction (``derived/color.json``).

    ``matrix`` (3, 3) takes white-balanced camera RGB to linear Rec.709: ``rgb = M @ c``;
    the identity when no chart was usable (``found`` False, ``note`` says why).
    """

    matrix: np.ndarray
    found: bool
    source: str  # "clicked", "detected" or "none"
    note: str = ""
    corners_px: list[list[float]] | None = None
    turned: int = 0
    shots: list[str] = field(default_factory=list)
    measured: np.ndarray | None = None  # (24, 3): the patches as the slices see them
    delta_e_before: np.ndarray | None = None  # (24,)
    delta_e_after: np.ndarray | None = None  # (24,)

    @classmethod
    def identity(cls, note: str) -> ColorCorrection:
        return cls(np.eye(3), False, "none", note)

    def summary(self) -> dict[str, Any]:
        """Median and worst ΔE2000 before and after (None without a chart)."""
        if self.delta_e_before is None or self.delta_e_after is None:
            return {"found": self.found, "note": self.note}
        b, a = self.delta_e_before, self.delta_e_after
        return {
            "found": True,
            "source": self.source,
            "delta_e2000_before": {"median": float(np.median(b)), "max": float(b.max())},
            "delta_e2000_after": {"median": float(np.median(a)), "max": float(a.max())},
        }

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "colour_space": "linear Rec.709 (D65); patches compared in CIELAB D50 (Bradford)",
            "reference": "X-Rite ColorChecker Classic, after November 2014 (CIE xyY, D50)",
            "matrix": np.asarray(self.matrix).tolist(),
            "applies_to": "white-balanced camera RGB of the slices: rgb = matrix @ c",
            "found": self.found,
            "source": self.source,
            "note": self.note,
            "corners_px": self.corners_px,
            "turned": self.turned,
            "shots": list(self.shots),
            "summary": self.summary(),
        }
        if self.delta_e_before is not None and self.delta_e_after is not None:
            ref = cc.reference_lab_d50()
            out["patches"] = [
                {
                    "index": i + 1,
                    "name": cc.PATCH_NAMES[i],
                    "reference_lab_d50": ref[i].round(3).tolist(),
                    "measured_rgb": None if self.measured is None else self.measured[i].tolist(),
                    "delta_e2000_before": round(float(self.delta_e_before[i]), 4),
                    "delta_e2000_after": round(float(self.delta_e_after[i]), 4),
                }
                for i in range(len(ref))
            ]
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ColorCorrection:
        m = np.asarray(d.get("matrix", np.eye(3)), np.float64)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise ValueError(f"colour matrix must be 3 × 3 finite numbers, got {d.get('matrix')!r}")
        patches = d.get("patches") or []
        before = after = measured = None
        if patches:
            before = np.array([p["delta_e2000_before"] for p in patches], np.float64)
            after = np.array([p["delta_e2000_after"] for p in patches], np.float64)
            if all(p.get("measured_rgb") is not None for p in patches):
                measured = np.array([p["measured_rgb"] for p in patches], np.float64)
        return cls(
            m, bool(d.get("found")), str(d.get("source", "none")), str(d.get("note", "")),
            d.get("corners_px"), int(d.get("turned", 0)), list(d.get("shots", [])),
            measured, before, after,
        )  # fmt: skip


def delta_e_patches(rgb: np.ndarray) -> np.ndarray:
    """ΔE2000 (24,) of linear Rec.709 patch colours (24, 3) against the published values."""
    return ciede2000(rec709_to_lab_d50(np.asarray(rgb, np.float64)), cc.reference_lab_d50())


def fit_color_matrix(measured: np.ndarray, refine: bool = True) -> np.ndarray:
    """The 3 × 3 matrix ``M`` with ``M @ measured[i]`` closest to patch ``i``'s published colour.

    Weighted linear least squares (each patch weighted by ``1 / (Y + 0.05)``, so the dark patches
    count about as much as ΔE says they should), then, with ``refine``, the nine entries refined
    to the least squared CIEDE2000 differences (SciPy's ``least_squares``, robust ``soft_l1``
    loss: one patch that the camera clipped cannot pull the rest).

    Parameters
    ----------
    measured : (24, 3)
        The patches as the slices see them (white-balanced camera RGB, reflectance scale).
    """
    m = np.asarray(measured, np.float64)
    if m.shape != (cc.ROWS * cc.COLS, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"measured patches must be finite (24, 3), got shape {m.shape}")
    ref = cc.reference_rec709()
    w = np.sqrt(1.0 / (cc.CLASSIC_XYY_D50[:, 2] + 0.05))[:, None]
    sol, *_ = np.linalg.lstsq(m * w, ref * w, rcond=None)
    M = sol.T
    if not refine:
        return M
    lab_ref = cc.reference_lab_d50()

    def residual(p: np.ndarray) -> np.ndarray:
        return ciede2000(rec709_to_lab_d50(m @ p.reshape(3, 3).T), lab_ref)

    res = least_squares(residual, M.ravel(), loss="soft_l1", f_scale=2.0, x_scale=0.1)
    if res.success and np.all(np.isfinite(res.x)):
        cand = res.x.reshape(3, 3)
        if np.median(residual(cand)) <= np.median(residual(M.ravel())):
            M = cand
    return M


CLIPPED = 0.95  # a patch whose brightest channel reads above this may be clipped


def to_reflectance(samples: np.ndarray, flash_colour: np.ndarray) -> np.ndarray | None:
    """One shot's patches (24, 3) white-balanced by the flash colour and scaled so that the
    neutral patches read their published luminance; a patch that may be clipped is NaN
    (None: no unclipped neutral bright enough to scale by)."""
    raw = np.asarray(samples, np.float64)
    s = raw / np.asarray(flash_colour, np.float64)
    s[raw.max(axis=1) > CLIPPED] = np.nan
    idx = [i for i in cc.NEUTRALS if np.all(np.isfinite(s[i]))]
    if len(idx) < 3:
        return None
    y_meas = s[idx].mean(axis=1)
    y_ref = cc.CLASSIC_XYY_D50[idx, 2]
    denom = float(y_meas @ y_meas)
    if not np.isfinite(denom) or y_meas.max() < 1e-3:
        return None
    return s * float(y_ref @ y_meas) / denom


def combine_shots(per_shot: list[np.ndarray]) -> tuple[np.ndarray, list[int]]:
    """The per-patch median (24, 3) of shots' reflectances (a clipped patch, NaN, left out),
    and the shots kept: those within 10 % of the first median (a shot with a shadow across
    the chart is dropped)."""
    a = np.stack(per_shot)  # (n, 24, 3)
    med = np.nanmedian(a, axis=0)
    dev = np.nanmedian(np.abs(a - med) / np.maximum(med, 0.02), axis=(1, 2))
    keep = [i for i in range(len(a)) if dev[i] <= 0.10] or list(range(len(a)))
    out = np.nanmedian(a[keep], axis=0)
    return np.where(np.isfinite(out), out, np.nanmedian(a, axis=0)), keep


def patch_points(
    corners_px: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    plane_point_mm: np.ndarray,
    plane_normal: np.ndarray,
) -> np.ndarray:
    """The patch centres (24, 3) in the camera frame (mm) of a chart lying in a plane.

    The corners' rays meet the plane; the chart is a rectangle, so its patch centres are the
    affine combinations of those corner points.
    """
    c = np.asarray(corners_px, np.float64).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(c, np.asarray(K, np.float64), np.asarray(dist, np.float64))
    rays = np.c_[rays.reshape(-1, 2), np.ones(4)]
    n = np.asarray(plane_normal, np.float64)
    lam = float(n @ np.asarray(plane_point_mm, np.float64)) / (rays @ n)
    if np.any(~np.isfinite(lam)) or np.any(lam <= 0):
        raise ValueError("the colour chart's corners do not meet the table plane")
    p = rays * lam[:, None]
    uv = cc.patch_centres_chart() / np.array([cc.GRID_W, cc.GRID_H])
    return p[0] + uv[:, :1] * (p[1] - p[0]) + uv[:, 1:] * (p[3] - p[0])


def patch_irradiance(points_mm: np.ndarray, normal: np.ndarray, flash_mm: np.ndarray) -> np.ndarray:
    """cos θ / d² (1/mm²) at the patches (24,) from a point flash (camera frame, mm); the
    normal's sign does not matter (the chart faces the camera, and so does the lit side)."""
    d = np.asarray(flash_mm, np.float64) - np.asarray(points_mm, np.float64)
    d2 = np.einsum("ij,ij->i", d, d)
    cos = np.abs(d @ np.asarray(normal, np.float64)) / np.sqrt(d2)
    return cos / d2


@dataclass(frozen=True)
class ChartFound:
    """A chart located in the marking photo, its corners in patch order."""

    oriented: cc.OrientedChart
    source: str  # "clicked" or "detected"


def locate_chart(marking: np.ndarray, clicked_corners: Any = None) -> ChartFound | str:
    """The chart in the marking photo (clicked corners, else the ``mcc`` detector), turned to
    patch order; or, when there is none to use, the reason (a string)."""
    if clicked_corners is not None:
        corners, source = np.asarray(clicked_corners, np.float64).reshape(4, 2), "clicked"
    else:
        found = cc.detect_chart(marking)
        if found is None:
            if getattr(cv2, "mcc", None) is None:
                return "no ColorChecker marked, and this OpenCV has no mcc (contrib) detector"
            return "no ColorChecker found in the marking photo (click its four corners)"
        corners, source = found, "detected"
    side = cc.patch_side_px(corners)
    if side < MIN_PATCH_PX:
        return (
            f"the colour chart's patches are {side:.1f} px across; at least {MIN_PATCH_PX:g}"
            " are needed"
        )
    oriented = cc.orient(marking, corners)
    if oriented is None:
        return f"the {source} colour chart does not read as a ColorChecker Classic in any turn"
    return ChartFound(oriented, source)


def fit_chart(
    chart: ChartFound,
    shots: Iterable[tuple[str, np.ndarray, np.ndarray | None]],
    flash_colour: np.ndarray,
    vignetting: np.ndarray | None = None,
) -> ColorCorrection:
    """The :class:`ColorCorrection` from a located chart sampled on ``shots`` (see
    :func:`correct_from_chart`)."""
    oriented, source = chart.oriented, chart.source
    per_shot: list[np.ndarray] = []
    ids: list[str] = []
    for sid, img, irradiance in shots:
        try:
            s = cc.sample_patches(img, oriented.corners_px, vignetting)
        except ValueError:
            continue
        if irradiance is not None:
            e = np.asarray(irradiance, np.float64)
            if e.shape != (len(s),) or not np.all(e > 0):
                continue  # a patch the flash does not reach
            clipped = s.max(axis=1) > CLIPPED
            s = s / (e / e.max())[:, None]
            s[clipped] = 2.0  # still recognised as clipped by to_reflectance
        r = to_reflectance(s, flash_colour)
        if r is not None:
            per_shot.append(r)
            ids.append(sid)
    if len(per_shot) < MIN_SHOTS:
        return ColorCorrection.identity("the colour chart is not lit in any usable shot")
    measured, keep = combine_shots(per_shot)
    if not np.all(np.isfinite(measured)):
        return ColorCorrection.identity("a colour chart patch is clipped in every usable shot")
    M = fit_color_matrix(measured)
    # The gray cards set the slices' photometric scale: the matrix keeps a neutral's luminance.
    M = M / float(_Y709 @ M @ np.ones(3))
    note = "" if oriented.turned == 0 else (
        f"the chart's corners were given {oriented.turned} quarter turn(s) off patch order;"
        " turned to it"
    )  # fmt: skip
    return ColorCorrection(
        M, True, source, note, oriented.corners_px.round(2).tolist(), oriented.turned,
        [ids[i] for i in keep], measured, delta_e_patches(measured),
        delta_e_patches(measured @ M.T),
    )  # fmt: skip


def correct_from_chart(
    marking: np.ndarray,
    shots: Iterable[tuple[str, np.ndarray, np.ndarray | None]],
    flash_colour: np.ndarray,
    clicked_corners: Any = None,
    vignetting: np.ndarray | None = None,
) -> ColorCorrection:
    """The session's :class:`ColorCorrection` from its chart.

    Parameters
    ----------
    marking : (H, W, 3)
        The marking photo (linear), where the chart is found when it is not clicked.
    shots : iterable of (shot id, (H, W, 3) linear photo, irradiance (24,) or None)
        Lit shots to sample the chart on (a dozen, spread over the session, is plenty), with
        the flash's relative irradiance at each patch (:func:`patch_irradiance`) when the
        flash position is known: a flash a metre away lights a 12 cm chart 10-20 % unevenly.
        The irradiance is in patch order (the chart's corners as :func:`locate_chart` turns
        them).
    flash_colour : (3,)
        The flash's colour as the gray cards measured it (the slices' white balance).
    clicked_corners : (4, 2), optional
        The chart's four clicked corners (``target.color_chart.corners_px``).
    vignetting : (H, W), optional
        Relative illumination, divided out of the samples.

    Never raises for a missing or unreadable chart: the identity, with the reason in ``note``.
    """
    found = locate_chart(marking, clicked_corners)
    if isinstance(found, str):
        return ColorCorrection.identity(found)
    return fit_chart(found, shots, flash_colour, vignetting)


def apply_color_matrix(image: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``matrix @`` every pixel of ``image`` (..., 3), float32 (negative results kept: a colour
    outside Rec.709 stays measurable)."""
    M = np.asarray(matrix, np.float32)
    if np.array_equal(M, np.eye(3, dtype=np.float32)):
        return np.asarray(image, np.float32)
    return np.asarray(image, np.float32) @ M.T


def spread(items: list[Any], n: int = MAX_SHOTS) -> list[Any]:
    """At most ``n`` of ``items``, evenly spread over them (the flash all round the chart)."""
    if len(items) <= n:
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


COLOR_FILE = "color.json"
STAGE_VERSION = 1


def chart_plane(geo: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """The plane the chart lies in (a point, mm, and a normal; camera frame): the table the
    gray cards were placed on, else the cards' own plane; None without either."""
    table = geo.get("table") or {}
    if table.get("point_mm") is not None and table.get("normal") is not None:
        return np.asarray(table["point_mm"], np.float64), np.asarray(table["normal"], np.float64)
    cards = [c for c in geo.get("gray_cards") or [] if c.get("t_mm") is not None and c.get("R")]
    if not cards:
        return None
    point = np.mean([np.asarray(c["t_mm"], np.float64) for c in cards], axis=0)
    normal = np.mean([np.asarray(c["R"], np.float64)[:, 2] for c in cards], axis=0)
    return point, normal / np.linalg.norm(normal)


def _usable(lights: list[dict[str, Any]], photo_of: dict[str, Path]) -> list[dict[str, Any]]:
    """The shots the chart is sampled on: lit, posed, the camera where it was marked."""
    usable = [
        lt for lt in lights
        if lt.get("flash_camera_mm") is not None and lt.get("shot_id") in photo_of
        and not {"misfire", "unreadable", "camera_moved"} & set(lt.get("flags") or {})
    ]  # fmt: skip
    return spread(usable)


def color_key(
    target: dict[str, Any],
    geo: dict[str, Any],
    lights: list[dict[str, Any]],
    photo_of: dict[str, Path],
    flash_colour: Any,
    vignetting_key: str = "",
) -> str:
    """What ``derived/color.json`` was computed from (its ``hash``)."""
    key_obj = {
        "v": STAGE_VERSION, "geo": geo.get("hash"),
        "chart": (target.get("color_chart") or {}).get("corners_px"),
        "shots": [(lt["shot_id"], lt["flash_camera_mm"]) for lt in _usable(lights, photo_of)],
        "colour": np.asarray(flash_colour, float).round(6).tolist(), "vig": vignetting_key,
    }  # fmt: skip
    return hashlib.sha256(json.dumps(key_obj, sort_keys=True).encode()).hexdigest()


def color_stage(
    derived: Path,
    target: dict[str, Any],
    geo: dict[str, Any],
    lights: list[dict[str, Any]],
    photo_of: dict[str, Path],
    flash_colour: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    read: Any,
    vignetting: np.ndarray | None = None,
    vignetting_key: str = "",
    force: bool = False,
) -> ColorCorrection:
    """The colour stage of processing: ``derived/color.json`` (reused while its inputs hold,
    unless ``force``).

    Parameters
    ----------
    derived : Path
        The session's ``derived/`` folder.
    target : dict
        The manifest's target (``color_chart.corners_px`` when clicked).
    geo : dict
        ``geometry.json``: the marking photo (``reference_shots[0]``) and the table's plane.
    lights : list of dict
        ``lights.json``'s shots: flash position, flags.
    photo_of : dict
        Shot id → photo path.
    flash_colour : (3,)
        The gray cards' flash colour (the slices' white balance).
    K, dist
        The calibration.
    read : callable
        Path → linear photo (H, W, 3), raising InputError when it cannot.
    vignetting : (H, W), optional
        The relative illumination divided out of every photo; ``vignetting_key`` names it.
    """
    key = color_key(target, geo, lights, photo_of, flash_colour, vignetting_key)
    path = Path(derived) / COLOR_FILE
    if not force:
        try:
            old = json.loads(path.read_text())
            if isinstance(old, dict) and old.get("hash") == key:
                return ColorCorrection.from_dict(old)
        except (OSError, ValueError, KeyError, TypeError):
            pass
    res = _stage_result(
        target.get("color_chart") or {}, geo.get("reference_shots") or [],
        _usable(lights, photo_of), photo_of, flash_colour, K, dist, read, vignetting, geo,
    )  # fmt: skip
    out = {"hash": key, **res.to_dict()}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_durably(path, json.dumps(out, indent=1).encode())
    return res


def _stage_result(
    chart: dict[str, Any],
    refs: list[str],
    picked: list[dict[str, Any]],
    photo_of: dict[str, Path],
    flash_colour: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    read: Any,
    vignetting: np.ndarray | None,
    geo: dict[str, Any],
) -> ColorCorrection:
    if not picked:
        return ColorCorrection.identity("no lit shot with a flash position to sample a chart on")
    marking_id = refs[0] if refs and refs[0] in photo_of else picked[0]["shot_id"]
    try:
        marking = read(photo_of[marking_id])
    except InputError as exc:
        return ColorCorrection.identity(f"the marking photo cannot be read: {exc}")
    found = locate_chart(marking, chart.get("corners_px"))
    if isinstance(found, str):
        return ColorCorrection.identity(found)
    plane = chart_plane(geo)
    pts = None
    if plane is not None:
        try:
            pts = patch_points(found.oriented.corners_px, K, dist, plane[0], plane[1])
        except ValueError:
            pts = None

    def shots() -> Iterator[tuple[str, np.ndarray, np.ndarray | None]]:
        for lt in picked:
            try:
                img = marking if lt["shot_id"] == marking_id else read(photo_of[lt["shot_id"]])
            except InputError:
                continue
            e = None
            if pts is not None and plane is not None:
                e = patch_irradiance(pts, plane[1], np.asarray(lt["flash_camera_mm"], float))
            yield lt["shot_id"], img, e

    res = fit_chart(found, shots(), flash_colour, vignetting)
    if res.found and pts is None:
        res.note = (res.note + "; " if res.note else "") + (
            "no table plane: the chart's uneven lighting is not divided out"
        )
    return res
