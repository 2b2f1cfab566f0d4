"""The lens's vignetting: from a flat-field photo, a lens profile, or a typed strength.

A flat field is one photo of a uniform gray card (or a diffuser) filling the frame, lit evenly,
taken with the capture's lens, aperture and focus. What it records is the relative illumination
of the lens times the card's own unevenness; the lens part is radial about the optical axis and
smooth, the card's is (to first order) a tilt. :func:`fit_flat_field` fits

    value(x, y) = g · (1 + t_x·x + t_y·y) · (1 + a₁ r² + a₂ r⁴ + a₃ r⁶)

(``r`` the distance from the principal point over the focal length, i.e. the tangent of the
field angle; ``x, y`` the same offsets) by least squares on block medians of the photo, keeps
the radial part as the lens's profile ``V(r)`` (1 on the axis) and drops the tilt. A photo that
is not a flat field (a pattern, a strong gradient, clipping) leaves a large residual and is
refused with the reason.

Where the profile comes from, in order (:func:`vignetting_for`): the session's flat-field photo
(setting ``flat_field_photo``, a session-relative path, stored in ``calibration/flatfield/``),
the typed ``vignetting_strength`` of the natural ``1 − s (1 − cos⁴ α)``, a lensfun profile for
the camera and lens the shots' EXIF names (the optional ``lens`` extra,
:mod:`processing.acquire.lensprofile`), else none.

References
----------
D. B. Goldman, "Vignette and exposure calibration and compensation", IEEE TPAMI 32 (12), 2010
(the even polynomial in r of the radial falloff).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.lensprofile import LensId, LensProfileUnavailable, lensfun_vignetting
from processing.core.errors import InputError
from processing.formats.photos import read_photo

BLOCKS = 48  # block medians across the photo's width for the fit
MAX_RESIDUAL = 0.02  # RMS relative residual of a usable flat field
MIN_LEVEL, MAX_LEVEL = 0.02, 0.92  # a usable flat field is neither dark nor clipped


class FlatFieldError(ValueError):
    """The photo is not a usable flat field (the message says why)."""


@dataclass(frozen=True)
class VignettingProfile:
    """Relative illumination ``V(r) = 1 + a₁ r² + a₂ r⁴ + a₃ r⁶`` about the principal point
    (``r`` = tan of the field angle: distance in pixels over the focal length)."""

    coefficients: tuple[float, float, float]
    source: str  # "flat field" or "lensfun"
    residual: float = 0.0  # RMS relative residual of the fit (flat field)
    note: str = ""

    def relative_illumination(self, r: np.ndarray) -> np.ndarray:
        r2 = np.asarray(r, np.float64) ** 2
        a1, a2, a3 = self.coefficients
        return 1 + r2 * (a1 + r2 * (a2 + r2 * a3))

    def map(self, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """``V`` at every pixel (H, W) float32 of a photo ``size`` (w, h) with intrinsics K."""
        w, h = size
        xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
        ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
        r = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2)
        return np.clip(self.relative_illumination(r), 0.05, None).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": "V(r) = 1 + a1 r^2 + a2 r^4 + a3 r^6, r = |pixel - principal point| / f",
            "coefficients": list(self.coefficients),
            "source": self.source,
            "residual": self.residual,
            "note": self.note,
        }


def fit_flat_field(image: np.ndarray, K: np.ndarray) -> VignettingProfile:
    """The lens's :class:`VignettingProfile` from a flat-field photo.

    Parameters
    ----------
    image : (H, W, 3) or (H, W)
        The flat field, linear.
    K : (3, 3)
        The camera's intrinsics (the calibration's): the centre and the focal length.

    Raises
    ------
    FlatFieldError
        Too dark, clipped, or not flat (RMS residual over :data:`MAX_RESIDUAL`).
    """
    a = np.asarray(image, np.float32)
    gray = a.mean(axis=2) if a.ndim == 3 else a
    h, w = gray.shape
    n = max(4, min(BLOCKS, w // 4))
    bs = w / n
    m = max(3, int(round(h / bs)))
    small = cv2.resize(gray, (n, m), interpolation=cv2.INTER_AREA).astype(np.float64)
    xs = ((np.arange(n) + 0.5) * w / n - 0.5 - K[0, 2]) / K[0, 0]
    ys = ((np.arange(m) + 0.5) * h / m - 0.5 - K[1, 2]) / K[1, 1]
    gx, gy = np.meshgrid(xs, ys)
    level = float(np.median(small))
    if level < MIN_LEVEL:
        raise FlatFieldError(f"the flat field is too dark (median {level:.3f} of full scale)")
    if np.mean(small > MAX_LEVEL) > 0.01 or float(small.max()) >= 0.99:
        raise FlatFieldError("the flat field is clipped: expose it darker (about half scale)")
    r2 = gx**2 + gy**2
    # log V is linear in the tilt to first order; fit value = g (1 + tx x + ty y) * radial as
    # a linear model in (g, g tx, g ty, g a1, g a2, g a3) (the products tilt x radial are
    # second order: a tilt of a few % times a falloff of a few %).
    cols = [np.ones_like(r2), gx, gy, r2, r2**2, r2**3]
    A = np.stack([c.ravel() for c in cols], axis=1)
    y = small.ravel()
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    g = sol[0]
    if g <= 0:
        raise FlatFieldError("the flat field has no usable level")
    fit = A @ sol
    resid = float(np.sqrt(np.mean(((y - fit) / fit) ** 2)))
    if resid > MAX_RESIDUAL:
        raise FlatFieldError(
            f"the photo is not a flat field: {100 * resid:.1f} % RMS left after a smooth"
            f" radial falloff (at most {100 * MAX_RESIDUAL:.0f} %); photograph a uniform gray"
            " card filling the frame, lit evenly"
        )
    coeffs = (float(sol[3] / g), float(sol[4] / g), float(sol[5] / g))
    tilt = float(np.hypot(sol[1], sol[2]) / g)
    prof = VignettingProfile(coeffs, "flat field", resid)
    edge = prof.relative_illumination(np.sqrt(r2.max()))
    if not 0.1 < edge <= 1.05:
        raise FlatFieldError(
            f"the flat field's falloff is implausible (corner at {edge:.2f} of the centre)"
        )
    note = f"card tilt {100 * tilt:.1f} %/focal length dropped" if tilt > 0.005 else ""
    return VignettingProfile(coeffs, "flat field", resid, note)


@dataclass
class LensVignetting:
    """The relative illumination divided out of every photo, and where it came from."""

    map: np.ndarray | None  # (H, W) float32; None: nothing divided out
    source: str  # "flat field", "lensfun", "strength" or "none"
    notes: list[str]
    profile: VignettingProfile | None = None

    def summary(self) -> dict[str, Any]:
        """What ``derived/vignetting.json`` and the report say (JSON-ready)."""
        out: dict[str, Any] = {"source": self.source, "notes": list(self.notes)}
        if self.profile is not None:
            out["profile"] = self.profile.to_dict()
        if self.map is not None:
            out["corner_relative_illumination"] = float(
                min(self.map[0, 0], self.map[0, -1], self.map[-1, 0], self.map[-1, -1])
            )
        return out


def vignetting_for(
    session_path: Path,
    flat_field_photo: str | None,
    K: np.ndarray,
    dist: np.ndarray,
    size: tuple[int, int],
    strength: float,
    exif: dict[str, Any] | None = None,
    exposure: dict[str, float] | None = None,
) -> LensVignetting:
    """The session's vignetting, from the best source it has (see the module docstring).

    A flat field that cannot be read or is not flat, a lens lensfun does not know, a missing
    ``lens`` extra: each is a note, and the next source is tried; never an exception.

    Parameters
    ----------
    session_path : Path
        The session folder (``flat_field_photo`` is relative to it).
    flat_field_photo : str, optional
        The setting ``flat_field_photo``.
    K, dist, size
        The calibration: intrinsics, distortion, photo (w, h).
    strength : float
        The setting ``vignetting_strength`` (0: none typed).
    exif, exposure : dict, optional
        A shot's EXIF and exposure (:class:`processing.formats.photos.Photo`), for lensfun.
    """
    notes: list[str] = []
    if flat_field_photo:
        path = Path(session_path) / flat_field_photo
        try:
            photo = read_photo(path, expected_size=(int(size[0]), int(size[1])))
            prof = fit_flat_field(photo.pixels, K)
            if prof.note:
                notes.append(prof.note)
            return LensVignetting(prof.map(K, size), "flat field", notes, prof)
        except (InputError, FlatFieldError) as exc:
            notes.append(f"flat field {flat_field_photo}: {exc}")
    if strength:  # typed in: the user's word goes before a database's
        return LensVignetting(natural_vignetting(K, dist, size, strength), "strength", notes)
    if exif:
        try:
            lens_id = LensId.from_exif(exif, exposure or {})
            vmap = lensfun_vignetting(lens_id, size)
            return LensVignetting(vmap, "lensfun", [*notes, f"lensfun: {lens_id.lens}"])
        except LensProfileUnavailable as exc:
            notes.append(str(exc))
    return LensVignetting(None, "none", notes)


def natural_vignetting(
    K: np.ndarray, dist: np.ndarray, size: tuple[int, int], strength: float
) -> np.ndarray:
    """Relative illumination ``1 − s (1 − cos⁴ α)`` (H, W) float32 per photo pixel."""
    w, h = size
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2)
    n = cv2.undistortPoints(pts, K, dist).reshape(h, w, 2)
    cos2 = 1.0 / (1.0 + n[..., 0] ** 2 + n[..., 1] ** 2)
    return (1.0 - strength * (1.0 - cos2**2)).astype(np.float32)
