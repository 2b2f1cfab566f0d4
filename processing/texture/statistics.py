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
rows are binned onto a fine grid of ``min(16384, n/4)`` equal cells spanning their range (one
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

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from processing.texture.pyramid import SteerablePyramid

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


@lru_cache(maxsize=8)
def _levels(n_quantiles: int) -> np.ndarray:
    levels = np.linspace(0.0, 1.0, n_quantiles)
    levels.setflags(write=False)
    return levels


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


def _quantiles_of_sorted(s: np.ndarray, n_quantiles: int) -> np.ndarray:
    """Rows of ``s`` sorted ascending -> (..., Q) float32 linear-interpolated quantiles."""
    n = s.shape[-1]
    pos = _levels(n_quantiles) * (n - 1)
    i0 = np.minimum(np.floor(pos).astype(np.intp), n - 1)
    i1 = np.minimum(i0 + 1, n - 1)
    frac = (pos - i0).astype(np.float32)
    lo = s[..., i0]
    return lo + frac * (s[..., i1] - lo)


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
        ``method='linear'``): entry 0 is the minimum, entry Q-1 the maximum. Exact (one sort).
    """
    return _quantiles_of_sorted(np.sort(np.asarray(x, dtype=np.float32), axis=-1), n_quantiles)


def _unique_knots(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge ties of a non-decreasing ``src``: each tie maps to the mean of its ``dst`` values."""
    keep = np.concatenate(([True], src[1:] != src[:-1]))
    if keep.all():
        return src, dst
    group = np.cumsum(keep) - 1
    counts = np.bincount(group)
    return src[keep], np.bincount(group, weights=dst) / counts


class _InterpPlan:
    """``np.interp(x, knots, values)`` for fixed ``x`` and ``knots``, bit for bit, for any values.

    A base texture's rows are matched to a new target for every view of a light: the query
    points and the knots stay, only the knot values change. What ``np.interp`` searches for every
    point (its interval ``j``, and ``x - knots[j]``) is found once; a use is then two 256-entry
    table look-ups (``cv2.LUT``, 8-bit interval indices) and ``slope[j] * (x - knots[j]) +
    values[j]``, numpy's own arithmetic, about a quarter of the time of ``np.interp`` followed
    by the scatter of sorted values. Where ``np.interp`` returns a knot's value itself (a point
    on a knot, before the first or from the last), the offset is ``-0.0``, so that the sum is
    that value exactly (signed zeros included): this needs non-negative, finite slopes, i.e.
    non-decreasing values, which inverse CDFs are; otherwise :meth:`__call__` returns None.

    Parameters
    ----------
    x : (n,) float64
        The query points, ascending.
    knots : (K,) float64
        Strictly increasing, 2 <= K <= 256.
    order : (n,) intp, optional
        Where each point's result goes (a permutation): results come out in that order, with no
        scatter per use.
    """

    MAX_KNOTS = 256

    def __init__(self, x: np.ndarray, knots: np.ndarray, order: np.ndarray | None = None) -> None:
        k = knots.size
        if not 2 <= k <= self.MAX_KNOTS:
            raise ValueError(f"an interpolation plan takes 2 to 256 knots, got {k}")
        j = np.searchsorted(knots, x, side="right") - 1
        exact = j < 0  # before the first knot: np.interp gives values[0]
        np.clip(j, 0, k - 1, out=j)
        dx = x - knots[j]
        exact |= (dx == 0.0) | (j == k - 1)  # on a knot, or from the last one on
        dx[exact] = -0.0
        if order is not None:
            j_out = np.empty_like(j)
            j_out[order] = j
            dx_out = np.empty_like(dx)
            dx_out[order] = dx
            j, dx = j_out, dx_out
        self.j = j.astype(np.uint8).reshape(1, -1)
        self.dx = dx
        self.width = np.diff(knots)  # knots[j + 1] - knots[j], as np.interp computes it

    def __call__(self, values: np.ndarray) -> np.ndarray | None:
        """``np.interp(x, knots, values)`` (n,) float64 in the plan's order, or None when some
        slope is negative or not finite (then call ``np.interp``)."""
        slope = np.diff(values) / self.width
        if not (np.isfinite(slope).all() and (slope >= 0.0).all()):
            return None
        tables = np.zeros((2, self.MAX_KNOTS), dtype=np.float64)
        tables[0, : slope.size] = slope  # the last knot's slope is 0: its points are exact
        tables[1, : values.size] = values
        out: np.ndarray = np.asarray(cv2.LUT(self.j, tables[0:1]), dtype=np.float64).reshape(-1)
        out *= self.dx
        out += np.asarray(cv2.LUT(self.j, tables[1:2]), dtype=np.float64).reshape(-1)
        return out


def _plan_on_reuse(
    plans: dict[int, _InterpPlan | None],
    q: int,
    knots: np.ndarray,
    make: Callable[[], _InterpPlan],
) -> _InterpPlan | None:
    """The plan kept in ``plans`` for ``q`` quantiles, made on the second use: a one-off match
    (the usual case) builds nothing. None when there is none (yet, or too many knots)."""
    if q not in plans:
        plans[q] = None
        return None
    if plans[q] is None and 2 <= knots.size <= _InterpPlan.MAX_KNOTS:
        plans[q] = make()
    return plans[q]


class _SortedRows:
    """Rows of ``x`` (R, n) sorted once, matched with exact source quantiles to any targets.

    All rows go through one ``np.interp`` call: row k's values and knots are shifted by k times
    a span larger than every row's range, which keeps them in one increasing sequence. The sort
    and the source knots (per quantile count) are kept for the next targets; a single row matched
    a second time to the same number of quantiles gets an :class:`_InterpPlan` (same result).
    """

    def __init__(self, x: np.ndarray) -> None:
        r, n = x.shape
        self.shape = (r, n)
        order = np.argsort(x, axis=1)
        self.xs = np.take_along_axis(x, order, axis=1).astype(np.float64)
        # where each sorted value goes in the flattened rows (a 1-D scatter is twice as fast
        # as put_along_axis)
        self.order = (order + (np.arange(r) * n)[:, None]).ravel()
        span = 2.0 * float(np.abs(self.xs).max()) + 1.0
        self.shift = (np.arange(r, dtype=np.float64) * span)[:, None]
        self.flat = (self.xs + self.shift).ravel()
        self._knots: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._plans: dict[int, _InterpPlan | None] = {}  # None: used once, no plan yet

    def _knots_for(self, q: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hit = self._knots.get(q)
        if hit is None:
            src = _quantiles_of_sorted(self.xs, q)
            keep = np.ones((self.shape[0], q), dtype=bool)
            keep[:, 1:] = src[:, 1:] != src[:, :-1]  # merge tied knots: their targets averaged
            group = np.cumsum(keep.ravel()) - 1
            hit = self._knots[q] = (group, np.bincount(group), (src + self.shift)[keep])
        return hit

    def match(self, targets: np.ndarray) -> np.ndarray:
        """The rows matched to ``targets`` (R, Q) float64: (R, n) float32."""
        q = targets.shape[1]
        group, counts, knots = self._knots_for(q)
        values = np.bincount(group, weights=targets.ravel()) / counts
        out = np.empty(self.shape, dtype=np.float32)
        plan = self._plan_for(q, knots)
        mapped = plan(values) if plan is not None else None
        if mapped is not None:
            out.reshape(-1)[:] = mapped
        else:
            out.reshape(-1)[self.order] = np.interp(self.flat, knots, values)
        return out

    def _plan_for(self, q: int, knots: np.ndarray) -> _InterpPlan | None:
        if self.shape[0] != 1:  # rows share one np.interp through shifted knots: no plan
            return None
        return _plan_on_reuse(
            self._plans, q, knots, lambda: _InterpPlan(self.flat, knots, self.order)
        )


def _match_exact(x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Knot-to-knot matching of each row of ``x`` (R, n) with exact source quantiles (a sort)."""
    return _SortedRows(x).match(targets)


EXACT_MATCH_MAX = 4096  # rows up to this many values are matched with exact quantiles (a sort)
MAX_CELLS = 16384  # < 2^16: cell indices are uint16


def _cells_for(n: int) -> int:
    return int(min(MAX_CELLS, max(256, n // 4)))


@dataclass(frozen=True)
class _Binned:
    """One row's values on a grid of ``cells`` equal cells spanning its range [lo, lo + span].

    ``idx`` is the nearest cell of every value (uint16, 0 .. cells-1), ``counts`` (cells,) int64
    how many values each cell holds. Built by :func:`_bin_row`. What depends only on the row and
    a quantile count (the positions of its quantiles) is computed once and kept: a base texture's
    subbands are matched to a new target for every view of a light.
    """

    idx: np.ndarray
    counts: np.ndarray
    lo: float
    span: float
    _positions: dict[int, np.ndarray] = field(default_factory=dict, compare=False, repr=False)
    _sorted: list[_SortedRows] = field(default_factory=list, compare=False, repr=False)
    _plans: dict[int, _InterpPlan | None] = field(default_factory=dict, compare=False, repr=False)

    def positions(self, q: int) -> np.ndarray:
        """Where the row's quantiles at ``linspace(0, 1, q)`` lie, in cell units (q,) float64.

        Values are taken uniform within their cell: cell k holds ranks ``cum[k] - counts[k]`` to
        ``cum[k] - 1`` spread over ``[k - 1/2, k + 1/2)``.
        """
        hit = self._positions.get(q)
        if hit is None:
            ranks = _levels(q) * (self.idx.size - 1)
            counts = self.counts
            cum = np.cumsum(counts)
            k = np.minimum(np.searchsorted(cum, ranks, side="right"), counts.size - 1)
            below = cum[k] - counts[k]
            hit = self._positions[q] = k - 0.5 + (ranks - below + 0.5) / counts[k]
        return hit

    def peaked(self, q: int) -> bool:
        """Whether a cell holds more than one step of ``q`` quantile levels (the grid is too
        coarse there: a nearly constant row), so that exact quantiles are needed."""
        return bool(self.counts.max() > self.idx.size / (q - 1))

    def sorted_rows(self, xr: np.ndarray) -> _SortedRows:
        """The row's values ``xr`` (1, n) sorted, for exact matching; sorted once and kept."""
        if not self._sorted:
            self._sorted.append(_SortedRows(xr))
        return self._sorted[0]


@lru_cache(maxsize=8)
def _centres(cells: int) -> np.ndarray:
    centres = np.arange(cells, dtype=np.float64)
    centres.setflags(write=False)
    return centres


def _bin_row(xr: np.ndarray, cells: int) -> _Binned | None:
    """Bin a contiguous 1-D float32 row onto ``cells`` cells; ``None`` for a constant row.

    Two vectorised passes of OpenCV (a range-normalising conversion to uint16 that rounds to the
    nearest cell, then a 16-bit histogram), about a third of the cost of the same in numpy.
    """
    xr = xr.reshape(1, -1)  # one row: OpenCV walks an (n, 1) column row by row
    lo, hi, _, _ = cv2.minMaxLoc(xr)
    span = hi - lo
    if not span > 0:
        return None
    src = xr
    if abs(lo) * (cells - 1) / span >= 2**20:
        # far from zero relative to its spread: shift first to keep float32 precision
        src = np.subtract(xr, np.float32(lo))
    idx = np.empty(src.shape, dtype=np.uint16)
    cv2.normalize(src, idx, 0, cells - 1, cv2.NORM_MINMAX, cv2.CV_16U)
    counts = cv2.calcHist([idx], [0], None, [cells], [0, cells]).reshape(-1).astype(np.int64)
    return _Binned(idx.reshape(-1), counts, float(lo), float(span))


def _binned_quantiles(x: np.ndarray, n_quantiles: int) -> np.ndarray:
    """Inverse CDFs of the rows of ``x`` (R, n) float32 from a fine histogram, no sort.

    Good to half a histogram cell (range / 2C with C = :func:`_cells_for` (n)); the minimum and
    maximum are exact. Small rows (n <= :data:`EXACT_MATCH_MAX`) and very peaked rows take the
    exact path (a sort), as :func:`_match_rows` does.
    """
    r, n = x.shape
    if n <= EXACT_MATCH_MAX:
        return inverse_cdf(x, n_quantiles)
    cells = _cells_for(n)
    out = np.empty((r, n_quantiles), dtype=np.float32)
    for row in range(r):
        xr = np.ascontiguousarray(x[row])
        b = _bin_row(xr, cells)
        if b is None:
            out[row] = xr[0]
            continue
        if b.peaked(n_quantiles):
            out[row] = inverse_cdf(xr, n_quantiles)
            continue
        pos = np.clip(b.positions(n_quantiles), 0.0, cells - 1.0)
        out[row] = b.lo + pos * (b.span / (cells - 1))
        out[row, 0], out[row, -1] = b.lo, b.lo + b.span
    return out


def _map_table(b: _Binned, target: np.ndarray) -> np.ndarray:
    """The knot-to-knot map of a binned row onto the inverse CDF ``target`` (Q,) float64,
    tabulated at the cell centres: (cells,) float32."""
    q = target.size
    knots, values = _unique_knots(b.positions(q), target)
    plan = _plan_on_reuse(b._plans, q, knots, lambda: _InterpPlan(_centres(b.counts.size), knots))
    table = plan(values) if plan is not None else None
    if table is None:
        table = np.interp(_centres(b.counts.size), knots, values)
    return table.astype(np.float32)


def _match_binned(x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Knot-to-knot matching of each row of ``x`` (R, n) through a fine histogram, no sort.

    Each row's range is cut into ``C`` equal cells (``C = n/4``, at most :data:`MAX_CELLS`);
    one pass bins the values, the cumulative counts give the row's quantiles (values taken
    uniform within a cell), the map is tabulated at the cell centres and one look-up applies
    it. Values of one cell share their output: the result is the exact map of the values rounded
    to the cell grid, off by at most half a cell (range / 2C: 3e-5 of a 512² subband's range).
    """
    r, n = x.shape
    cells = _cells_for(n)
    out = np.empty((r, n), dtype=np.float32)
    for row in range(r):
        b = _bin_row(np.ascontiguousarray(x[row]), cells)
        out[row] = _apply_binned(b, x[row : row + 1], targets[row])
    return out


def _apply_binned(b: _Binned | None, xr: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Match one row ``xr`` (1, n), binned as ``b``, to ``target`` (Q,) float64: (n,) float32."""
    if b is None:  # a constant row: the best a monotone map can do is the target's mean
        return np.full(xr.shape[1], target.mean(), dtype=np.float32)
    if b.peaked(target.size):
        # a cell holding more than one quantile step of the samples (a very peaked
        # distribution, e.g. a nearly flat image) would squeeze them onto one value
        return b.sorted_rows(xr).match(target[None, :])[0]
    # the cells are in range by construction; "clip" skips the bounds check (1.5x faster)
    return np.take(_map_table(b, target), b.idx, mode="clip")


def _match_rows(x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Match each row of ``x`` (R, n) float32 to the inverse CDF in ``targets`` (R, Q)."""
    targets = np.asarray(targets, dtype=np.float64)
    if x.shape[1] <= EXACT_MATCH_MAX:
        return _match_exact(x, targets)
    return _match_binned(x, targets)


def match_histogram(x: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Map ``x`` monotonically so that its distribution follows the inverse CDF ``target``.

    Histogram matching between inverse CDFs (Heeger & Bergen; Ngan & Durand keep every histogram
    as an inverse CDF): the map is piecewise linear and sends each quantile of ``x`` at the levels
    ``linspace(0, 1, Q)`` to the target's quantile at the same level. The result's quantiles are
    the target's at every level, and matching an image to its own inverse CDF is the identity
    (between two levels the values keep their spacing, where a rank-based match would spread
    them evenly; the two agree as Q grows). Tied source quantiles map to the mean of their
    targets; a constant ``x`` maps to the target's mean. Up to :data:`EXACT_MATCH_MAX` values the
    source quantiles are exact (a sort); above, they come from a fine histogram
    (:func:`_match_binned`), good to half a histogram cell.

    Parameters
    ----------
    x : array, any shape
        Values to map.
    target : (Q,) array
        Non-decreasing target inverse CDF at ``linspace(0, 1, Q)``.

    Returns
    -------
    float32 array shaped like ``x``.
    """
    x = np.asarray(x, dtype=np.float32)
    target = np.asarray(target, dtype=np.float64)
    if target.ndim != 1 or target.size < 2:
        raise ValueError(f"target inverse CDF must be 1-D with >= 2 levels, got {target.shape}")
    if x.size == 0:
        return x.copy()
    return _match_rows(x.reshape(1, -1), target[None, :]).reshape(x.shape)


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
        return cv2.merge(list(np.asarray(channels, dtype=np.float32)))  # 5x moveaxis + copy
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
        Inverse CDFs exact for rows of up to :data:`EXACT_MATCH_MAX` values, binned (within half
        a cell of a 16384-cell grid of the row's range) above: see the module's notes.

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
    pixel = _binned_quantiles(channels.reshape(3, -1), n_quantiles)
    hi, levels, lo = pyr.decompose_stacked(channels)
    del channels
    rows = [hi.reshape(3, 1, -1)] + [lv.reshape(3, ORIENTATIONS, -1) for lv in levels]
    rows.append(lo.reshape(3, 1, -1))
    per_level = []
    for r in rows:
        c, k, n = r.shape
        q = _binned_quantiles(r.reshape(c * k, n), n_quantiles).reshape(c, k, -1)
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
    targets = stats.bands  # (B, 3, Q)
    for _ in range(int(iterations)):
        # channel by channel: a third of the working set, same arithmetic
        for ch in range(3):
            hi, levels, lo = pyr.decompose_stacked(channels[ch])
            hi = _match_rows(hi.reshape(1, -1), targets[0, ch : ch + 1]).reshape(hi.shape)
            lo = _match_rows(lo.reshape(1, -1), targets[-1, ch : ch + 1]).reshape(lo.shape)
            for i, level in enumerate(levels):  # (K, h, w) against targets (K, Q)
                t = targets[1 + i * k : 1 + (i + 1) * k, ch]
                levels[i] = _match_rows(level.reshape(k, -1), t).reshape(level.shape)
            channels[ch] = pyr.collapse_stacked(hi, levels, lo)
        channels = _match_rows(channels.reshape(3, -1), stats.pixel).reshape(channels.shape)
    return _from_channels(channels, stats.basis)
