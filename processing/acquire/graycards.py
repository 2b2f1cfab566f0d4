"""Flash power and colour from the gray cards.

A gray card of known reflectance ρ is Lambertian: it reads L = ρ E / π, so the irradiance on it is
E = π L / ρ, and for a point flash of intensity I at distance d and incidence θ, E = I cos θ / d²:
I = π L d² / (ρ cos θ). The card is sampled at a grid of points over its inner part; each point's
own d and θ are used (the irradiance falls off across a card), and the per-channel *median* over
the points is the card's estimate: a card less than half in shadow still gives the lit value.

Per shot, the cards that agree with each other and with the session's typical power give the
shot's power (their mean); a card far below them is in shadow (flagged, not used). When no card
is lit the shot is flagged and the session's mean power is used: either every card is shadowed
(the flash fired: the spheres show highlights) or the flash misfired (no highlight anywhere: the
shot holds no flash light and gives no slice).

The flash's colour (RGB, mean 1) is the median over the lit cards of all shots; slices are
divided by the per-channel irradiance ``power · colour · cos θ / d²``, which white-balances them to
the flash.

Units (docs/INTERFACES.md, the virtual rig): power I in linear pixel value × mm², so that a
Lambertian surface of albedo ρ reads ρ I cos θ / (π d²).

References
----------
Ngan & Durand, EGSR 2006, Section 2 ("flash intensity").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from processing.core.errors import InputError

CARD_INSET = 0.15  # fraction of each side left out around the card's border
CARD_SAMPLES = 12  # samples per side of the card's inner part
LIT_FRACTION = 0.6  # a card below this fraction of the reference power is in shadow
AGREE_TOLERANCE = 0.25  # lit cards within ±25 % of their median agree
SHOT_TOLERANCE = 0.35  # a shot's power this far from the session's typical one is suspect


@dataclass
class CardGeometry:
    """A gray card's pose in the camera frame (mm) and its reflectance.

    Attributes
    ----------
    id : str
    R : (3, 3)
        Card-to-camera rotation (card frame as a board's: x corner 0→1, y corner 0→3, z normal).
    t : (3,)
        The card's centre, camera frame, mm.
    size_mm : (w, h)
    reflectance : float
        Diffuse reflectance ρ in (0, 1].
    """

    id: str
    R: np.ndarray
    t: np.ndarray
    size_mm: tuple[float, float]
    reflectance: float

    def __post_init__(self) -> None:
        if not 0 < self.reflectance <= 1:
            raise InputError(
                f"gray card {self.id}: reflectance must be in (0, 1], got {self.reflectance}"
            )

    def sample_points(self, n: int = CARD_SAMPLES, inset: float = CARD_INSET) -> np.ndarray:
        """An n×n grid of points (n², 3) over the card's inner part, camera frame, mm."""
        w, h = self.size_mm
        s = (np.arange(n) + 0.5) / n
        s = inset + (1 - 2 * inset) * s - 0.5
        gx, gy = np.meshgrid(s * w, s * h)
        local = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
        return local @ self.R.T + self.t

    @property
    def normal(self) -> np.ndarray:
        return self.R[:, 2].copy()

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "R": np.asarray(self.R).tolist(),
            "t_mm": np.asarray(self.t).tolist(),
            "size_mm": [float(v) for v in self.size_mm],
            "reflectance": float(self.reflectance),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CardGeometry:
        w, h = (float(v) for v in d["size_mm"])
        return cls(
            str(d["id"]),
            np.asarray(d["R"], np.float64),
            np.asarray(d["t_mm"], np.float64),
            (w, h),
            float(d["reflectance"]),
        )


def sample_image(
    image: np.ndarray, points_mm: np.ndarray, K: np.ndarray, dist: np.ndarray | None
) -> np.ndarray:
    """Bilinear samples (N, C) of the photo at the images of 3-D points (N, 3), camera frame."""
    dist_arr = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    px, _ = cv2.projectPoints(
        np.asarray(points_mm, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist_arr
    )
    px = px.reshape(-1, 2).astype(np.float32)
    img = np.asarray(image, np.float32)
    if img.ndim == 2:
        img = img[..., None]
    h, w = img.shape[:2]
    inside = (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
    if not np.all(inside):
        raise InputError(f"{int((~inside).sum())} card points fall outside the {w}x{h} photo")
    out = cv2.remap(img, px[:, None, 0].copy(), px[:, None, 1].copy(), cv2.INTER_LINEAR)
    return out.reshape(len(px), -1)


def card_samples(
    image: np.ndarray,
    card: CardGeometry,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    vignetting: np.ndarray | None = None,
) -> np.ndarray:
    """Linear radiance samples (n², 3) over a card's inner part (vignetting divided out)."""
    pts = card.sample_points()
    L = sample_image(image, pts, K, dist).astype(np.float64)
    if vignetting is not None:
        L = L / sample_image(vignetting, pts, K, dist).astype(np.float64)
    return L


def intensity_from_samples(
    L: np.ndarray, card: CardGeometry, flash_mm: np.ndarray
) -> tuple[np.ndarray, float]:
    """The flash intensity (3,) that a card's samples (from :func:`card_samples`) imply.

    Returns the per-channel median of π L d² / (ρ cos θ) over the samples, linear pixel × mm²,
    and the card's lit fraction (samples above half the median).
    """
    pts = card.sample_points()
    L = np.asarray(L, np.float64).reshape(len(pts), -1)
    to_f = np.asarray(flash_mm, np.float64)[None, :] - pts
    d2 = np.sum(to_f**2, axis=1)
    cos_t = (to_f @ card.normal) / np.sqrt(d2)
    if np.median(cos_t) <= 0.02:
        return np.zeros(L.shape[1]), 0.0  # the flash is behind or edge-on to the card
    per = np.pi * L * (d2 / np.maximum(cos_t, 1e-3))[:, None] / card.reflectance
    med = np.median(per, axis=0)
    lum = per.mean(axis=1)
    lit = float(np.mean(lum > 0.5 * np.median(lum))) if np.median(lum) > 0 else 0.0
    return med, lit


def card_intensity(
    image: np.ndarray,
    card: CardGeometry,
    flash_mm: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    vignetting: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """The flash intensity (3,) a card implies in one photo, and the card's lit fraction.

    Parameters
    ----------
    image : (H, W, 3) float32
        Linear photo.
    card : CardGeometry
    flash_mm : (3,)
        Flash position, camera frame, mm.
    vignetting : (H, W), optional
        The lens's relative illumination; pixels are divided by it.

    Returns
    -------
    intensity : (3,) float64
        Per-channel median of π L d² / (ρ cos θ) over the card's samples, linear pixel × mm².
    lit_fraction : float
        Fraction of the samples above half the median (1 for a card fully lit).
    """
    return intensity_from_samples(card_samples(image, card, K, dist, vignetting), card, flash_mm)


@dataclass
class ShotPower:
    """One shot's flash power, as the cards say, before and after the session's judgement.

    Attributes
    ----------
    cards : dict
        Card id -> intensity (3,) the card implies (None where it could not be measured).
    power : float or None
        The shot's flash power (scalar, mean over RGB), linear pixel × mm².
    used_cards : list of str
    flags : dict of str -> str
        QA flags and their reasons (e.g. ``card_shadowed``, ``cards_shadowed``, ``misfire``).
    from_session_mean : bool
        True when the session's mean power stands in for the shot's own.
    """

    cards: dict[str, np.ndarray | None]
    power: float | None = None
    rgb: np.ndarray | None = None
    used_cards: list[str] = field(default_factory=list)
    flags: dict[str, str] = field(default_factory=dict)
    from_session_mean: bool = False
    misfire: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "cards": {
                k: (None if v is None else np.asarray(v).tolist()) for k, v in self.cards.items()
            },
            "power": self.power,
            "rgb": None if self.rgb is None else np.asarray(self.rgb).tolist(),
            "used_cards": list(self.used_cards),
            "flags": dict(self.flags),
            "from_session_mean": self.from_session_mean,
            "misfire": self.misfire,
        }


@dataclass
class SessionPower:
    """The session's flash: per-shot powers, the typical power and the flash colour."""

    shots: list[ShotPower]
    typical_power: float
    mean_power: float
    colour: np.ndarray

    def irradiance_rgb(self, j: int) -> np.ndarray:
        """Per-channel intensity I·colour (3,) of shot j, for the irradiance."""
        p = self.shots[j].power
        return (self.mean_power if p is None else p) * self.colour


def judge_session(
    card_estimates: Sequence[dict[str, np.ndarray | None]],
    flash_fired: Sequence[bool | None] | None = None,
) -> SessionPower:
    """Per-shot power from the cards' estimates over a whole session.

    Parameters
    ----------
    card_estimates : list (per shot) of {card id: intensity (3,) or None}
        From :func:`card_intensity`; None where the card could not be measured.
    flash_fired : list of bool or None, optional
        Per shot, whether the spheres showed the flash (True), showed nothing (False), or it is
        unknown (None). A shot with no lit card and no highlight is a misfire.

    Returns
    -------
    SessionPower
        Shots with no agreeing card get the session's mean power and a flag.
    """
    n = len(card_estimates)
    fired = list(flash_fired) if flash_fired is not None else [None] * n
    if len(fired) != n:
        raise ValueError(f"{n} shots of card estimates but {len(fired)} flash_fired values")
    lum = [
        {k: float(np.mean(v)) for k, v in cards.items() if v is not None and np.all(np.isfinite(v))}
        for cards in card_estimates
    ]
    # Typical power: the median of each shot's best card (most cards are lit in most shots).
    best = [max(d.values()) for d in lum if d and max(d.values()) > 0]
    if not best:
        raise InputError("no gray card is lit in any shot: the flash power cannot be measured")
    typical = float(np.median(best))
    shots: list[ShotPower] = []
    for cards, d, f in zip(card_estimates, lum, fired, strict=True):
        sp = ShotPower(cards={k: (None if v is None else np.asarray(v)) for k, v in cards.items()})
        lit = {k: v for k, v in d.items() if v >= LIT_FRACTION * typical}
        if lit:
            med = float(np.median(list(lit.values())))
            agree = [k for k, v in lit.items() if abs(v / med - 1) <= AGREE_TOLERANCE]
            if not agree:
                agree = list(lit)
            sp.used_cards = sorted(agree)
            rgb = np.mean([np.asarray(cards[k], np.float64) for k in agree], axis=0)
            sp.rgb = rgb
            sp.power = float(np.mean(rgb))
            dark = sorted(k for k in d if k not in agree and d[k] < sp.power)
            bright = sorted(k for k in d if k not in agree and d[k] >= sp.power)
            if dark:
                sp.flags["card_shadowed"] = (
                    f"gray card(s) {', '.join(dark)} read"
                    f" {', '.join(f'{d[k] / sp.power:.0%}' for k in dark)} of the shot's power"
                    " given by the others: in shadow, not used"
                )
            if bright:
                sp.flags["card_disagrees"] = (
                    f"gray card(s) {', '.join(bright)} read"
                    f" {', '.join(f'{d[k] / sp.power:.0%}' for k in bright)} of the shot's power"
                    " given by the others (a poor flash position?): not used"
                )
            if abs(sp.power / typical - 1) > SHOT_TOLERANCE:
                sp.flags["flash_power"] = (
                    f"flash power {sp.power / typical:.0%} of the session's typical power"
                )
        elif f is False:
            sp.misfire = True
            sp.flags["misfire"] = (
                "no gray card lit and no highlight on any sphere: the flash did not fire"
            )
        else:
            sp.from_session_mean = True
            sp.flags["cards_shadowed"] = (
                "every gray card is in shadow (or reads far below the session's typical power):"
                " the session's mean power is used"
            )
        shots.append(sp)
    good = [s for s in shots if s.power is not None and "flash_power" not in s.flags]
    if not good:
        good = [s for s in shots if s.power is not None]
    mean_power = float(np.mean([s.power for s in good]))
    cols = [s.rgb / np.mean(s.rgb) for s in good if s.rgb is not None]
    colour = np.median(np.array(cols), axis=0)
    colour = colour / colour.mean()
    for s in shots:
        if s.from_session_mean:
            s.power = mean_power
            s.rgb = mean_power * colour
    return SessionPower(shots, typical, mean_power, colour)
