"""The reconstruction on a GPU with PyTorch (``--device cuda``; the ``gpu`` extra).

The same algorithm as :class:`processing.btf.engine.SliceEngine` (Ngan & Durand Sec. 3.2): base
texture of the light, its steerable pyramid (the masks of :mod:`processing.texture.pyramid`,
applied with ``torch.fft``), every subband matched to the blended target inverse CDF, collapse,
pixel histogram matched; batched over the views of one light, all three channels at once. Where
the measured set holds every view's images, ``ours``'s base is the blend of the views' own
images (:meth:`processing.btf.reconstruct.Reconstructor.views_slice`): each input view's image
at the light is decomposed on the device once per light, and each target view's bands are the
blend of those pyramids with its view weights (the pyramid is linear), then matched (scale 0's
bands given their target variances, as the CPU path does).

What differs from the CPU path, and the tolerance it gives:

* histogram matching uses the *exact* source quantiles (a sort on the device, once per light)
  and the same knot-to-knot piecewise-linear map; the CPU path bins the values of rows above
  4096 values into a fine histogram (off by at most half a cell, 3e-5 of a subband's range), and
  merges tied knots to the mean of their targets where this path takes the lower knot's
  interval. Float32 FFTs differ in rounding (cuFFT / pocketfft).
* Agreement (tested on the CPU build of PyTorch, 64² and 128²): the slices agree with
  :meth:`processing.btf.reconstruct.Reconstructor.slice` within ``GPU_TOLERANCE`` = 1 % (max abs
  difference relative to the slice's value range; measured: 0 at 64², where both match
  exactly, at most 0.4 % at 128², 99th percentile 0.02 %) and their means within 1e-4 relative.

The measured set's statistics are blended on the CPU (a few hundred kilobytes per target); the
bands, FFTs and look-ups run on the device; slices come back as float32 and are encoded to EXR
by a pool of threads.

Optional dependency: without torch, :func:`torch_available` says why and
:class:`GpuExecutor` raises :class:`~processing.core.errors.BtfcapError` (never an ImportError at
start-up).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from itertools import groupby
from multiprocessing import get_context
from typing import Any

import numpy as np

from processing.btf.fitted import load_fits
from processing.btf.measured import load_measured_npz
from processing.btf.reconstruct import Reconstructor
from processing.core.errors import BtfcapError
from processing.core.progress import CancelToken
from processing.formats.exr import HALF_MAX
from processing.jobs.tasks import encode_and_deliver, peak_rss_mb
from processing.texture.pyramid import SteerablePyramid
from processing.texture.statistics import GAIN_SCALES, inverse_cdf_variance

GPU_TOLERANCE = 0.01
"""Max |GPU - CPU| over a slice, relative to the CPU slice's value range (max - min)."""

Direction = tuple[float, float]


def torch_available(device: str = "cuda") -> tuple[bool, str]:
    """Whether PyTorch can run on ``device``, and why not."""
    try:
        import torch
    except ImportError:
        return False, "PyTorch is not installed (pip install 'btfcap[gpu]')"
    if device.startswith("cuda") and not torch.cuda.is_available():
        return False, f"PyTorch {torch.__version__} sees no CUDA device"
    return True, f"PyTorch {torch.__version__} on {device}"


def _torch():
    import torch

    return torch


class TorchPyramid:
    """:class:`processing.texture.pyramid.SteerablePyramid`'s transform on torch tensors (..., H,
    W)."""

    def __init__(self, shape: tuple[int, int], device: Any, orientations: int = 4) -> None:
        torch = _torch()
        self.cpu = SteerablePyramid(shape, orientations)
        p = self.cpu._plan
        self.shape = p.shape
        self.lowpass_shape = p.lowpass_shape

        def t(a: np.ndarray) -> Any:
            return torch.from_numpy(np.array(a)).to(device)  # a writable copy

        self.hi0, self.lo0 = t(p.hi0), t(p.lo0)
        self.levels = [
            (
                lv.shape,
                lv.next_shape,
                t(lv.band_spec_masks),
                t(lv.band_spec_masks_conj),
                t(lv.lo_mask),
            )
            for lv in p.levels
        ]

    @staticmethod
    def _crop(spec: Any, shape: tuple[int, int]) -> Any:
        torch = _torch()
        hp, wp = shape
        pos = hp - hp // 2
        rows = torch.cat([spec[..., :pos, :], spec[..., spec.shape[-2] - hp // 2 :, :]], dim=-2)
        return rows[..., : wp // 2 + 1]

    @staticmethod
    def _embed(spec: Any, shape: tuple[int, int]) -> Any:
        torch = _torch()
        h, w = shape
        hp = spec.shape[-2]
        out = torch.zeros(spec.shape[:-2] + (h, w // 2 + 1), dtype=spec.dtype, device=spec.device)
        pos = hp - hp // 2
        out[..., :pos, : spec.shape[-1]] = spec[..., :pos, :]
        if hp // 2:
            out[..., h - hp // 2 :, : spec.shape[-1]] = spec[..., pos:, :]
        return out

    def decompose(self, x: Any) -> tuple[Any, list[Any], Any]:
        """(..., H, W) -> highpass (..., H, W), levels [(..., K, h, w)], lowpass (..., h, w)."""
        fft = _torch().fft
        spec = fft.rfft2(x)
        hi = fft.irfft2(spec * self.hi0, s=self.shape)
        lo = spec * self.lo0
        levels = []
        for shape, nxt, masks, _conj, lo_mask in self.levels:
            levels.append(fft.irfft2(lo[..., None, :, :] * masks, s=shape))
            lo = self._crop(lo, nxt) * lo_mask
        return hi, levels, fft.irfft2(lo, s=self.lowpass_shape)

    def collapse(self, hi: Any, levels: list[Any], lowpass: Any) -> Any:
        """Inverse of :meth:`decompose`."""
        fft = _torch().fft
        spec = fft.rfft2(lowpass)
        for i in range(len(self.levels) - 1, -1, -1):
            shape, _nxt, _masks, conj, lo_mask = self.levels[i]
            spec = self._embed(spec * lo_mask, shape)
            spec = spec + (fft.rfft2(levels[i]) * conj).sum(dim=-3)
        spec = spec * self.lo0 + fft.rfft2(hi) * self.hi0
        return fft.irfft2(spec, s=self.shape)


def _quantiles(x: Any, q: int, dtype: Any = None) -> Any:
    """Exact inverse CDFs (R, Q) of the rows of ``x`` (R, n) (a sort), linear between order
    statistics, computed in ``dtype`` (default float64)."""
    torch = _torch()
    dtype = torch.float64 if dtype is None else dtype
    n = x.shape[-1]
    xs, _ = torch.sort(x, dim=-1)
    pos = torch.linspace(0.0, 1.0, q, dtype=torch.float64, device=x.device) * (n - 1)
    i0 = torch.clamp(torch.floor(pos).long(), max=n - 1)
    i1 = torch.clamp(i0 + 1, max=n - 1)
    frac = (pos - i0).to(dtype)
    lo = xs[..., i0].to(dtype)
    return lo + frac * (xs[..., i1].to(dtype) - lo)


def _source_plan(x: Any, q: int) -> tuple[Any, Any]:
    """Where each value of the rows of ``x`` (R, n) falls among the row's Q source quantiles.

    Returns the knot index k (R, n) int64 in [0, Q-2] and the fraction within [knot k, k+1]:
    the source half of histogram matching (depends only on the base texture).
    """
    torch = _torch()
    src = _quantiles(x, q, x.dtype).contiguous()  # (R, Q) non-decreasing
    k = torch.searchsorted(src, x.contiguous(), right=True) - 1
    k = torch.clamp(k, 0, q - 2)
    x0 = torch.gather(src, -1, k)
    x1 = torch.gather(src, -1, k + 1)
    span = x1 - x0
    w = torch.where(span > 0, (x - x0) / torch.where(span > 0, span, 1.0), 0.0)
    return k, torch.clamp(w, 0.0, 1.0)


def _apply_plan(k: Any, w: Any, targets: Any) -> Any:
    """Target half: values (B, R, n) from knot plans (R, n) and target inverse CDFs (B, R, Q)."""
    torch = _torch()
    b = targets.shape[0]
    kk = k.unsqueeze(0).expand(b, *k.shape)
    t0 = torch.gather(targets, -1, kk)
    t1 = torch.gather(targets, -1, kk + 1)
    return t0 + w * (t1 - t0)


def _tails(x: Any, q: int) -> Any:
    """:class:`processing.texture.statistics.BlendSource`'s tails of bands ``x`` (..., h, w):
    each band's mean square over its inverse CDF's variance, (...) float32."""
    torch = _torch()
    flat = x.reshape(-1, x.shape[-2] * x.shape[-1])
    icdf = _quantiles(flat, q)
    a, b = icdf[:, :-1], icdf[:, 1:]
    mean = ((a + b) / 2.0).mean(dim=-1)
    var = torch.clamp(((a * a + a * b + b * b) / 3.0).mean(dim=-1) - mean * mean, min=0.0)
    ms = flat.double().square().mean(dim=-1)
    tails = torch.where(var > 0, ms / torch.where(var > 0, var, 1.0), 1.0)
    return tails.float().reshape(x.shape[:-2])


def _targets(bands: Any, i: int, k: int, nv: int, q: int) -> Any:
    """Scale ``i``'s target inverse CDFs of ``bands`` (V, B, 3, Q) as (V, 3 * K, Q)."""
    return bands[:, 1 + i * k : 1 + (i + 1) * k].transpose(1, 2).reshape(nv, -1, q)


def _match(x: Any, targets: Any) -> Any:
    """Histogram matching of the rows of ``x`` (B, R, n) to ``targets`` (B, R, Q)."""
    k, w = _source_plan(x.reshape(-1, x.shape[-1]), targets.shape[-1])
    tk = targets.reshape(-1, targets.shape[-1])
    out = _apply_plan(k, w, tk.unsqueeze(0))[0]
    return out.reshape(x.shape)


class TorchEngine:
    """Slices of one measured set on a torch device, batched over the views of a light.

    Parameters
    ----------
    measured : MeasuredSet
        The measured slices (top-view images needed).
    device : str
        ``"cuda"``, ``"cuda:1"``, or ``"cpu"`` (tests).
    fits : dict, optional
        What a reconstructor of the same set fitted (as :class:`processing.btf.engine.
        SliceEngine` takes them).
    """

    def __init__(
        self, measured: Any, device: str = "cuda", fits: dict[str, Any] | None = None
    ) -> None:
        ok, why = torch_available(device)
        if not ok:
            raise BtfcapError(f"--device {device}: {why}")
        torch = _torch()
        self.torch = torch
        self.device = torch.device(device)
        self.rec = Reconstructor(measured)
        if fits is not None:
            self.rec.adopt_fits(fits)
        self.size = self.rec.size
        self.pyr = TorchPyramid((self.size, self.size), self.device)
        self._light: Any = None
        self._plans: Any = None
        self._views_key: Any = None
        self._views: Any = None

    def _plan_for(self, light: Direction, basis: np.ndarray, q: int) -> Any:
        key = (light, basis.tobytes(), q)
        if self._light == key:
            return self._plans
        torch = self.torch
        base = torch.from_numpy(self.rec.base_texture(light)).to(self.device)
        b = torch.from_numpy(basis.astype(np.float32)).to(self.device)
        channels = torch.einsum("cj,hwj->chw", b, base)  # (3, H, W)
        hi, levels, lo = self.pyr.decompose(channels)
        plans = [_source_plan(hi.reshape(3, -1), q)]
        plans += [_source_plan(lv.reshape(3 * lv.shape[1], -1), q) for lv in levels]
        plans.append(_source_plan(lo.reshape(3, -1), q))
        shapes = [hi.shape] + [lv.shape for lv in levels] + [lo.shape]
        self._light, self._plans = key, (plans, shapes, b)
        return self._plans

    def slices(self, light: Direction, views: list[Direction], half: bool = False) -> np.ndarray:
        """Slices (V, S, S, 3) float32 of one light and several views.

        ``half=True``: rounded to half floats on the device (clipped to the half range, as the
        EXR writer does), half the bytes to bring back and to hand to the encoders.
        """
        torch = self.torch
        light = (float(light[0]), float(light[1]))
        stats = [self.rec.target_stats(light, (float(v[0]), float(v[1]))) for v in views]
        if self.rec.blends_views:
            return self._views_slices(light, views, stats, half)
        basis = stats[0].basis
        q = stats[0].n_quantiles
        plans, shapes, b = self._plan_for(light, basis, q)
        bands = torch.from_numpy(np.stack([s.bands for s in stats])).to(self.device)  # (V,B,3,Q)
        pixel = torch.from_numpy(np.stack([s.pixel for s in stats])).to(self.device)  # (V,3,Q)
        nv, k = len(views), 4
        out_bands = []
        for j, ((kk, ww), shape) in enumerate(zip(plans, shapes, strict=True)):
            if j == 0 or j == len(plans) - 1:
                t = bands[:, 0 if j == 0 else -1]  # (V, 3, Q)
            else:
                t = bands[:, 1 + (j - 1) * k : 1 + j * k].transpose(1, 2).reshape(nv, 3 * k, q)
            out_bands.append(_apply_plan(kk, ww, t.float()).reshape(nv, *shape))
        hi, levels, lo = out_bands[0], out_bands[1:-1], out_bands[-1]
        channels = self.pyr.collapse(hi, levels, lo)  # (V, 3, H, W)
        channels = _match(channels.reshape(nv, 3, -1), pixel.float()).reshape(channels.shape)
        rgb = torch.einsum("cj,vchw->vhwj", b, channels)
        if self.rec.height is not None:
            # the parallax displacement of 'ours' (Reconstructor.displaced), on the host
            host = rgb.cpu().numpy().astype(np.float32, copy=False)
            host = np.stack(
                [self.rec.displaced(host[j], views[j], stats[j]) for j in range(nv)]
            ).astype(np.float32, copy=False)
            rgb = torch.from_numpy(host).to(self.device)
        if half:
            return torch.clamp(rgb, 0.0, HALF_MAX).half().cpu().numpy()
        rgb = torch.clamp(rgb, min=0.0)
        return rgb.cpu().numpy().astype(np.float32, copy=False)

    def _view_pyramids(self, light: Direction, basis: np.ndarray, q: int) -> Any:
        # every input view's own image at the light (Reconstructor.view_image), decomposed on
        # the device once per light: (M, 3, ...) stacks, and the finest bands' tails
        key = (light, basis.tobytes(), q)
        if self._views_key == key:
            return self._views
        torch = self.torch
        b = torch.from_numpy(basis.astype(np.float32)).to(self.device)
        parts = []
        for v in range(len(self.rec.groups)):
            image = torch.from_numpy(self.rec.view_image(v, light)).to(self.device)
            parts.append(self.pyr.decompose(torch.einsum("cj,hwj->chw", b, image)))
        hi = torch.stack([p[0] for p in parts])
        levels = [torch.stack([p[1][i] for p in parts]) for i in range(len(parts[0][1]))]
        lo = torch.stack([p[2] for p in parts])
        # the gained scales' tails, scale by scale: (M, 3, G * K)
        gained = min(GAIN_SCALES, len(levels))
        tails = torch.cat([_tails(levels[i], q) for i in range(gained)], dim=-1)
        self._views_key, self._views = key, (hi, levels, lo, b, tails)
        return self._views

    def _views_slices(
        self, light: Direction, views: list[Direction], stats: list[Any], half: bool
    ) -> np.ndarray:
        """'ours' where the set holds every view's images (Reconstructor.views_slice): the
        views' pyramids blended with each target view's weights (the pyramid is linear), the
        GAIN_SCALES finest scales' bands given their targets' variances and every other band
        matched, collapsed and the pixels matched, batched over the target views."""
        torch = self.torch
        q = stats[0].n_quantiles
        hi, levels, lo, b, tails = self._view_pyramids(light, stats[0].basis, q)
        weights = np.zeros((len(views), hi.shape[0]), dtype=np.float32)
        for j, v in enumerate(views):
            for k, wk in self.rec.base_view_weights((float(v[0]), float(v[1]))):
                weights[j, k] = wk
        w = torch.from_numpy(weights).to(self.device)
        bands = torch.from_numpy(np.stack([s.bands for s in stats])).to(self.device).float()
        pixel = torch.from_numpy(np.stack([s.pixel for s in stats])).to(self.device).float()
        nv, k = len(views), 4

        def matched(x: Any, targets: Any) -> Any:  # x (M, 3, ..., h, w), targets (V, 3 * R, Q)
            blended = torch.einsum("vm,m...->v...", w, x)
            flat = blended.reshape(nv, targets.shape[1], -1)
            return _match(flat, targets).reshape(blended.shape)

        # the finest scales' bands are given their targets' variances (transfer_blend's gain)
        gk = tails.shape[-1]
        variance = torch.from_numpy(
            np.stack([inverse_cdf_variance(s.bands[1 : 1 + gk]).T for s in stats]).astype(
                np.float32
            )
        ).to(self.device)  # (V, 3, G * K)
        variance = variance * torch.clamp(torch.einsum("vm,mcj->vcj", w, tails), min=0.5)

        def scaled(x: Any, want: Any) -> Any:  # x (M, 3, [K,] h, w), want (V, 3[, K])
            blended = torch.einsum("vm,m...->v...", w, x)
            have = blended.square().mean(dim=(-2, -1))
            gain = torch.where(have > 0, torch.sqrt(want / have.clamp_min(1e-30)), 0.0)
            return blended * gain[..., None, None]

        hi_m = matched(hi, bands[:, 0])
        levels_m = [
            scaled(lv, variance[..., i * k : (i + 1) * k])
            if i * k < gk
            else matched(lv, _targets(bands, i, k, nv, q))
            for i, lv in enumerate(levels)
        ]
        lo_m = matched(lo, bands[:, -1])
        channels = self.pyr.collapse(hi_m, levels_m, lo_m)  # (V, 3, H, W)
        channels = _match(channels.reshape(nv, 3, -1), pixel).reshape(channels.shape)
        rgb = torch.einsum("cj,vchw->vhwj", b, channels)
        if half:
            return torch.clamp(rgb, 0.0, HALF_MAX).half().cpu().numpy()
        return torch.clamp(rgb, min=0.0).cpu().numpy().astype(np.float32, copy=False)

    def slice(self, light: Direction, view: Direction) -> np.ndarray:
        """One slice (S, S, 3) float32."""
        return self.slices(light, [view])[0]


class GpuExecutor:
    """Runs the tasks of a job on one torch device, a light's views in batches.

    Parameters
    ----------
    device : str
        Torch device (``"cuda"``; ``"cpu"`` for tests).
    batch : int
        Views per batch (about 60 MB of device memory each at 512²).
    encoders : int, optional
        Processes encoding and writing the EXR files (default: all cores; 1: a thread of this
        process). Encoding takes ~7 ms of CPU per 512² slice and writing it ~2 ms, so a GPU that
        makes a slice in a few milliseconds needs several; each writes its slices itself, so
        this process only journals them.
    """

    name = "gpu"
    shares_files = True

    def __init__(self, device: str = "cuda", batch: int = 16, encoders: int | None = None) -> None:
        ok, why = torch_available(device)
        if not ok:
            raise BtfcapError(f"--device {device}: {why}")
        self.device = device
        self.batch = max(1, int(batch))
        self.workers = 1
        self.encoders = int(encoders or os.cpu_count() or 1)

    def run(
        self,
        tasks: Iterable[Any],
        source: Any,
        method: str,
        cancel: CancelToken | None = None,
    ) -> Iterator[Any]:
        from dataclasses import replace

        if method != "ours":
            raise BtfcapError(f"--device {self.device} computes the method 'ours', not {method!r}")
        fits = None if source.fits is None else load_fits(source.fits, source.digest)
        engine = TorchEngine(load_measured_npz(source.path), self.device, fits)
        pid = os.getpid()
        pool: Executor
        if self.encoders > 1:
            pool = ProcessPoolExecutor(self.encoders, mp_context=get_context("spawn"))
        else:
            pool = ThreadPoolExecutor(1)
        with pool:
            pending: list[Any] = []
            for light, grouped in groupby(tasks, key=lambda t: t.light):
                group = list(grouped)
                for i in range(0, len(group), self.batch):
                    if cancel is not None:
                        cancel.raise_if_cancelled()
                    chunk = group[i : i + self.batch]
                    imgs = engine.slices(light, [t.view for t in chunk], half=True)
                    pending += [
                        pool.submit(encode_and_deliver, t, img)
                        for t, img in zip(chunk, imgs, strict=True)
                    ]
                    # hand back what is encoded, keep the device busy meanwhile
                    while pending and (pending[0].done() or len(pending) > 4 * self.batch):
                        fut = pending.pop(0)
                        yield replace(fut.result(), pid=pid, peak_rss_mb=peak_rss_mb())
            for fut in pending:
                yield replace(fut.result(), pid=pid, peak_rss_mb=peak_rss_mb())
