"""The Review page's model (Qt-free): the shot table, photo overlays, reject/restore, the slice
browser, the average BRDF before and after smoothing, per-view light coverage.

Everything is read from the session and what ``btfcap process`` wrote into ``derived/``
(``lights.json``, ``qa.json``, ``slices/index.json``, ``slices/*.exr``); a session that has not
been processed yet still gets its shot table (time, flags), with the processed columns empty.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from processing.acquire.derived_records import Lights, read_object, read_qa
from processing.core.errors import InputError
from processing.store.plain_json import is_number
from processing.store.records import Target

_LUMA = np.array([0.2126, 0.7152, 0.0722])
FILTERS = ("all", "kept", "flagged", "rejected")
COLUMNS = ("id", "time", "top", "ring 30°", "ring 60°", "power", "flags")


def _ring_of_board(board: str, theta_v: float | None = None) -> str:
    """'top', 'ring 30°' or 'ring 60°' from the board's view elevation, else its id
    (``top``, ``t30p090``, ``t60p306`` in the pyramid13 layout)."""
    if theta_v is not None:
        return "top" if theta_v < 15 else "ring 30°" if theta_v < 45 else "ring 60°"
    b = board.lower()
    if b.startswith("t30"):
        return "ring 30°"
    if b.startswith("t60"):
        return "ring 60°"
    return "top"


def _time_text(value: str | float | None) -> str:
    """A shot's time as text: cameras give EXIF-style or ISO strings, some a Unix time."""
    if value is None or value == "":
        return ""
    if isinstance(value, int | float):
        stamp = datetime.datetime.fromtimestamp(float(value), tz=datetime.UTC)
        return stamp.isoformat(sep=" ", timespec="seconds")
    return str(value)


@dataclass
class ShotRow:
    """One row of the shot table."""

    id: str
    name: str
    time: str
    directions: dict[str, tuple[float, float]] = field(default_factory=dict)  # ring -> (θ, φ)
    power: float | None = None
    flags: dict[str, str] = field(default_factory=dict)
    rejected: bool = False
    slices: int = 0

    def cell(self, column: str) -> str:
        """The text of one table cell."""
        if column == "id":
            return self.id
        if column == "time":
            # "2026:01:01 10:00:32" or an ISO stamp: the time of day is what tells shots apart
            t = self.time.replace("T", " ")
            return t.split(" ", 1)[1][:8] if " " in t else t
        if column in ("top", "ring 30°", "ring 60°"):
            d = self.directions.get(column)
            return "" if d is None else f"{d[0]:.0f}°, {d[1]:.0f}°"
        if column == "power":
            return "" if self.power is None else f"{self.power:.3g}"
        if column == "flags":
            text = ", ".join(self.flags)
            return ("rejected" + (": " + text if text else "")) if self.rejected else text
        raise KeyError(column)

    def sort_key(self, column: str) -> Any:
        if column in ("top", "ring 30°", "ring 60°"):
            d = self.directions.get(column)
            return (d is None, d or (0.0, 0.0))
        if column == "power":
            return (self.power is None, self.power or 0.0)
        if column == "flags":
            return (not self.rejected, not self.flags, ",".join(self.flags))
        if column == "time":
            return self.time
        return self.cell(column)


def slice_entry_problem(e: Any) -> str | None:
    """What is wrong with one entry of ``slices/index.json`` (what the page reads of it), or
    None when nothing is."""
    if not isinstance(e, dict):
        return f"not an object, got {type(e).__name__}"
    for key in ("name", "shot_id", "board"):
        if not (isinstance(e.get(key), str) and e[key]):
            return f"{key} must be a non-empty string, got {e.get(key)!r}"
    if "/" in e["name"] or "\\" in e["name"] or e["name"].startswith("."):
        return f"name must be a slice file's name, got {e['name']!r}"
    for key in ("theta_i", "phi_i", "theta_v", "phi_v"):
        if not is_number(e.get(key)):
            return f"{key} must be a finite number, got {e.get(key)!r}"
    for key in ("mean_rgb", "scale_rgb"):
        v = e.get(key)
        if (v is not None or key == "mean_rgb") and not (
            isinstance(v, list) and len(v) == 3 and all(map(is_number, v))
        ):
            return f"{key} must be 3 finite numbers, got {v!r}"
    return None


def _is_there(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:  # there, and not even its folder can be read
        return True


class ReviewModel:
    """What the Review page shows, for one session.

    Parameters
    ----------
    session : processing.store.session.Session
        Open for writing when shots are to be rejected or restored.
    """

    def __init__(self, session: Any) -> None:
        self.session = session
        self.sort_column = "id"
        self.descending = False
        self.filter = "all"
        self.search = ""
        self.reload()

    # ------------------------------------------------------------------ data
    def reload(self) -> None:
        """Re-read the session and ``derived/`` (after processing, rejecting ...).

        A file of ``derived/`` that is there but does not hold what ``btfcap process`` writes
        is read as absent, and :attr:`problems` says which and why (processing makes it again).
        """
        derived = Path(self.session.derived_dir)
        self.problems: list[str] = []
        again = "process the session again to rebuild it"
        lights_path = derived / "lights.json"
        lights = Lights.read(lights_path)  # None: not processed, or damaged
        if lights is None and _is_there(lights_path):
            self.problems.append(
                f"{lights_path}: cannot be read, or is not what 'btfcap process' writes: no"
                f" flash powers shown; {again}"
            )
        self.power = {s.shot_id: s.power for s in (lights.shots if lights else ())}
        self.qa = read_qa(derived / "qa.json")
        index_path = derived / "slices" / "index.json"
        index = read_object(index_path)
        entries = [] if index is None else index.get("slices", [])
        problem = None
        if index is None and _is_there(index_path):
            problem = "cannot be read, or is not a JSON object"
        elif not isinstance(entries, list):
            problem = f"slices must be a list, got {type(entries).__name__}"
        else:
            problem = next(
                (f"slices[{k}]: {p}" for k, e in enumerate(entries)
                 if (p := slice_entry_problem(e)) is not None),
                None,
            )  # fmt: skip
        if problem is not None:
            self.problems.append(f"{index_path}: {problem}: no slices shown; {again}")
            entries = []
        self.slice_entries: list[dict[str, Any]] = list(entries)
        self._by_shot: dict[str, list[dict[str, Any]]] = {}
        for e in self.slice_entries:
            self._by_shot.setdefault(str(e.get("shot_id")), []).append(e)

    def all_rows(self) -> list[ShotRow]:
        rows = []
        for s in self.session.shots:
            flags = dict(self.qa.get(s.id) or {})
            flags.update(s.flags)
            dirs: dict[str, list[tuple[float, float]]] = {}
            for e in self._by_shot.get(s.id, []):
                ring = _ring_of_board(str(e["board"]), e.get("theta_v"))
                dirs.setdefault(ring, []).append((e["theta_i"], e["phi_i"]))
            rows.append(
                ShotRow(
                    id=s.id,
                    name=s.name,
                    time=_time_text(s.camera_time or s.stored_at),
                    directions={k: _mean_direction(v) for k, v in dirs.items()},
                    power=self.power.get(s.id),
                    flags=flags,
                    rejected=bool(s.rejected),
                    slices=len(self._by_shot.get(s.id, [])),
                )
            )
        return rows

    def rows(self) -> list[ShotRow]:
        """The table's rows after the filter and the search, in the current sort order."""
        if self.filter not in FILTERS:
            raise ValueError(f"unknown filter {self.filter!r} (known: {', '.join(FILTERS)})")
        out = []
        q = self.search.strip().lower()
        for r in self.all_rows():
            if self.filter == "kept" and r.rejected:
                continue
            if self.filter == "flagged" and not (r.flags and not r.rejected):
                continue
            if self.filter == "rejected" and not r.rejected:
                continue
            if q and q not in " ".join([r.id, r.name, *r.flags, *r.flags.values()]).lower():
                continue
            out.append(r)
        out.sort(key=lambda r: r.sort_key(self.sort_column), reverse=self.descending)
        return out

    def sort_by(self, column: str) -> None:
        """Sort by ``column``; the same column again reverses the order."""
        if column not in COLUMNS:
            raise ValueError(f"unknown column {column!r}")
        if column == self.sort_column:
            self.descending = not self.descending
        else:
            self.sort_column, self.descending = column, False

    # ------------------------------------------------------------------ actions
    def reject(self, shot_id: str, reason: str = "rejected on the Review page") -> None:
        self.session.reject_shot(shot_id, reason)

    def restore(self, shot_id: str) -> None:
        self.session.restore_shot(shot_id)

    # ------------------------------------------------------------------ photo and overlays
    def photo(self, shot_id: str, reduce: int = 4) -> np.ndarray:
        """The shot's photo, linear RGB float32 reduced ``reduce`` times (blocking: decodes)."""
        from processing.formats.photos import read_photo

        shot = self.session.shot(shot_id)
        return read_photo(shot.path, reduce=reduce).pixels

    def overlays(self, reduce: int = 4) -> dict[str, list]:
        """What to draw over a photo, in the reduced photo's pixels: ``boards`` (id, 4 corners),
        ``spheres`` (id, cx, cy, r), ``cards`` (id, 4 corners), from the marked target."""
        marks = Target.read(self.session.target or {}, partial=True)
        k = 1.0 / reduce
        out: dict[str, list] = {"boards": [], "spheres": [], "cards": []}
        for b in marks.boards:
            if b.corners_px:
                out["boards"].append((b.id, [(x * k, y * k) for x, y in b.corners_px]))
        for s in marks.spheres:
            if s.circle_px:
                cx, cy, r = s.circle_px
                out["spheres"].append((s.id, cx * k, cy * k, r * k))
        for c in marks.gray_cards:
            if c.corners_px:
                out["cards"].append((c.id, [(x * k, y * k) for x, y in c.corners_px]))
        return out

    # ------------------------------------------------------------------ slice browser
    def boards(self) -> list[str]:
        seen: dict[str, None] = {}
        for e in self.slice_entries:
            seen.setdefault(str(e["board"]), None)
        return list(seen)

    def slices_of(self, board: str) -> list[dict[str, Any]]:
        return [e for e in self.slice_entries if str(e["board"]) == board]

    def slice_image(self, entry: dict[str, Any]) -> np.ndarray:
        """The rectified slice of an index entry (before the BRDF rescale), times its rescale
        factor when there is one: (S, S, 3) float32 BTF values."""
        from processing.formats.btf_io import decode_exr

        path = Path(self.session.derived_dir) / "slices" / f"{entry['name']}.exr"
        try:
            data = path.read_bytes()
        except OSError as e:
            raise InputError(f"cannot read the slice: {e.strerror or e}", path) from e
        img = decode_exr(data, path)
        scale = entry.get("scale_rgb")
        if scale is not None:
            img = img * np.asarray(scale, dtype=np.float32)
        return img

    # ------------------------------------------------------------------ average BRDF, coverage
    def average_brdf(self) -> dict[str, np.ndarray]:
        """Per slice: ``theta_i``, ``theta_v`` (degrees), ``before`` and ``after`` (luminance of
        the slice's mean, before and after the smoothed-BRDF rescale)."""
        es = self.slice_entries
        if not es:
            return {k: np.zeros(0) for k in ("theta_i", "theta_v", "before", "after")}
        mean = np.array([e["mean_rgb"] for e in es], dtype=np.float64)
        scale = np.array([e.get("scale_rgb", [1.0, 1.0, 1.0]) for e in es], dtype=np.float64)
        return {
            "theta_i": np.array([e["theta_i"] for e in es], dtype=np.float64),
            "theta_v": np.array([e["theta_v"] for e in es], dtype=np.float64),
            "before": mean @ _LUMA,
            "after": (mean * scale) @ _LUMA,
        }

    def coverage(self) -> dict[str, np.ndarray]:
        """Per board (view): the (N, 2) light directions (θ, φ) of its slices."""
        out: dict[str, list] = {}
        for e in self.slice_entries:
            out.setdefault(str(e["board"]), []).append((e["theta_i"], e["phi_i"]))
        return {k: np.asarray(v, dtype=np.float64).reshape(-1, 2) for k, v in out.items()}


def _mean_direction(dirs: list[tuple[float, float]]) -> tuple[float, float]:
    from processing.core.directions import from_vector, to_vector

    d = np.asarray(dirs, dtype=np.float64)
    v = to_vector(d[:, 0], d[:, 1]).mean(axis=0)
    t, p = from_vector(v)
    return float(t), float(p)
