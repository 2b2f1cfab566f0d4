"""The exposure lock: every shot of a session at the exposure of its first shot, or flagged.

The per-shot gray-card power absorbs a pure exposure change only where the cards are lit and the
camera's response is linear; a shot whose cards are shadowed falls back to the session's typical
power, and a JPEG whose white balance or tone curve changed is not a linear scale of the others.
So the settings of the session's first shot are recorded in session.json (setting
``exposure_lock``) and every later shot is compared with them: the photo's EXIF (ISO, exposure
time, f-number) where the file has it, else what the camera reported at the shot, plus the
camera's reported white balance and image format. A shot that differs is flagged
``exposure_changed`` with the values.

Values are compared by number (``1/200`` = ``0.0050s`` = EXIF 0.005) with a 2 % tolerance, far
below a third of a stop (26 %), so EXIF's rounded rationals never flag a shot.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from processing.formats.photos import read_exposure
from rig.controls import exposure_numbers

SETTING_KEY = "exposure_lock"
FLAG = "exposure_changed"
COMPARED = ("iso", "shutterspeed", "aperture", "whitebalance", "imageformat")
RTOL = 0.02
_EXIF_NAMES = {"iso": "iso", "exposure_time_s": "shutterspeed", "f_number": "aperture"}


def shot_exposure(data: bytes | Path, reported: dict[str, Any] | None) -> dict[str, Any]:
    """The comparable exposure of one shot: its EXIF, completed by the camera's report.

    Returns
    -------
    dict
        ``iso`` and ``aperture`` (numbers), ``shutterspeed`` (seconds), ``whitebalance`` and
        ``imageformat`` (lower-case text), each where known, and ``source``: ``"exif"``,
        ``"camera"`` or ``"exif+camera"``.
    """
    head = data if isinstance(data, bytes) else _head(data)
    exif = {_EXIF_NAMES[k]: float(v) for k, v in read_exposure(head).items() if k in _EXIF_NAMES}
    camera = {k: v for k, v in exposure_numbers(dict(reported or {})).items() if k in COMPARED}
    values: dict[str, Any] = {**camera, **exif}  # the file says how the photo was really taken
    sources = [name for name, part in (("exif", exif), ("camera", camera)) if part]
    values["source"] = "+".join(sources) or "none"
    return values


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(1 << 20)


def describe_value(name: str, value: Any) -> str:
    """A value as an operator reads it: ``ISO 400``, ``1/100 s``, ``f/5.6``."""
    if name == "iso":
        return f"ISO {value:g}" if isinstance(value, float) else f"ISO {value}"
    if name == "shutterspeed" and isinstance(value, float):
        return f"1/{round(1 / value)} s" if value < 1 else f"{value:g} s"
    if name == "aperture" and isinstance(value, float):
        return f"f/{value:g}"
    return f"{name} {value}"


def differences(locked: dict[str, Any], shot: dict[str, Any]) -> list[str]:
    """What differs between the locked exposure and a shot's (names both know), in words."""
    out = []
    for name in COMPARED:
        a, b = locked.get(name), shot.get(name)
        if a is None or b is None:
            continue
        if isinstance(a, int | float) and isinstance(b, int | float):
            same = abs(a - b) <= RTOL * max(abs(a), abs(b))
        else:
            same = str(a) == str(b)
        if not same:
            out.append(f"{describe_value(name, b)} (locked at {describe_value(name, a)})")
    return out


class ExposureLock:
    """Compare each stored shot with the session's first (recorded in session.json).

    Parameters
    ----------
    session : processing.store.session.Session
        Where the lock is kept (``settings["exposure_lock"]``, ``set_setting``).
    """

    def __init__(self, session: Any) -> None:
        self.session = session
        settings = getattr(session, "settings", {}) or {}
        lock = settings.get(SETTING_KEY)
        self.locked: dict[str, Any] | None = dict(lock) if isinstance(lock, dict) else None

    def check(
        self, shot_id: str, data: bytes | Path, reported: dict[str, Any] | None
    ) -> str | None:
        """Record the first shot's exposure; for a later shot, the reason it is flagged
        (``"ISO 400 (locked at ISO 100)"``) or None when it matches."""
        values = shot_exposure(data, reported)
        if self.locked is None:
            if values["source"] == "none":
                return None  # nothing known yet: the first shot that says something locks
            self.locked = {"shot_id": shot_id, **values}
            self.session.set_setting(SETTING_KEY, self.locked)
            return None
        diff = differences(self.locked, values)
        if not diff:
            return None
        return "; ".join(diff) + f" (first shot {self.locked.get('shot_id', '?')})"
