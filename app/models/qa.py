"""Per-shot quality flags from a photo (Qt-free): misfire, exposure, blur, missing highlight.

A flag is a short code (labels in :data:`FLAGS`) with a reason an operator can act on
(``"misfire": "the photo is 12% as bright as the session's median"``). Flags that compare a
shot with the others (misfire, blur) use a :class:`SessionReference` built from the shots so far;
the first shots of a session are judged on absolute thresholds only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.lights import find_highlight, luminance01
from processing.core.errors import InputError
from processing.store.records import Target

FLAGS: dict[str, str] = {
    "misfire": "flash did not fire",
    "overexposed": "over-exposed",
    "underexposed": "under-exposed",
    "blurred": "blurred",
    "highlight_missing": "highlight missing",
    "exposure_changed": "exposure changed",
}
"""Flag codes and their short labels."""

MISFIRE_RATIO = 0.35  # brightness below this fraction of the session's median: no flash
BLUR_RATIO = 0.35  # sharpness below this fraction of the session's median: blurred
CLIPPED_FRACTION = 0.02  # more than this fraction of the target's pixels at 8-bit ≥ 250
DARK_P99 = 40.0  # the target's 99th percentile below this 8-bit level: under-exposed


def decode_photo(data: bytes, name: str = "photo") -> np.ndarray:
    """Decode an encoded 8-bit photo (JPEG, PNG, TIFF) to (H, W, 3) uint8 RGB.

    Raises
    ------
    InputError
        Naming ``name``: empty, or not a photo OpenCV can decode.
    """
    if not data:
        raise InputError("the photo file is empty", name)
    buf = np.frombuffer(data, dtype=np.uint8)
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error:  # OpenCV refuses some damaged headers with an assertion, not None
        img = None
    if img is None:
        raise InputError("cannot decode the photo (not a JPEG, PNG or TIFF?)", name)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_photo_file(path: str | Path) -> np.ndarray:
    """:func:`decode_photo` of a file; an unreadable file is an InputError naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the photo: {exc.strerror or exc}", path) from exc
    return decode_photo(data, str(path))


def _quad_mask(shape: tuple[int, int], quads: list[np.ndarray]) -> np.ndarray:
    mask = np.zeros(shape, dtype=np.uint8)
    for q in quads:
        cv2.fillConvexPoly(mask, np.round(np.asarray(q)).astype(np.int32), 1)
    return mask.astype(bool)


@dataclass(frozen=True)
class Highlight:
    """The mirror highlight on a sphere (:func:`processing.acquire.lights.find_highlight`): its
    centre (x, y) in pixels, or None with the reason, and the sphere's 8-bit peak level."""

    sphere_id: str
    x: float | None
    y: float | None
    peak: float
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.x is not None


@dataclass(frozen=True)
class ShotMetrics:
    """What :func:`measure_shot` reads from a photo (8-bit levels, 0–255)."""

    brightness: float  # mean gray level over the target's boards (or the whole photo)
    p99: float
    clipped_fraction: float
    sharpness: float  # variance of the Laplacian over the boards
    highlights: tuple[Highlight, ...]
    card_levels: dict[str, float] = field(default_factory=dict)  # mean linear value per card
    # luminance in [0, 1] around the spheres only (0 elsewhere), for the flash estimate
    lum: np.ndarray | None = field(default=None, repr=False, compare=False)


def _marks(target: dict[str, Any] | None) -> Target:
    """The marks of a target as the session stores them (None: nothing marked)."""
    return Target.read(target if target is not None else {}, partial=True)


def sphere_luminance(rgb: np.ndarray, target: dict[str, Any] | None) -> np.ndarray:
    """:func:`processing.acquire.lights.luminance01` of the photo around each marked sphere, 0
    elsewhere.

    (H, W) float32. The highlights are looked for inside the spheres' circles only, and the full
    image's luminance costs ~40 ms at 1200×800: this computes the windows the spheres need.
    """
    h, w = rgb.shape[:2]
    lum = np.zeros((h, w), dtype=np.float32)
    for s in _marks(target).spheres:
        if s.circle_px is None:
            continue
        cx, cy, r = s.circle_px
        m = 1.5 * r + 4
        x0, x1 = max(int(cx - m), 0), min(int(cx + m) + 1, w)
        y0, y1 = max(int(cy - m), 0), min(int(cy + m) + 1, h)
        if x1 > x0 and y1 > y0:
            lum[y0:y1, x0:x1] = luminance01(rgb[y0:y1, x0:x1])
    return lum


def measure_shot(rgb: np.ndarray, target: dict[str, Any] | None = None) -> ShotMetrics:
    """Measure a photo for the quality flags.

    Parameters
    ----------
    rgb : (H, W, 3) uint8
        The photo, sRGB.
    target : dict or None
        The marked target (docs/INTERFACES.md); its boards restrict the exposure and sharpness
        measures, its spheres give the highlights, its cards the readings. None: the whole photo.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 photo, got {rgb.shape} {rgb.dtype}")
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    marks = _marks(target)
    boards = [np.asarray(b.corners_px) for b in marks.boards if b.corners_px is not None]
    mask = _quad_mask(gray.shape, boards) if boards else np.ones(gray.shape, dtype=bool)
    vals = gray[mask]
    if vals.size == 0:
        mask = np.ones(gray.shape, dtype=bool)
        vals = gray.ravel()
    lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=3)
    highlights = []
    lum = sphere_luminance(rgb, target)
    for s in marks.spheres:
        if s.circle_px is None:
            continue
        hl = find_highlight(rgb, s.circle_px, lum=lum)
        if hl.xy_px is None:
            highlights.append(Highlight(s.id, None, None, 255.0 * hl.peak, hl.reason))
        else:
            x, y = (float(v) for v in hl.xy_px)
            highlights.append(Highlight(s.id, x, y, 255.0 * hl.peak))
    cards = {}
    for c in marks.gray_cards:
        if c.corners_px is None:
            continue
        m = _quad_mask(gray.shape, [np.asarray(c.corners_px)])
        if m.any():
            lin = (rgb[m].astype(np.float32) / 255.0).mean(axis=0)
            lin = np.where(lin <= 0.04045, lin / 12.92, ((lin + 0.055) / 1.055) ** 2.4)
            cards[c.id] = float(lin.mean())
    return ShotMetrics(
        brightness=float(vals.mean()),
        p99=float(np.percentile(vals, 99)),
        clipped_fraction=float(np.mean(vals >= 250)),
        sharpness=float(lap[mask].var()),
        highlights=tuple(highlights),
        card_levels=cards,
        lum=lum,
    )


@dataclass
class SessionReference:
    """Running medians of the good shots' brightness and sharpness."""

    brightness: list[float] = field(default_factory=list)
    sharpness: list[float] = field(default_factory=list)
    min_shots: int = 3

    def add(self, m: ShotMetrics, flags: dict[str, str]) -> None:
        if "misfire" not in flags:
            self.brightness.append(m.brightness)
        if "misfire" not in flags and "blurred" not in flags:
            self.sharpness.append(m.sharpness)

    def median_brightness(self) -> float | None:
        return float(np.median(self.brightness)) if len(self.brightness) >= self.min_shots else None

    def median_sharpness(self) -> float | None:
        return float(np.median(self.sharpness)) if len(self.sharpness) >= self.min_shots else None


def flags_for(m: ShotMetrics, reference: SessionReference | None = None) -> dict[str, str]:
    """The quality flags of one shot from its metrics, each with a reason an operator can act on."""
    flags: dict[str, str] = {}
    ref_b = reference.median_brightness() if reference else None
    ref_s = reference.median_sharpness() if reference else None
    no_highlight = bool(m.highlights) and not any(h.found for h in m.highlights)
    if ref_b is not None and m.brightness < MISFIRE_RATIO * ref_b:
        flags["misfire"] = (
            f"the photo is {100 * m.brightness / ref_b:.0f}% as bright as the session's median"
        )
    elif ref_b is None and no_highlight and m.p99 < DARK_P99:
        flags["misfire"] = "dark photo with no highlight on any sphere: the flash did not fire"
    if m.clipped_fraction > CLIPPED_FRACTION:
        flags["overexposed"] = (
            f"{100 * m.clipped_fraction:.1f}% of the target is clipped:"
            " lower the flash power or move it back"
        )
    if "misfire" not in flags and m.p99 < DARK_P99:
        flags["underexposed"] = (
            f"the target's brightest pixels reach only {m.p99:.0f}/255: raise the flash power"
        )
    if "misfire" not in flags and ref_s is not None and m.sharpness < BLUR_RATIO * ref_s:
        flags["blurred"] = (
            f"sharpness {100 * m.sharpness / ref_s:.0f}% of the session's median:"
            " the camera or the target moved"
        )
    if "misfire" not in flags:
        missing = [h for h in m.highlights if not h.found]
        if missing:
            why = "; ".join(f"{h.sphere_id}: {h.reason}" for h in missing)
            flags["highlight_missing"] = (
                f"no usable highlight on {', '.join(h.sphere_id for h in missing)} ({why})"
            )
    return flags


def assess(
    rgb: np.ndarray, target: dict[str, Any] | None, reference: SessionReference | None
) -> tuple[ShotMetrics, dict[str, str]]:
    """Measure a photo, flag it, and add it to the reference (when given)."""
    m = measure_shot(rgb, target)
    flags = flags_for(m, reference)
    if reference is not None:
        reference.add(m, flags)
    return m, flags
