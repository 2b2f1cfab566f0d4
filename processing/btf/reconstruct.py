"""Reconstruction of BTF slices from measured statistics (Section 3.2 of the paper).

The slice at (ω_i, ω_v) is built in three steps:

1. the **base texture**: the top view's slices blended with the light weights of ω_i
   (:class:`~processing.btf.interpolation.LightInterpolator` over the top view's lights);
2. the **target statistics**: the measured slices' statistics blended with the two-level weights of
   (ω_i, ω_v) (:class:`~processing.btf.interpolation.TwoLevelInterpolator`), negative weights
   allowed;
3. :func:`processing.texture.statistics.transfer` of the target statistics onto the base texture.

That is the method ``paper``. The method ``ours`` extrapolates the view weights of step 2 past
the outermost ring of views in the squared stereographic radius of the view (the paper: in θ),
takes them along each ring from a periodic cubic spline in φ (the paper: linear) and
triangulates each view's lights in the stereographic plane (the paper: on the unit disk), and
adds to step 2 a smooth per-view model of the statistics against light direction
(:mod:`processing.btf.tone`), fitted robustly to the measured slices, which corrects the
blended inverse CDFs' tone at every target: between sparse lights (where the reflectance is not
affine on the disk) and past the measured lights' hull (where the paper projects the target onto
the hull's edge, the model extrapolates); past the outermost ring of views it gives the pixels the
contrast that the camera pixel's wider footprint there leaves, where the set records its camera's
footprint (:mod:`processing.btf.footprint`). And it reproduces how each view sees the material (on
unless ``parallax=False``). Where the set holds every view's images, its base texture is blended
from the views around the target view, each view's images at the target light corrected by that
view's per-pixel form of the model (:meth:`Reconstructor.view_image`): parallax, masking and a
pile's side come from the views' own images; the target statistics are transferred onto the blend.
Where it holds only the top view's images (a stats BTF), the base is the top view's blend corrected
by its per-pixel model and transferred, and a height field recovered from the top view's slices by
photometric stereo displaces it for the target view (:mod:`processing.btf.parallax`; occlusion
included; bicubic resampling, with remap tables computed once per view), whose finest band and
pixel histograms are then matched again; that transfer, of the undisplaced base, keeps a light's
decomposition shared by every view (the engine's reuse).

Every output slice is a pure function of the measured set and its (ω_i, ω_v), so a whole BTF can be
computed in any order, by any number of worker processes, and still come out byte-identical:
:class:`processing.btf.engine.SliceEngine` computes them reusing each light's base decomposition,
and the resumable job of :mod:`processing.jobs.btf_job` writes whole BTFs with it.

Baselines, for the comparisons of Figs. 8, 11 and 12 of the paper:

* ``top_view``: the base texture alone;
* ``brdf_modulated``: the top view's texture under its most zenithal light, scaled per channel so
  that its mean is the interpolated average BRDF (the two-level blend of the slices' ``mean_rgb``);
* ``direct_interp``: the neighbouring slices' images blended with the same two-level weights
  (meaningful only where the views are registered, as in validation).

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 3.2, 4.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from processing.btf.footprint import (
    FOOTPRINT_META_KEY,
    footprint_contrast,
    footprint_of,
    footprint_texels,
    with_footprint,
)
from processing.btf.interpolation import LightInterpolator, TwoLevelInterpolator
from processing.btf.measured import MeasuredSet, MeasuredSlice, top_view_id
from processing.btf.parallax import apply_tables, height_field, relief_scale, remap_tables
from processing.btf.tone import ImageToneModel, ToneModel
from processing.core.directions import direction_set
from processing.core.errors import InputError
from processing.texture.channels import from_channels, to_channels
from processing.texture.matching import match_rows
from processing.texture.pyramid import SteerablePyramid
from processing.texture.statistics import (
    ORIENTATIONS,
    BlendSource,
    SliceStats,
    analyze,
    blend,
    decompose_channels,
    transfer,
    transfer_blend,
)

METHODS: tuple[str, ...] = ("ours", "paper", "top_view", "brdf_modulated", "direct_interp")
"""The reconstruction methods: ours, the paper's as published, and three baselines."""

STATISTICAL_METHODS: tuple[str, ...] = ("ours", "paper")
"""The methods that transfer blended statistics onto a base texture."""

Direction = tuple[float, float]

SCALE_LIGHTS = 3
"""Lights per oblique view whose images calibrate the relief's height (the most zenithal)."""

SCALE_SIZE = 64
"""The relief's height is calibrated at most at this size (px)."""

SCALE_MIN_VIEW_DEG = 30.0
"""Views from this elevation on show enough parallax to calibrate the relief's height."""

TABLES_BUDGET_BYTES = 256 << 20
"""Memory for the per-view remap tables of parallax (6 bytes a texel a view: 81 views of 512²
take 127 MB)."""

STATS_MEMO = 8
"""Targets whose statistics a :class:`Reconstructor` keeps."""

VIEW_SHARES_BYTES = 48 << 20
"""Memory for the views' shares of ours's target statistics (:meth:`Reconstructor._view_share`,
95 KB each at 512², 43 KB at 32 px): a job's worker going light by light needs a light's 13,
validate going view by view every light's of a view's neighbours (at 32 px all 81 × 13 fit)."""

PARTS_BUDGET_BYTES = 320 << 20
"""Memory for the pyramids of the views' own images that ``ours`` blends (a light's 13 views of
512² take 260 MB)."""

OURS_PAST_RIM = "stereographic"
"""How ``ours``'s view weights extrapolate past the outermost ring of views (the paper: θ)."""

OURS_ALONG_RING = "spline"
"""How ``ours``'s target statistics interpolate along a ring of views
(:data:`processing.btf.interpolation.ALONG_RING`; the paper: linearly in φ)."""

OURS_LIGHT_PLANE = "stereographic"
"""Where ``ours``'s target statistics triangulate each view's lights
(:data:`processing.btf.interpolation.LIGHT_PLANES`; the paper: the unit disk)."""

PARALLAX_META_KEY = "parallax"
"""The measured set's ``meta`` key that turns parallax off (``False``) for every engine built on
it: the worker processes of a job, the GPU engine (see :func:`with_parallax`)."""


def with_parallax(measured: MeasuredSet, parallax: bool) -> MeasuredSet:
    """``measured`` whose engines reproduce parallax or not (``meta["parallax"]``).

    The setting travels with the measured set to wherever its slices are computed (the job's
    workers load the set from its file), and it is part of the set's file, hence of the job's
    identity. On (the default), the key is left out, so the file is what it was without it.
    """
    meta = {k: v for k, v in measured.meta.items() if k != PARALLAX_META_KEY}
    if not parallax:
        meta[PARALLAX_META_KEY] = False
    if meta == measured.meta:
        return measured
    return dataclasses.replace(measured, meta=meta)  # a StatsBtf stays one


def parallax_of(measured: MeasuredSet) -> bool:
    """Whether reconstructions of ``measured`` reproduce parallax (see :func:`with_parallax`)."""
    return measured.meta.get(PARALLAX_META_KEY, True) is not False


RELIEF_SCALE_META_KEY = "relief_scale"
"""The measured set's ``meta`` key holding the relief's height calibration (the factor of
:func:`processing.btf.parallax.relief_scale`; see :func:`with_relief_scale`)."""

MAX_RELIEF_SCALE = 16.0
"""The largest calibration a measured set may carry (the calibration's own grid ends at 4)."""


def relief_scale_slices(measured: MeasuredSet) -> list[int]:
    """Indices (into ``measured.slices``) of the oblique slices whose images calibrate the
    relief's height: each view from ``SCALE_MIN_VIEW_DEG`` on (in the set's order), its
    ``SCALE_LIGHTS`` most zenithal lights (the fewest shadows)."""
    dirs = measured.view_directions()
    top = top_view_id(dirs)
    out: list[int] = []
    by_view: dict[str, list[int]] = {}
    for i, s in enumerate(measured.slices):
        by_view.setdefault(s.view_id, []).append(i)
    for view_id, idx in by_view.items():
        if view_id == top or dirs[view_id][0] < SCALE_MIN_VIEW_DEG:
            continue
        out.extend(sorted(idx, key=lambda i: measured.slices[i].theta_i)[:SCALE_LIGHTS])
    return out


def with_relief_scale(
    measured: MeasuredSet, read_image: Callable[[int], np.ndarray] | None = None
) -> MeasuredSet:
    """``measured`` with its relief's height calibration in ``meta["relief_scale"]``.

    The calibration compares the top view's base textures with a few oblique views' images
    (:func:`relief_scale_slices`). Computed once where those images are at hand (the process's
    statistics stage, a stats BTF written from a full set) and carried in the set, every engine
    built on the set uses it, also where those images are not loaded (a reconstruction reads
    the top view's only) or not kept (a stats BTF): so every face gives the same slices.

    Parameters
    ----------
    measured : MeasuredSet
        The measured set; the top view's slices must carry images.
    read_image : callable, optional
        ``read_image(i)``: the image of slice ``i`` where the set holds none (the pipeline
        reads them from ``derived/slices/``). Without it, slices without images are left out
        of the calibration.

    Returns
    -------
    MeasuredSet
        ``measured`` itself when it already carries the calibration, else a copy with it.
    """
    if RELIEF_SCALE_META_KEY in measured.meta:
        return measured
    slices = list(measured.slices)
    if read_image is not None:
        for i in relief_scale_slices(measured):
            if slices[i].image is None:
                slices[i] = dataclasses.replace(slices[i], image=read_image(i))
    rec = Reconstructor(MeasuredSet(slices, measured.size, dict(measured.meta)), parallax=True)
    _ = rec.height  # computes the calibration
    meta = {**measured.meta, RELIEF_SCALE_META_KEY: float(rec.height_scale)}
    return dataclasses.replace(measured, meta=meta)  # a StatsBtf stays one


def _stored_relief_scale(measured: MeasuredSet) -> float | None:
    """The calibration the set carries (None: none), checked."""
    value = measured.meta.get(RELIEF_SCALE_META_KEY)
    if value is None:
        return None
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not (0.0 <= float(value) <= MAX_RELIEF_SCALE):
        raise InputError(
            f"the measured set's {RELIEF_SCALE_META_KEY!r} must be a number in "
            f"0..{MAX_RELIEF_SCALE:g}, got {value!r}"
        )
    return float(value)


def resize_image(image: np.ndarray, size: int) -> np.ndarray:
    """Resample an (H, W, 3) texture to (size, size, 3) float32 (area averaging when shrinking)."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"a slice image must be (H, W, 3), got {image.shape}")
    if image.shape[:2] == (size, size):
        return image
    shrink = size < min(image.shape[:2])
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (size, size), interpolation=interp).astype(np.float32, copy=False)


def resize_measured(measured: MeasuredSet, size: int) -> MeasuredSet:
    """The measured set at another texture size: images resampled, statistics recomputed.

    Raises
    ------
    InputError
        When the set holds no images to resample.
    """
    if size == measured.size:
        return measured
    if any(s.image is None for s in measured.slices):
        raise InputError(
            f"the measured slices are {measured.size} px and hold no images, so they cannot be "
            f"resampled to {size} px; reconstruct at --size {measured.size}"
        )
    out = []
    for s in measured.slices:
        assert s.image is not None
        img = resize_image(s.image, size)
        out.append(
            MeasuredSlice(
                s.theta_i, s.phi_i, s.theta_v, s.phi_v, analyze(img), img, s.view_id, s.shot_id
            )
        )
    meta = dict(measured.meta)
    if FOOTPRINT_META_KEY in meta:
        # a camera pixel covers the same board, so that many texels times the new size's scale
        meta = with_footprint(meta, footprint_of(meta) * size / measured.size)
    return MeasuredSet(out, size, meta)


def _weighted_stats(
    parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], weights: Sequence[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sum_k weights[k] parts[k]`` of (pixel, bands, mean colour) triples: the inverse CDFs
    in float32 products (their own precision, as :func:`~processing.texture.statistics.blend`
    forms them), the means in float64; not re-sorted."""
    w32 = np.asarray(weights, dtype=np.float32)
    pixel = w32 @ np.stack([p for p, _, _ in parts]).reshape(len(parts), -1)
    bands = w32 @ np.stack([b for _, b, _ in parts]).reshape(len(parts), -1)
    mean = np.asarray(weights, dtype=np.float64) @ np.stack([m for _, _, m in parts])
    return pixel.reshape(parts[0][0].shape), bands.reshape(parts[0][1].shape), mean


@dataclass(frozen=True)
class _ViewGroup:
    view_id: str
    direction: Direction
    slices: list[MeasuredSlice]


class Reconstructor:
    """Reconstructs slices of one measured set; builds the interpolators once.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices; images are needed for the top view (base textures) and, for
        ``direct_interp``, for every view.
    ring_gap_deg : float
        Passed to :class:`~processing.btf.interpolation.ViewInterpolator`.
    parallax : bool, optional
        Whether ``ours`` reproduces how each view sees the material: its base blended from the
        views' own images where the set holds them (:meth:`views_slice`), else the top view's
        displaced by the relief recovered from it (default: as the measured set says,
        :func:`parallax_of`; on unless turned off).
    """

    def __init__(
        self, measured: MeasuredSet, ring_gap_deg: float = 7.5, parallax: bool | None = None
    ) -> None:
        self.measured = measured
        self.parallax = parallax_of(measured) if parallax is None else bool(parallax)
        self.size = measured.size
        # texels a camera pixel covers seen square on, as the set records it (or assumed)
        self.footprint = footprint_of(measured.meta)
        dirs = measured.view_directions()
        self.groups = [_ViewGroup(v, dirs[v], sl) for v, sl in measured.views().items()]
        self.two_level = TwoLevelInterpolator(
            [g.direction for g in self.groups],
            [[s.light for s in g.slices] for g in self.groups],
            ring_gap_deg,
        )
        # ours's target statistics: the same views and lights, each view's lights triangulated
        # in the tone model's plane (its base keeps two_level's light weights)
        self.stats_weights = TwoLevelInterpolator(
            [g.direction for g in self.groups],
            [[s.light for s in g.slices] for g in self.groups],
            ring_gap_deg,
            light_plane=OURS_LIGHT_PLANE,
        )
        top_id = measured.top_view_id()
        self.top = next(g for g in self.groups if g.view_id == top_id)
        missing = [s.light for s in self.top.slices if s.image is None]
        if missing:
            raise InputError(
                f"the top view {top_id!r} has slices without images (lights {missing[:3]}...); "
                "base textures need them"
            )
        self.top_lights = LightInterpolator([s.light for s in self.top.slices])
        k = int(np.argmin([s.theta_i for s in self.top.slices]))
        self.top_light_slice = self.top.slices[k]
        self._tone: ToneModel | None = None
        self._image_tone: ImageToneModel | None = None
        # every view's own images, where the set holds them: ours's base is blended from the
        # views around the target (each view's per-pixel model fitted on first use)
        self.blends_views = self.parallax and all(s.image is not None for s in measured.slices)
        self._view_tone: dict[int, ImageToneModel | None] = {}
        self._height: np.ndarray | None = None
        self._height_done = False
        self.height_scale = 1.0  # the relief's calibration from the views' parallax
        # per view, where the relief moves each texel (the tables of parallax.remap_tables): the
        # same for every light of the view. Lights come in turn with all their views (the
        # executors' order), so the views are kept until the budget is spent and then computed
        # afresh, never evicted (evicting in a cycle would keep none that is used again)
        self._tables: dict[Direction, Any] = {}
        self._tables_bytes = 0
        self.tables_budget_bytes = TABLES_BUDGET_BYTES
        # the pyramids of the views' own images at the lights last asked for (views_slice),
        # the oldest dropped beyond PARTS_BUDGET_BYTES: a light's views at 512² (260 MB) as a
        # job's worker goes light by light, every light's at validate's sizes, which go view by
        # view
        self._parts: OrderedDict[tuple[tuple[Direction, bytes, int], int], BlendSource] = (
            OrderedDict()
        )
        self._parts_bytes = 0
        self.parts_budget_bytes = PARTS_BUDGET_BYTES
        self.view_decompositions = 0  # how many views' images were decomposed (tests, reports)
        # the last targets' statistics: a slice and its distances (validate) ask twice
        self._stats_memo: OrderedDict[tuple[Direction, Direction, str], SliceStats] = OrderedDict()
        # per (light, view index), that view's part of ours's target statistics (_view_share)
        self._shares: OrderedDict[
            tuple[Direction, int], tuple[np.ndarray, np.ndarray, np.ndarray]
        ] = OrderedDict()
        self._shares_bytes = 0

    @property
    def tone(self) -> ToneModel:
        """The per-view models of the statistics against light direction (fitted on first use)."""
        if self._tone is None:
            self._tone = ToneModel(
                [[s.light for s in g.slices] for g in self.groups],
                [[s.stats for s in g.slices] for g in self.groups],
            )
        return self._tone

    # ------------------------------------------------------------------ pieces

    def weights(self, light: Direction, view: Direction) -> list[tuple[MeasuredSlice, float]]:
        """The two-level weights of (light, view) as (slice, weight) pairs summing to 1."""
        return [
            (self.groups[v].slices[li], w)
            for v, li, w in self.two_level.weights(light, view)
            if w != 0.0
        ]

    @property
    def image_tone(self) -> ImageToneModel:
        """The top view's per-pixel model against light direction (fitted on first use)."""
        if self._image_tone is None:
            self._image_tone = ImageToneModel(
                np.array([s.light for s in self.top.slices]),
                [np.asarray(s.image) for s in self.top.slices],
            )
        return self._image_tone

    @property
    def height(self) -> np.ndarray | None:
        """The relief (S, S) in texels from the top view's slices, or None (parallax off, or
        too few lights for photometric stereo)."""
        if not self.parallax:
            return None
        if not self._height_done:
            h = height_field(
                [np.asarray(s.image) for s in self.top.slices],
                np.array([s.light for s in self.top.slices]),
            )
            if h is not None:
                stored = _stored_relief_scale(self.measured)
                self.height_scale = self._relief_scale(h) if stored is None else stored
                # no parallax matches the views best: leave the texture as it is
                h = (h * np.float32(self.height_scale)).astype(np.float32)
                if self.height_scale == 0.0:
                    h = None
            self._height = h
            self._height_done = True
        return self._height

    def _relief_scale(self, h: np.ndarray) -> float:
        """:func:`~processing.btf.parallax.relief_scale` over the oblique views' measured
        images: each view's ``SCALE_LIGHTS`` most zenithal lights (the fewest shadows), against
        the base texture of the same light (the top view's own slice where it measured it),
        at most ``SCALE_SIZE`` px (heights in texels scale with the size)."""
        pairs = []
        size = min(self.size, SCALE_SIZE)
        f = size / self.size
        dirs = self.measured.view_directions()
        for i in relief_scale_slices(self.measured):
            sl = self.measured.slices[i]
            if sl.image is None:
                continue
            top = resize_image(self.base_texture(sl.light, "ours"), size)
            pairs.append((top, resize_image(np.asarray(sl.image), size), dirs[sl.view_id]))
        if not pairs:
            return 1.0
        small = cv2.resize(h, (size, size), interpolation=cv2.INTER_AREA) * np.float32(f)
        return relief_scale(small, pairs)

    def remap_tables(self, view: Direction) -> Any:
        """The remap tables of ``view`` over the relief (:func:`processing.btf.parallax.
        remap_tables`), or None where there is nothing to displace (kept per view)."""
        view = (float(view[0]), float(view[1]))
        if view in self._tables:
            return self._tables[view]
        h = self.height
        tables = None if h is None else remap_tables(h, view)
        self._keep_tables(view, tables)
        return tables

    def _keep_tables(self, view: Direction, tables: Any) -> None:
        size = 0 if tables is None else sum(t.nbytes for t in tables)
        if self._tables_bytes + size <= self.tables_budget_bytes:
            self._tables[view] = tables
            self._tables_bytes += size

    # ------------------------------------------------------------------ fitted once

    FITTED = (
        "_tone",
        "_image_tone",
        "_view_tone",
        "_height",
        "_height_done",
        "height_scale",
        "_tables",
    )
    """The attributes that hold what is fitted to the measured set (on first use, or by
    :meth:`fit`): what :meth:`fitted_state` gives and :meth:`adopt_fits` takes. A model fitted
    lazily to the whole set belongs here, so that a job fits it once for all its workers."""

    def fit(self, views: Sequence[Direction] = (), threads: int = 1) -> None:
        """Fit now what the slices will need: the tone models, the base texture's model, and
        either every view's per-pixel model (where ours blends the views' own images,
        :attr:`blends_views`) or the relief and the remap tables of ``views`` (as many as the
        tables' budget keeps).

        ``threads`` > 1 fits them side by side in threads (the models are independent); each is
        the same arithmetic as on first use, so the slices are the same. Measured at 512², the
        threads hardly overlap (29.5 s of wall for 30.1 CPU-s with two): the interpreter lock
        is held through much of the fits.
        """
        if self.blends_views:
            # ours blends the views' own images: each view's per-pixel model, and no relief
            others = [v for v in range(len(self.groups)) if self.groups[v] is not self.top]
            if threads <= 1:
                _ = self.tone, self.image_tone, [self.view_tone(v) for v in others]
                return
            with ThreadPoolExecutor(threads, thread_name_prefix="btfcap-fit") as pool:
                tone = pool.submit(lambda: self.tone)
                image_tone = pool.submit(lambda: self.image_tone)
                fits = list(pool.map(self._fit_view_tone, others))
                tone.result(), image_tone.result()
            self._view_tone.update(zip(others, fits, strict=True))
            return
        if threads <= 1:
            _ = self.tone, self.image_tone, self.height
            for view in views:
                self.remap_tables(view)
            return
        with ThreadPoolExecutor(threads, thread_name_prefix="btfcap-fit") as pool:
            tone = pool.submit(lambda: self.tone)
            # the relief's calibration reads base textures, hence the per-pixel model first
            h = pool.submit(lambda: (self.image_tone, self.height)[1]).result()
            if h is not None:
                per_view = self.size * self.size * 6  # the tables' bytes (CV_16SC2 + index)
                room = max(0, self.tables_budget_bytes - self._tables_bytes) // per_view
                wanted = ((float(v[0]), float(v[1])) for v in views)
                todo = [v for v in dict.fromkeys(wanted) if v not in self._tables][:room]
                for view, tables in zip(
                    todo, pool.map(lambda v: remap_tables(h, v), todo), strict=True
                ):
                    self._keep_tables(view, tables)
            tone.result()

    def fitted_state(self) -> dict[str, Any]:
        """What is fitted so far (:data:`FITTED`), for :func:`processing.btf.fitted.save_fits`."""
        return {name: getattr(self, name) for name in self.FITTED}

    def adopt_fits(self, state: dict[str, Any]) -> None:
        """Take the fits of :meth:`fitted_state` of a reconstructor of the same measured set
        (loaded by :func:`processing.btf.fitted.load_fits`) instead of fitting them."""
        unknown = set(state) - set(self.FITTED)
        if unknown:
            raise ValueError(f"not fitted state: {sorted(unknown)}")
        for name, value in state.items():
            setattr(self, name, value)
        self._tables = dict(self._tables)
        self._tables_bytes = sum(
            sum(t.nbytes for t in tables) for tables in self._tables.values() if tables is not None
        )

    def view_tone(self, v: int) -> ImageToneModel | None:
        """The per-pixel model of view ``v`` (an index into ``groups``) against light direction
        (fitted on first use; the top view's is :attr:`image_tone`)."""
        g = self.groups[v]
        if g is self.top:
            return self.image_tone
        if v not in self._view_tone:
            self._view_tone[v] = self._fit_view_tone(v)
        return self._view_tone[v]

    def _fit_view_tone(self, v: int) -> ImageToneModel:
        slices = self.groups[v].slices
        return ImageToneModel(
            np.array([s.light for s in slices]), [np.asarray(s.image) for s in slices]
        )

    def view_image(self, v: int, light: Direction) -> np.ndarray:
        """View ``v``'s own image at ``light`` (``v`` an index into ``groups``): (S, S, 3)
        float32, what ``ours`` blends across views where the set holds every view's images.

        The view's measured images blended with its light weights of ``light``, corrected by
        the view's per-pixel model (:class:`processing.btf.tone.ImageToneModel`) as the top
        view's base is. Each view's rectified images are registered on the board's plane and
        show the relief as that view sees it (parallax, masking, a pile's or a rib's side, a
        fibre's highlight), which the top view's image, displaced by a height field,
        reproduces only in part.
        """
        idx, weights = self.two_level.lights[v].weights(*light)
        slices = self.groups[v].slices
        out = _weighted_sum([slices[i].image for i in idx], weights)
        model = self.view_tone(v)
        corr = None if model is None else model.correction(light, idx, weights)
        if corr is not None:
            out += corr
        return out

    def _view_parts(self, light: Direction, v: int, stats: SliceStats) -> BlendSource:
        # a light's views' pyramids, kept while the light's target views come (the executors
        # hand out the pairs light-major): each decomposed once per light, not once per view
        key = ((light, stats.basis.tobytes(), stats.n_quantiles), v)
        parts = self._parts.get(key)
        if parts is not None:
            self._parts.move_to_end(key)
            return parts
        parts = decompose_channels(self.view_image(v, light), stats.basis, stats.n_quantiles)
        self.view_decompositions += 1
        self._parts[key] = parts
        self._parts_bytes += parts.nbytes
        while self._parts_bytes > self.parts_budget_bytes and len(self._parts) > 1:
            _, old = self._parts.popitem(last=False)
            self._parts_bytes -= old.nbytes
        return parts

    def views_slice(self, light: Direction, view: Direction, stats: SliceStats) -> np.ndarray:
        """``ours`` where the set holds every view's images: the target statistics ``stats``
        transferred onto the blend of the views around ``view`` (:meth:`view_image`), weighted
        as the statistics are (barycentric over the views' triangulation, extrapolated past
        the outer ring in tan²(θ/2)).

        The blend is made in the pyramid domain (:func:`processing.texture.statistics.
        transfer_blend`): each view's image at ``light`` is decomposed once and serves every
        target view of the light. (S, S, 3) float32.
        """
        keep = self.base_view_weights(view)
        parts = [self._view_parts(light, v, stats) for v, _ in keep]
        return transfer_blend(parts, [w for _, w in keep], stats)

    def base_view_weights(self, view: Direction) -> list[tuple[int, float]]:
        """The views ``ours``'s base blends for ``view`` where the set holds every view's
        images, as (index into ``groups``, weight) pairs, the zero weights left out: barycentric
        over the views' triangulation, extrapolated past the outer ring in tan²(θ/2)."""
        vidx, vw = self.two_level.view.weights(*view, past_rim=OURS_PAST_RIM)
        return [(v, w) for v, w in zip(vidx.tolist(), vw.tolist(), strict=True) if w != 0.0]

    def displaced(self, image: np.ndarray, view: Direction, stats: SliceStats) -> np.ndarray:
        """``ours``'s last step: ``image`` displaced for ``view`` by the relief, its high-pass
        band and pixel histograms given those of ``stats`` again (unchanged where there is
        nothing to displace).

        The resampling (bicubic) blurs the finest band, the pyramid's high-pass residual, most;
        the coarser bands lie well below their sampling rate. Against bilinear resampling
        followed by a whole second transfer (``btfcap validate``, 32 px, knit and carpet, 13,
        20 and all lights): RMSE and SSIM as close or closer, pixel W1 the same, subband W1
        within 2 %, at a third of the cost; with the pixels matched alone, the carpet's subband
        W1 with all lights was 6 % further, beyond the paper's.
        """
        tables = self.remap_tables(view)
        if tables is None:
            return image
        # resampling is linear: the decorrelated channels are resampled instead of the RGB
        # image, one plane at a time (OpenCV's bicubic remap of a plane, a third faster than
        # of three interleaved values)
        channels = to_channels(image, stats.basis)
        for plane in channels:
            plane[:] = apply_tables(plane, tables, cv2.INTER_CUBIC)
        pyr = SteerablePyramid(stats.shape, ORIENTATIONS)
        hi = pyr.highpass(channels)
        # the high-pass band is peaked (most texels near zero): its histogram's cells are
        # refined at the peak rather than the band sorted
        matched = match_rows(hi.reshape(3, -1), stats.bands[0], refine=True).reshape(hi.shape)
        channels += pyr.highpass(matched - hi)
        flat = match_rows(channels.reshape(3, -1), stats.pixel, refine=True)
        channels = flat.reshape(channels.shape)
        return from_channels(channels, stats.basis)

    def base_texture(self, light: Direction, method: str = "ours") -> np.ndarray:
        """The base texture at ``light``: (S, S, 3) float32.

        ``paper`` (and the baselines): the top view's slices blended with the light weights of
        ``light``. ``ours``: that blend corrected by the top view's per-pixel model
        (:class:`processing.btf.tone.ImageToneModel`), kept non-negative.
        """
        idx, w = self.top_lights.weights(*light)
        out = _weighted_sum([self.top.slices[i].image for i in idx], w)
        if method != "ours":
            return out
        corr = self.image_tone.correction(light, idx, w)
        if corr is None:
            return out
        return np.maximum(out + corr, 0.0)

    def target_stats(self, light: Direction, view: Direction, method: str = "ours") -> SliceStats:
        """The target statistics of (light, view).

        ``paper``: the two-level blend of the measured statistics. ``ours``: that blend with
        each view's lights triangulated in the stereographic plane rather than on the disk
        (:data:`OURS_LIGHT_PLANE`), the view weights a periodic cubic spline along each ring
        rather than linear in φ (:data:`OURS_ALONG_RING`) and extrapolated past the outermost
        ring of views in tan²(θ/2) rather than θ (:data:`OURS_PAST_RIM`), plus the tone
        model's correction (:class:`processing.btf.tone.ToneModel`), re-sorted (a monotone
        rearrangement, as :func:`~processing.texture.statistics.blend` does) and, for the
        pixels, kept non-negative; past the outermost ring of views the pixels' contrast is the
        one the camera pixel's wider footprint there leaves, where the set records its
        camera's footprint (:func:`processing.btf.footprint.footprint_contrast`).
        """
        if method not in STATISTICAL_METHODS:
            raise ValueError(f"no target statistics for method {method!r}")
        key = ((float(light[0]), float(light[1])), (float(view[0]), float(view[1])), method)
        hit = self._stats_memo.get(key)
        if hit is None:
            hit = self._stats_memo[key] = self._target_stats(*key)
            while len(self._stats_memo) > STATS_MEMO:
                self._stats_memo.popitem(last=False)
        return hit

    def _view_share(self, light: Direction, v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """View ``v``'s part of ``ours``'s target statistics at ``light``, per unit of its view
        weight: the blend of its slices' inverse CDFs with its light weights plus the tone
        model's correction there (pixel (3, Q) float32, bands (B, 3, Q) float32, mean colour
        (3,) float64; not re-sorted).

        The two-level weights of a target are its view weights times each view's light
        weights, and the light weights depend on the light alone: so the 81 target views of a
        light share these parts, and a target blends three or four of them.
        """
        key = (light, v)
        hit = self._shares.get(key)
        if hit is not None:
            return hit
        lidx, lw = self.stats_weights.lights[v].weights(*light)
        items = [(int(li), float(w)) for li, w in zip(lidx, lw, strict=True) if w != 0.0]
        stats = [self.groups[v].slices[li].stats for li, _ in items]
        pixel, bands, mean = _weighted_stats(
            [(s.pixel, s.bands, s.mean_rgb) for s in stats], [w for _, w in items]
        )
        corr = self.tone.correction(light, [(v, li, w) for li, w in items])
        if corr is not None:
            pixel += corr[0]
            bands += corr[1]
            mean = mean + corr[2]
        hit = self._shares[key] = (pixel, bands, mean)
        self._shares_bytes += pixel.nbytes + bands.nbytes
        while self._shares_bytes > VIEW_SHARES_BYTES:  # the oldest first
            try:
                _, (p, b, _) = self._shares.popitem(last=False)
            except KeyError:  # emptied by another thread meanwhile
                break
            self._shares_bytes -= p.nbytes + b.nbytes
        return hit

    def _target_stats(self, light: Direction, view: Direction, method: str) -> SliceStats:
        if method == "paper":
            raw = self.two_level.weights(light, view)
            ws = [(self.groups[v].slices[li], w) for v, li, w in raw if w != 0.0]
            return blend([s.stats for s, _ in ws], [w for _, w in ws])
        # ours: the views' shares at the light (the blend and the tone model's correction are
        # both linear in the weights), summed with the view weights, re-sorted once (a
        # monotone rearrangement, as blend does) and the pixels kept non-negative
        vidx, vw = self.stats_weights.view.weights(*view, OURS_PAST_RIM, OURS_ALONG_RING)
        shares = [
            (self._view_share(light, int(v)), float(w))
            for v, w in zip(vidx, vw, strict=True)
            if w != 0.0
        ]
        pixel, bands, mean = _weighted_stats([p for p, _ in shares], [w for _, w in shares])
        top = self.groups[0].slices[0].stats
        np.maximum(pixel, 0.0, out=pixel)
        stats = SliceStats(
            pixel=np.sort(pixel, axis=-1),
            bands=np.sort(bands, axis=-1),
            shape=top.shape,
            mean_rgb=mean,
            basis=top.basis,
        )
        # past the outermost ring the camera pixel's footprint outgrows what the extrapolated
        # blend carries: its contrast is the outermost ring's blurred by the difference (where
        # the set records its camera's footprint)
        rim_deg = self.stats_weights.view.rim_theta_deg(view[1])
        if self.footprint > 0.0 and view[0] > rim_deg:
            extra = footprint_texels(view[0], self.footprint)
            extra -= footprint_texels(rim_deg, self.footprint)
            stats = footprint_contrast(stats, extra, view[1])
        return stats

    def average_brdf(self, light: Direction, view: Direction) -> np.ndarray:
        """The interpolated average BRDF (3,): the two-level blend of the slices' mean colours."""
        ws = self.weights(light, view)
        return np.sum([w * np.asarray(s.stats.mean_rgb, dtype=np.float64) for s, w in ws], axis=0)

    # ------------------------------------------------------------------ methods

    def slice(self, light: Direction, view: Direction, method: str = "ours") -> np.ndarray:
        """The reconstructed slice at (light, view), both (θ, φ) degrees: (S, S, 3) float32."""
        light = (float(light[0]), float(light[1]))
        view = (float(view[0]), float(view[1]))
        if method == "ours" and self.blends_views:
            stats = self.target_stats(light, view, method)
            # every band matched: with the high-pass band and the pixels alone, the blend's
            # coarser bands (cross-faded views) left the corduroy's subband W1 with all lights
            # 4 % beyond the paper's
            out = self.views_slice(light, view, stats)
        elif method in STATISTICAL_METHODS:
            stats = self.target_stats(light, view, method)
            out = transfer(self.base_texture(light, method), stats)
            if method == "ours":
                out = self.displaced(out, view, stats)
        elif method == "top_view":
            out = self.base_texture(light, "paper")
        elif method == "brdf_modulated":
            tex = self.top_light_slice.image
            assert tex is not None
            own = np.asarray(tex, dtype=np.float64).reshape(-1, 3).mean(axis=0)
            target = self.average_brdf(light, view)
            scale = np.divide(target, own, out=np.zeros(3), where=own > 0)
            out = tex * scale.astype(np.float32)
        elif method == "direct_interp":
            ws = self.weights(light, view)
            if any(s.image is None for s, _ in ws):
                raise InputError("direct_interp needs the images of every measured slice")
            out = _weighted_sum([s.image for s, _ in ws], np.array([w for _, w in ws]))
        else:
            raise ValueError(f"unknown method {method!r} (known: {', '.join(METHODS)})")
        # BTF values are non-negative; extrapolated (negative) weights can dip below 0
        return np.maximum(np.asarray(out, dtype=np.float32), 0.0)


def _weighted_sum(images: Sequence[np.ndarray | None], weights: np.ndarray) -> np.ndarray:
    acc = np.zeros_like(np.asarray(images[0], dtype=np.float32))
    for img, w in zip(images, np.asarray(weights, dtype=np.float32), strict=True):
        acc += w * np.asarray(img, dtype=np.float32)
    return acc


def reconstruct_slice(
    measured: MeasuredSet,
    light: Direction,
    view: Direction,
    size: int | None = None,
    method: str = "ours",
) -> np.ndarray:
    """Reconstruct one slice.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices (statistics and, for the top view, images).
    light, view : (θ, φ) in degrees
        The target light and view directions, in the board frame.
    size : int, optional
        Output size in pixels (default: the measured size); another size resamples the measured
        images and recomputes their statistics first.
    method : str
        One of :data:`METHODS`.

    Returns
    -------
    float32 array (size, size, 3)
        BTF values (linear reflectance factors).

    Notes
    -----
    Builds the interpolators on every call; for many slices use :class:`Reconstructor`.
    """
    if size is not None:
        measured = resize_measured(measured, int(size))
    return Reconstructor(measured).slice(light, view, method)


def output_pairs(
    lights: str | np.ndarray | Sequence[Direction], views: str | np.ndarray | Sequence[Direction]
) -> list[tuple[Direction, Direction]]:
    """Every (light, view) pair of an output sampling, view-major (the Bonn files' order)."""
    ls = direction_set(lights)  # type: ignore[arg-type]
    vs = direction_set(views)  # type: ignore[arg-type]
    return [((float(lt), float(lp)), (float(vt), float(vp))) for vt, vp in vs for lt, lp in ls]
