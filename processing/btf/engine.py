"""The reconstruction engine: slices of one measured set, each light's base decomposed once.

Every output slice is a pure function of the measured set and its (light, view) pair. The base
texture and its steerable-pyramid decomposition depend only on the light, so the engine keeps the
last few lights' decompositions and their histogram-matching plans
(:class:`processing.texture.matching.RowMatcher`); the executors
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
from processing.formats.btf_io import encode_slice
from processing.texture import pyramid
from processing.texture.channels import check_image, from_channels, to_channels
from processing.texture.matching import RowMatcher, match_rows
from processing.texture.statistics import ORIENTATIONS

Direction = tuple[float, float]


def _matched_row(m: RowMatcher, row: int, targets: np.ndarray, shape: tuple[int, ...]) -> Any:
    return m.row(row, targets).reshape(shape)


def _matched_band(
    matchers: list[RowMatcher], targets: list[np.ndarray], shapes: list[Any], i: int, b: int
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
    parallax : bool, optional
        Whether ``ours`` displaces the base texture by the view's parallax (as
        :class:`~processing.btf.reconstruct.Reconstructor`; default: as the measured set says).
    fits : dict, optional
        What a reconstructor of the same set fitted
        (:meth:`~processing.btf.reconstruct.Reconstructor.fitted_state`, e.g. loaded by
        :func:`processing.btf.fitted.load_fits`): taken instead of fitted again.
    """

    def __init__(
        self,
        measured: Any,
        cache_lights: int = 2,
        *,
        parallax: bool | None = None,
        fits: dict[str, Any] | None = None,
    ) -> None:
        self.rec = reconstruct.Reconstructor(measured, parallax=parallax)
        if fits is not None:
            self.rec.adopt_fits(fits)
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
        k = ORIENTATIONS
        pyr = pyramid.SteerablePyramid((self.size, self.size), k)
        base = check_image(self.rec.base_texture(light, method), "base")
        channels = to_channels(base, basis)
        per_channel = []
        for ch in range(3):
            hi, levels, lo = pyr.decompose_stacked(channels[ch])
            per_channel.append(
                (
                    RowMatcher(hi.reshape(1, -1)),
                    [RowMatcher(lv.reshape(k, -1)) for lv in levels],
                    RowMatcher(lo.reshape(1, -1)),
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
        if method not in reconstruct.STATISTICAL_METHODS or (
            method == "ours" and self.rec.blends_views
        ):
            # no base shared by a light's views: the views' own blend is transferred onto
            return self.rec.slice(light, view, method)
        stats = self.rec.target_stats(light, view, method)  # blended once per target
        pyr, per_channel, dtype, shape = self._decomposed(light, stats.basis, method)
        k = ORIENTATIONS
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
        channels = match_rows(channels.reshape(3, -1), stats.pixel).reshape(channels.shape)
        out = from_channels(channels, stats.basis)
        if method == "ours":
            out = self.rec.displaced(out, view, stats)
        return np.maximum(np.asarray(out, dtype=np.float32), 0.0)

    def encoded(
        self, light: Direction, view: Direction, method: str = "ours", fmt: str = "exr"
    ) -> bytes:
        """The slice as the bytes of its file in BTF format ``fmt`` (deterministic: no
        timestamps; :func:`processing.formats.btf_io.encode_slice`)."""
        return encode_slice(self.slice(light, view, method), fmt)
