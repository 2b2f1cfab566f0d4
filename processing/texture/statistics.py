"""Texture statistics of a BTF slice: histograms kept as inverse CDFs, blended, transferred.

This is the statistical core of Ngan & Durand (EGSR 2006), section 4: every slice is described by
the histogram of its pixels and the histograms of every subband of its steerable pyramid
(:mod:`processing.texture.pyramid`, 4 orientations, all scales), each kept as an *inverse CDF*
sampled at ``N_QUANTILES`` equally spaced probability levels ``p = 0, 1/(Q-1), ..., 1`` (``p = 0``
and ``p = 1`` are the minimum and maximum). Inverse CDFs blend linearly (a blend of inverse CDFs is
the displacement interpolation of the distributions), and histogram transfer maps a base
texture's subbands onto blended targets (Heeger & Bergen 1995, one pass as in the paper).

Number of quantiles: 256. Between two levels lies 1/255 = 0.4 % of the samples, finer than the
sampling noise of a histogram of the coarse subbands (an 8x8 band has 64 samples) and, for the
fine bands, below what a texture's appearance depends on; it also matches the 256 levels of an
8-bit photo. A slice's statistics then take (1 + 30) x 3 x 256 float32 = 95 KB at 512².

Accuracy: rows of up to 4096 values (the coarse subbands) get exact quantiles (a sort). Larger
rows are binned onto a fine grid of ``min(16384, n/2)`` equal cells spanning their range (one
pass, no sort) and their quantiles read from the cumulative counts, values taken uniform within
a cell: the minimum and maximum are exact, the others within half a cell (range / 32768 for a
512² subband), far below the spacing of 256 levels. A row so peaked that one cell holds more
than a quantile step of its values falls back to the sort.

Colour: each channel is treated independently, in a *fixed* colour basis given by ``basis``
(3x3, orthonormal rows, each a direction in linear RGB), the same for every slice of a BTF so
that their statistics are comparable and can be blended (statistics in different bases never
mix: :func:`blend` raises ``ValueError``). The default, and our recommendation, is the identity:
plain linear RGB. Matched channel by channel, every output channel stays within its target's
range, so a non-negative BTF stays non-negative and the mean colour is the target's. A
decorrelated basis (the PCA of a BTF's slices, :func:`color_basis`) is available; it reduces
colour noise where channels are strongly correlated, but independent matching of rotated axes can
leave the gamut (on the two-colour virtual knit, transfers between lightings gave negative
values down to -0.3), so it is opt-in. Either way a texture given its own statistics keeps its
hue (tested).

References
----------
A. Ngan and F. Durand, "Statistical acquisition of texture appearance", EGSR 2006, section 4.
D. J. Heeger and J. R. Bergen, "Pyramid-based texture analysis/synthesis", SIGGRAPH 1995.
V. Chernozhukov, I. Fernández-Val and A. Galichon, "Improving point and interval estimators of
monotone functions by rearrangement", Biometrika 96(3), 2009 (why :func:`blend` sorts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from processing.texture.channels import (
    check_basis,
    check_image,
    color_basis,
    from_channels,
    to_channels,
)
from processing.texture.matching import (
    EXACT_MATCH_MAX,
    N_QUANTILES,
    binned_quantiles,
    inverse_cdf,
    match_histogram,
    match_rows,
    quantile_levels,
)
from processing.texture.pyramid import SteerablePyramid

__all__ = [
    "BlendSource",
    "N_QUANTILES",
    "ORIENTATIONS",
    "SliceStats",
    "analyze",
    "blend",
    "color_basis",
    "decompose_channels",
    "inverse_cdf_variance",
    "inverse_cdf",
    "match_histogram",
    "transfer",
    "transfer_blend",
]

ORIENTATIONS = 4
_FORMAT_VERSION = 1

GAIN_SCALES = 2
"""The finest oriented scales that :func:`transfer_blend` gives their targets' variances
rather than their whole histograms, blended as spectra (no DFT a band): the blend of
registered views keeps their shape, and their contrast is what blending loses
(:meth:`_BlendedBands.spectrum`)."""


@dataclass(frozen=True, eq=False)
class SliceStats:
    """Statistics of one BTF slice.

    Attributes
    ----------
    pixel : (3, Q) float32
        Inverse CDF of each channel's pixel values (in the basis ``basis``).
    bands : (B, 3, Q) float32
        Inverse CDF of each subband (pyramid order: high-pass, oriented bands fine to coarse,
        low-pass) of each channel; ``B = 2 + 4 * n_scales``.
    shape : (H, W)
        Size of the slice the statistics describe (transfer needs a base of this size).
    mean_rgb : (3,) float64
        Mean linear RGB value of the slice (its average-BRDF sample), in BTF units.
    basis : (3, 3) float64
        Colour basis: channel ``c`` is ``image @ basis[c]``. Identity for plain RGB.
    """

    pixel: np.ndarray
    bands: np.ndarray
    shape: tuple[int, int]
    mean_rgb: np.ndarray
    basis: np.ndarray

    def __post_init__(self) -> None:
        pixel = np.asarray(self.pixel, dtype=np.float32)
        bands = np.asarray(self.bands, dtype=np.float32)
        mean = np.asarray(self.mean_rgb, dtype=np.float64)
        basis = np.asarray(self.basis, dtype=np.float64)
        shape = tuple(int(s) for s in self.shape)
        if pixel.ndim != 2 or pixel.shape[0] != 3 or pixel.shape[1] < 2:
            raise ValueError(f"pixel inverse CDFs must be (3, Q >= 2), got {pixel.shape}")
        q = pixel.shape[1]
        if len(shape) != 2:
            raise ValueError(f"shape must be (H, W), got {shape}")
        n_bands = 2 + ORIENTATIONS * SteerablePyramid(shape).n_scales
        if bands.shape != (n_bands, 3, q):
            raise ValueError(
                f"band inverse CDFs must be {(n_bands, 3, q)} for a {shape} slice, "
                f"got {bands.shape}"
            )
        if mean.shape != (3,):
            raise ValueError(f"mean_rgb must have 3 values, got shape {mean.shape}")
        if basis.shape != (3, 3):
            raise ValueError(f"basis must be 3x3, got {basis.shape}")
        for name, arr in (("pixel", pixel), ("bands", bands), ("mean_rgb", mean), ("basis", basis)):
            if not np.isfinite(arr).all():
                raise ValueError(f"SliceStats.{name} has non-finite values")
        if np.any(np.diff(pixel, axis=-1) < 0) or np.any(np.diff(bands, axis=-1) < 0):
            raise ValueError("inverse CDFs must be non-decreasing")
        for arr in (pixel, bands, mean, basis):
            arr.setflags(write=False)
        object.__setattr__(self, "pixel", pixel)
        object.__setattr__(self, "bands", bands)
        object.__setattr__(self, "mean_rgb", mean)
        object.__setattr__(self, "basis", basis)
        object.__setattr__(self, "shape", shape)

    @property
    def n_quantiles(self) -> int:
        """Number of probability levels Q of every inverse CDF."""
        return int(self.pixel.shape[1])

    @property
    def levels(self) -> np.ndarray:
        """(Q,) float64 probability levels ``0 .. 1`` at which the inverse CDFs are sampled."""
        return quantile_levels(self.n_quantiles)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``np.savez`` (no pickle needed to read them back)."""
        return {
            "format_version": np.array(_FORMAT_VERSION, dtype=np.int64),
            "pixel": self.pixel.copy(),
            "bands": self.bands.copy(),
            "shape": np.array(self.shape, dtype=np.int64),
            "mean_rgb": self.mean_rgb.copy(),
            "basis": self.basis.copy(),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SliceStats:
        """Inverse of :meth:`to_arrays` (accepts an ``np.load`` result too).

        Raises
        ------
        ValueError
            When a key is missing or an array has the wrong shape or values.
        """
        keys = ("format_version", "pixel", "bands", "shape", "mean_rgb", "basis")
        missing = [k for k in keys if k not in arrays]
        if missing:
            raise ValueError(f"SliceStats arrays lack {missing}")
        version = int(np.asarray(arrays["format_version"]))
        if version != _FORMAT_VERSION:
            raise ValueError(
                f"SliceStats format version {version} is not supported ({_FORMAT_VERSION})"
            )
        shape = np.asarray(arrays["shape"])
        if shape.shape != (2,):
            raise ValueError(f"SliceStats shape must be 2 ints, got {shape!r}")
        return cls(
            pixel=np.asarray(arrays["pixel"]),
            bands=np.asarray(arrays["bands"]),
            shape=(int(shape[0]), int(shape[1])),
            mean_rgb=np.asarray(arrays["mean_rgb"]),
            basis=np.asarray(arrays["basis"]),
        )


def analyze(
    image: np.ndarray, basis: np.ndarray | None = None, n_quantiles: int = N_QUANTILES
) -> SliceStats:
    """Statistics of one slice: pixel and subband inverse CDFs of each channel.

    Parameters
    ----------
    image : (H, W, 3) array
        Linear RGB slice (BTF reflectance factors), float32 preferred; H and W even, >= 8.
    basis : (3, 3) array, optional
        Colour basis (orthonormal rows) fixed for the whole BTF; identity (RGB) by default.
    n_quantiles : int
        Levels per inverse CDF (default :data:`N_QUANTILES`).

    Returns
    -------
    SliceStats
        Inverse CDFs exact for rows of up to
        :data:`processing.texture.matching.EXACT_MATCH_MAX` values, binned (within half
        a cell of a 16384-cell grid of the row's range) above: see the module's notes.

    Raises
    ------
    ValueError
        Wrong shape, non-finite values, an image too small for one pyramid scale, a bad basis.
    """
    image = check_image(image)
    basis = check_basis(basis)
    if int(n_quantiles) < 2:
        raise ValueError(f"n_quantiles must be >= 2, got {n_quantiles}")
    pyr = SteerablePyramid(image.shape[:2], ORIENTATIONS)
    channels = to_channels(image, basis)
    pixel = binned_quantiles(channels.reshape(3, -1), n_quantiles)
    hi, levels, lo = pyr.decompose_stacked(channels)
    del channels
    rows = [hi.reshape(3, 1, -1)] + [lv.reshape(3, ORIENTATIONS, -1) for lv in levels]
    rows.append(lo.reshape(3, 1, -1))
    per_level = []
    for r in rows:
        c, k, n = r.shape
        q = binned_quantiles(r.reshape(c * k, n), n_quantiles).reshape(c, k, -1)
        per_level.append(np.moveaxis(q, 1, 0))  # (k, 3, Q)
    return SliceStats(
        pixel=pixel,
        bands=np.concatenate(per_level),
        shape=image.shape[:2],
        mean_rgb=np.array(cv2.mean(np.ascontiguousarray(image))[:3]),  # double sums; 20x numpy's
        basis=basis,
    )


def blend(stats_list: Sequence[SliceStats], weights: Sequence[float] | np.ndarray) -> SliceStats:
    """Weighted sum of inverse CDFs (displacement interpolation of the histograms).

    Parameters
    ----------
    stats_list : sequence of SliceStats
        Statistics of the same size, quantile count and colour basis.
    weights : (len(stats_list),) floats
        Summing to 1 (within 1e-6); negative weights (extrapolation) are allowed.

    Returns
    -------
    SliceStats
        Each inverse CDF is ``sum_k w_k F_k^-1``. Negative weights can make it locally
        decreasing; it is then replaced by its monotone rearrangement (its values sorted). That
        keeps the multiset of quantile values, hence the distribution's mean (the average BRDF),
        and rearrangement never moves an estimate farther from any non-decreasing function in
        any L^p norm (Chernozhukov et al. 2009); ``np.maximum.accumulate`` would instead bias it
        upward. ``mean_rgb`` is the same weighted sum of the means.

    Raises
    ------
    ValueError
        Empty list, a weight count that differs, non-finite weights, weights not summing to 1,
        statistics of different shapes, quantile counts or bases.
    """
    stats_list = list(stats_list)
    w = np.asarray(weights, dtype=np.float64)
    if not stats_list:
        raise ValueError("blend needs at least one SliceStats")
    if w.shape != (len(stats_list),):
        raise ValueError(f"blend got {len(stats_list)} statistics but weights of shape {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError(f"blend weights must be finite, got {w.tolist()}")
    if abs(w.sum() - 1.0) > 1e-6:
        raise ValueError(f"blend weights must sum to 1, got {w.tolist()} (sum {w.sum():.9g})")
    first = stats_list[0]
    for k, s in enumerate(stats_list[1:], start=1):
        if s.shape != first.shape or s.n_quantiles != first.n_quantiles:
            raise ValueError(
                f"statistics {k} is of a {s.shape} slice with {s.n_quantiles} quantiles, "
                f"statistics 0 of a {first.shape} slice with {first.n_quantiles}"
            )
        same = s.basis is first.basis or np.array_equal(s.basis, first.basis)
        if not same and not np.allclose(s.basis, first.basis, atol=1e-9):
            raise ValueError(f"statistics {k} uses another colour basis than statistics 0")
    # float32 products (the inverse CDFs' own precision): a quarter of float64's time, which
    # would convert every stacked inverse CDF first
    w32 = w.astype(np.float32)
    pixel = w32 @ np.stack([s.pixel for s in stats_list]).reshape(len(stats_list), -1)
    bands = w32 @ np.stack([s.bands for s in stats_list]).reshape(len(stats_list), -1)
    mean = w @ np.stack([s.mean_rgb for s in stats_list])
    return SliceStats(
        pixel=np.sort(pixel.reshape(first.pixel.shape), axis=-1),
        bands=np.sort(bands.reshape(first.bands.shape), axis=-1),
        shape=first.shape,
        mean_rgb=mean,
        basis=first.basis,
    )


def transfer(base: np.ndarray, stats: SliceStats, iterations: int = 1) -> np.ndarray:
    """Give ``base`` the statistics ``stats`` (step 3 of Ngan & Durand's reconstruction).

    Every subband of the base's pyramid is matched to its target inverse CDF, the pyramid is
    collapsed and the pixel histogram matched, channel by channel in ``stats.basis``.

    Parameters
    ----------
    base : (H, W, 3) array
        Linear RGB base texture of the statistics' size ``stats.shape``.
    stats : SliceStats
        Target statistics (e.g. from :func:`blend`).
    iterations : int
        Passes of subband + pixel matching. The paper uses one; more passes (Heeger & Bergen)
        bring the subband histograms closer still, since the final pixel matching and the
        collapse disturb them. Measured on a sharp base given a blurred texture's statistics
        (tests): high-frequency energy 33x the target's before, then 1.36x after 1 pass, 1.14x
        after 2, 1.09x after 3, 1.07x after 5, 1.065x after 8 (marginal histograms alone do
        not pin the spectrum down completely).

    Returns
    -------
    (H, W, 3) float32 linear RGB.

    Raises
    ------
    ValueError
        A base of the wrong shape or with non-finite values, ``iterations < 1``.
    """
    base = check_image(base, "base")
    if not isinstance(stats, SliceStats):
        raise ValueError(f"stats must be a SliceStats, got {type(stats).__name__}")
    if base.shape[:2] != stats.shape:
        raise ValueError(
            f"base is {base.shape[0]}x{base.shape[1]} but the statistics describe a "
            f"{stats.shape[0]}x{stats.shape[1]} slice"
        )
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    pyr = SteerablePyramid(stats.shape, ORIENTATIONS)
    channels = to_channels(base, stats.basis)
    k = ORIENTATIONS
    targets = stats.bands  # (B, 3, Q)
    for _ in range(int(iterations)):
        # channel by channel: a third of the working set, same arithmetic
        for ch in range(3):
            hi, levels, lo = pyr.decompose_stacked(channels[ch])
            hi = match_rows(hi.reshape(1, -1), targets[0, ch : ch + 1]).reshape(hi.shape)
            lo = match_rows(lo.reshape(1, -1), targets[-1, ch : ch + 1]).reshape(lo.shape)
            for i, level in enumerate(levels):  # (K, h, w) against targets (K, Q)
                t = targets[1 + i * k : 1 + (i + 1) * k, ch]
                levels[i] = match_rows(level.reshape(k, -1), t).reshape(level.shape)
            channels[ch] = pyr.collapse_stacked(hi, levels, lo)
        channels = match_rows(channels.reshape(3, -1), stats.pixel).reshape(channels.shape)
    return from_channels(channels, stats.basis)


@dataclass(frozen=True)
class BlendSource:
    """One image's pyramids, its three channels stacked, as :func:`transfer_blend` blends them.

    Attributes
    ----------
    highpass : (3, H, W) float32
        Per channel (in the statistics' basis), the high-pass residual.
    levels : list of (3, K, h, w) float32
        The oriented bands, fine to coarse; the :data:`GAIN_SCALES` finest as spectra.
    lowpass : (3, h, w) float32
        The low-pass residual.
    tails : (G * K, 3) float64
        Per band of the :data:`GAIN_SCALES` finest scales (G of them, or fewer where the
        pyramid has fewer; scale by scale, orientation by orientation) and channel: the band's
        variance over that of its inverse CDF (:func:`inverse_cdf_variance`). 256 levels
        describe a peaked band's tails coarsely (the last level spans its extreme values
        linearly), so the inverse CDF's variance is off from the band's, by 4-15 % at 256² for
        scale 0; the ratio says by how much for a band of this shape.

    The spectra are :meth:`processing.texture.pyramid.SteerablePyramid.decompose_spectral`'s.
    """

    highpass: np.ndarray
    levels: list[np.ndarray]
    lowpass: np.ndarray
    tails: np.ndarray

    @property
    def nbytes(self) -> int:
        """Bytes held by the pyramids."""
        return self.highpass.nbytes + self.lowpass.nbytes + sum(lv.nbytes for lv in self.levels)


def decompose_channels(
    image: np.ndarray, basis: np.ndarray, n_quantiles: int = N_QUANTILES
) -> BlendSource:
    """The pyramid of each channel of ``image`` (H, W, 3) in ``basis``, the
    :data:`GAIN_SCALES` finest scales' bands as spectra, with their tails
    (:class:`BlendSource`): what :func:`transfer_blend` blends. ``n_quantiles``: the levels of
    the statistics it will be given."""
    image = check_image(image, "image")
    pyr = SteerablePyramid(image.shape[:2], ORIENTATIONS)
    gained = min(GAIN_SCALES, pyr.n_scales)
    hi, levels, lo = pyr.decompose_spectral(to_channels(image, check_basis(basis)), gained)
    k = ORIENTATIONS
    mean_square = np.empty((gained * k, 3))
    icdfs = np.empty((gained * k, 3, n_quantiles), dtype=np.float32)
    for ch in range(3):
        for j in range(gained * k):
            i, b = divmod(j, k)
            spectrum = levels[i][ch, b]
            band = pyr.spectral_band(spectrum).reshape(1, -1)
            mean_square[j, ch] = pyr.spectral_mean_square(spectrum)
            icdfs[j, ch] = binned_quantiles(band, n_quantiles)[0]
    icdf_variance = inverse_cdf_variance(icdfs)  # every band's at once
    tails = np.ones((gained * k, 3))
    kept = icdf_variance > 0.0
    tails[kept] = mean_square[kept] / icdf_variance[kept]
    return BlendSource(hi, levels, lo, tails)


def inverse_cdf_variance(icdf: np.ndarray) -> np.ndarray:
    """Variance of the distributions whose inverse CDFs (..., Q) are given at
    ``linspace(0, 1, Q)`` and linear in between (as histogram matching maps onto them):
    (...) float64, exact for that piecewise-linear quantile function."""
    q = np.asarray(icdf, dtype=np.float64)
    a, b = q[..., :-1], q[..., 1:]
    mean = ((a + b) / 2.0).mean(axis=-1)
    square = ((a * a + a * b + b * b) / 3.0).mean(axis=-1)
    return np.maximum(square - mean * mean, 0.0)


def _blended(arrays: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """``sum_k weights[k] arrays[k]`` (float32 arrays of one shape), one fused pass a term."""
    shape = arrays[0].shape
    flat = [np.ascontiguousarray(a, dtype=np.float32).reshape(-1, shape[-1]) for a in arrays]
    if len(flat) == 1:
        out = np.multiply(flat[0], np.float32(weights[0]))
    else:
        out = cv2.addWeighted(flat[0], float(weights[0]), flat[1], float(weights[1]), 0.0)
    for a, w in zip(flat[2:], weights[2:], strict=True):
        cv2.scaleAdd(a, float(w), out, dst=out)
    return out.reshape(shape)


class _BlendedBands:
    """The blended, matched bands of one transfer, handed to the collapse a scale at a time.

    Each scale is blended for every channel and orientation at once (the same weights), then
    matched, its rows in one call. The small scales (at most
    :data:`~processing.texture.matching.EXACT_MATCH_MAX` values a band, matched with exact
    quantiles: a sort) are made up front; a large one when the collapse asks for it (then
    transformed while in the cache). The :data:`GAIN_SCALES` finest scales' oriented bands are
    given their targets' variances, blended as spectra (:meth:`spectra`).
    """

    def __init__(
        self,
        parts: Sequence[BlendSource],
        weights: list[float],
        stats: SliceStats,
        pyr: SteerablePyramid,
    ) -> None:
        self.parts, self.weights, self.bands = parts, weights, stats.bands  # (B, 3, Q)
        self.pyr = pyr
        self.small: dict[int, np.ndarray] = {}  # scale -> (3, K, h, w) matched
        k = ORIENTATIONS
        # the gained scales' target variances: (G * K, 3); the blend's tails are its images'
        # (they share those bands' shapes)
        tails = np.sum([w * p.tails for w, p in zip(weights, parts, strict=True)], axis=0)
        self.gained = tails.shape[0] // k
        self.variance = inverse_cdf_variance(stats.bands[1 : 1 + tails.shape[0]])
        self.variance *= np.maximum(tails, 0.5)
        for i, level in enumerate(parts[0].levels):
            if i >= self.gained and level[0, 0].size <= EXACT_MATCH_MAX:
                self.small[i] = self._matched(i, refine=False)

    def _matched(self, i: int, refine: bool) -> np.ndarray:
        k = ORIENTATIONS
        blended = _blended([p.levels[i] for p in self.parts], self.weights)  # (3, K, h, w)
        targets = self.bands[1 + i * k : 1 + (i + 1) * k].transpose(1, 0, 2)  # (3, K, Q)
        flat = match_rows(blended.reshape(3 * k, -1), targets.reshape(3 * k, -1), refine=refine)
        return flat.reshape(blended.shape)

    def bands_of(self, i: int) -> np.ndarray:
        """Scale ``i``'s bands (3, K, h, w), blended and matched to their targets."""
        small = self.small.pop(i, None)
        return small if small is not None else self._matched(i, refine=True)

    def spectra(self, i: int) -> np.ndarray:
        """The blended spectra (3, K, h, w) of scale ``i`` (one of the :data:`GAIN_SCALES`
        finest), each band's scaled to its target's variance.

        Matching these bands' histograms would cost an inverse and a forward DFT each and
        change little: the blend of registered views keeps the finest scales' shape, and the
        variance (their contrast) is what blending loses. A gain keeps it linear, so the band
        never leaves the frequency domain; its variance comes from Parseval (its mean is 0:
        the band's masks vanish at frequency 0). Scale 0 so, against every band matched, at
        512² against the virtual rig's truth: subband W1 0.0801 -> 0.0790, SSIM 0.6626 ->
        0.6636, pixel W1 and RMSE the same (docs/fidelity.md, item 2).
        """
        out = _blended([p.levels[i] for p in self.parts], self.weights)
        for ch in range(out.shape[0]):
            for b in range(ORIENTATIONS):
                s = out[ch, b]
                have = self.pyr.spectral_mean_square(s)
                want = float(self.variance[i * ORIENTATIONS + b, ch])
                s *= np.float32(math.sqrt(want / have) if have > 0.0 else 0.0)
        return out

    def highpass(self) -> np.ndarray:
        """The high-pass residuals (3, H, W), blended and matched.

        Matched: the high-pass residual's peaked histogram is far from its blend's (a gain
        left its W1 at 512² 25-60 % beyond the full match's)."""
        hi = _blended([p.highpass for p in self.parts], self.weights)  # (3, H, W)
        return match_rows(hi.reshape(3, -1), self.bands[0], refine=True).reshape(hi.shape)

    def lowpass(self) -> np.ndarray:
        lo = _blended([p.lowpass for p in self.parts], self.weights)
        return match_rows(lo.reshape(3, -1), self.bands[-1], refine=True).reshape(lo.shape)


def transfer_blend(
    parts: Sequence[BlendSource], weights: Sequence[float], stats: SliceStats
) -> np.ndarray:
    """:func:`transfer` (one pass) of the blend ``sum_k weights[k] image_k`` onto ``stats``,
    given each image's pyramids (``parts[k] = decompose_channels(image_k, stats.basis)``).

    The pyramid is linear, so the blend's bands are the blend of the images' bands: images
    decomposed once serve every blend of them (a light's views' own images serve each of the
    light's target views, :class:`processing.btf.reconstruct.Reconstructor`). Each band is
    blended, matched to its target inverse CDF and transformed by the collapse in turn (while
    it is in the cache); then the pixels are matched, as :func:`transfer` does. The
    :data:`GAIN_SCALES` finest scales' oriented bands are given their targets' variances rather
    than their whole histograms, blended as spectra (:meth:`_BlendedBands.spectra`).

    Parameters
    ----------
    parts : sequence of BlendSource
        One per image (:func:`decompose_channels`), all of the statistics' shape, in
        ``stats.basis``.
    weights : sequence of float
        One per image (negative allowed: an extrapolating blend).
    stats : SliceStats
        Target statistics.

    Returns
    -------
    (H, W, 3) float32 linear RGB.
    """
    if len(parts) != len(weights) or not parts:
        raise ValueError(f"{len(parts)} decompositions for {len(weights)} weights")
    if parts[0].highpass.shape[1:] != stats.shape:
        raise ValueError(
            f"the decompositions are {parts[0].highpass.shape[1:]} but the statistics describe a "
            f"{stats.shape[0]}x{stats.shape[1]} slice"
        )
    pyr = SteerablePyramid(stats.shape, ORIENTATIONS)
    blended = _BlendedBands(parts, [float(x) for x in weights], stats, pyr)
    channels = pyr.collapse_spectral(
        blended.highpass, blended.spectra, blended.bands_of, blended.lowpass(), blended.gained
    )
    channels = match_rows(channels.reshape(3, -1), stats.pixel, refine=True)
    return from_channels(channels.reshape(3, *stats.shape), stats.basis)
