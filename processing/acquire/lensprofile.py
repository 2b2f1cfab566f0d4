"""Lens profiles from the lensfun database (the optional ``lens`` extra: ``lensfunpy``).

When a photo's EXIF names the camera (make, model) and the lens, with the focal length and the
f-number, lensfun's profile for that lens gives its vignetting at those settings. The relative
illumination is read through lensfun's own correction (applied to a uniform image, the
correction is ``1 / V``), so this module never restates lensfun's normalisation conventions.
The calibration measures the distortion; lensfun's distortion model is not used.

``lensfunpy`` is imported only here and only when a profile is asked for; without it the
answer says which extra to install, and processing goes on without the profile.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

LENS_EXTRA_HINT = "lens profiles need lensfunpy (pip install 'btfcap[lens]')"


class LensProfileUnavailable(LookupError):
    """No lensfun profile: the extra is missing, the EXIF is incomplete, or the camera or the
    lens is not in lensfun's database (the message says which)."""


def import_lensfun() -> Any:
    """The ``lensfunpy`` module, or :class:`LensProfileUnavailable` naming the extra."""
    try:
        import lensfunpy
    except ImportError:
        raise LensProfileUnavailable(LENS_EXTRA_HINT) from None
    return lensfunpy


@dataclass(frozen=True)
class LensId:
    """What the EXIF says of the camera and lens."""

    make: str
    model: str
    lens: str
    focal_mm: float
    f_number: float

    @classmethod
    def from_exif(cls, exif: dict[str, Any], exposure: dict[str, float]) -> LensId:
        """From :class:`processing.formats.photos.Photo`'s ``exif`` and ``exposure``."""
        missing = [
            name for name, v in (
                ("camera make", exif.get("make")), ("camera model", exif.get("model")),
                ("lens model", exif.get("lens_model")), ("focal length", exif.get("focal_mm")),
                ("f-number", exposure.get("f_number")),
            ) if not v
        ]  # fmt: skip
        if missing:
            raise LensProfileUnavailable(f"the photos' EXIF has no {', '.join(missing)}")
        return cls(
            str(exif["make"]), str(exif["model"]), str(exif["lens_model"]),
            float(exif["focal_mm"]), float(exposure["f_number"]),
        )  # fmt: skip


def lensfun_vignetting(lens_id: LensId, size: tuple[int, int], distance_m: float = 1.0):
    """lensfun's relative illumination ``V`` (H, W) float32 for ``lens_id`` at ``size`` (w, h).

    Raises
    ------
    LensProfileUnavailable
        No ``lensfunpy``, the camera or the lens not in lensfun, or no vignetting data for it.
    """
    lf = import_lensfun()
    db = lf.Database()
    cams = db.find_cameras(lens_id.make, lens_id.model)
    if not cams:
        raise LensProfileUnavailable(
            f"camera {lens_id.make} {lens_id.model!r} is not in lensfun's database"
        )
    cam = cams[0]
    lenses = db.find_lenses(cam, None, lens_id.lens)
    if not lenses:
        raise LensProfileUnavailable(f"lens {lens_id.lens!r} is not in lensfun's database")
    lens = lenses[0]
    w, h = size
    mod = lf.Modifier(lens, cam.crop_factor, w, h)
    mod.initialize(
        lens_id.focal_mm, lens_id.f_number, distance_m, pixel_format=np.float32,
        flags=lf.ModifyFlags.VIGNETTING,
    )  # fmt: skip
    ones = np.ones((h, w, 3), np.float32)
    if not mod.apply_color_modification(ones):
        raise LensProfileUnavailable(f"lensfun has no vignetting profile for {lens.model!r}")
    corr = ones[..., 1]
    if np.allclose(corr, 1.0):
        raise LensProfileUnavailable(f"lensfun has no vignetting profile for {lens.model!r}")
    return (1.0 / np.maximum(corr, 1e-3)).astype(np.float32)
