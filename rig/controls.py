"""What an operator sets and watches on a camera besides firing it: exposure settings, live view,
battery and card.

Every backend offers the four methods of :class:`rig.camera.Camera` that use these types:

- ``settings() -> dict[str, CameraSetting]``: the six settings of :data:`SETTING_NAMES`, each with
  its current value and the values the camera itself allows (its own spelling: ``"1/200"``,
  ``"f/8"``, ``"Daylight"``); one the backend cannot read says so (``supported`` False and
  ``reason``).
- ``set_setting(name, value)``: sets one; a value the camera does not allow raises
  :class:`SettingRefused` (the message lists the allowed ones) and so does a camera that answers
  the set with an error; a setting the backend cannot touch raises :class:`SettingUnsupported`.
- ``live_view() -> PreviewFrame``: one live-view frame (a JPEG); :class:`LiveViewUnsupported`
  where the camera has none.
- ``camera_state() -> CameraState``: battery and free space where the camera reports them.

Exposure values are compared by number (:func:`exposure_numbers`): ``"1/200"``, ``"0.0050s"`` and
EXIF's 0.005 are the same shutter speed.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field
from typing import Any

from rig.camera import CameraError, Status

__all__ = [
    "SETTING_LABELS",
    "SETTING_NAMES",
    "CameraSetting",
    "CameraState",
    "ControlCall",
    "LiveViewUnsupported",
    "NoControls",
    "PreviewFrame",
    "SettingRefused",
    "SettingUnsupported",
    "check_value",
    "exposure_numbers",
    "parse_aperture",
    "parse_shutter_s",
    "unsupported_settings",
]

SETTING_NAMES = ("iso", "shutterspeed", "aperture", "whitebalance", "imageformat", "focusmode")
SETTING_LABELS = {
    "iso": "ISO",
    "shutterspeed": "Shutter speed",
    "aperture": "Aperture",
    "whitebalance": "White balance",
    "imageformat": "Image format",
    "focusmode": "Focus mode",
}


class SettingUnsupported(CameraError):
    """The backend cannot read or set this setting on this camera."""


class SettingRefused(CameraError, ValueError):
    """A value the camera does not allow, or that it refused when asked to set it."""


class LiveViewUnsupported(CameraError):
    """The camera (or the backend driving it) has no live view."""


@dataclass(frozen=True)
class CameraSetting:
    """One camera setting as the camera reports it.

    Attributes
    ----------
    name : str
        One of :data:`SETTING_NAMES`.
    value : str or None
        The current value in the camera's own spelling; None where unsupported.
    choices : tuple of str
        The values the camera allows now (empty where it does not list them).
    writable : bool
        False for a setting the camera reports but will not change (a mode dial decides it).
    supported : bool
        False where the backend cannot read the setting at all.
    reason : str
        Why it is unsupported or read-only.
    """

    name: str
    value: str | None
    choices: tuple[str, ...] = ()
    writable: bool = True
    supported: bool = True
    reason: str = ""

    @property
    def label(self) -> str:
        return SETTING_LABELS.get(self.name, self.name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "label": self.label,
            "value": self.value,
            "choices": list(self.choices),
            "writable": self.writable,
            "supported": self.supported,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class CameraState:
    """Battery and card as the camera reports them (None: not reported)."""

    battery_percent: float | None = None
    free_bytes: int | None = None
    capacity_bytes: int | None = None
    free_shots: int | None = None
    reason: str = ""  # why nothing is reported, where nothing is

    def summary(self) -> str:
        """Battery and card in one line: ``battery 80 % · card: 412 photos · 7.95 GB free``."""
        parts = []
        if self.battery_percent is not None:
            parts.append(f"battery {self.battery_percent:g} %")
        if self.free_bytes is not None:
            shots = f"{self.free_shots} photos · " if self.free_shots is not None else ""
            free = self.free_bytes
            size = f"{free / 1e9:.2f} GB" if free >= 1e9 else f"{free / 1e6:.1f} MB"
            parts.append(f"card: {shots}{size} free")
        return " · ".join(parts) if parts else (self.reason or "not reported")

    def to_dict(self) -> dict[str, Any]:
        return {
            "battery_percent": self.battery_percent,
            "free_bytes": self.free_bytes,
            "capacity_bytes": self.capacity_bytes,
            "free_shots": self.free_shots,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class PreviewFrame:
    """One live-view frame: a JPEG as the camera sent it."""

    data: bytes
    taken_at: float = field(default_factory=time.monotonic)


class ControlCall(Status):
    """A control request a backend's I/O thread runs for another thread, with its result
    (libgphoto2 and a USB device are driven from one thread only)."""

    def __init__(self, what: str, args: tuple[Any, ...] = ()) -> None:
        super().__init__(what)
        self.args = args
        self.result: Any = None


def unsupported_settings(reason: str) -> dict[str, CameraSetting]:
    """All six settings marked as unsupported, with ``reason``."""
    return {n: CameraSetting(n, None, (), False, False, reason) for n in SETTING_NAMES}


def _same(a: str, b: str) -> bool:
    return a.strip().lower() == b.strip().lower()


def check_value(setting: CameraSetting, value: Any, where: str) -> str:
    """The allowed choice ``value`` names (case-insensitive, numbers by value), or raise.

    Raises
    ------
    SettingUnsupported
        The setting cannot be touched here.
    SettingRefused
        ``value`` is not one of the setting's choices (the message lists them).
    """
    text = str(value).strip()
    if not setting.supported:
        raise SettingUnsupported(f"{where}: {setting.label} cannot be set here ({setting.reason})")
    if not setting.writable:
        raise SettingUnsupported(
            f"{where}: the camera does not let {setting.label} be changed"
            + (f" ({setting.reason})" if setting.reason else "")
        )
    if not setting.choices:
        return text
    for choice in setting.choices:
        if _same(choice, text):
            return choice
    want = exposure_numbers({setting.name: text}).get(setting.name)
    if want is not None:
        for choice in setting.choices:
            got = exposure_numbers({setting.name: choice}).get(setting.name)
            if isinstance(got, float) and isinstance(want, float) and _close(got, want):
                return choice
    raise SettingRefused(
        f"{where}: {setting.name}={text!r} is not a value this camera allows; allowed: "
        + ", ".join(setting.choices)
    )


def _close(a: float, b: float, rtol: float = 0.02) -> bool:
    return abs(a - b) <= rtol * max(abs(a), abs(b))


_NUMBER = r"[0-9]+(?:\.[0-9]*)?"


def parse_shutter_s(text: str) -> float | None:
    """Seconds from ``"1/200"``, ``"1/200s"``, ``"0.0050s"``, ``"2.5"``, ``'2"'``; else None."""
    t = str(text).strip().lower().rstrip("s").rstrip('"').strip()
    m = re.fullmatch(rf"({_NUMBER})\s*/\s*({_NUMBER})", t)
    try:
        if m:
            v = float(m.group(1)) / float(m.group(2))
        elif re.fullmatch(_NUMBER, t):
            v = float(t)
        else:
            return None
    except ZeroDivisionError:
        return None
    return v if math.isfinite(v) and v > 0 else None


def parse_aperture(text: str) -> float | None:
    """The f-number from ``"f/8"``, ``"F8.0"``, ``"8"``; else None."""
    t = str(text).strip().lower().removeprefix("f/").removeprefix("f").strip()
    if re.fullmatch(_NUMBER, t):
        v = float(t)
        return v if v > 0 else None
    return None


def _parse_iso(text: str) -> float | None:
    t = str(text).strip().lower().removeprefix("iso").strip()
    return float(t) if re.fullmatch(_NUMBER, t) and float(t) > 0 else None


def exposure_numbers(values: dict[str, Any]) -> dict[str, float | str]:
    """Settings (camera spelling) -> comparable values: ``iso`` and ``aperture`` as numbers,
    ``shutterspeed`` in seconds, the others as lower-case text. Unparseable or missing values
    are left out (``"Auto"`` ISO is kept as text)."""
    out: dict[str, float | str] = {}
    parsers = {"iso": _parse_iso, "shutterspeed": parse_shutter_s, "aperture": parse_aperture}
    for name, value in values.items():
        if value is None or name not in SETTING_NAMES:
            continue
        parser = parsers.get(name)
        number = parser(str(value)) if parser is not None else None
        out[name] = number if number is not None else str(value).strip().lower()
    return out


class NoControls:
    """The four control methods for a backend that only releases the shutter (a serial trigger,
    a watched folder): every call says why it cannot."""

    uri: str
    controls_reason = "this backend only fires the camera; set the camera on its own dials"

    def settings(self) -> dict[str, CameraSetting]:
        return unsupported_settings(self.controls_reason)

    def set_setting(self, name: str, value: str) -> None:
        if name not in SETTING_NAMES:
            raise SettingUnsupported(f"{self.uri}: unknown setting {name!r}")
        raise SettingUnsupported(
            f"{self.uri}: {SETTING_LABELS[name]} cannot be set ({self.controls_reason})"
        )

    def live_view(self) -> PreviewFrame:
        raise LiveViewUnsupported(f"{self.uri}: this camera has no live view here")

    def camera_state(self) -> CameraState:
        return CameraState(reason=self.controls_reason)
