"""Validation of reconstruction against a dense ground-truth BTF (Section 4 of the paper).

Keep only the input views' slices of a dense BTF (all of their lights, or N spread over the
hemisphere), build their statistics as a capture would, reconstruct every (light, view) pair of the
ground truth with each method, write each method's BTF, and measure, on the views that were *not*
inputs:

* ``w1_pixel``: the Wasserstein-1 distance between the pixel-value distributions of the
  reconstruction and the ground truth (per channel, averaged), in BTF units;
* ``w1_subband``: the same between the coefficient distributions of every steerable-pyramid
  subband (high-pass and the 4 orientations of every scale, per channel), each band's distance
  relative to the ground truth band's RMS (both summed over the slices), averaged over the bands:
  every scale counts alike, whatever its coefficients' magnitude. The low-pass residual (the
  local mean, which ``w1_pixel`` covers) is left out. ``w1_subband_abs`` is the plain mean of the
  bands' W1 distances, low-pass included, in pyramid coefficient units;
* ``rmse``: the root-mean-square pixel difference: position-aware, so it sees parallax and
  misplaced shadows that W1 does not (meaningful for registered textures, as validation's are);
* ``ssim``: the structural similarity of Wang et al. (2004), per channel, averaged: a Gaussian
  window of σ 1.5 px, constants C1 = (0.01 L)², C2 = (0.03 L)² with L = 1 (the BTF value of a
  white Lambertian), windows wrapped around the edges (slices tile); 1 is identical, higher is
  better;
* ``hf_energy_ratio``: the energy of the top spatial-frequency octave (|f| > 1/4 cycle/pixel,
  mean removed) summed over the slices, relative to the ground truth's; < 1: detail was lost;
* ``detail_retention``: the energy of the finest subbands (high-pass residual and finest
  oriented scale) of the reconstruction, relative to the energy that the blended target
  statistics give those bands (both summed over slices): ours's own target for ``ours``, the
  plain blend of the measured statistics for the other methods. Ours's parallax resamples the
  transferred texture, which costs it some of that energy (0.91 against 0.97 without, virtual
  knit, 13 lights, 32 px) while its energy against the ground truth stays near 1. Blending
  differently lit images averages their shadows and highlights away: that *cross-fading* shows
  as a retention below 1.

The same distances are reported over the input views at the lights that were not inputs
(``held_out_lights``, only with ``lights=N``): there only the light interpolation acts. Every
distance is also given per view (``per_view``), per ring of view elevation θ_v (``per_theta_v``)
and per ring of light elevation θ_i (``per_theta_i``; ``held_out_per_theta_i`` for the held-out
lights), so that a method's gain at grazing lights or views is seen where it happens.

References
----------
Ngan, A. and Durand, F., "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 4,
Figs. 7, 8, 11, 12.
Wang, Z., Bovik, A. C., Sheikh, H. R. and Simoncelli, E. P., "Image quality assessment: from
error visibility to structural similarity", IEEE TIP 13(4), 2004.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.ndimage import gaussian_filter

from processing.btf.engine import SliceEngine
from processing.btf.footprint import FOOTPRINT_META_KEY, footprint_of
from processing.btf.measured import MeasuredSet, MeasuredSlice
from processing.btf.reconstruct import METHODS, resize_image
from processing.core.directions import direction_set, to_vector
from processing.core.errors import InputError
from processing.core.progress import CancelToken, Progress, ProgressCallback
from processing.formats.btf_io import writer_for
from processing.outputs.report_html import render_report
from processing.store.durable import write_bytes_durably
from processing.texture.pyramid import SteerablePyramid
from processing.texture.statistics import analyze

Pair = tuple[float, float, float, float]


class BtfSource(Protocol):
    """What validation reads (``processing.formats.btf_io.BtfReader`` satisfies it)."""

    pairs: list[Pair]
    size: int
    meta: dict

    def read(self, tl: float, pl: float, tv: float, pv: float) -> np.ndarray: ...


# ------------------------------------------------------------------ choosing the inputs


def select_lights(lights_deg: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` lights spread over the hemisphere (farthest-point sampling).

    Starts from the most zenithal light and adds, each time, the light farthest (in angle) from
    those chosen; ties go to the lower index, so the choice is deterministic.

    Returns
    -------
    int array (n,)
        Sorted rows of ``lights_deg``.
    """
    lights_deg = np.asarray(lights_deg, dtype=np.float64)
    if n < 1:
        raise ValueError(f"the number of lights per view must be at least 1, got {n}")
    if n >= len(lights_deg):
        return np.arange(len(lights_deg))
    v = to_vector(lights_deg[:, 0], lights_deg[:, 1])
    chosen = [int(np.argmin(lights_deg[:, 0]))]
    dist = np.arccos(np.clip(v @ v[chosen[0]], -1, 1))
    for _ in range(n - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.arccos(np.clip(v @ v[k], -1, 1)))
    return np.sort(np.asarray(chosen))


def _match(target: np.ndarray, available: np.ndarray, tol_deg: float) -> int | None:
    a = to_vector(available[:, 0], available[:, 1])
    t = to_vector(target[0], target[1])
    ang = np.degrees(np.arccos(np.clip(a @ t, -1, 1)))
    k = int(np.argmin(ang))
    return k if ang[k] <= tol_deg else None


def unique_directions(dirs: Sequence[tuple[float, float]]) -> np.ndarray:
    """Distinct (θ, φ) rows in order of first appearance (φ ignored at θ = 0)."""
    seen: dict[tuple[float, float], None] = {}
    for t, p in dirs:
        seen.setdefault(_key(t, p), None)
    return np.asarray(list(seen), dtype=np.float64).reshape(-1, 2)


def _key(t: float, p: float) -> tuple[float, float]:
    return (round(float(t), 6), 0.0 if abs(t) < 1e-9 else round(float(p) % 360.0, 6))


def measured_from_btf(
    source: BtfSource,
    views: str | np.ndarray = "paper13",
    lights: str | int = "all",
    size: int | None = None,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> MeasuredSet:
    """The measured set a capture of ``views`` would give: the input views' slices, analysed.

    Parameters
    ----------
    source : BtfSource
        The dense BTF.
    views : str or (M, 2) array
        The input views (matched to the BTF's views within 1°).
    lights : "all" or int
        All the BTF's lights for each input view, or that many spread over the hemisphere.
    size : int, optional
        Analyse at this size (default the BTF's).

    Raises
    ------
    InputError
        When an input view is not among the BTF's views, or the BTF's provenance records a
        camera footprint (:data:`processing.btf.footprint.FOOTPRINT_META_KEY`) that is not a
        number >= 0. Where it records one, the set carries it (scaled to ``size``), so that
        ``ours`` corrects the views past the outer ring for it.
    """
    size = int(size or source.size)
    vset = direction_set(views)
    by_view: dict[tuple[float, float], list[Pair]] = {}
    for pr in source.pairs:
        by_view.setdefault(_key(pr[2], pr[3]), []).append(pr)
    gt_views = np.asarray(list(by_view), dtype=np.float64)
    plan: list[tuple[str, list[Pair]]] = []
    for t, p in vset:
        k = _match(np.array([t, p]), gt_views, 1.0)
        if k is None:
            raise InputError(
                f"input view ({t:g}°, {p:g}°) is not among the ground truth's {len(gt_views)} views"
            )
        prs = by_view[tuple(gt_views[k])]
        if lights != "all":
            idx = select_lights(np.array([(q[0], q[1]) for q in prs]), int(lights))
            prs = [prs[i] for i in idx]
        vt, vp = gt_views[k]
        plan.append((f"tv{round(vt):03} pv{round(vp) % 360:03}", prs))
    total = sum(len(prs) for _, prs in plan)
    report = progress or (lambda _p: None)
    out = []
    for vid, prs in plan:
        for pr in prs:
            if cancel is not None:
                cancel.raise_if_cancelled()
            img = resize_image(source.read(*pr), size)
            out.append(MeasuredSlice(pr[0], pr[1], pr[2], pr[3], analyze(img), img, vid, None))
            report(Progress("analyze", len(out), total))
    meta: dict[str, Any] = {"source": "validation", "lights_per_view": lights}
    # the camera pixel's footprint, where the BTF's provenance records it (a dense BTF from
    # elsewhere may have none: rendered in texture space, its views are not blurred by one)
    provenance = source.meta.get("provenance") if isinstance(source.meta, dict) else None
    if isinstance(provenance, dict) and FOOTPRINT_META_KEY in provenance:
        texels = footprint_of(provenance, "the ground truth's provenance")
        meta[FOOTPRINT_META_KEY] = texels * size / int(source.size)
    return MeasuredSet(out, size, meta)


# ------------------------------------------------------------------ metrics


def wasserstein1(a: np.ndarray, b: np.ndarray) -> float:
    """W1 distance between the value distributions of two equal-size samples (..., N).

    For equal sample counts it is the mean absolute difference of the sorted samples; leading
    axes (channels) are averaged.
    """
    a = np.sort(np.asarray(a, dtype=np.float64).reshape(-1, np.shape(a)[-1]), axis=-1)
    b = np.sort(np.asarray(b, dtype=np.float64).reshape(-1, np.shape(b)[-1]), axis=-1)
    if a.shape != b.shape:
        raise ValueError(f"samples differ in shape: {a.shape} vs {b.shape}")
    return float(np.mean(np.abs(a - b)))


def high_frequency_energy(image: np.ndarray) -> float:
    """Energy (sum of squared DFT magnitudes / N) at |f| > 1/4 cycle/pixel, channels summed."""
    x = np.moveaxis(np.asarray(image, dtype=np.float64), -1, 0)
    x = x - x.mean(axis=(-2, -1), keepdims=True)
    h, w = x.shape[-2:]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    mask = np.hypot(fy, fx) > 0.25
    spec = np.fft.fft2(x)
    return float(np.sum(np.abs(spec[..., mask]) ** 2) / (h * w))


SSIM_SIGMA_PX = 1.5
SSIM_DATA_RANGE = 1.0


def ssim(a: np.ndarray, b: np.ndarray, data_range: float = SSIM_DATA_RANGE) -> float:
    """Mean structural similarity of two (H, W, 3) images, channels averaged (Wang et al. 2004).

    Local means, variances and the covariance are Gaussian-weighted (σ 1.5 px, truncated at 3.5
    σ: an 11 × 11 window) with population (not sample) moments, as in the paper; windows wrap
    around the edges, since BTF slices tile.

    Parameters
    ----------
    a, b : (H, W, 3) arrays
        Linear BTF values.
    data_range : float
        L of the stabilising constants C1 = (0.01 L)², C2 = (0.03 L)².
    """
    x = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    y = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    if x.shape != y.shape:
        raise ValueError(f"images differ in shape: {np.shape(a)} vs {np.shape(b)}")
    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    sig = (0.0, SSIM_SIGMA_PX, SSIM_SIGMA_PX)  # not across channels

    def smooth(z: np.ndarray) -> np.ndarray:
        return gaussian_filter(z, sig, mode="wrap", truncate=3.5)

    mx, my = smooth(x), smooth(y)
    vx = smooth(x * x) - mx * mx
    vy = smooth(y * y) - my * my
    cov = smooth(x * y) - mx * my
    num = (2 * mx * my + c1) * (2 * cov + c2)
    den = (mx * mx + my * my + c1) * (vx + vy + c2)
    return float(np.mean(num / den))


@dataclass
class _Accumulator:
    sums: dict[str, float] = field(default_factory=dict)
    count: int = 0

    def add(self, **values: float) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
        self.count += 1

    def summary(self) -> dict[str, float]:
        """Means of the per-slice distances; energy ratios as ratios of sums over slices."""
        if not self.count:
            return {}
        s = self.sums
        out: dict[str, float] = {
            k: s[k] / self.count for k in ("w1_pixel", "w1_subband_abs", "rmse", "ssim") if k in s
        }
        nb = sum(1 for k in s if k.startswith("band_w1_"))
        if nb:
            rel = [s[f"band_w1_{b}"] / max(s[f"band_rms_{b}"], 1e-30) for b in range(nb)]
            out["w1_subband"] = float(np.mean(rel))
        if s.get("hf_energy_truth"):
            out["hf_energy_ratio"] = s["hf_energy"] / s["hf_energy_truth"]
        if s.get("detail_target"):
            out["detail_retention"] = s["detail"] / s["detail_target"]
        return out


def _fine_band_energy_from_stats(stats: Any, n_bands: int) -> float:
    """Mean square of the finest ``n_bands`` subbands, from their inverse CDFs (all channels)."""
    q = np.asarray(stats.bands[:n_bands], dtype=np.float64)
    return float(np.sum(np.mean(q**2, axis=-1)))


class SliceMetrics:
    """Computes the metrics of one reconstruction against one ground-truth slice."""

    def __init__(self, size: int) -> None:
        self.pyramid = SteerablePyramid((size, size), orientations=4)
        # the high-pass residual and the finest scale's oriented bands (all full size)
        self.fine = 1 + self.pyramid.orientations

    def ground_truth(self, gt: np.ndarray) -> dict[str, Any]:
        """Precompute what every method's comparison with ``gt`` needs."""
        chans = np.moveaxis(gt, -1, 0)
        bands = self.pyramid.decompose(chans)
        return {
            "image": gt,
            "pixels": np.sort(chans.reshape(3, -1), axis=-1),
            "bands": [np.sort(b.reshape(3, -1), axis=-1) for b in bands],
            "band_rms": [float(np.sqrt(np.mean(np.square(b, dtype=np.float64)))) for b in bands],
            "hf": high_frequency_energy(gt),
        }

    def compare(
        self, ref: dict[str, Any], rec: np.ndarray, target: Any | None = None
    ) -> dict[str, float]:
        """Distances of ``rec`` to the ground truth ``ref``; with the blended target statistics,
        also the fine-band energy of ``rec`` and of the target (for ``detail_retention``)."""
        chans = np.moveaxis(rec, -1, 0)
        pix = np.sort(chans.reshape(3, -1), axis=-1)
        bands = self.pyramid.decompose(chans)
        w1_bands = [
            float(np.mean(np.abs(np.sort(b.reshape(3, -1), axis=-1) - g)))
            for b, g in zip(bands, ref["bands"], strict=True)
        ]
        out = {
            "w1_pixel": float(np.mean(np.abs(pix - ref["pixels"]))),
            "w1_subband_abs": float(np.mean(w1_bands)),
            "rmse": float(np.sqrt(np.mean((rec.astype(np.float64) - ref["image"]) ** 2))),
            "ssim": ssim(ref["image"], rec),
            "hf_energy": high_frequency_energy(rec),
            "hf_energy_truth": ref["hf"],
        }
        for b in range(len(bands) - 1):  # not the low-pass residual
            out[f"band_w1_{b}"] = w1_bands[b]
            out[f"band_rms_{b}"] = ref["band_rms"][b]
        if target is not None:
            out["detail"] = float(
                sum(
                    np.sum(np.mean(b.astype(np.float64).reshape(3, -1) ** 2, axis=-1))
                    for b in bands[: self.fine]
                )
            )
            out["detail_target"] = _fine_band_energy_from_stats(target, self.fine)
        return out


# ------------------------------------------------------------------ the whole validation


def _pick_showcase(
    views: np.ndarray, is_input: np.ndarray, lights: np.ndarray, count: int = 6
) -> list[tuple[int, int]]:
    """(light row, view row) pairs for the contact sheets: non-input views spread in θ."""
    cand = np.flatnonzero(~is_input)
    if len(cand) == 0:
        cand = np.arange(len(views))
    order = cand[np.lexsort((views[cand, 1], views[cand, 0]))]
    picks = order[
        np.unique(np.linspace(0, len(order) - 1, min(count, len(order))).round().astype(int))
    ]
    out = []
    for j, v in enumerate(picks):
        # lights from several directions, relative to the view's azimuth
        want = np.array([[35.0, 45.0, 60.0][j % 3], (views[v, 1] + 120.0 * j) % 360.0])
        out.append((_match(want, lights, 180.0) or 0, int(v)))
    return out


def validate_btf(
    source: BtfSource,
    out_dir: str | Path,
    *,
    views: str | np.ndarray = "paper13",
    fmt: str = "exr",
    size: int | None = None,
    lights: str | int = "all",
    methods: Sequence[str] = METHODS,
    label: str = "",
    html: bool = True,
    parallax: bool = True,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
) -> dict[str, Any]:
    """Validate reconstruction on a dense BTF; write the methods' BTFs and the report.

    Parameters
    ----------
    source : BtfSource
        The dense ground truth (e.g. ``processing.formats.btf_io.open_btf(path)``).
    out_dir : path
        Receives ``<method>/`` (each method's BTF in ``fmt``), ``report.json`` and
        ``report.html``.
    views, lights, size
        As for :func:`measured_from_btf`.
    fmt : {"exr", "ubo2003"}
        Format of the methods' BTFs.
    methods : sequence of str
        Subset of :data:`~processing.btf.reconstruct.METHODS`.
    label : str
        Name of the ground truth in the report (e.g. its path).
    parallax : bool
        Whether ``ours`` reproduces parallax (:class:`~processing.btf.reconstruct.Reconstructor`).

    Returns
    -------
    dict
        The report (what ``report.json`` holds).
    """
    methods = list(methods)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"unknown method(s) {bad} (known: {', '.join(METHODS)})")
    if fmt not in ("exr", "ubo2003"):
        raise ValueError(f"unknown format {fmt!r} (known: exr, ubo2003)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    size = int(size or source.size)
    t0 = time.perf_counter()
    report = progress or (lambda _p: None)

    measured = measured_from_btf(source, views, lights, size, progress, cancel)
    input_keys = {_key(s.theta_v, s.phi_v) for s in measured}
    measured_keys = {(_key(s.theta_i, s.phi_i), _key(s.theta_v, s.phi_v)) for s in measured}
    pairs = list(source.pairs)
    gt_lights = unique_directions([(p[0], p[1]) for p in pairs])
    gt_views = unique_directions([(p[2], p[3]) for p in pairs])
    # pairs come view-major: keep every light's base decomposition where it is small
    engine = SliceEngine(
        measured, cache_lights=len(gt_lights) if size <= 128 else 2, parallax=parallax
    )
    is_input = np.array([_key(*v) in input_keys for v in gt_views])
    showcase = _pick_showcase(gt_views, is_input, gt_lights)
    show_keys = {(_key(*gt_lights[li]), _key(*gt_views[vi])) for li, vi in showcase}
    thumbs: dict[tuple, dict[str, np.ndarray]] = {}

    metrics = SliceMetrics(size)
    totals = {m: _Accumulator() for m in methods}
    held_out = {m: _Accumulator() for m in methods}
    per_view: dict[str, dict[tuple[float, float], _Accumulator]] = {m: {} for m in methods}
    per_theta_v: dict[str, dict[float, _Accumulator]] = {m: {} for m in methods}
    per_theta_i: dict[str, dict[float, _Accumulator]] = {m: {} for m in methods}
    held_theta_i: dict[str, dict[float, _Accumulator]] = {m: {} for m in methods}
    provenance = {"software": "btfcap validate", "ground_truth": label, "views": str(views)}
    writers = {}
    try:
        for m in methods:
            dest = out_dir / m if fmt == "exr" else out_dir / m / f"{m}.zip"
            if fmt == "ubo2003":
                dest.parent.mkdir(parents=True, exist_ok=True)
            writers[m] = writer_for(
                fmt,
                dest,
                size=size,
                lights=gt_lights,
                views=gt_views,
                provenance={**provenance, "method": m},
            )
        for k, pr in enumerate(pairs):
            if cancel is not None:
                cancel.raise_if_cancelled()
            light, view = (pr[0], pr[1]), (pr[2], pr[3])
            vkey = _key(*view)
            evaluated = vkey not in input_keys
            # an input view at a light that was not measured: light interpolation alone
            held = not evaluated and (_key(*light), vkey) not in measured_keys
            show = (_key(*light), vkey) in show_keys
            gt = resize_image(source.read(*pr), size) if (evaluated or held or show) else None
            ref = metrics.ground_truth(gt) if gt is not None and (evaluated or held) else None
            # detail_retention's reference: ours's own target statistics for ours, the plain
            # blend of the measured statistics (the paper's) for every other method
            targets = (
                {
                    k: engine.rec.target_stats(light, view, k)
                    for k in {"ours" if m == "ours" else "paper" for m in methods}
                }
                if ref is not None
                else {}
            )
            if show and gt is not None:
                thumbs[(light, view)] = {"ground truth": gt}
            for m in methods:
                img = engine.slice(light, view, m)
                writers[m].write(pr[0], pr[1], pr[2], pr[3], img)
                if ref is not None:
                    vals = metrics.compare(ref, img, targets["ours" if m == "ours" else "paper"])
                    ring_i = _ring(light[0])
                    if evaluated:
                        totals[m].add(**vals)
                        per_view[m].setdefault(vkey, _Accumulator()).add(**vals)
                        per_theta_v[m].setdefault(_ring(view[0]), _Accumulator()).add(**vals)
                        per_theta_i[m].setdefault(ring_i, _Accumulator()).add(**vals)
                    else:
                        held_out[m].add(**vals)
                        held_theta_i[m].setdefault(ring_i, _Accumulator()).add(**vals)
                if show:
                    thumbs[(light, view)][m] = img
            report(Progress("validate", k + 1, len(pairs)))
    finally:
        for w in writers.values():
            w.close()

    result: dict[str, Any] = {
        "ground_truth": label,
        "input_views": [list(v) for v in measured.view_directions().values()],
        "lights_per_view": lights if lights == "all" else int(lights),
        "parallax": bool(parallax),
        "size": size,
        "format": fmt,
        "pairs": len(pairs),
        "evaluated_views": int((~is_input).sum()),
        "methods": {m: {**totals[m].summary(), "slices": totals[m].count} for m in methods},
        "held_out_lights": {
            m: {**held_out[m].summary(), "slices": held_out[m].count}
            for m in methods
            if held_out[m].count
        },
        "per_view": {
            m: [
                {"theta_v": v[0], "phi_v": v[1], **acc.summary()}
                for v, acc in sorted(per_view[m].items())
            ]
            for m in methods
        },
        "per_theta_v": _rings(per_theta_v, "theta_v"),
        "per_theta_i": _rings(per_theta_i, "theta_i"),
        "held_out_per_theta_i": _rings(held_theta_i, "theta_i"),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if "ours" in methods:
        ours = result["methods"]["ours"]
        # distances: theirs / ours (> 1: ours is closer); SSIM: ours / theirs (> 1: ours is
        # more similar), so that every ratio above 1 says ours does better
        result["ours_vs"] = {
            m: {
                **{
                    k: (result["methods"][m][k] / ours[k] if ours.get(k) else None)
                    for k in ("w1_pixel", "w1_subband", "rmse")
                },
                "ssim": (
                    ours["ssim"] / result["methods"][m]["ssim"]
                    if result["methods"][m].get("ssim")
                    else None
                ),
            }
            for m in methods
            if m != "ours" and result["methods"][m].get("w1_pixel") is not None
        }
    write_bytes_durably(
        out_dir / "report.json", (json.dumps(result, indent=2, sort_keys=False) + "\n").encode()
    )
    if html:
        write_bytes_durably(
            out_dir / "report.html", render_report(result, thumbs, measured).encode("utf-8")
        )
    return result


def _ring(theta_deg: float) -> float:
    """The ring of an elevation: θ rounded to whole degrees (the rings of a sampling)."""
    return float(round(float(theta_deg)))


def _rings(table: dict[str, dict[float, _Accumulator]], name: str) -> dict[str, list[dict]]:
    return {
        m: [{name: t, **acc.summary(), "slices": acc.count} for t, acc in sorted(rows.items())]
        for m, rows in table.items()
        if rows
    }


def _atomic_text(path: Path, text: str) -> None:
    write_bytes_durably(path, text.encode("utf-8"))  # a full disk names the file
