"""Typed records of what a session's manifest holds, validated once where they are read.

``session.json`` (and the journal lines replayed on top of it) carry the target (boards, spheres,
gray cards and their clicked marks), the calibration result and the settings as JSON. These
dataclasses are what processing reads instead of ``dict[str, Any]``: each ``read`` checks every
field it relies on (type, range, finiteness) and raises a :class:`SessionError` naming the file
and the field (``session.json: settings.vignetting_strength must be a number within [0, 1),
got 'strong'``), so a hand-edited or damaged manifest never reaches the numerics.

Known settings (others are kept as free JSON)::

    vignetting_strength   float in [0, 1)    the lens's cos⁴ falloff divided out (default 0)
    card_thickness_mm     float in [0, 100]  gray cards' plane above the table (default 0.5)
    calibration_pattern   {inner_corners: [cols, rows] in 2..100, square_mm: (0, 10000]}
    calibration_model     "zhang" | "full"
    max_pixels            int in [1e5, 2e9]  the most pixels a photo's header may declare
    parallax              bool               reconstruction displaces the texture by the relief
                                             recovered from the top view (default true)
    reference_photo       str                a path inside the session folder (relative, no ..)
    flat_field_photo      str                the same: the lens's flat field
    exposure_lock         {shot_id: str, iso, shutterspeed (s), aperture: numbers > 0,
                          whitebalance, imageformat, source: str}  the first shot's exposure
    target_tolerance      {position_mm: (0, 1000], angle_deg: (0, 90]}  how far the target's
                          boards may stand off its layout (default: the layout file's)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from processing.core.errors import SessionError
from processing.store.plain_json import dumps_plain, is_number

CALIBRATION_MODELS = ("zhang", "full")
DEFAULT_CARD_THICKNESS_MM = 0.5
DEFAULT_MAX_PIXELS = 200_000_000  # as processing.formats.photos.DEFAULT_MAX_PIXELS
_MAX_COORD_PX = 1e6  # a clicked mark beyond a million pixels is no photo's


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v: Any, where: str, path: Path | None, lo: float, hi: float, *, lo_open=False) -> float:
    ok = is_number(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        span = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise SessionError(f"{where} must be a number within {span}, got {v!r}", path)
    return float(v)


def _points(v: Any, n: int, where: str, path: Path | None) -> tuple[tuple[float, float], ...]:
    if not (isinstance(v, list | tuple) and len(v) == n):
        raise SessionError(f"{where} must be a list of {n} [x, y] points, got {v!r}", path)
    out = []
    for k, p in enumerate(v):
        if not (isinstance(p, list | tuple) and len(p) == 2 and all(is_number(c) for c in p)):
            raise SessionError(f"{where}[{k}] must be [x, y] numbers, got {p!r}", path)
        if not all(abs(c) <= _MAX_COORD_PX for c in p):
            raise SessionError(f"{where}[{k}] lies outside any photo: {list(p)!r}", path)
        out.append((float(p[0]), float(p[1])))
    return tuple(out)


def _size_mm(v: Any, where: str, path: Path | None) -> tuple[float, float]:
    if not (isinstance(v, list | tuple) and len(v) == 2):
        raise SessionError(f"{where} must be [width_mm, height_mm], got {v!r}", path)
    return (
        _number(v[0], f"{where}[0]", path, 0.0, 10_000.0, lo_open=True),
        _number(v[1], f"{where}[1]", path, 0.0, 10_000.0, lo_open=True),
    )


def _distinct_corners(c: tuple[tuple[float, float], ...], where: str, path: Path | None) -> None:
    # Four clicks on (nearly) one spot give no pose; say so here rather than deep in a solver.
    xs, ys = [p[0] for p in c], [p[1] for p in c]
    area = 0.5 * abs(sum(xs[i] * ys[(i + 1) % 4] - xs[(i + 1) % 4] * ys[i] for i in range(4)))
    if area < 1.0:
        raise SessionError(f"{where}: the four corners enclose no area ({area:.2g} px²)", path)


@dataclass(frozen=True)
class Board:
    """A backing board of the target: its size and, once clicked, its 4 corners (px).

    ``size_mm`` is None only in a target read ``partial`` (still being described).
    """

    id: str
    size_mm: tuple[float, float] | None
    corners_px: tuple[tuple[float, float], ...] | None


@dataclass(frozen=True)
class Sphere:
    """A specular sphere: its diameter and, once marked, its circle (cx, cy, r) in px."""

    id: str
    diameter_mm: float | None
    circle_px: tuple[float, float, float] | None


@dataclass(frozen=True)
class GrayCard:
    """A diffuse gray card: size, reflectance and, once clicked, its 4 corners (px)."""

    id: str
    size_mm: tuple[float, float] | None
    corners_px: tuple[tuple[float, float], ...] | None
    reflectance: float = 0.18


@dataclass(frozen=True)
class ColorChart:
    """A ColorChecker Classic in the scene; once clicked, the outer corners of its corner
    patches (px): dark skin, bluish green, black, white. Unclicked, it is looked for."""

    corners_px: tuple[tuple[float, float], ...] | None


@dataclass(frozen=True)
class Target:
    """The target's boards, spheres and gray cards with their marks (and the colour chart's,
    optional: ``target.color_chart``)."""

    layout: str
    boards: tuple[Board, ...]
    spheres: tuple[Sphere, ...]
    gray_cards: tuple[GrayCard, ...]
    color_chart: ColorChart | None = None

    @classmethod
    def read(cls, d: Any, path: Path | None = None, *, partial: bool = False) -> Target:
        """Check a manifest's ``target`` and return it typed.

        Parameters
        ----------
        d : Any
            The manifest's ``target``: ``{"layout": str, "boards": [...], "spheres": [...],
            "gray_cards": [...]}``; keys it does not know are left alone.
        path : Path, optional
            The file it came from, for the message.
        partial : bool
            A target still being described and marked, as the session stores it: a board's
            size, a marked sphere's diameter or a marked card's size may be missing yet, and
            four corners may still coincide. What is there is checked all the same. Processing
            reads a target whole (the default).

        Raises
        ------
        SessionError
            Naming ``path`` and the field (``target.boards[2].size_mm[0]``) that is wrong.
        """
        if not isinstance(d, dict):
            raise SessionError(f"target must be an object, got {type(d).__name__}", path)
        layout = d.get("layout", "")
        if not isinstance(layout, str):
            raise SessionError(f"target.layout must be a string, got {layout!r}", path)
        groups: dict[str, list[Any]] = {}
        for group in ("boards", "spheres", "gray_cards"):
            items = d.get(group, [])
            if not isinstance(items, list):
                raise SessionError(f"target.{group} must be a list, got {items!r}", path)
            seen: set[str] = set()
            for i, item in enumerate(items):
                where = f"target.{group}[{i}]"
                if not isinstance(item, dict):
                    raise SessionError(f"{where} must be an object", path)
                ident = item.get("id")
                if not isinstance(ident, str) or not ident:
                    raise SessionError(f"{where}.id must be a non-empty string", path)
                if ident in seen:
                    raise SessionError(f"{where}.id {ident!r} is used twice", path)
                seen.add(ident)
            groups[group] = items
        boards = []
        for i, b in enumerate(groups["boards"]):
            where = f"target.boards[{i}]"
            if "size_mm" not in b and not partial:
                raise SessionError(f"{where}.size_mm is missing", path)
            board_size = None
            if "size_mm" in b:
                board_size = _size_mm(b["size_mm"], f"{where}.size_mm", path)
            corners = None
            if b.get("corners_px") is not None:
                corners = _points(b["corners_px"], 4, f"{where}.corners_px", path)
                if not partial:
                    _distinct_corners(corners, f"{where}.corners_px", path)
            boards.append(Board(b["id"], board_size, corners))
        spheres = []
        for i, sp in enumerate(groups["spheres"]):
            where = f"target.spheres[{i}]"
            dia = sp.get("diameter_mm")
            if dia is not None:
                dia = _number(dia, f"{where}.diameter_mm", path, 0.0, 10_000.0, lo_open=True)
            circle = None
            c = sp.get("circle_px")
            if c is not None:
                if not (isinstance(c, list | tuple) and len(c) == 3 and all(map(is_number, c))):
                    raise SessionError(f"{where}.circle_px must be [cx, cy, r], got {c!r}", path)
                if not (0 < c[2] <= _MAX_COORD_PX and abs(c[0]) <= _MAX_COORD_PX
                        and abs(c[1]) <= _MAX_COORD_PX):  # fmt: skip
                    raise SessionError(f"{where}.circle_px is out of range: {c!r}", path)
                if dia is None and not partial:
                    raise SessionError(f"{where}.diameter_mm is missing (it is marked)", path)
                circle = (float(c[0]), float(c[1]), float(c[2]))
            spheres.append(Sphere(sp["id"], dia, circle))
        cards = []
        for i, g in enumerate(groups["gray_cards"]):
            where = f"target.gray_cards[{i}]"
            size = _size_mm(g["size_mm"], f"{where}.size_mm", path) if "size_mm" in g else None
            corners = None
            if g.get("corners_px") is not None:
                corners = _points(g["corners_px"], 4, f"{where}.corners_px", path)
                if not partial:
                    _distinct_corners(corners, f"{where}.corners_px", path)
                    if size is None:
                        raise SessionError(f"{where}.size_mm is missing (it is marked)", path)
            refl = g.get("reflectance")
            refl = 0.18 if refl is None else _number(refl, f"{where}.reflectance", path, 0, 1,
                                                      lo_open=True)  # fmt: skip
            cards.append(GrayCard(g["id"], size, corners, refl))
        chart = None
        ch = d.get("color_chart")
        if ch is not None:
            if not isinstance(ch, dict):
                raise SessionError("target.color_chart must be an object", path)
            corners = None
            if ch.get("corners_px") is not None:
                corners = _points(ch["corners_px"], 4, "target.color_chart.corners_px", path)
                if not partial:
                    _distinct_corners(corners, "target.color_chart.corners_px", path)
            chart = ColorChart(corners)
        return cls(layout, tuple(boards), tuple(spheres), tuple(cards), chart)


def validate_target(target: Any, path: Path | None = None) -> dict[str, Any]:
    """Check a target as the session stores it (:meth:`Target.read` with ``partial``).

    Known keys must have the documented types; extra keys are kept (nominal poses, notes ...).

    Parameters
    ----------
    target : dict
        ``{"layout": str, "boards": [...], "spheres": [...], "gray_cards": [...]}``.
    path : Path, optional
        The file the target came from, for the error message.

    Returns
    -------
    dict
        A deep copy of ``target``.

    Raises
    ------
    SessionError
        On the first wrong type or value, naming it.
    """
    Target.read(target, path, partial=True)
    dumps_plain(target, where="target", path=path)
    return copy.deepcopy(target)


@dataclass(frozen=True)
class Calibration:
    """The camera calibration result: intrinsics, distortion, the photo size it holds for."""

    K: tuple[tuple[float, ...], ...]
    dist: tuple[float, ...]
    image_size: tuple[int, int]
    rms_px: float | None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def read(cls, d: Any, path: Path | None = None) -> Calibration:
        """Check a manifest's ``calibration`` and return it typed (SessionError naming the
        field when it is incomplete or out of range)."""
        if not isinstance(d, dict):
            raise SessionError(f"calibration must be an object, got {type(d).__name__}", path)
        K = _calibration_K(d.get("K"), path)
        flat = _calibration_dist(d.get("dist"), path)
        size = _calibration_image_size(d.get("image_size"), path)
        rms = d.get("rms_px")
        if rms is not None:
            rms = _number(rms, "calibration.rms_px", path, 0.0, 1e6)
        return cls(
            K=tuple(tuple(float(v) for v in r) for r in K),
            dist=tuple(float(v) for v in flat),
            image_size=(size[0], size[1]),
            rms_px=rms,
            extra={k: v for k, v in d.items() if k not in ("K", "dist", "image_size", "rms_px")},
        )


def _calibration_K(K: Any, path: Path | None) -> list[list[float]]:
    if not (
        isinstance(K, list)
        and len(K) == 3
        and all(isinstance(r, list) and len(r) == 3 and all(map(is_number, r)) for r in K)
    ):
        raise SessionError(f"calibration.K must be a 3x3 list of numbers, got {K!r}", path)
    fx, fy = K[0][0], K[1][1]
    if not (fx > 0 and fy > 0 and K[2] == [0, 0, 1]):
        raise SessionError(
            f"calibration.K must have fx, fy > 0 and a last row [0, 0, 1], got {K!r}", path
        )
    return K


def _calibration_dist(dist: Any, path: Path | None) -> list[float]:
    flat = dist
    if isinstance(dist, list) and dist and all(isinstance(v, list) for v in dist):
        flat = [v for row in dist for v in row]  # OpenCV's (1, N) layout
    if not (
        isinstance(flat, list)
        and len(flat) in (4, 5, 8, 12, 14)
        and all(is_number(v) and abs(v) < 1e6 for v in flat)
    ):
        raise SessionError(
            f"calibration.dist must be 4, 5, 8, 12 or 14 numbers, got {dist!r}", path
        )
    return flat


def _calibration_image_size(size: Any, path: Path | None) -> list[int]:
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(_is_int(v) and 1 <= v <= 1_000_000 for v in size)
    ):
        raise SessionError(
            f"calibration.image_size must be [width, height] in pixels, got {size!r}", path
        )
    return size


def validate_calibration(calibration: Any, path: Path | None = None) -> dict[str, Any] | None:
    """Check a calibration as the journal carries it: every field it has (``K``, ``dist``,
    ``image_size``, ``rms_px``) as :meth:`Calibration.read` checks it; a field left out is
    left to :meth:`Calibration.read` where processing reads it.

    Parameters
    ----------
    calibration : dict or None
        The calibration result (None: no calibration).
    path : Path, optional
        The file the calibration came from, for the error message.

    Returns
    -------
    dict or None
        A deep copy of ``calibration``.

    Raises
    ------
    SessionError
        On the first wrong type or value, naming it.
    """
    if calibration is None:
        return None
    if not isinstance(calibration, dict):
        raise SessionError(
            f"calibration must be null or an object, got {type(calibration).__name__}", path
        )
    if "K" in calibration:
        _calibration_K(calibration["K"], path)
    if "dist" in calibration:
        _calibration_dist(calibration["dist"], path)
    if "image_size" in calibration:
        _calibration_image_size(calibration["image_size"], path)
    if calibration.get("rms_px") is not None:
        _number(calibration["rms_px"], "calibration.rms_px", path, 0.0, 1e6)
    dumps_plain(calibration, where="calibration", path=path)
    return copy.deepcopy(calibration)


@dataclass(frozen=True)
class TargetTolerance:
    """How far a board may stand off the target's layout: the setting ``target_tolerance``;
    None in a field: the layout file's value."""

    position_mm: float | None = None
    angle_deg: float | None = None

    def to_dict(self) -> dict[str, float]:
        """The setting's JSON form (only the fields given)."""
        out = {}
        if self.position_mm is not None:
            out["position_mm"] = self.position_mm
        if self.angle_deg is not None:
            out["angle_deg"] = self.angle_deg
        return out


@dataclass(frozen=True)
class Settings:
    """The settings processing reads (see the module docstring); ``extra`` keeps the rest."""

    vignetting_strength: float = 0.0
    card_thickness_mm: float = DEFAULT_CARD_THICKNESS_MM
    pattern: tuple[int, int] | None = None
    square_mm: float | None = None
    calibration_model: str = "zhang"
    max_pixels: int = DEFAULT_MAX_PIXELS
    target_tolerance: TargetTolerance = field(default_factory=TargetTolerance)
    parallax: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def read(cls, d: Any, path: Path | None = None) -> Settings:
        """Check a manifest's ``settings`` (the known keys) and return them typed."""
        if not isinstance(d, dict):
            raise SessionError(f"settings must be an object, got {type(d).__name__}", path)
        kw: dict[str, Any] = {}
        for key in d:
            check_setting(key, d[key], path)
        if d.get("vignetting_strength") is not None:
            kw["vignetting_strength"] = float(d["vignetting_strength"])
        if d.get("card_thickness_mm") is not None:
            kw["card_thickness_mm"] = float(d["card_thickness_mm"])
        pattern = d.get("calibration_pattern") or {}
        if pattern.get("inner_corners") is not None:
            kw["pattern"] = (int(pattern["inner_corners"][0]), int(pattern["inner_corners"][1]))
        if pattern.get("square_mm") is not None:
            kw["square_mm"] = float(pattern["square_mm"])
        if d.get("calibration_model") is not None:
            kw["calibration_model"] = d["calibration_model"]
        if d.get("max_pixels") is not None:
            kw["max_pixels"] = int(d["max_pixels"])
        tol = d.get("target_tolerance") or {}
        kw["target_tolerance"] = TargetTolerance(
            None if tol.get("position_mm") is None else float(tol["position_mm"]),
            None if tol.get("angle_deg") is None else float(tol["angle_deg"]),
        )
        if d.get("parallax") is not None:
            kw["parallax"] = bool(d["parallax"])
        known = ("vignetting_strength", "card_thickness_mm", "calibration_pattern",
                 "calibration_model", "max_pixels", "target_tolerance", "parallax")  # fmt: skip
        return cls(**kw, extra={k: v for k, v in d.items() if k not in known})


def check_setting(key: str, value: Any, path: Path | None = None) -> None:
    """Check one setting's value (a known key; others are free JSON). SessionError naming
    ``path`` and ``settings.<key>`` when it is of the wrong type or out of range."""
    where = f"settings.{key}"
    if value is None:
        return
    if key == "vignetting_strength":
        if not (is_number(value) and 0 <= value < 1):
            raise SessionError(f"{where} must be a number within [0, 1), got {value!r}", path)
    elif key == "card_thickness_mm":
        _number(value, where, path, 0.0, 100.0)
    elif key == "calibration_model":
        if value not in CALIBRATION_MODELS:
            raise SessionError(
                f"{where} must be one of {', '.join(CALIBRATION_MODELS)}, got {value!r}", path
            )
    elif key == "max_pixels":
        if not (_is_int(value) and 100_000 <= value <= 2_000_000_000):
            raise SessionError(
                f"{where} must be an integer within 100000..2000000000, got {value!r}", path
            )
    elif key == "parallax":
        if not isinstance(value, bool):
            raise SessionError(f"{where} must be true or false, got {value!r}", path)
    elif key == "calibration_pattern":
        if not isinstance(value, dict):
            raise SessionError(f"{where} must be an object, got {value!r}", path)
        corners = value.get("inner_corners")
        if corners is not None and not (
            isinstance(corners, list)
            and len(corners) == 2
            and all(_is_int(v) and 2 <= v <= 100 for v in corners)
        ):
            raise SessionError(
                f"{where}.inner_corners must be [cols, rows] within 2..100, got {corners!r}", path
            )
        sq = value.get("square_mm")
        if sq is not None:
            _number(sq, f"{where}.square_mm", path, 0.0, 10_000.0, lo_open=True)
    elif key == "target_tolerance":
        if not isinstance(value, dict):
            raise SessionError(
                f"{where} must be an object {{position_mm, angle_deg}}, got {value!r}", path
            )
        for name in value:
            if name not in ("position_mm", "angle_deg"):
                raise SessionError(
                    f"{where}.{name} is not a tolerance: use position_mm and angle_deg", path
                )
        if value.get("position_mm") is not None:
            _number(value["position_mm"], f"{where}.position_mm", path, 0.0, 1000.0, lo_open=True)
        if value.get("angle_deg") is not None:
            _number(value["angle_deg"], f"{where}.angle_deg", path, 0.0, 90.0, lo_open=True)
    elif key in ("reference_photo", "flat_field_photo"):
        if not isinstance(value, str) or not value:
            raise SessionError(f"{where} must be a session-relative path, got {value!r}", path)
        rel = PurePosixPath(value.replace("\\", "/"))
        if rel.is_absolute() or ".." in rel.parts or "\x00" in value:
            raise SessionError(
                f"{where} must be a path inside the session folder, got {value!r}", path
            )
    elif key == "exposure_lock":
        if not isinstance(value, dict):
            raise SessionError(f"{where} must be an object, got {value!r}", path)
        for name, v in value.items():
            if name in ("iso", "shutterspeed", "aperture") and isinstance(v, str):
                continue  # a camera's word for it ("auto"): compared as text
            if name in ("iso", "shutterspeed", "aperture") and not (is_number(v) and v > 0):
                raise SessionError(f"{where}.{name} must be a number > 0, got {v!r}", path)
            if name in ("shot_id", "whitebalance", "imageformat", "source") and not isinstance(
                v, str
            ):
                raise SessionError(f"{where}.{name} must be text, got {v!r}", path)
