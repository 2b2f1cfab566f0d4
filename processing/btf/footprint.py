"""The camera pixel's footprint on the board, and what it does to the contrast of a grazing view.

A rectified slice is a photograph resampled onto the board. One camera pixel covers ``s``
texels of the board seen square on (the measured set's record, :func:`footprint_of`), and
``s/cos θ_v`` texels along the view's azimuth seen at elevation θ_v: the slice is the board
blurred along φ_v by a box of about ``s (1/cos θ_v − 1)`` texels beyond what the top view
shows (:func:`footprint_texels`; rectification averages every photo pixel a texel covers, and
one photo pixel spreads over several texels there; the virtual rig blurs its views by exactly
this). With one texel a pixel (the rig's camera) that is 0.15 texels at 30°, 1 at 60°, 2.9 at
75°. Between measured views the blend of
their statistics follows it; past the outermost ring of views (a view at 75° from rings at 30°
and 60°) the extrapolation cannot: on the virtual corduroy, whose ribs run along the board's y
axis, a 75° view's pixel contrast (standard deviation) is 0.26 (φ 195°, across the ribs) to
0.47 (diagonal) of the 60° ring's, and the extrapolated statistics keep about three quarters
of it.

The footprint is a property of the capture, not of the material, and the data cannot tell it
apart from the material's own relief (parallax and masking also soften the fine bands along a
tilted view's azimuth: a fit of ``s`` to the views' band variances read about one texel a pixel
on the virtual materials rendered with no footprint at all). So it is recorded with the data
(the measured set's ``meta``, a BTF's provenance): ``btfcap process`` writes the rectification's
own, the virtual rig its camera's. A set or a BTF that does not say is taken to have one
texel a pixel (:data:`ASSUMED_TEXELS_PER_PIXEL`: a capture is rectified at about its camera's
resolution, as the rig's is); one that says 0 (rendered in texture space) is not corrected.

:func:`footprint_contrast` scales the pixel inverse CDF's deviations from its mean by the blur
the target view has beyond the outermost ring's, ``L = footprint_texels(θ_t, s) −
footprint_texels(θ_ring, s)`` texels along the target's azimuth. What a box blur does to the
variance of a texture follows from its spectrum; the slice's statistics hold it coarsely, one
variance per subband. For a spectrum flat within each band, band ``b``'s variance is multiplied by

    G_b(L, φ) = Σ_f P_b(f) sinc²(L f·d) / Σ_f P_b(f),    d = (cos φ, sin φ),

where ``P_b`` is the band's own power response (the steerable pyramid's mask, taken from its
impulse response) and f runs over the band's frequencies in cycles per texel, and the pixel
variance ``V`` by ``V' = V − Σ_b k_b var_b (1 − G_b)``, ``k_b`` being the share of the pixel
variance per unit variance of band ``b`` (the pyramid is a tight frame: the bands' shares add up
to the pixel variance). Each subband's inverse CDF (zero-mean) is scaled by ``sqrt(G_b)``: the
transfer matches the bands before the pixels, and with the pixels' contrast alone lowered the
last pixel match squeezed bands still as contrasted as the ring's (the carpet's subband W1 with
13 lights rose 13 %; with the bands scaled too it falls 6 %).

The pyramid's scales are the same in cycles per texel at every image size, so the responses are
taken once at ``ANALYSIS_SIZE`` (or the slice's size if smaller); a band coarser than those
loses under 1 % of its variance to a blur of a few texels and is left alone, as is the low-pass
residual.

References
----------
Simoncelli, E. P. and Freeman, W. T., "The steerable pyramid: a flexible architecture for
multi-scale derivative computation", ICIP 1995 (the bands and their masks).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from processing.core.errors import InputError
from processing.texture.pyramid import SteerablePyramid
from processing.texture.statistics import ORIENTATIONS, SliceStats

FOOTPRINT_META_KEY = "footprint_texels"
"""The measured set's ``meta`` key (and a BTF's ``provenance`` key) holding ``s``: texels one
camera pixel covers on the board seen square on (see the module notes)."""

ASSUMED_TEXELS_PER_PIXEL = 1.0
"""``s`` where the data records none. Assuming none would cost more where there is one than
assuming one costs where there is none: on the virtual rig's knit with its camera (13 lights),
no correction raised subband W1 10 % and RMSE 8 %; on the knit rendered with no footprint (20
lights), the correction raised pixel W1 11 % and lowered RMSE 2 %, and on such a corduroy it
lowered subband W1 5 % and RMSE 4 % (its ribs' relief softens the grazing views as a footprint
does)."""

ANALYSIS_SIZE = 64
"""Side of the image on which the pyramid's band responses are taken (see the module notes)."""

MIN_VARIANCE_FRACTION = 0.05
"""The pixel variance is never scaled below this fraction of the blend's (a guard against a
spectrum far from flat within its bands)."""

_MAX_THETA_DEG = 89.0  # 1/cos θ stays finite at the horizon


def footprint_texels(theta_deg: float, texels_per_pixel: float) -> float:
    """Length (texels) of the box by which a view at θ_v is blurred along its azimuth beyond
    the top view's, for a camera pixel of ``texels_per_pixel`` texels seen square on:
    ``s (1/cos θ_v − 1)``, the virtual rig's own model of its camera."""
    c = math.cos(math.radians(min(max(float(theta_deg), 0.0), _MAX_THETA_DEG)))
    return float(texels_per_pixel) * (1.0 / c - 1.0)


def footprint_of(meta: Mapping[str, Any], where: str = "the measured set") -> float:
    """The footprint ``s`` recorded in ``meta`` (:data:`FOOTPRINT_META_KEY`);
    :data:`ASSUMED_TEXELS_PER_PIXEL` where none is recorded.

    Raises
    ------
    InputError
        A record that is not a finite number >= 0 (naming ``where``).
    """
    value = meta.get(FOOTPRINT_META_KEY)
    if value is None:
        return ASSUMED_TEXELS_PER_PIXEL
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: {FOOTPRINT_META_KEY} is {value!r}, not a number")
    if not (math.isfinite(value) and value >= 0.0):
        raise InputError(f"{where}: {FOOTPRINT_META_KEY} is {value!r}; it must be >= 0")
    return float(value)


def with_footprint(meta: Mapping[str, Any], texels_per_pixel: float | None) -> dict[str, Any]:
    """``meta`` recording the footprint ``texels_per_pixel`` (None: the record removed)."""
    out = {k: v for k, v in meta.items() if k != FOOTPRINT_META_KEY}
    if texels_per_pixel is not None:
        out[FOOTPRINT_META_KEY] = float(texels_per_pixel)
    return out


@lru_cache(maxsize=8)
def _band_responses(
    shape: tuple[int, int], orientations: int
) -> tuple[tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...], np.ndarray]:
    """Per band (fine to coarse, the coarse ones of ``shape`` beyond the analysis left out):
    its power response and frequencies (cycles per texel), and k_b."""
    a = (min(shape[0], ANALYSIS_SIZE), min(shape[1], ANALYSIS_SIZE))
    pyr = SteerablePyramid(a, orientations)
    delta = np.zeros(a, np.float32)
    delta[0, 0] = 1.0
    bands = pyr.decompose(delta)
    # the low-pass residual holds the mean and what no blur of a few texels touches (and the
    # analysis's is not the slice's where the slice is larger): left out
    n = len(bands) - 1
    responses = []
    shares = np.empty(n)
    for b in range(n):
        r = bands[b].astype(np.float64)
        h, w = r.shape
        power = np.abs(np.fft.fft2(r)) ** 2
        fy = (np.fft.fftfreq(h) * h / a[0])[:, None]
        fx = (np.fft.fftfreq(w) * w / a[1])[None, :]
        responses.append(
            (
                power / power.sum(),
                np.broadcast_to(fx, power.shape).ravel(),
                np.broadcast_to(fy, power.shape).ravel(),
            )
        )
        # the bands' parts of an image (each band alone collapsed) add up to it, so its
        # variance is the sum of their covariances with it. Unit white noise: band b's
        # coefficients have variance a² |r|² / n_b and its part's covariance with the noise is
        # the part of the impulse at the impulse (both shift-invariant)
        only = [np.zeros_like(x) for x in bands]
        only[b] = bands[b]
        part = pyr.collapse(only).astype(np.float64)
        shares[b] = float(part[0, 0]) / (a[0] * a[1] * float((r**2).sum()) / r.size)
    return tuple((p.ravel(), fx, fy) for p, fx, fy in responses), shares


@lru_cache(maxsize=256)
def band_gains(
    shape: tuple[int, int], blur_texels: float, phi_deg: float, orientations: int = ORIENTATIONS
) -> np.ndarray:
    """G_b: the factor by which a box blur of ``blur_texels`` along φ multiplies each band's
    variance (the bands of :func:`_band_responses`), for a spectrum flat within each band."""
    responses, _ = _band_responses(tuple(shape), orientations)
    dx, dy = math.cos(math.radians(phi_deg)), math.sin(math.radians(phi_deg))
    out = np.empty(len(responses))
    for b, (power, fx, fy) in enumerate(responses):
        out[b] = float(power @ np.sinc(blur_texels * (fx * dx + fy * dy)) ** 2)
    return out


def footprint_contrast(stats: SliceStats, blur_texels: float, phi_deg: float) -> SliceStats:
    """``stats`` with each subband's inverse CDF scaled as a box blur of ``blur_texels`` along
    φ (degrees, the image's x axis at 0, y at 90) scales its variance, and the pixel inverse
    CDFs' deviations from their means as it scales the pixel variance (see the module notes);
    the low-pass residual and the mean colour are kept."""
    if blur_texels <= 0.0:
        return stats
    shape = (int(stats.shape[0]), int(stats.shape[1]))
    _, shares = _band_responses(shape, ORIENTATIONS)
    gains = band_gains(shape, round(float(blur_texels), 6), round(float(phi_deg) % 360.0, 6))
    n = len(gains)
    var_b = np.asarray(stats.bands[:n], dtype=np.float64).var(axis=-1)  # (n, 3)
    pixel = np.asarray(stats.pixel, dtype=np.float64)
    mean = pixel.mean(axis=-1, keepdims=True)
    var = pixel.var(axis=-1)  # (3,)
    lost = ((shares * (1.0 - gains))[:, None] * var_b).sum(axis=0)
    kept = np.maximum(var - lost, MIN_VARIANCE_FRACTION * var)
    scale = np.sqrt(kept / np.maximum(var, 1e-30))[:, None]
    bands = np.array(stats.bands, dtype=np.float32, copy=True)
    bands[:n] *= np.sqrt(gains).astype(np.float32)[:, None, None]  # zero-mean bands: a scale
    return SliceStats(
        pixel=(mean + (pixel - mean) * scale).astype(np.float32),
        bands=bands,
        shape=stats.shape,
        mean_rgb=stats.mean_rgb,
        basis=stats.basis,
    )
