"""The straightforward implementation of the statistics core with pyrtools (the baseline).

What a user of pyrtools would write from its documentation: per channel, build a
``pyrtools.pyramids.SteerablePyramidFreq(image, height='auto', order=3)``, read or edit
``pyr.pyr_coeffs`` and rebuild with ``pyr.recon_pyr()``; histograms from a full sort, histogram
matching by rank (``argsort``, each value replaced by the target quantile at its rank). It computes
the same statistics as :mod:`processing.texture.statistics` (same quantile levels, same band order,
plain RGB channels) and is used for timing and as an independent cross-check, never by the program.
"""

from __future__ import annotations

import numpy as np

try:
    import pyrtools as pt
except ImportError:  # pragma: no cover - pyrtools is in the dev extra
    pt = None


def _require_pyrtools() -> None:
    if pt is None:
        raise ImportError("the pyrtools reference needs pyrtools (pip install 'btfcap[dev]')")


def _keys(pyr) -> list:
    """Band keys in our order: high-pass, (scale, band) fine to coarse, low-pass."""
    keys = ["residual_highpass"]
    keys += [(s, b) for s in range(pyr.num_scales) for b in range(pyr.num_orientations)]
    return keys + ["residual_lowpass"]


def quantiles_by_sort(x: np.ndarray, n_quantiles: int) -> np.ndarray:
    """Inverse CDF at ``linspace(0, 1, Q)`` from a full sort (linear interpolation)."""
    s = np.sort(np.ravel(x))
    pos = np.linspace(0.0, 1.0, n_quantiles) * (s.size - 1)
    return np.interp(pos, np.arange(s.size), s)


def match_by_rank(x: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Histogram matching by rank: the value of rank r becomes the target quantile r/(n-1)."""
    flat = np.ravel(x)
    order = np.argsort(flat)
    levels = np.linspace(0.0, 1.0, len(target))
    values = np.interp(np.arange(flat.size) / max(flat.size - 1, 1), levels, target)
    out = np.empty_like(flat, dtype=np.float64)
    out[order] = values
    return out.reshape(np.shape(x))


def analyze(image: np.ndarray, n_quantiles: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (3, Q) and band (B, 3, Q) inverse CDFs of an H x W x 3 image, per RGB channel."""
    _require_pyrtools()
    pixel, bands = [], []
    for c in range(3):
        channel = np.asarray(image[..., c], dtype=np.float64)
        pixel.append(quantiles_by_sort(channel, n_quantiles))
        pyr = pt.pyramids.SteerablePyramidFreq(channel, height="auto", order=3)
        bands.append([quantiles_by_sort(pyr.pyr_coeffs[k], n_quantiles) for k in _keys(pyr)])
    return np.array(pixel), np.transpose(np.array(bands), (1, 0, 2))


def transfer(base: np.ndarray, pixel: np.ndarray, bands: np.ndarray) -> np.ndarray:
    """Match every subband of ``base`` to ``bands``, recon, match the pixels to ``pixel``."""
    _require_pyrtools()
    out = np.empty(base.shape, dtype=np.float64)
    for c in range(3):
        pyr = pt.pyramids.SteerablePyramidFreq(
            np.asarray(base[..., c], dtype=np.float64), height="auto", order=3
        )
        for i, k in enumerate(_keys(pyr)):
            pyr.pyr_coeffs[k] = match_by_rank(pyr.pyr_coeffs[k], bands[i, c])
        out[..., c] = match_by_rank(pyr.recon_pyr(), pixel[c])
    return out.astype(np.float32)
