"""The target's layout: where its boards, spheres and gray cards are built to be, and how closely.

A layout file (``resources/layouts/<name>.json``) gives each board's size, centre and view
direction in the target's world frame (origin at the top board's centre, z up, mm), the table's
height, and the build tolerance: how far a board may sit from its nominal place
(``"tolerance": {"position_mm": 1.0, "angle_deg": 1.5}``; a session setting
``target_tolerance`` of the same form overrides it). Each board is aimed so that the direction
from its centre to the nominal camera (``camera_mm``) is its ``view_deg`` in the board's frame;
:func:`aimed_board_frame` is that construction, shared by the virtual rig and the target fit.

References
----------
Ngan & Durand, EGSR 2006, Section 2 and Fig. 2.
"""

from __future__ import annotations

import copy
import json
import math
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.core.errors import InputError
from processing.core.resources import DEFAULT_LAYOUT as DEFAULT_LAYOUT_NAME
from processing.core.resources import layout_resource, read_layout
from processing.core.rotations import rotation_between

DEFAULT_TOLERANCE_MM = 1.0
DEFAULT_TOLERANCE_DEG = 1.5
DEFAULT_TABLE_Z_MM = -112.0
DEFAULT_CAMERA_MM = (0.0, 0.0, 1000.0)


def names_a_file(layout: str | Path) -> bool:
    """Whether a target's ``layout`` names a layout file (it has a suffix, or exists) rather
    than a shipped layout."""
    return bool(Path(layout).suffix) or Path(layout).exists()


def load_layout(layout: str | Path | dict[str, Any] | None = None) -> dict[str, Any]:
    """The target layout: a dict, a JSON file, the name of a shipped layout, or the default.

    Raises
    ------
    InputError
        (a ValueError) No such file or shipped layout, not a regular file, not JSON, not an
        object, or no ``boards`` / ``spheres`` / ``gray_cards`` lists of objects; the message
        names the file.
    """
    where: Path | str | None
    if isinstance(layout, dict):
        data: Any = copy.deepcopy(layout)
        where = None
    elif layout is None or not names_a_file(layout):
        # A shipped layout: package data read through processing.core.resources.
        name = DEFAULT_LAYOUT_NAME if layout is None else str(layout)
        data = read_layout(name)
        where = str(layout_resource(name))
    else:
        where = Path(layout)
        data = _read_layout_file(where)
    if not isinstance(data, dict):
        raise InputError(f"a layout is a JSON object, not {type(data).__name__}", where)
    for key in ("boards", "spheres", "gray_cards"):
        items = data.get(key)
        if not isinstance(items, list):
            raise InputError(f"the layout has no list {key!r}", where)
        for k, item in enumerate(items):
            if not isinstance(item, dict):
                raise InputError(
                    f"{key}[{k}] is a {type(item).__name__}, not an object with an id", where
                )
    return data


MAX_LAYOUT_BYTES = 4 * 2**20
"""Larger than any layout (the shipped ones are a few kB): a bigger file is not one."""


def _read_layout_file(where: Path) -> Any:
    # a regular file, read whole: a device or a pipe named as the layout would block or
    # never end
    try:
        st = where.stat()
    except FileNotFoundError:
        raise InputError("no such layout file", where) from None
    except OSError as exc:
        raise InputError(f"cannot read the layout ({exc.strerror or exc})", where) from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError("not a layout file (a folder, a device or a pipe)", where)
    if st.st_size > MAX_LAYOUT_BYTES:
        raise InputError(f"{st.st_size / 2**20:.0f} MiB, larger than any layout", where)
    try:
        return json.loads(where.read_bytes())
    except OSError as exc:
        raise InputError(f"cannot read the layout ({exc.strerror or exc})", where) from None
    except UnicodeDecodeError:
        raise InputError("not a JSON layout (not UTF-8 text)", where) from None
    except json.JSONDecodeError as exc:
        raise InputError(f"not a JSON layout ({exc})", where) from None


def aimed_board_frame(
    center_mm: np.ndarray, view_deg: tuple[float, float], eye_mm: np.ndarray
) -> np.ndarray:
    """Board axes (3, 3), columns x, y, z in the world, such that the eye is at ``view_deg``.

    In a frame whose z is the direction from ``center_mm`` to ``eye_mm``, the normal leans by θ
    toward azimuth φ + 180° (then the eye sits at (θ, φ) in the board frame); x and y follow by
    the minimal rotation.
    """
    theta, phi = (math.radians(float(v)) for v in view_deg)
    alpha = phi + math.pi
    axis = np.array([-math.sin(alpha), math.cos(alpha), 0.0])
    lean, _ = cv2.Rodrigues(axis * theta)
    c = np.asarray(eye_mm, np.float64) - np.asarray(center_mm, np.float64)
    aim = rotation_between(np.array([0.0, 0.0, 1.0]), c / np.linalg.norm(c))
    return aim @ lean


@dataclass(frozen=True)
class NominalBoard:
    """A board where the layout builds it: world frame, mm."""

    id: str
    frame: np.ndarray  # (3, 3) board-to-world rotation (columns x, y, z)
    center_mm: np.ndarray  # (3,)
    size_mm: tuple[float, float]


def nominal_boards(layout: dict[str, Any]) -> dict[str, NominalBoard]:
    """Every board of a layout at its nominal place, by id.

    Raises
    ------
    ValueError
        A board without ``size_mm``, ``center_mm`` or ``view_deg``.
    """
    eye = np.asarray(layout.get("camera_mm", DEFAULT_CAMERA_MM), np.float64)
    out = {}
    for b in layout["boards"]:
        try:
            center = np.asarray(b["center_mm"], np.float64).reshape(3)
            view = (float(b["view_deg"][0]), float(b["view_deg"][1]))
            w, h = (float(v) for v in b["size_mm"])
        except (KeyError, TypeError, ValueError, IndexError):
            raise ValueError(
                f"layout board {b.get('id')!r} needs size_mm, center_mm and view_deg"
            ) from None
        out[str(b["id"])] = NominalBoard(
            str(b["id"]), aimed_board_frame(center, view, eye), center, (w, h)
        )
    return out


def layout_tolerance(
    layout: dict[str, Any] | None, setting: dict[str, Any] | None = None
) -> tuple[float, float]:
    """The build tolerance (position mm, angle degrees): the setting, else the layout's.

    Raises
    ------
    ValueError
        A tolerance that is not a positive number.
    """
    tol: dict[str, Any] = dict((layout or {}).get("tolerance") or {})
    tol.update(setting or {})
    pos = tol.get("position_mm", DEFAULT_TOLERANCE_MM)
    ang = tol.get("angle_deg", DEFAULT_TOLERANCE_DEG)
    try:
        pos_f, ang_f = float(pos), float(ang)
    except (TypeError, ValueError):
        raise ValueError(f"target tolerance must be numbers, got {pos!r} mm and {ang!r}°") from None
    if not (pos_f > 0 and ang_f > 0 and math.isfinite(pos_f) and math.isfinite(ang_f)):
        raise ValueError(f"target tolerance must be positive, got {pos_f} mm and {ang_f}°")
    return pos_f, ang_f
