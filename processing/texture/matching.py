"""Histogram matching between inverse CDFs: the engine behind texture statistics.

A distribution is kept as its *inverse CDF*, sampled at ``Q`` equally spaced probability levels
``linspace(0, 1, Q)`` (:func:`quantile_levels`); :func:`inverse_cdf` computes one, and
:func:`match_rows` maps each row of an array monotonically (piecewise linear, knot to knot) so
that its quantiles become a target's (Heeger & Bergen 1995; Ngan & Durand 2006, section 4).
:mod:`processing.texture.statistics` builds the paper's analyze / blend / transfer on it.

Accuracy and speed: rows of up to :data:`EXACT_MATCH_MAX` values get exact quantiles (a sort,
:class:`SortedRows`). Larger rows are binned onto a fine grid of ``min(16384, n/2)`` equal cells
spanning their range (:func:`bin_row`, one pass, no sort), their quantiles read from the
cumulative counts, the map tabulated at the cell centres; a row so peaked that one cell holds
more than a quantile step of its values falls back to the sort, or, with ``refine``, is binned
again on cells made finer at its peak (:func:`match_refined_row`), sorted only when those do
not resolve it either.

A base texture's subbands are matched to a new target for every view of a light: what depends
only on the source values is split from what depends on the target (:class:`RowMatcher`, and
:class:`InterpPlan` for a map reused with new values), so that it is done once; the results are
bit-identical to a fresh :func:`match_rows`.

References
----------
D. J. Heeger and J. R. Bergen, "Pyramid-based texture analysis/synthesis", SIGGRAPH 1995.
A. Ngan and F. Durand, "Statistical acquisition of texture appearance", EGSR 2006, section 4.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

__all__ = [
    "EXACT_MATCH_MAX",
    "MAX_CELLS",
    "N_QUANTILES",
    "BinnedRow",
    "InterpPlan",
    "RowMatcher",
    "SortedRows",
    "bin_row",
    "binned_quantiles",
    "cells_for",
    "inverse_cdf",
    "match_binned_row",
    "match_histogram",
    "match_refined_row",
    "match_rows",
    "quantile_levels",
    "quantiles_of_sorted",
]

N_QUANTILES = 256  # default levels per inverse CDF (the reasons: processing.texture.statistics)


@lru_cache(maxsize=8)
def quantile_levels(n_quantiles: int) -> np.ndarray:
    """The probability levels ``linspace(0, 1, n_quantiles)`` of an inverse CDF (read-only)."""
    levels = np.linspace(0.0, 1.0, n_quantiles)
    levels.setflags(write=False)
    return levels


def quantiles_of_sorted(s: np.ndarray, n_quantiles: int) -> np.ndarray:
    """Rows of ``s`` sorted ascending -> (..., Q) float32 linear-interpolated quantiles."""
    n = s.shape[-1]
    # k (n - 1) / (Q - 1), not linspace(0, 1, Q) * (n - 1): exact where a level falls on an
    # order statistic (the product can land a rounding below it, taking its neighbour's value)
    pos = np.arange(n_quantiles) * (n - 1) / max(n_quantiles - 1, 1)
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
    return quantiles_of_sorted(np.sort(np.asarray(x, dtype=np.float32), axis=-1), n_quantiles)


def _unique_knots(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge ties of a non-decreasing ``src``: each tie maps to the mean of its ``dst`` values."""
    keep = np.concatenate(([True], src[1:] != src[:-1]))
    if keep.all():
        return src, dst
    group = np.cumsum(keep) - 1
    counts = np.bincount(group)
    return src[keep], np.bincount(group, weights=dst) / counts


class InterpPlan:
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
    plans: dict[int, InterpPlan | None],
    q: int,
    knots: np.ndarray,
    make: Callable[[], InterpPlan],
) -> InterpPlan | None:
    """The plan kept in ``plans`` for ``q`` quantiles, made on the second use: a one-off match
    (the usual case) builds nothing. None when there is none (yet, or too many knots)."""
    if q not in plans:
        plans[q] = None
        return None
    if plans[q] is None and 2 <= knots.size <= InterpPlan.MAX_KNOTS:
        plans[q] = make()
    return plans[q]


def sort_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row of ``x`` (R, n) sorted: the permutation (R, n) intp and the sorted rows.

    For float32 rows, one sort of 64-bit keys (the value's bits made order-preserving, above its
    column): numpy's vectorised sort of integers, about half the time of ``argsort`` on
    float32 at a subband's size. Equal values may come in any order, as from ``argsort``: a
    match maps them to one value whatever their order. Other types go through ``argsort``.
    """
    if x.dtype != np.float32 or x.shape[1] >= 2**32 or not np.isfinite(x).all():
        order = np.argsort(x, axis=1)
        return order, np.take_along_axis(x, order, axis=1)
    bits = np.ascontiguousarray(x).view(np.uint32)
    # order-preserving bits: a negative value's complemented, a positive one's sign bit set
    negative = bits >= np.uint32(0x80000000)
    keys = np.where(negative, ~bits, bits | np.uint32(0x80000000)).astype(np.uint64)
    keys <<= np.uint64(32)
    keys |= np.arange(x.shape[1], dtype=np.uint64)
    keys.sort(axis=1)
    order = (keys & np.uint64(0xFFFFFFFF)).astype(np.intp)
    high = (keys >> np.uint64(32)).astype(np.uint32)
    was_negative = high < np.uint32(0x80000000)
    values = np.where(was_negative, ~high, high & np.uint32(0x7FFFFFFF)).view(np.float32)
    return order, values


class SortedRows:
    """Rows of ``x`` (R, n) sorted once, matched with exact source quantiles to any targets.

    All rows go through one ``np.interp`` call: row k's values and knots are shifted by k times
    a span larger than every row's range, which keeps them in one increasing sequence. The sort
    and the source knots (per quantile count) are kept for the next targets; a single row matched
    a second time to the same number of quantiles gets an :class:`InterpPlan` (same result).
    """

    def __init__(self, x: np.ndarray) -> None:
        r, n = x.shape
        self.shape = (r, n)
        order, xs = sort_rows(x)
        self.xs = xs.astype(np.float64)
        # where each sorted value goes in the flattened rows (a 1-D scatter is twice as fast
        # as put_along_axis)
        self.order = (order + (np.arange(r) * n)[:, None]).ravel()
        span = 2.0 * float(np.abs(self.xs).max()) + 1.0
        self.shift = (np.arange(r, dtype=np.float64) * span)[:, None]
        self.flat = (self.xs + self.shift).ravel()
        self._knots: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._plans: dict[int, InterpPlan | None] = {}  # None: used once, no plan yet

    def _knots_for(self, q: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hit = self._knots.get(q)
        if hit is None:
            src = quantiles_of_sorted(self.xs, q)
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

    def _plan_for(self, q: int, knots: np.ndarray) -> InterpPlan | None:
        if self.shape[0] != 1:  # rows share one np.interp through shifted knots: no plan
            return None
        return _plan_on_reuse(
            self._plans, q, knots, lambda: InterpPlan(self.flat, knots, self.order)
        )


def _match_exact(x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Knot-to-knot matching of each row of ``x`` (R, n) with exact source quantiles (a sort)."""
    return SortedRows(x).match(targets)


EXACT_MATCH_MAX = 4096  # rows up to this many values are matched with exact quantiles (a sort)
MAX_CELLS = 16384  # < 2^16: cell indices are uint16


def cells_for(n: int) -> int:
    """Cells of a binned row of ``n`` values: two values a cell on average, 256 to
    :data:`MAX_CELLS` (at four a cell, half of a 128² subband's rows held more than a quantile
    step in a cell and took the slower refined path; at one a cell the tables cost more than
    they save)."""
    return int(min(MAX_CELLS, max(256, n // 2)))


@dataclass(frozen=True)
class BinnedRow:
    """One row's values on a grid of ``cells`` equal cells spanning its range [lo, lo + span].

    ``idx`` is the nearest cell of every value (uint16, 0 .. cells-1), ``counts`` (cells,) int64
    how many values each cell holds. Built by :func:`bin_row`. What depends only on the row and
    a quantile count (the positions of its quantiles) is computed once and kept: a base texture's
    subbands are matched to a new target for every view of a light.
    """

    idx: np.ndarray
    counts: np.ndarray
    lo: float
    span: float
    _positions: dict[int, np.ndarray] = field(default_factory=dict, compare=False, repr=False)
    _sorted: list[SortedRows] = field(default_factory=list, compare=False, repr=False)
    _plans: dict[int, InterpPlan | None] = field(default_factory=dict, compare=False, repr=False)

    def positions(self, q: int) -> np.ndarray:
        """Where the row's quantiles at ``linspace(0, 1, q)`` lie, in cell units (q,) float64.

        Values are taken uniform within their cell: cell k holds ranks ``cum[k] - counts[k]`` to
        ``cum[k] - 1`` spread over ``[k - 1/2, k + 1/2)``.
        """
        hit = self._positions.get(q)
        if hit is None:
            ranks = quantile_levels(q) * (self.idx.size - 1)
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

    def sorted_rows(self, xr: np.ndarray) -> SortedRows:
        """The row's values ``xr`` (1, n) sorted, for exact matching; sorted once and kept."""
        if not self._sorted:
            self._sorted.append(SortedRows(xr))
        return self._sorted[0]


@lru_cache(maxsize=8)
def _centres(cells: int) -> np.ndarray:
    centres = np.arange(cells, dtype=np.float64)
    centres.setflags(write=False)
    return centres


def bin_row(xr: np.ndarray, cells: int) -> BinnedRow | None:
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
    return BinnedRow(idx.reshape(-1), counts, float(lo), float(span))


def binned_quantiles(x: np.ndarray, n_quantiles: int) -> np.ndarray:
    """Inverse CDFs of the rows of ``x`` (R, n) float32 from a fine histogram, no sort.

    Good to half a histogram cell (range / 2C with C = :func:`cells_for` (n)); the minimum and
    maximum are exact. Small rows (n <= :data:`EXACT_MATCH_MAX`) and very peaked rows take the
    exact path (a sort), as :func:`match_rows` does.
    """
    r, n = x.shape
    if n <= EXACT_MATCH_MAX:
        return inverse_cdf(x, n_quantiles)
    cells = cells_for(n)
    out = np.empty((r, n_quantiles), dtype=np.float32)
    for row in range(r):
        xr = np.ascontiguousarray(x[row])
        b = bin_row(xr, cells)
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


def _map_table(b: BinnedRow, target: np.ndarray) -> np.ndarray:
    """The knot-to-knot map of a binned row onto the inverse CDF ``target`` (Q,) float64,
    tabulated at the cell centres: (cells,) float32."""
    q = target.size
    knots, values = _unique_knots(b.positions(q), target)
    plan = _plan_on_reuse(b._plans, q, knots, lambda: InterpPlan(_centres(b.counts.size), knots))
    table = plan(values) if plan is not None else None
    if table is None:
        table = np.interp(_centres(b.counts.size), knots, values)
    return table.astype(np.float32)


def _match_binned(x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Knot-to-knot matching of each row of ``x`` (R, n) through a fine histogram, no sort.

    Each row's range is cut into ``C`` equal cells (``C = n/2``, at most :data:`MAX_CELLS`);
    one pass bins the values, the cumulative counts give the row's quantiles (values taken
    uniform within a cell), the map is tabulated at the cell centres and one look-up applies
    it. Values of one cell share their output: the result is the exact map of the values rounded
    to the cell grid, off by at most half a cell (range / 2C: 3e-5 of a 512² subband's range).
    """
    r, n = x.shape
    cells = cells_for(n)
    rows = []
    for row in range(r):
        b = bin_row(np.ascontiguousarray(x[row]), cells)
        rows.append(match_binned_row(b, x[row : row + 1], targets[row]))
    return _stacked(rows, n)


def _stacked(rows: list[np.ndarray], n: int) -> np.ndarray:
    """Matched rows (n,) float32 as one (R, n) array; a single row as it is, not copied."""
    if len(rows) == 1:
        return rows[0].reshape(1, n)
    return np.stack(rows) if rows else np.empty((0, n), dtype=np.float32)


def match_binned_row(b: BinnedRow | None, xr: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Match one row ``xr`` (1, n), binned as ``b``, to ``target`` (Q,) float64: (n,) float32."""
    if b is None:  # a constant row: the best a monotone map can do is the target's mean
        return np.full(xr.shape[1], target.mean(), dtype=np.float32)
    if b.peaked(target.size):
        # a cell holding more than one quantile step of the samples (a very peaked
        # distribution, e.g. a nearly flat image) would squeeze them onto one value
        return b.sorted_rows(xr).match(target[None, :])[0]
    # the cells are in range by construction; "clip" skips the bounds check (1.5x faster)
    return np.take(_map_table(b, target), b.idx, mode="clip")


REFINE_SHARE = 8  # a cell holding over 1/8 of a quantile step of the values is refined
MAX_REFINED_CELLS = 65535  # the refined grid's cells, indices in uint16


def _edges(first: int, stop: int, lo: float, width: float) -> np.ndarray:
    return lo + (np.arange(first, stop, dtype=np.float64) - 0.5) * width


def _scalar(value: float) -> np.ndarray:
    """``value`` as OpenCV's arithmetic takes a scalar operand (a 1-element float64 array)."""
    return np.array([value], dtype=np.float64)


def match_refined_row(b: BinnedRow, xr: np.ndarray, target: np.ndarray) -> np.ndarray | None:
    """Match one peaked row ``xr`` (1, n) float32, binned as ``b``, on cells made finer at its
    peak: no sort.

    The block of cells from the first to the last holding more than ``1/REFINE_SHARE`` of a
    quantile step of the values is cut again into equal cells, ``REFINE_SHARE`` times the
    highest cell's share of a quantile step finer (at least as many as the row has, at most
    what uint16 indices allow); the other cells stay. The match is then
    :func:`match_binned_row`'s on these unequal cells (quantiles from the cumulative counts,
    values uniform within a cell, the map tabulated at the cell centres, one look-up per
    value), good to half a cell where each value lies.

    Returns
    -------
    (n,) float32, or None when a refined cell still holds more than a quantile step (ties, or
    peaks far apart) or the block is too narrow for float32 arithmetic: then only a sort
    resolves the row.
    """
    n, q, cells = b.idx.size, target.size, b.counts.size
    step = n / (q - 1)
    dense = np.flatnonzero(b.counts > step / REFINE_SHARE)
    k0, k1 = int(dense[0]), int(dense[-1])
    width = b.span / (cells - 1)  # grid value k is lo + k * width (cv2.normalize rounds to it)
    block = k1 - k0 + 1
    fine_lo = b.lo + (k0 - 0.5) * width
    # cells / block times finer at least, and enough for a peak of its height spread evenly
    # over its cell to leave each of its fine cells 1/REFINE_SHARE of a quantile step, as far
    # as uint16 cell indices go
    need = block * math.ceil(REFINE_SHARE * float(b.counts.max()) / step)
    fine_cells = int(min(max(cells, need), MAX_REFINED_CELLS - (cells - block)))
    fine_width = block * width / fine_cells
    offset = -fine_lo / fine_width - 0.5  # fine cell j: [fine_lo + j w, fine_lo + (j + 1) w)
    if abs(offset) >= 2**20:  # float32 would misplace values by more than 1/8 of a cell
        return None
    # one pass each, saturating: values below the block get fine cell 0, above it the last one
    fine = cv2.addWeighted(xr, 1.0 / fine_width, xr, 0.0, offset, dtype=cv2.CV_16U)
    fine = cv2.min(fine, _scalar(fine_cells - 1))
    # the combined grid: coarse cells below the block, its fine cells, coarse cells above
    # (OpenCV's uint16 arithmetic saturates: idx - k1 is 0 below k1; a third of numpy's time)
    idx = b.idx.reshape(1, -1)
    cell = cv2.add(cv2.add(cv2.min(idx, _scalar(k0)), fine), cv2.subtract(idx, _scalar(k1)))
    n_cells = cells - block + fine_cells
    counts = cv2.calcHist([cell], [0], None, [n_cells], [0, n_cells]).reshape(-1)
    counts = counts.astype(np.int64)
    if counts.max() > step:
        return None
    lower = np.concatenate(
        (
            b.lo + (np.arange(k0, dtype=np.float64) - 0.5) * width,
            fine_lo + np.arange(fine_cells, dtype=np.float64) * fine_width,
            b.lo + (np.arange(k1 + 1, cells, dtype=np.float64) - 0.5) * width,
        )
    )
    widths = np.full(n_cells, width)
    widths[k0 : k0 + fine_cells] = fine_width
    ranks = quantile_levels(q) * (n - 1)
    cum = np.cumsum(counts)
    k = np.minimum(np.searchsorted(cum, ranks, side="right"), n_cells - 1)
    positions = lower[k] + widths[k] * (ranks - (cum[k] - counts[k]) + 0.5) / counts[k]
    knots, values = _unique_knots(positions, target)
    table = np.interp(lower + 0.5 * widths, knots, values).astype(np.float32)
    out: np.ndarray = np.take(table, np.asarray(cell, dtype=np.uint16).reshape(-1), mode="clip")
    return out


def match_rows(
    x: np.ndarray,
    targets: np.ndarray,
    *,
    refine: bool = False,
    exact_max: int = EXACT_MATCH_MAX,
) -> np.ndarray:
    """Match each row of ``x`` (R, n) float32 to the inverse CDF in ``targets`` (R, Q).

    ``refine``: a large row too peaked for the histogram's equal cells is matched on cells made
    finer at its peak (:func:`match_refined_row`) rather than sorted, where that resolves it
    (about a fifth of the sort's cost at 512²; not bit for bit the sort's result, within half
    a refined cell of it). ``exact_max``: rows up to this many values get exact quantiles (a
    sort), larger ones are binned.
    """
    targets = np.asarray(targets, dtype=np.float64)
    if x.shape[1] <= exact_max:
        return _match_exact(x, targets)
    if not refine:
        return _match_binned(x, targets)
    r, n = x.shape
    cells = cells_for(n)
    rows = []
    for row in range(r):
        xr = np.ascontiguousarray(x[row : row + 1])
        b = bin_row(xr, cells)
        got = None
        if b is not None and b.peaked(targets.shape[1]):
            got = match_refined_row(b, xr, targets[row])
        rows.append(got if got is not None else match_binned_row(b, xr, targets[row]))
    return _stacked(rows, n)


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
    return match_rows(x.reshape(1, -1), target[None, :]).reshape(x.shape)


class RowMatcher:
    """:func:`match_rows` of one source array (R, n), its source half done once.

    Histogram matching splits into work that depends only on the source values (their range, the
    cell of every value, the cell counts; or their sort) and work that depends on the target (the
    table of the map at the cell centres, one look-up per value). A base texture's subbands are
    matched to a different target for every view, so the source half is done once per light.
    Both halves are :func:`match_rows`'s own, so the result is bit-identical.

    Parameters
    ----------
    x : (R, n) float32
        The source rows (kept, not copied: not to be modified while in use).
    """

    def __init__(self, x: np.ndarray) -> None:
        self.x = x
        r, n = x.shape
        self.sorted = SortedRows(x) if n <= EXACT_MATCH_MAX else None
        self.rows: list[BinnedRow | None] = []
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # row(): the last whole match
        if self.sorted is None:
            cells = cells_for(n)
            self.rows = [bin_row(np.ascontiguousarray(x[row]), cells) for row in range(r)]

    def row(self, row: int, targets: np.ndarray) -> np.ndarray:
        """Row ``row`` of :meth:`match` (``targets`` (R, Q)): (n,) float32, matched alone when
        the rows are binned (the whole match, once per ``targets``, when they are sorted)."""
        if self.sorted is not None:
            if self._last is None or self._last[0] is not targets:
                self._last = (targets, self.match(targets))
            return self._last[1][row]
        t = np.asarray(targets[row], dtype=np.float64)
        return match_binned_row(self.rows[row], self.x[row : row + 1], t)

    def match(self, targets: np.ndarray) -> np.ndarray:
        """``match_rows(self.x, targets)`` for targets (R, Q)."""
        targets = np.asarray(targets, dtype=np.float64)
        if self.sorted is not None:
            return self.sorted.match(targets)
        out = np.empty(self.x.shape, dtype=np.float32)
        for row, binned in enumerate(self.rows):
            out[row] = match_binned_row(binned, self.x[row : row + 1], targets[row])
        return out
