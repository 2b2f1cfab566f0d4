"""Texture statistics of a BTF slice: histograms kept as inverse CDFs, blended, transferred.

This is the statistical core of Ngan & Durand (EGSR 2006), section 4: every slice is described by
the histogram of its pixels and the histograms of every subband of its steerable pyramid
(:mod:`processing.pyramid`, 4 orientations, all scales), each kept as an *inverse CDF* sampled
at ``N_QUANTILES`` equally spaced probability levels ``p = 0, 1/(Q-1), ..., 1`` (``p = 0`` and
``p = 1`` are the minimum and maximum). Inverse CDFs blend linearly (a blend of inverse CDFs is
the displacement interpolation of the distributions), and histogram transfer maps a base
texture's subbands onto blended targets (Heeger & Bergen 1995, one pass as in the paper).

Number of quantiles: 256. Between two levels lies 1/255 = 0.4 % of the samples, finer than the
sampling noise of a histogram of the coarse subbands (an 8x8 band has 64 samples) and, for the
fine bands, below what a texture's appearance depends on; it also matches the 256 levels of an
8-bit photo. A slice's statistics then take (1 + 30) x 3 x 256 float32 = 95 KB at 512².

Colour: each channel is treated independently, in a *fixed* colour basis given by ``basis``
(3x3, orthonormal rows, each a direction in linear RGB). The default is the identity (plain
linear RGB). For a whole BTF, pass one basis to every :func:`analyze` call, e.g. the PCA basis of
all its slices from :func:`color_basis`: decorrelated axes make independent matching of channels
less likely to create colours the material does not have, and one basis for all slices keeps their
statistics comparable, so they can be blended. Statistics in different bases never mix
(:func:`blend` raises ``ValueError``).

References
----------
A. Ngan and F. Durand, "Statistical acquisition of texture appearance", EGSR 2006, section 4.
D. J. Heeger and J. R. Bergen, "Pyramid-based texture analysis/synthesis", SIGGRAPH 1995.
V. Chernozhukov, I. Fernández-Val and A. Galichon, "Improving point and interval estimators of
monotone functions by rearrangement", Biometrika 96(3), 2009 (why :func:`blend` sorts).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from processing.pyramid import SteerablePyramid

__all__ = [
    "N_QUANTILES",
    "ORIENTATIONS",
    "SliceStats",
    "analyze",
    "blend",
    "color_basis",
    "inverse_cdf",
    "match_histogram",
    "transfer",
]

N_QUANTILES = 256
ORIENTATIONS = 4
_FORMAT_VERSION = 1


def _levels(n_quantiles: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, n_quantiles)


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
        return _levels(self.n_quantiles)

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


# ----------------------------------------------------------------------------- inverse CDFs


def inverse_cdf(x: np.ndarray, n_quantiles: int = N_QUANTILES) -> np.ndarray:
    """Inverse CDF of the values in each row of ``x``.

    Parameters
    ----------
    x : (..., n) array
        Samples; each row is one distribution (n >= 1).
    n_quantiles : int
        Number Q of probability levels ``linspace(0, 1, Q)``.

    Returns
    -------
    (..., Q) float32
        Quantiles with linear interpolation between order statistics (numpy's default
        ``method='linear'``): entry 0 is the minimum, entry Q-1 the maximum.
    """
    x = np.asarray(x, dtype=np.float32)
    n = x.shape[-1]
    s = np.sort(x, axis=-1)
    pos = _levels(n_quantiles) * (n - 1)
    i0 = np.minimum(np.floor(pos).astype(np.intp), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    frac = (pos - i0).astype(np.float32)
    lo = s[..., i0]
    return lo + frac * (s[..., i1] - lo)


def _unique_knots(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge ties of a non-decreasing ``src``: each tie maps to the mean of its ``dst`` values."""
    u, inverse, counts = np.unique(src, return_inverse=True, return_counts=True)
    return u, (np.bincount(inverse, weights=dst) / counts)


def match_histogram(
    x: np.ndarray, target: np.ndarray, source: np.ndarray | None = None
) -> np.ndarray:
    """Map ``x`` monotonically so that its distribution follows the inverse CDF ``target``.

    The map is piecewise linear through the knots ``(source[k], target[k])`` where ``source`` is
    the inverse CDF of ``x`` at the same levels, so the result's quantiles equal ``target``'s at
    every level (exactly, up to float rounding, when ``source`` is the exact inverse CDF).

    Parameters
    ----------
    x : (n,) or any-shape array
        Values to map.
    target : (Q,) array
        Non-decreasing target inverse CDF at ``linspace(0, 1, Q)``.
    source : (Q,) array, optional
        Inverse CDF of ``x`` at the same levels; computed when not given.

    Returns
    -------
    float32 array shaped like ``x``.
    """
    x = np.asarray(x, dtype=np.float32)
    target = np.asarray(target, dtype=np.float64)
    if target.ndim != 1 or target.size < 2:
        raise ValueError(f"target inverse CDF must be 1-D with >= 2 levels, got {target.shape}")
    if source is None:
        source = inverse_cdf(x.ravel(), target.size)
    knots, values = _unique_knots(np.asarray(source, dtype=np.float64), target)
    if knots.size == 1:  # constant input: the best a monotone map can do is the target's mean
        return np.full(x.shape, values[0], dtype=np.float32)
    return np.interp(x, knots, values).astype(np.float32)


# ----------------------------------------------------------------------------- public API


def _check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be H x W x 3 (linear RGB), got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.number) or np.iscomplexobj(image):
        raise ValueError(f"{name} must be real numbers, got dtype {image.dtype}")
    image = image.astype(np.float32, copy=False)
    finite = np.isfinite(image)
    if not finite.all():
        bad = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{name} has non-finite values (first at {bad}: {image[bad]})")
    return image


def _check_basis(basis: np.ndarray | None) -> np.ndarray:
    if basis is None:
        return np.eye(3)
    basis = np.asarray(basis, dtype=np.float64)
    if basis.shape != (3, 3) or not np.isfinite(basis).all():
        raise ValueError(f"colour basis must be a finite 3x3 matrix, got shape {basis.shape}")
    err = np.abs(basis @ basis.T - np.eye(3)).max()
    if err > 1e-5:
        raise ValueError(f"colour basis rows must be orthonormal (|B B^T - I| = {err:.2g})")
    return basis


def _to_channels(image: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(H, W, 3) image -> (3, H, W) float32 channels in ``basis``."""
    if np.array_equal(basis, np.eye(3)):
        return np.ascontiguousarray(np.moveaxis(image, -1, 0))
    return np.einsum("cj,hwj->chw", basis.astype(np.float32), image, optimize=True)


def _from_channels(channels: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(3, H, W) channels in ``basis`` -> (H, W, 3) float32 linear RGB."""
    if np.array_equal(basis, np.eye(3)):
        return np.ascontiguousarray(np.moveaxis(channels, 0, -1))
    return np.einsum("cj,chw->hwj", basis.astype(np.float32), channels, optimize=True)


def color_basis(images: Sequence[np.ndarray] | np.ndarray, max_pixels: int = 1 << 20) -> np.ndarray:
    """A fixed decorrelating colour basis (PCA of linear RGB) for a set of slices.

    Parameters
    ----------
    images : sequence of (H, W, 3) arrays, or one (..., 3) array
        Slices of one BTF (linear RGB).
    max_pixels : int
        At most this many pixels (a regular subsample) enter the covariance.

    Returns
    -------
    (3, 3) float64
        Orthonormal rows, the principal axes by decreasing variance; each row's largest
        component is positive (so axis 0 is a luminance-like sum for typical materials).
    """
    if isinstance(images, np.ndarray):
        images = [images]
    pix = [_check_image_any(im).reshape(-1, 3) for im in images]
    allpix = np.concatenate(pix, axis=0)
    step = max(1, allpix.shape[0] // max_pixels)
    sample = allpix[::step].astype(np.float64)
    if sample.shape[0] < 2:
        raise ValueError("color_basis needs at least 2 pixels")
    cov = np.cov(sample, rowvar=False)
    vals, vecs = np.linalg.eigh(cov)
    basis = vecs[:, ::-1].T.copy()
    for row in basis:
        if row[np.argmax(np.abs(row))] < 0:
            row *= -1
    return basis


def _check_image_any(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.shape[-1:] != (3,):
        raise ValueError(f"expected linear RGB (..., 3), got shape {image.shape}")
    if not np.isfinite(image).all():
        raise ValueError("image has non-finite values")
    return image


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

    Raises
    ------
    ValueError
        Wrong shape, non-finite values, an image too small for one pyramid scale, a bad basis.
    """
    image = _check_image(image)
    basis = _check_basis(basis)
    if int(n_quantiles) < 2:
        raise ValueError(f"n_quantiles must be >= 2, got {n_quantiles}")
    pyr = SteerablePyramid(image.shape[:2], ORIENTATIONS)
    channels = _to_channels(image, basis)
    pixel = inverse_cdf(channels.reshape(3, -1), n_quantiles)
    hi, levels, lo = pyr.decompose_stacked(channels)
    bands = [inverse_cdf(hi.reshape(3, -1), n_quantiles)]
    for level in levels:  # (3, K, h, w) -> (K, 3, Q)
        q = inverse_cdf(level.reshape(3, ORIENTATIONS, -1), n_quantiles)
        bands.extend(np.moveaxis(q, 1, 0))
    bands.append(inverse_cdf(lo.reshape(3, -1), n_quantiles))
    return SliceStats(
        pixel=pixel,
        bands=np.stack(bands),
        shape=image.shape[:2],
        mean_rgb=image.reshape(-1, 3).mean(axis=0, dtype=np.float64),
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
        if not np.allclose(s.basis, first.basis, atol=1e-9):
            raise ValueError(f"statistics {k} uses another colour basis than statistics 0")
    pixel = np.tensordot(w, np.stack([s.pixel for s in stats_list]), axes=1)
    bands = np.tensordot(w, np.stack([s.bands for s in stats_list]), axes=1)
    mean = w @ np.stack([s.mean_rgb for s in stats_list])
    return SliceStats(
        pixel=np.sort(pixel.astype(np.float32), axis=-1),
        bands=np.sort(bands.astype(np.float32), axis=-1),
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
        collapse disturb them slightly.

    Returns
    -------
    (H, W, 3) float32 linear RGB.

    Raises
    ------
    ValueError
        A base of the wrong shape or with non-finite values, ``iterations < 1``.
    """
    base = _check_image(base, "base")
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
    channels = _to_channels(base, stats.basis)
    k = ORIENTATIONS
    for _ in range(int(iterations)):
        hi, levels, lo = pyr.decompose_stacked(channels)
        for c in range(3):
            hi[c] = match_histogram(hi[c], stats.bands[0, c])
            lo[c] = match_histogram(lo[c], stats.bands[-1, c])
            for i, level in enumerate(levels):
                for b in range(k):
                    level[c, b] = match_histogram(level[c, b], stats.bands[1 + i * k + b, c])
        channels = pyr.collapse_stacked(hi, levels, lo)
        for c in range(3):
            channels[c] = match_histogram(channels[c], stats.pixel[c])
    return _from_channels(channels, stats.basis)
