"""Typed records of what ``process`` writes into ``derived/``, checked where they are read.

``derived/`` is recomputable, so a derived file that does not hold what it should (hand-edited,
cut short, written by another version) is never trusted: the geometry is recomputed, and the
lights and QA flags read as absent (the application then says the session is not processed).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_MAX_DERIVED_JSON = 256 << 20


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _vector(v: Any, n: int) -> bool:
    return isinstance(v, list) and len(v) == n and all(_number(x) for x in v)


def _matrix3(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(_vector(r, 3) for r in v)


def read_object(path: Path) -> dict[str, Any] | None:
    """A record of ``derived/`` (a JSON object), or None when it is missing or is not one (torn,
    not UTF-8, not an object, not a file, larger than any record): it is then made again."""
    try:
        if path.stat().st_size > _MAX_DERIVED_JSON:
            return None
        d = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def geometry_is_sound(d: Any) -> bool:
    """Whether a ``geometry.json`` holds what processing reads from it: every board, card and
    sphere with an id and, when ``ok``, a finite pose (R 3x3, t_mm 3, size_mm > 0)."""
    if not isinstance(d, dict) or not isinstance(d.get("settings"), dict):
        return False
    for group in ("boards", "gray_cards", "spheres"):
        items = d.get(group)
        if not isinstance(items, list):
            return False
        for item in items:
            if not isinstance(item, dict) or not isinstance(item.get("id"), str):
                return False
            if group == "boards" and not isinstance(item.get("ok"), bool):
                return False
            if not item.get("ok"):
                continue
            if group == "spheres":
                if not (_vector(item.get("circle_px"), 3) and _vector(item.get("center_mm"), 3)
                        and _number(item.get("radius_mm"))):  # fmt: skip
                    return False
                continue
            size = item.get("size_mm")
            if not (_matrix3(item.get("R")) and _vector(item.get("t_mm"), 3)):
                return False
            if not (isinstance(size, list) and _vector(size, 2) and all(x > 0 for x in size)):
                return False
            if group == "gray_cards" and not _number(item.get("reflectance")):
                return False
    normal = d.get("table_normal")
    return normal is None or _vector(normal, 3)


@dataclass(frozen=True)
class ShotLight:
    """One shot's line of ``lights.json``: flash position (camera frame, mm), power, flags."""

    shot_id: str
    file: str
    flash_camera_mm: tuple[float, float, float] | None
    power: float | None
    flags: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Lights:
    """``derived/lights.json``: every shot's light, and the session's typical flash power."""

    typical_power: float | None
    shots: tuple[ShotLight, ...]

    @classmethod
    def read(cls, path: Path) -> Lights | None:
        """The lights of a processed session; None when the file is missing or does not hold
        what ``process`` writes (then it is recomputed by the next ``process``)."""
        d = read_object(path)
        if d is None or not isinstance(d.get("shots"), list):
            return None
        shots = []
        for e in d["shots"]:
            if not isinstance(e, dict) or not isinstance(e.get("shot_id"), str):
                return None
            pos = e.get("flash_camera_mm")
            power = e.get("power")
            flags = e.get("flags") or {}
            if pos is not None and not _vector(pos, 3):
                return None
            if power is not None and not _number(power):
                return None
            if not isinstance(flags, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in flags.items()
            ):
                return None
            shots.append(
                ShotLight(
                    e["shot_id"],
                    str(e.get("file", "")),
                    None if pos is None else (float(pos[0]), float(pos[1]), float(pos[2])),
                    None if power is None else float(power),
                    dict(flags),
                )
            )
        typical = d.get("typical_power")
        power = float(typical) if isinstance(typical, int | float) and _number(typical) else None
        return cls(power, tuple(shots))


def read_qa(path: Path) -> dict[str, dict[str, str]]:
    """``derived/qa.json``: shot id -> {flag: reason}; entries that are not such are left out
    (the journal keeps the flags too)."""
    d = read_object(path)
    if d is None:
        return {}
    return {
        sid: {k: v for k, v in flags.items() if isinstance(k, str) and isinstance(v, str)}
        for sid, flags in d.items()
        if isinstance(sid, str) and isinstance(flags, dict)
    }


@dataclass(frozen=True)
class BoardFitRecord:
    """One board of ``geometry.json`` as the whole-target fit left it.

    Attributes
    ----------
    id : str
    ok : bool
        Whether the board was posed.
    worst_residual_px : float or None
        Its worst corner's reprojection error.
    deviation_mm, deviation_deg : float or None
        How far the fit puts it from its place in the layout.
    held_by_layout : bool
    off_layout : str
        Empty, or why the board is named as disagreeing with the layout.
    problems : tuple of str
        Why it was not posed.
    """

    id: str
    ok: bool
    worst_residual_px: float | None = None
    deviation_mm: float | None = None
    deviation_deg: float | None = None
    held_by_layout: bool = False
    off_layout: str = ""
    problems: tuple[str, ...] = ()


def read_board_fits(path: Path) -> dict[str, BoardFitRecord]:
    """The boards of a ``derived/geometry.json`` by id; {} when it is absent or not sound."""
    d = read_object(path)
    if d is None or not geometry_is_sound(d):
        return {}
    out = {}
    for b in d["boards"]:
        fit = b.get("fit") if isinstance(b.get("fit"), dict) else {}
        res = fit.get("residual_px")
        worst = max(res) if isinstance(res, list) and res and all(map(_number, res)) else None
        dev_mm: Any = fit.get("deviation_mm")
        dev_deg: Any = fit.get("deviation_deg")
        off = fit.get("off_layout")
        probs = b.get("problems")
        out[b["id"]] = BoardFitRecord(
            b["id"],
            bool(b["ok"]),
            None if worst is None else float(worst),
            float(dev_mm) if _number(dev_mm) else None,
            float(dev_deg) if _number(dev_deg) else None,
            fit.get("held_by_layout") is True,
            off if isinstance(off, str) else "",
            tuple(p for p in probs if isinstance(p, str)) if isinstance(probs, list) else (),
        )
    return out
