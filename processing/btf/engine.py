"""The reconstruction engine: slices of one measured set, each light's base decomposed once.

Every output slice is a pure function of the measured set and its (light, view) pair. The base
texture and its steerable-pyramid decomposition depend only on the light, so the engine keeps the
last few lights' decompositions and their histogram-matching plans; the executors
(:mod:`processing.jobs.executors`) hand out the pairs light-major, so each worker decomposes each
base texture about once, where :meth:`processing.btf.reconstruct.Reconstructor.slice` decomposes
it for every view. The arithmetic is the one of :func:`processing.texture.statistics.transfer`
step for step, so the slices are bit-identical to ``Reconstructor.slice`` (tested).
"""

from __future__ import annotations

from collections import OrderedDict
from functools import partial
from typing import Any

import numpy as np

from processing.btf import reconstruct
from processing.formats.btf_io import encode_exr
from processing.texture import pyramid
from processing.texture import statistics as st

Direction = tuple[float, float]


class _RowMatcher:
    """:func:`processing.texture.statistics._match_rows` of one source array, its source half done
    once.

    Histogram matching splits into work that depends only on the source values (their range, the
    cell of every value, the cell counts) and work that depends on the target (the table of the
    map at the cell centres, one look-up per value). A base texture's subbands are matched to a
    different target for every view, so the source half is done once per light. Both halves are
    :func:`processing.texture.statistics._match_binned`'s own functions, so the result is
    bit-identical; small rows are sorted once (``_SortedRows``, exact quantiles, as ``_match_rows``
    does).
    """

    def __init__(self, x: np.ndarray) -> None:
        self.x = x  # (R, n) float32, read-only
        r, n = x.shape
        self.sorted = st._SortedRows(x) if n <= st.EXACT_MATCH_MAX else None
        self.rows: list[Any] = []
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # row(): the last whole match
        if self.sorted is None:
            cells = st._cells_for(n)
            self.rows = [st._bin_row(np.ascontiguousarray(x[row]), cells) for row in range(r)]

    def row(self, row: int, targets: np.ndarray) -> np.ndarray:
        """Row ``row`` of :meth:`match` (``targets`` (R, Q)): (n,) float32, matched alone when
        the rows are binned (the whole match, once per ``targets``, when they are sorted)."""
        if self.sorted is not None:
            if self._last is None or self._last[0] is not targets:
                self._last = (targets, self.match(targets))
            return self._last[1][row]
        t = np.asarray(targets[row], dtype=np.float64)
        return st._apply_binned(self.rows[row], self.x[row : row + 1], t)

    def match(self, targets: np.ndarray) -> np.ndarray:
        """``_match_rows(self.x, targets)`` for targets (R, Q)."""
        targets = np.asarray(targets, dtype=np.float64)
        if self.sorted is not None:
            return self.sorted.match(targets)
        out = np.empty(self.x.shape, dtype=np.float32)
        for row, binned in enumerate(self.rows):
            out[row] = st._apply_binned(binned, self.x[row : row + 1], targets[row])
        return out


def _matched_row(m: _RowMatcher, row: int, targets: np.ndarray, shape: tuple[int, ...]) -> Any:
    return m.row(row, targets).reshape(shape)


def _matched_band(
    matchers: list[_RowMatcher], targets: list[np.ndarray], shapes: list[Any], i: int, b: int
) -> Any:
    return matchers[i].row(b, targets[i]).reshape(shapes[i][-2:])


class SliceEngine:
    """Computes slices of one measured set, reusing each light's base decomposition.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices (top-view images needed).
    cache_lights : int
        Lights whose base decomposition and matching plans are kept (about 60 MB each at 512²;
        the executors hand out pairs light-major, so two suffice).
    """

    def __init__(self, measured: Any, cache_lights: int = 2) -> None:
        self.rec = reconstruct.Reconstructor(measured)
        self.size = self.rec.size
        self._cache: OrderedDict[Any, Any] = OrderedDict()
        self._cache_lights = max(1, int(cache_lights))
        self.decompositions = 0  # how many base textures were decomposed (for tests, reports)

    def _decomposed(self, light: Direction, basis: np.ndarray, method: str) -> Any:
        # the base texture depends on the light and the method, not on the view
        key = (light, method, basis.tobytes())
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        k = st.ORIENTATIONS
        pyr = pyramid.SteerablePyramid((self.size, self.size), k)
        base = st._check_image(self.rec.base_texture(light, method), "base")
        channels = st._to_channels(base, basis)
        per_channel = []
        for ch in range(3):
            hi, levels, lo = pyr.decompose_stacked(channels[ch])
            per_channel.append(
                (
                    _RowMatcher(hi.reshape(1, -1)),
                    [_RowMatcher(lv.reshape(k, -1)) for lv in levels],
                    _RowMatcher(lo.reshape(1, -1)),
                    (hi.shape, [lv.shape for lv in levels], lo.shape),
                )
            )
        entry = (pyr, per_channel, channels.dtype, channels.shape)
        self.decompositions += 1
        self._cache[key] = entry
        while len(self._cache) > self._cache_lights:
            self._cache.popitem(last=False)
        return entry

    def slice(self, light: Direction, view: Direction, method: str = "ours") -> np.ndarray:
        """The slice at (light, view): (S, S, 3) float32, equal to ``Reconstructor.slice``."""
        light = (float(light[0]), float(light[1]))
        view = (float(view[0]), float(view[1]))
        if method not in reconstruct.STATISTICAL_METHODS:
            return self.rec.slice(light, view, method)
        stats = self.rec.target_stats(light, view, method)  # blended once per target
        pyr, per_channel, dtype, shape = self._decomposed(light, stats.basis, method)
        k = st.ORIENTATIONS
        targets = stats.bands
        channels = np.empty(shape, dtype=dtype)
        # the arithmetic of processing.texture.statistics.transfer (iterations=1), minus the
        # decompose; each band is matched just before the collapse transforms it (still in the
        # cache)
        for ch in range(3):
            hi_m, lv_m, lo_m, (hi_s, lv_s, lo_s) = per_channel[ch]
            level_targets = [targets[1 + i * k : 1 + (i + 1) * k, ch] for i in range(len(lv_m))]
            channels[ch] = pyr.collapse_on_demand(
                partial(_matched_row, hi_m, 0, targets[0, ch : ch + 1], hi_s[-2:]),
                partial(_matched_band, lv_m, level_targets, lv_s),
                lo_m.match(targets[-1, ch : ch + 1]).reshape(lo_s[-2:]),
            )
        channels = st._match_rows(channels.reshape(3, -1), stats.pixel).reshape(channels.shape)
        out = st._from_channels(channels, stats.basis)
        if method == "ours":
            out = self.rec.displaced(out, view, stats)
        return np.maximum(np.asarray(out, dtype=np.float32), 0.0)

    def encoded(self, light: Direction, view: Direction, method: str = "ours") -> bytes:
        """The slice as the bytes of its EXR file (deterministic: no timestamps)."""
        return encode_exr(self.slice(light, view, method))
