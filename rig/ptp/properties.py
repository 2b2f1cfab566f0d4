"""The PTP device properties behind the operator's settings, and their values in words.

ISO 15740 names the exposure properties (5.5.4): ExposureIndex (0x500F, the ISO number),
ExposureTime (0x500D, in units of 0.1 ms), FNumber (0x5007, the f-number x 100), WhiteBalance
(0x5005, an enumeration; 0x8000 and up are the vendor's), CompressionSetting (0x5004; Nikon's
values name JPEG qualities and NEF, the RAW) and FocusMode (0x500A). Values travel as numbers;
the operator sees and types them as a camera shows them (``"1/200"``, ``"f/8"``, ``"Daylight"``).
"""

from __future__ import annotations

from rig.controls import parse_aperture, parse_shutter_s
from rig.ptp.protocol import (
    DPC_COMPRESSION_SETTING,
    DPC_EXPOSURE_INDEX,
    DPC_EXPOSURE_TIME,
    DPC_F_NUMBER,
    DPC_FOCUS_MODE,
    DPC_WHITE_BALANCE,
    VENDOR_NIKON,
)

SETTING_PROPERTIES = {
    "iso": DPC_EXPOSURE_INDEX,
    "shutterspeed": DPC_EXPOSURE_TIME,
    "aperture": DPC_F_NUMBER,
    "whitebalance": DPC_WHITE_BALANCE,
    "imageformat": DPC_COMPRESSION_SETTING,
    "focusmode": DPC_FOCUS_MODE,
}

WHITE_BALANCE = {
    1: "Manual",
    2: "Auto",
    3: "One-push auto",
    4: "Daylight",
    5: "Fluorescent",
    6: "Tungsten",
    7: "Flash",
}
NIKON_WHITE_BALANCE = {0x8010: "Cloudy", 0x8011: "Shade", 0x8012: "Color temperature",
                       0x8013: "Preset"}  # fmt: skip
FOCUS_MODE = {1: "Manual", 2: "Auto", 3: "Auto macro"}
NIKON_FOCUS_MODE = {0x8010: "AF-S", 0x8011: "AF-C", 0x8012: "AF-A", 0x8013: "Manual (lens)"}
NIKON_COMPRESSION = {
    0: "JPEG Basic",
    1: "JPEG Normal",
    2: "JPEG Fine",
    3: "JPEG Extra Fine",
    4: "RAW",
    5: "RAW + JPEG Basic",
    6: "RAW + JPEG Normal",
    7: "RAW + JPEG Fine",
}
EXPOSURE_TIME_UNIT_S = 1e-4


def value_text(name: str, raw: int | str, vendor: int = 0) -> str:
    """A property value as the camera shows it."""
    if isinstance(raw, str):
        return raw
    if name == "iso":
        return "Auto" if raw in (0xFFFF, 0xFFFFFFFF) else str(raw)
    if name == "shutterspeed":
        if raw == 0xFFFFFFFF:
            return "Bulb"
        t = raw * EXPOSURE_TIME_UNIT_S
        if t <= 0:
            return str(raw)
        return f"1/{round(1 / t)}" if t < 1 else f"{t:g}"
    if name == "aperture":
        return f"f/{raw / 100:g}"
    table: dict[int, str] = {}
    if name == "whitebalance":
        table = {**WHITE_BALANCE, **(NIKON_WHITE_BALANCE if vendor == VENDOR_NIKON else {})}
    elif name == "focusmode":
        table = {**FOCUS_MODE, **(NIKON_FOCUS_MODE if vendor == VENDOR_NIKON else {})}
    elif name == "imageformat":
        table = NIKON_COMPRESSION  # the same codes on the standard cameras we know
    return table.get(raw, f"0x{raw:04X}")


def value_raw(name: str, text: str) -> int | None:
    """The number a free (un-enumerated) value is sent as; None if ``text`` is not one."""
    if name == "iso":
        return int(text) if text.strip().isdigit() else None
    if name == "shutterspeed":
        t = parse_shutter_s(text)
        return None if t is None else round(t / EXPOSURE_TIME_UNIT_S)
    if name == "aperture":
        n = parse_aperture(text)
        return None if n is None else round(n * 100)
    return None
