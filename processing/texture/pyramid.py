"""Real steerable pyramid built in the frequency domain (Simoncelli & Freeman 1995).

The transform is the one of pyrtools' ``SteerablePyramidFreq(order=3, twidth=1, height='auto',
is_complex=False)`` (and Portilla & Simoncelli's ``buildSFpyr``): the same radial raised-cosine
masks, the same angular masks ``cos(θ - πb/K)^(K-1)``, the same fine-to-coarse layout and the same
coefficient scaling, so that our subbands equal pyrtools' to float32 rounding. What differs is
how it is computed:

- real float32 FFTs instead of complex float64 ones: OpenCV's ``cv2.dft`` (Intel IPP inside
  the opencv-python wheels, about twice FFTW's speed here), one plane at a time in its packed
  ``CCS`` layout with every mask folded into the packing; or FFTW (pyFFTW) / scipy's pocketfft
  on all channels at once, multi-threaded, when ``FFT_WORKERS`` asks for threads;
- the masks are evaluated in closed form (no lookup table) and cached per image shape, so the
  pyramid is an exact tight frame: ``collapse(decompose(x)) == x`` to float32 rounding;
- each scale is downsampled by cropping its spectrum, as pyrtools does. The low-pass mask is
  exactly zero on every frequency the crop drops, so nothing is lost.

Borders are periodic (the DFT treats the image as one tile of an infinite periodic texture), which
suits BTF slices: they are texture tiles.

Sizes: any even height and width (not only powers of two; a coarser level may be odd, e.g.
100 -> 50 -> 25 -> 13). Odd sizes raise ``ValueError``: pyrtools' frequency grid is off-centre for
odd sizes and its reconstruction is not exact there, so there is nothing to agree with. The number
of scales is pyrtools' ``height='auto'``: ``floor(log2(min(H, W))) - 2``; an image needs at least
8 pixels on its shorter side for one scale.

References
----------
E. P. Simoncelli and W. T. Freeman, "The steerable pyramid: a flexible architecture for
multi-scale derivative computation", ICIP 1995. J. Portilla and E. P. Simoncelli, "A parametric
texture model based on joint statistics of complex wavelet coefficients", IJCV 40(1), 2000.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache, partial

import cv2
import numpy as np
import scipy.fft as sfft

__all__ = ["SteerablePyramid", "pyramid_height"]


def _fft_workers_from_env() -> int:
    raw = os.environ.get("BTFCAP_FFT_WORKERS", "1")
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"BTFCAP_FFT_WORKERS must be an integer, got {raw!r}") from None
    if value == 0:
        raise ValueError("BTFCAP_FFT_WORKERS must not be 0 (negative counts from the CPU count)")
    return value


# Threads per transform. One by default: it is what a pool of worker processes wants and keeps
# the benchmark single-core; a caller that owns the machine can raise it (here or with the
# BTFCAP_FFT_WORKERS environment variable; -1 = all cores), which switches to FFTW's threads.
FFT_WORKERS = _fft_workers_from_env()


def _workers() -> int:
    return FFT_WORKERS


try:  # FFTW through pyFFTW: the multi-threaded path, and about 1.5x faster than pocketfft
    import pyfftw
    import pyfftw.interfaces.scipy_fft as _fftw
except ImportError:  # pragma: no cover - pyFFTW is a dependency; degrade to scipy's pocketfft
    _fftw = None
else:
    pyfftw.interfaces.cache.enable()
    pyfftw.interfaces.cache.set_keepalive_time(600.0)
    # FFTW_ESTIMATE, not FFTW_MEASURE: a measured plan depends on timings, so two processes can
    # pick different algorithms and round differently, and the BTF must be byte-identical whichever
    # worker computes a slice. Estimated plans are deterministic (and as fast here at 512²).
    pyfftw.config.PLANNER_EFFORT = "FFTW_ESTIMATE"


def _backend_from_env() -> str:
    raw = os.environ.get("BTFCAP_FFT", "opencv")
    if raw not in ("opencv", "fftw", "pocketfft"):
        raise ValueError(f"BTFCAP_FFT must be opencv, fftw or pocketfft, got {raw!r}")
    if raw == "fftw" and _fftw is None:  # pragma: no cover - pyFFTW missing
        raise ValueError("BTFCAP_FFT=fftw but pyFFTW is not installed")
    return raw


FFT_BACKEND = _backend_from_env()
"""The FFT library of single-threaded transforms: ``opencv`` (default), ``fftw`` or ``pocketfft``.

OpenCV's ``cv2.dft`` (Intel IPP inside the opencv-python wheels) computes a 512² real transform
in about half the time FFTW takes (0.57 ms against 1.34 ms forward, 0.84 against 1.41 inverse,
measured here in one process; the ratio holds from 16² to 1024²). It works one plane at a time
in OpenCV's packed ``CCS`` layout, unpacked to and from numpy's ``rfft2`` layout below (a copy
of the plane). With ``FFT_WORKERS != 1`` the transforms go to FFTW's (or pocketfft's) threads.
"""

_CV_FORWARD = 0
_CV_INVERSE = cv2.DFT_INVERSE | cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE


def _ccs_column_to_half(c: np.ndarray, n: int) -> np.ndarray:
    """Packed self-conjugate CCS columns (..., n) -> their frequencies 0 .. n//2 (complex)."""
    v = np.empty(c.shape[:-1] + (n // 2 + 1,), dtype=np.complex64)
    nh = (n - 1) // 2
    v[..., 0] = c[..., 0]
    v[..., 1 : 1 + nh].real = c[..., 1 : 1 + 2 * nh : 2]
    v[..., 1 : 1 + nh].imag = c[..., 2 : 2 + 2 * nh : 2]
    if n % 2 == 0:
        v[..., n // 2] = c[..., n - 1]
    return v


def _ccs_unpack(c: np.ndarray, out: np.ndarray, unit: complex = 1.0) -> None:
    """OpenCV's CCS spectra of real (..., h, w) planes -> ``out`` (..., h, w//2+1), ``rfft2``'s
    layout.

    CCS keeps the columns of frequencies 1 .. (w-1)//2 as interleaved (re, im) pairs, and packs
    the self-conjugate columns (frequency 0, and w/2 for even w) as 1-D real spectra along y.
    ``unit`` (a complex factor) multiplies the spectrum before those columns are extended to
    their negative frequencies, so that the result stays Hermitian there.
    """
    h, w = c.shape[-2:]
    mi = (w - 1) // 2
    inner = c[..., 1 : 1 + 2 * mi].view(np.complex64)
    if unit == 1.0:
        out[..., 1 : 1 + mi] = inner
    else:
        np.multiply(inner, np.complex64(unit), out=out[..., 1 : 1 + mi])
    nh = (h - 1) // 2
    for src, dst in _self_conjugate_columns(w):
        v = _ccs_column_to_half(c[..., src], h)
        if unit != 1.0:
            v *= np.complex64(unit)
        out[..., : h // 2 + 1, dst] = v
        out[..., h - nh :, dst] = np.conj(v[..., 1 : 1 + nh])[..., ::-1]


def _set_ccs_column(c: np.ndarray, dst: int, v: np.ndarray) -> None:
    """Pack the frequencies 0 .. h//2 ``v`` (..., h//2+1) of self-conjugate columns into CCS
    column ``dst`` of ``c`` (..., h, w) (real parts only where CCS has room for nothing else:
    frequency 0 and h/2)."""
    h = c.shape[-2]
    nh = (h - 1) // 2
    c[..., 0, dst] = v[..., 0].real
    c[..., 1 : 1 + 2 * nh : 2, dst] = v[..., 1 : 1 + nh].real
    c[..., 2 : 2 + 2 * nh : 2, dst] = v[..., 1 : 1 + nh].imag
    if h % 2 == 0:
        c[..., h - 1, dst] = v[..., h // 2].real


def _ccs_pack(s: np.ndarray, w: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Inverse of :func:`_ccs_unpack` for (..., h, w//2+1) spectra times an optional ``mask``
    (real or complex, (h, w//2+1), broadcasting against them): the (..., h, w) CCS planes.

    The product is written straight into the plane (no intermediate spectrum). The
    self-conjugate columns keep their Hermitian part, ``(S[k] + conj S[-k]) / 2``, which is
    what a complex-to-real inverse transform uses of them (so the result equals ``irfft2``'s).
    """
    h = s.shape[-2]
    c = np.empty(s.shape[:-2] + (h, w), dtype=np.float32)
    mi = (w - 1) // 2
    inner = c[..., 1 : 1 + 2 * mi].view(np.complex64)
    if mask is None:
        inner[:] = s[..., 1 : 1 + mi]
    else:
        np.multiply(s[..., 1 : 1 + mi], mask[:, 1 : 1 + mi], out=inner)
    nh = (h - 1) // 2
    herm = np.empty(s.shape[:-2] + (h // 2 + 1,), dtype=np.complex64)
    for dst, src in _self_conjugate_columns(w):
        col = s[..., src] if mask is None else s[..., src] * mask[:, src]
        herm[..., 0] = col[..., 0]
        mirrored = np.conj(col[..., h - nh :][..., ::-1])
        herm[..., 1 : 1 + nh] = 0.5 * (col[..., 1 : 1 + nh] + mirrored)
        if h % 2 == 0:
            herm[..., h // 2] = col[..., h // 2]
        _set_ccs_column(c, dst, herm)
    return c


def _self_conjugate_columns(w: int) -> list[tuple[int, int]]:
    """(CCS column, rfft column) of the columns CCS packs: frequency 0, and w/2 for an even w."""
    return [(0, 0)] + ([(w - 1, w // 2)] if w % 2 == 0 else [])


def _irfft_plane(spec: np.ndarray, out: np.ndarray, mask: np.ndarray | None = None) -> None:
    """``out[:] = irfft2(spec * mask)`` for one (h, w//2+1) spectrum, with OpenCV."""
    cv2.dft(_ccs_pack(spec, out.shape[1], mask), dst=out, flags=_CV_INVERSE)


def _ccs_gain(mask: np.ndarray, w: int, parity: float = 1.0) -> np.ndarray:
    """A real (h, w//2+1) mask laid out like a CCS spectrum: (h, w) float32.

    Each packed value (the real or imaginary part of a frequency) gets that frequency's gain,
    so that an elementwise product with a CCS spectrum is the spectrum times the mask. On the
    packed self-conjugate columns only frequencies ky >= 0 are stored, the others being their
    conjugates: a real output sees there the part of the mask of the given ``parity`` in ky
    (even, +1, for a mask applied as it is; odd, -1, for a mask then multiplied by +-j), so that
    part is what the columns get.
    """
    h = mask.shape[0]
    g = np.empty((h, w), dtype=np.float32)
    mi = (w - 1) // 2
    g[:, 1 : 1 + 2 * mi] = np.repeat(mask[:, 1 : 1 + mi], 2, axis=1)
    nh = (h - 1) // 2
    rows = np.arange(h // 2 + 1)
    for dst, src in _self_conjugate_columns(w):
        col = 0.5 * (mask[rows, src] + parity * mask[(-rows) % h, src])
        g[0, dst] = col[0]
        g[1 : 1 + 2 * nh : 2, dst] = col[1 : 1 + nh]
        g[2 : 2 + 2 * nh : 2, dst] = col[1 : 1 + nh]
        if h % 2 == 0:
            g[h - 1, dst] = col[h // 2]
    return g


def _ccs_scaled(s: np.ndarray, w: int, unit: complex) -> np.ndarray:
    """``unit`` times a (h, w//2+1) spectrum, in CCS layout, without symmetrising anything.

    The self-conjugate columns keep their frequencies ky >= 0 as they are (real parts where
    CCS has room for nothing else); a gain of :func:`_ccs_gain` with the parity of ``unit``
    then turns the plane into the packed spectrum of ``unit * mask * s``.
    """
    h = s.shape[0]
    c = np.empty((h, w), dtype=np.float32)
    mi = (w - 1) // 2
    np.multiply(s[:, 1 : 1 + mi], np.complex64(unit), out=c[:, 1 : 1 + 2 * mi].view(np.complex64))
    for dst, src in _self_conjugate_columns(w):
        _set_ccs_column(c, dst, s[: h // 2 + 1, src] * np.complex64(unit))
    return c


def _ccs_to_half(c: np.ndarray, unit: complex = 1.0) -> np.ndarray:
    """``unit`` times CCS planes (..., h, w), as new (..., h, w//2+1) complex64 ``rfft2``
    spectra."""
    out = np.empty(c.shape[:-1] + (c.shape[-1] // 2 + 1,), dtype=np.complex64)
    _ccs_unpack(c, out, unit)
    return out


def _band_of(levels: list[np.ndarray], plane: int, i: int, b: int) -> np.ndarray:
    """Band ``b`` of scale ``i`` of one plane of stacked levels (``levels[i][plane, b]``)."""
    return levels[i][plane, b]


def _use_opencv() -> bool:
    return FFT_BACKEND == "opencv" and _workers() == 1


def _irfft2(spec: np.ndarray, shape: tuple[int, int], own: bool = False) -> np.ndarray:
    """Inverse real 2-D FFT over the last two axes; ``own=True`` lets it overwrite ``spec``.

    With pocketfft, a complex inverse along the rows followed by the real inverse along the
    columns is ~20 % faster than its ``irfft2`` (measured on 12 x 512² float32 bands).
    """
    if _use_opencv():
        h, w = shape
        planes = spec.reshape((-1,) + spec.shape[-2:])
        out = np.empty((planes.shape[0], h, w), dtype=np.float32)
        for i, plane in enumerate(planes):
            _irfft_plane(plane, out[i])
        return out.reshape(spec.shape[:-2] + (h, w))
    if FFT_BACKEND != "pocketfft" and _fftw is not None:
        return _fftw.irfft2(spec, s=shape, overwrite_x=own, workers=_workers())
    tmp = sfft.ifft(spec, axis=-2, overwrite_x=own, workers=_workers())
    return sfft.irfft(tmp, n=shape[1], axis=-1, overwrite_x=True, workers=_workers())


def _rfft2(x: np.ndarray) -> np.ndarray:
    """Real 2-D FFT over the last two axes: (..., h, w) float32 -> (..., h, w//2+1) complex64."""
    if _use_opencv():
        h, w = x.shape[-2:]
        planes = np.ascontiguousarray(x, dtype=np.float32).reshape(-1, h, w)
        out = np.empty((planes.shape[0], h, w // 2 + 1), dtype=np.complex64)
        for i, plane in enumerate(planes):
            _ccs_unpack(cv2.dft(plane, flags=_CV_FORWARD), out[i])
        return out.reshape(x.shape[:-2] + out.shape[-2:])
    if FFT_BACKEND != "pocketfft" and _fftw is not None:
        return _fftw.rfft2(x, workers=_workers())
    return sfft.rfft2(x, workers=_workers())


def pyramid_height(shape: tuple[int, int]) -> int:
    """Number of oriented scales for an image of ``shape`` (pyrtools' ``height='auto'``).

    Parameters
    ----------
    shape : (H, W) ints
        Image size in pixels.

    Returns
    -------
    int
        ``floor(log2(min(H, W))) - 2`` (may be <= 0 for tiny images).
    """
    return int(math.floor(math.log2(min(shape)))) - 2


def _check_shape(shape: tuple[int, ...]) -> tuple[int, int]:
    if len(shape) != 2:
        raise ValueError(f"a steerable pyramid needs a 2-D shape (H, W), got {tuple(shape)}")
    h, w = (int(s) for s in shape)
    if h <= 0 or w <= 0:
        raise ValueError(f"image shape must be positive, got {(h, w)}")
    if min(h, w) < 8:
        raise ValueError(
            f"image {h}x{w} is too small for one pyramid scale: the shorter side needs >= 8 px"
        )
    if h % 2 or w % 2:
        raise ValueError(
            f"image {h}x{w} has an odd side; the steerable pyramid needs even sizes "
            "(crop or pad by one pixel)"
        )
    return h, w


def _raised_cosine_hi(log_rad: np.ndarray, upper: float) -> np.ndarray:
    """High-pass half of pyrtools' raised cosine: 0 below ``upper - 1``, 1 above ``upper``."""
    t = np.clip(log_rad - upper, -1.0, 0.0)
    return np.abs(np.cos(0.5 * np.pi * t))


def _raised_cosine_lo(log_rad: np.ndarray, upper: float) -> np.ndarray:
    """Its complement ``sqrt(1 - hi^2)``: 1 below ``upper - 1``, 0 above ``upper``."""
    t = np.clip(log_rad - upper, -1.0, 0.0)
    return np.abs(np.sin(0.5 * np.pi * t))


@dataclass(frozen=True)
class _Level:
    shape: tuple[int, int]  # spatial size of this scale's bands
    next_shape: tuple[int, int]  # the next (cropped) level's size
    band_spec_masks: np.ndarray  # (K, h, w//2+1) complex64: (-j)^(K-1) sqrt(c) cos^(K-1) · hi
    band_spec_masks_conj: np.ndarray  # their complex conjugates (for collapse)
    lo_mask: np.ndarray  # (h', w'//2+1) float32 on the next level's grid
    band_gains: np.ndarray  # (K, h, w) float32: the real masks sqrt(c) cos^(K-1) · hi, CCS layout
    unit_conj: complex  # conj((-j)^(K-1)): band_spec_masks_conj = unit_conj * band_gains


@dataclass(frozen=True)
class _Plan:
    shape: tuple[int, int]
    orientations: int
    hi0: np.ndarray  # (H, W//2+1) float32
    lo0: np.ndarray  # (H, W//2+1) float32
    hi0_gain: np.ndarray  # (H, W) float32: hi0 in CCS layout
    levels: tuple[_Level, ...]
    lowpass_shape: tuple[int, int]


def _grid(shape_full: tuple[int, int], shape: tuple[int, int]):
    """log2 radius and angle of the rfft grid of a level of size ``shape``.

    Frequencies are in pyrtools' units: the full image's Nyquist is 1 on each axis (so for a
    non-square image the radius is anisotropic, as in pyrtools).
    """
    big_h, big_w = shape_full
    h, w = shape
    ky = np.fft.fftfreq(h) * h  # integer frequency indices, same on every level
    kx = np.arange(w // 2 + 1, dtype=np.float64)
    fy = (2.0 * ky / big_h)[:, None]
    fx = (2.0 * kx / big_w)[None, :]
    rad = np.sqrt(fx**2 + fy**2)
    # pyrtools puts the DC at its neighbour's radius (one step along x) to avoid log2(0).
    rad[0, 0] = 2.0 / big_w
    angle = np.arctan2(np.broadcast_to(fy, rad.shape), np.broadcast_to(fx, rad.shape))
    return np.log2(rad), angle


@lru_cache(maxsize=16)
def _plan(shape: tuple[int, int], orientations: int) -> _Plan:
    h, w = shape
    n_scales = pyramid_height(shape)
    order = orientations - 1
    const = (
        (2 ** (2 * order)) * math.factorial(order) ** 2 / (orientations * math.factorial(2 * order))
    )
    log_rad, angle = _grid(shape, shape)
    hi0 = _raised_cosine_hi(log_rad, 0.0).astype(np.float32)
    lo0 = _raised_cosine_lo(log_rad, 0.0).astype(np.float32)
    levels = []
    cur = (h, w)
    for i in range(n_scales):
        upper = -float(i + 1)  # transition band of this scale: log2 r in [upper - 1, upper]
        himask = _raised_cosine_hi(log_rad, upper)
        bands = np.empty((orientations,) + log_rad.shape, dtype=np.float32)
        for b in range(orientations):
            bands[b] = math.sqrt(const) * np.cos(angle - np.pi * b / orientations) ** order * himask
        nxt = (-(-cur[0] // 2), -(-cur[1] // 2))  # ceil(h/2), as pyrtools' crop
        log_rad, angle = _grid(shape, nxt)
        lomask = _raised_cosine_lo(log_rad, upper).astype(np.float32)
        # (-j)^order makes the odd angular masks Hermitian, so the bands are real.
        cmask = (bands * (-1j) ** order).astype(np.complex64)
        unit_conj = complex(np.conj((-1j) ** order))
        parity = 1.0 if order % 2 == 0 else -1.0  # conj(unit) / unit
        levels.append(
            _Level(
                shape=cur,
                next_shape=nxt,
                band_spec_masks=cmask,
                band_spec_masks_conj=np.conj(cmask),
                lo_mask=lomask,
                band_gains=np.stack(
                    [_ccs_gain(bands[b], cur[1], parity) for b in range(orientations)]
                ),
                unit_conj=unit_conj,
            )
        )
        cur = nxt
    hi0_gain = _ccs_gain(hi0, w)
    for arr in [hi0, lo0, hi0_gain] + [
        a
        for lv in levels
        for a in (lv.band_spec_masks, lv.band_spec_masks_conj, lv.lo_mask, lv.band_gains)
    ]:
        arr.setflags(write=False)
    return _Plan(
        shape=(h, w),
        orientations=orientations,
        hi0=hi0,
        lo0=lo0,
        hi0_gain=hi0_gain,
        levels=tuple(levels),
        lowpass_shape=cur,
    )


def _energy_root(shape: tuple[int, int]) -> np.ndarray:
    """The square roots of Parseval's weights of a CCS plane (h, w): float32.

    For a real plane ``x`` with CCS spectrum ``c``, ``sum(x**2) = sum(weights * c**2) / (h*w)``:
    a value of a complex column stands for its frequency and the mirrored one (weight 2); the
    packed self-conjugate columns hold real values at frequency 0 and h/2 (weight 1) and (re,
    im) pairs of the others, each standing for two frequencies (weight 2).
    """
    h, w = shape
    weights = np.full((h, w), 2.0, dtype=np.float32)
    for dst, _ in _self_conjugate_columns(w):
        weights[0, dst] = 1.0
        if h % 2 == 0:
            weights[h - 1, dst] = 1.0
    return np.sqrt(weights)


@lru_cache(maxsize=64)
def _root(shape: tuple[int, int]) -> np.ndarray:
    """:func:`_energy_root` of ``shape``, computed once (read-only)."""
    root = _energy_root(shape)
    root.setflags(write=False)
    return root


@dataclass(frozen=True)
class _SpectralPlan:
    roots: tuple[np.ndarray, ...]  # per scale, (h_i, w_i) float32: _energy_root of its grid
    band_gains: np.ndarray  # (K, H, W) float32: scale 0's collapse gains, times lo0, over root
    level_gains: tuple[np.ndarray, ...]  # per scale, (K, h_i, w_i): its band gains over its root
    spectrum_gains: tuple[np.ndarray, ...]  # per scale: its band gains times its root


def _ccs_times_unit(c: np.ndarray, unit: complex) -> None:
    """Multiply CCS planes (..., h, w) in place by ``unit``, one of 1, -1, j, -j, where the
    product is the packed spectrum of a real plane (as the parity of the masks makes it).

    Every (re, im) pair (the complex columns, and the packed self-conjugate columns' pairs
    along y) is multiplied as a complex number; the packed real values (frequency 0 and h/2
    of those columns) keep their real part: 0 for +-j.
    """
    u = complex(unit)
    if u == 1:
        return
    if u == -1:
        np.negative(c, out=c)
        return
    if u not in (1j, -1j):
        raise ValueError(f"a CCS plane can be multiplied by 1, -1, j or -j, not {unit!r}")
    h, w = c.shape[-2:]
    mi = (w - 1) // 2
    np.multiply(
        c[..., 1 : 1 + 2 * mi].view(np.complex64),
        np.complex64(u),
        out=c[..., 1 : 1 + 2 * mi].view(np.complex64),
    )
    nh = (h - 1) // 2
    for dst, _ in _self_conjugate_columns(w):
        re = c[..., 1 : 1 + 2 * nh : 2, dst].copy()
        im = c[..., 2 : 2 + 2 * nh : 2, dst]
        sign = np.float32(1.0 if u == 1j else -1.0)
        # (re + j im) * (+-j) = -+im +- j re
        c[..., 1 : 1 + 2 * nh : 2, dst] = -sign * im
        c[..., 2 : 2 + 2 * nh : 2, dst] = sign * re
        c[..., 0, dst] = 0.0
        if h % 2 == 0:
            c[..., h - 1, dst] = 0.0


@lru_cache(maxsize=16)
def _spectral_plan(shape: tuple[int, int], orientations: int) -> _SpectralPlan:
    p = _plan(shape, orientations)
    roots = tuple(_root(lv.shape) for lv in p.levels)
    # scale 0's bands are collapsed straight into the last spectrum: lo0 folded into their gains
    lo0 = _ccs_gain(p.lo0, shape[1])
    plan = _SpectralPlan(
        roots=roots,
        band_gains=p.levels[0].band_gains * lo0 / roots[0],
        level_gains=tuple(lv.band_gains / r for lv, r in zip(p.levels, roots, strict=True)),
        spectrum_gains=tuple(lv.band_gains * r for lv, r in zip(p.levels, roots, strict=True)),
    )
    for arr in (plan.band_gains, *plan.level_gains, *plan.spectrum_gains):
        arr.setflags(write=False)
    return plan


def _crop(spec: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Keep the frequencies of an rfft spectrum (..., h, w//2+1) that a (h', w') grid holds."""
    hp, wp = shape
    pos = hp - hp // 2  # rows of frequencies 0 .. ceil(h'/2)-1, then the negative ones
    rows = np.concatenate([spec[..., :pos, :], spec[..., spec.shape[-2] - hp // 2 :, :]], axis=-2)
    return rows[..., : wp // 2 + 1]


def _embed(spec: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Adjoint of :func:`_crop`: zero-pad a small rfft spectrum into the grid of ``shape``."""
    h, w = shape
    hp = spec.shape[-2]
    out = np.zeros(spec.shape[:-2] + (h, w // 2 + 1), dtype=spec.dtype)
    pos = hp - hp // 2
    out[..., :pos, : spec.shape[-1]] = spec[..., :pos, :]
    if hp // 2:
        out[..., h - hp // 2 :, : spec.shape[-1]] = spec[..., pos:, :]
    return out


class SteerablePyramid:
    """Real steerable pyramid of ``shape``-sized images, all scales (pyrtools-compatible).

    Parameters
    ----------
    shape : (H, W) ints
        Image size in pixels; both even, shorter side >= 8.
    orientations : int
        Oriented bands per scale (pyrtools' ``order + 1``); default 4.

    Attributes
    ----------
    n_scales : int
        Oriented scales, ``floor(log2(min(H, W))) - 2``.
    band_shapes : list of (h, w)
        Shape of every subband in :meth:`decompose`'s order.

    Notes
    -----
    :meth:`decompose` returns ``[highpass, s0b0, s0b1, ..., s0b(K-1), s1b0, ..., lowpass]``:
    ``2 + K * n_scales`` arrays. Scale ``s`` has size ``ceil(H / 2^s) x ceil(W / 2^s)``; the
    low-pass residual is one halving smaller again. Coefficients are scaled as pyrtools scales
    them (a crop of the spectrum without renormalisation: each halving multiplies a constant by 4).
    Inputs may carry leading batch axes (``(..., H, W)``), handled in one FFT call.

    Examples
    --------
    >>> pyr = SteerablePyramid((64, 64))
    >>> bands = pyr.decompose(np.random.rand(64, 64).astype(np.float32))
    >>> len(bands), bands[1].shape, bands[-1].shape
    (18, (64, 64), (4, 4))
    """

    def __init__(self, shape: tuple[int, int], orientations: int = 4) -> None:
        if int(orientations) != orientations or not 1 <= orientations <= 16:
            raise ValueError(f"orientations must be an integer in 1..16, got {orientations!r}")
        self.shape = _check_shape(tuple(shape))
        self.orientations = int(orientations)
        self._plan = _plan(self.shape, self.orientations)
        self.n_scales = len(self._plan.levels)
        self.band_shapes: list[tuple[int, int]] = [self.shape]
        for lv in self._plan.levels:
            self.band_shapes += [lv.shape] * self.orientations
        self.band_shapes.append(self._plan.lowpass_shape)

    @property
    def n_bands(self) -> int:
        """Number of subbands, ``2 + orientations * n_scales``."""
        return len(self.band_shapes)

    def _check_input(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim < 2 or x.shape[-2:] != self.shape:
            raise ValueError(
                f"expected an image of shape {self.shape} (optionally with leading batch axes), "
                f"got {x.shape}"
            )
        if not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
            raise ValueError(f"expected a real numeric image, got dtype {x.dtype}")
        x = x.astype(np.float32, copy=False)
        if not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0]
            raise ValueError(
                f"image has non-finite values (first at index {tuple(int(i) for i in bad)}: "
                f"{x[tuple(bad)]})"
            )
        return x

    def decompose(self, x: np.ndarray) -> list[np.ndarray]:
        """Split an image into its subbands.

        Parameters
        ----------
        x : (..., H, W) array
            Image(s), converted to float32; must be finite.

        Returns
        -------
        list of (..., h, w) float32 arrays
            High-pass residual, the oriented bands fine to coarse, low-pass residual.
        """
        hi, levels, lo = self.decompose_stacked(x)
        out = [hi]
        for level in levels:
            out.extend(level[..., b, :, :] for b in range(self.orientations))
        out.append(lo)
        return out

    def decompose_stacked(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """:meth:`decompose` with each scale's bands kept together.

        Returns
        -------
        highpass : (..., H, W) float32
        levels : list of (..., K, h, w) float32, fine to coarse
        lowpass : (..., h, w) float32
        """
        x = self._check_input(x)
        if _use_opencv():
            return self._decompose_planes(x)
        p = self._plan
        spec = _rfft2(x)
        hi = _irfft2(spec * p.hi0, self.shape, own=True)
        lo = spec * p.lo0
        del spec
        levels = []
        for lv in p.levels:
            bspec = lo[..., None, :, :] * lv.band_spec_masks  # (..., K, h, w//2+1)
            levels.append(_irfft2(bspec, lv.shape, own=True))
            del bspec
            lo = _crop(lo, lv.next_shape)
            lo *= lv.lo_mask
        return hi, levels, _irfft2(lo, p.lowpass_shape, own=True)

    def highpass(self, x: np.ndarray) -> np.ndarray:
        """The high-pass residual of ``x`` (..., H, W) alone: the first band of
        :meth:`decompose_stacked` without the others (two FFTs), float32.

        Applied to a change of that band, it gives the change it makes to the collapsed image
        (the collapse filters the band once more by the same mask).
        """
        x = self._check_input(x)
        if not _use_opencv():
            return _irfft2(_rfft2(x) * self._plan.hi0, self.shape, own=True)
        # the packed spectrum times the mask in its layout, as _decompose_planes does: no
        # unpacking to numpy's layout and back (a fifth of the cost at 512²)
        planes = np.ascontiguousarray(x).reshape((-1,) + self.shape)
        out = np.empty(planes.shape, dtype=np.float32)
        for j, plane in enumerate(planes):
            packed = cv2.dft(plane, flags=_CV_FORWARD)
            packed *= self._plan.hi0_gain
            cv2.dft(packed, dst=out[j], flags=_CV_INVERSE)
        return out.reshape(x.shape)

    def collapse(self, bands: list[np.ndarray]) -> np.ndarray:
        """Rebuild the image from its subbands (the adjoint of :meth:`decompose`, its inverse).

        Parameters
        ----------
        bands : list of (..., h, w) arrays
            As returned by :meth:`decompose` (possibly edited), same batch axes throughout.

        Returns
        -------
        (..., H, W) float32 array
        """
        if len(bands) != self.n_bands:
            raise ValueError(f"expected {self.n_bands} subbands, got {len(bands)}")
        bands = [np.asarray(b, dtype=np.float32) for b in bands]
        batch = bands[0].shape[:-2]
        for i, (b, shp) in enumerate(zip(bands, self.band_shapes, strict=True)):
            if b.shape != batch + shp:
                raise ValueError(f"subband {i} has shape {b.shape}, expected {batch + shp}")
        k = self.orientations
        levels = [
            np.stack(bands[1 + i * k : 1 + (i + 1) * k], axis=-3) for i in range(self.n_scales)
        ]
        return self.collapse_stacked(bands[0], levels, bands[-1])

    def collapse_stacked(
        self, highpass: np.ndarray, levels: list[np.ndarray], lowpass: np.ndarray
    ) -> np.ndarray:
        """Inverse of :meth:`decompose_stacked` (shapes are trusted; see :meth:`collapse`)."""
        if _use_opencv():
            return self._collapse_planes(highpass, levels, lowpass)
        p = self._plan
        spec = _rfft2(lowpass)
        for i in range(self.n_scales - 1, -1, -1):
            lv = p.levels[i]
            spec *= lv.lo_mask
            spec = _embed(spec, lv.shape)
            bspec = _rfft2(levels[i])
            bspec *= lv.band_spec_masks_conj
            spec += bspec.sum(axis=-3)
            del bspec
        spec *= p.lo0
        spec += _rfft2(highpass) * p.hi0
        return _irfft2(spec, self.shape, own=True)

    def decompose_spectral(
        self, x: np.ndarray, scales: int = 1
    ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """:meth:`decompose_stacked` with the ``scales`` finest scales' oriented bands left in
        the frequency domain.

        Those bands come as their spectra: OpenCV's packed ``CCS`` layout (real (h, w) planes,
        the band's size), each value times the square root of its Parseval weight, so that
        the sum of the squares of a spectrum is ``h * w`` times the sum of the squares of its
        band (:meth:`spectral_mean_square`). The high-pass residual, the other scales and the
        low-pass are the bands themselves. Everything is linear in ``x``: the blend of two
        images' spectra is the spectrum of their blend. :meth:`collapse_spectral` inverts it.
        Computed with OpenCV's DFT whatever :data:`FFT_BACKEND` says (one thread).

        Returns
        -------
        highpass : (..., H, W) float32
        levels : list of (..., K, h, w) float32, fine to coarse; ``levels[:scales]`` spectra
        lowpass : (..., h, w) float32
        """
        return self._decompose_planes(self._check_input(x), spectral=self._spectral(scales))

    def _spectral(self, scales: int) -> int:
        if not 1 <= int(scales) <= self.n_scales:
            raise ValueError(f"scales as spectra must be 1 to {self.n_scales}, got {scales}")
        return int(scales)

    @staticmethod
    def spectral_mean_square(spectrum: np.ndarray) -> float:
        """The mean square of the band whose spectrum (:meth:`decompose_spectral`), (h, w)
        float32, is given: by Parseval, without its inverse transform."""
        n = float(spectrum.shape[0] * spectrum.shape[1])
        return float(cv2.norm(spectrum, cv2.NORM_L2SQR)) / (n * n)

    @staticmethod
    def spectral_band(spectrum: np.ndarray) -> np.ndarray:
        """The band (h, w) float32 whose spectrum (:meth:`decompose_spectral`) is given."""
        root = _root((spectrum.shape[0], spectrum.shape[1]))
        out = np.empty(root.shape, dtype=np.float32)
        cv2.dft(np.divide(spectrum, root), dst=out, flags=_CV_INVERSE)
        return out

    def collapse_spectral(
        self,
        highpass: Callable[[], np.ndarray],
        spectra: Callable[[int], np.ndarray],
        bands: Callable[[int], np.ndarray],
        lowpass: np.ndarray,
        scales: int = 1,
    ) -> np.ndarray:
        """Inverse of :meth:`decompose_spectral` for a stack of planes (an image's channels,
        say), their bands made on demand, a scale at a time.

        Parameters
        ----------
        highpass : callable
            ``highpass()`` gives the high-pass residuals (C, H, W).
        spectra : callable
            ``spectra(i)`` gives the spectra (C, K, h_i, w_i) of scale ``i < scales``.
        bands : callable
            ``bands(i)`` gives the bands (C, K, h_i, w_i) of scale ``i >= scales``; asked for
            once each, coarse to fine.
        lowpass : (C, h, w) array
            The low-pass residuals.
        scales : int
            How many of the finest scales come as spectra.

        Returns
        -------
        (C, H, W) float32 array: each plane what the collapse of its own bands gives.
        """
        spectral = self._spectral(scales)
        p = self._plan
        sp = _spectral_plan(self.shape, self.orientations)
        k = self.orientations
        lows = np.ascontiguousarray(lowpass, dtype=np.float32)
        n = lows.shape[0]
        spec = _rfft2(lows)
        # sum_b rfft2(band_b) * conj(mask_b) = unit_conj * sum_b rfft2(band_b) * gain_b: real
        # gains, summed in CCS layout by one fused multiply-add per band (a plane at a time,
        # as OpenCV's DFT works); the masks and layout changes of every plane at once
        for i in range(self.n_scales - 1, 0, -1):
            lv = p.levels[i]
            spec *= lv.lo_mask
            spec = _embed(spec, lv.shape)
            acc = np.zeros((n, *lv.shape), dtype=np.float32)
            if i < spectral:  # spectra already: the gain over their root
                got = spectra(i)
                for j in range(n):
                    for b in range(k):
                        cv2.accumulateProduct(got[j, b], sp.level_gains[i][b], acc[j])
            else:
                got = bands(i)
                for j in range(n):
                    for b in range(k):
                        plane = np.ascontiguousarray(got[j, b], dtype=np.float32)
                        cv2.accumulateProduct(
                            cv2.dft(plane, flags=_CV_FORWARD), lv.band_gains[b], acc[j]
                        )
            del got
            spec += _ccs_to_half(acc, lv.unit_conj)
        # the whole last spectrum in CCS layout: scale 0's spectra (lo0 in their gains) times
        # the unit, the coarser scales' sum, the high-pass's DFT; one inverse DFT a plane
        lv = p.levels[0]
        spec *= lv.lo_mask
        acc = _ccs_pack(_embed(spec, lv.shape), self.shape[1], p.lo0)
        finest = np.zeros(acc.shape, dtype=np.float32)
        got = spectra(0)
        for j in range(n):
            for b in range(k):
                cv2.accumulateProduct(got[j, b], sp.band_gains[b], finest[j])
        del got
        _ccs_times_unit(finest, lv.unit_conj)
        acc += finest
        hi = highpass()
        out = np.empty((n, *self.shape), dtype=np.float32)
        for j in range(n):
            plane = np.ascontiguousarray(hi[j], dtype=np.float32)
            cv2.accumulateProduct(cv2.dft(plane, flags=_CV_FORWARD), p.hi0_gain, acc[j])
            cv2.dft(acc[j], dst=out[j], flags=_CV_INVERSE)
        return out

    # OpenCV's DFT works one plane at a time: the same transform, plane by plane, with each
    # mask applied while packing for (or unpacking from) the DFT.

    def _decompose_planes(
        self, x: np.ndarray, spectral: int = 0
    ) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        # spectral: the bands of that many finest scales stay packed spectra (decompose_spectral)
        p = self._plan
        gains = _spectral_plan(self.shape, self.orientations).spectrum_gains if spectral else ()
        lead = x.shape[:-2]
        planes = np.ascontiguousarray(x).reshape((-1,) + self.shape)
        n, k = planes.shape[0], self.orientations
        hi = np.empty((n,) + self.shape, dtype=np.float32)
        levels = [np.empty((n, k) + lv.shape, dtype=np.float32) for lv in p.levels]
        lo_out = np.empty((n,) + p.lowpass_shape, dtype=np.float32)
        for j, plane in enumerate(planes):
            packed = cv2.dft(plane, flags=_CV_FORWARD)
            spec = _ccs_to_half(packed)
            packed *= p.hi0_gain
            cv2.dft(packed, dst=hi[j], flags=_CV_INVERSE)
            lo = spec * p.lo0
            del spec, packed
            for i, lv in enumerate(p.levels):
                # band b = irfft2(lo * unit * gain_b): the unit once per scale, real gains
                scaled = _ccs_scaled(lo, lv.shape[1], np.conj(lv.unit_conj))
                product = np.empty_like(scaled)
                for b in range(k):
                    if i < spectral:  # the spectrum, times the root of Parseval's weights
                        np.multiply(scaled, gains[i][b], out=levels[i][j, b])
                        continue
                    np.multiply(scaled, lv.band_gains[b], out=product)
                    cv2.dft(product, dst=levels[i][j, b], flags=_CV_INVERSE)
                lo = _crop(lo, lv.next_shape)
                lo *= lv.lo_mask
            _irfft_plane(lo, lo_out[j])
        return (
            hi.reshape(lead + self.shape),
            [lvl.reshape(lead + lvl.shape[1:]) for lvl in levels],
            lo_out.reshape(lead + p.lowpass_shape),
        )

    def _collapse_planes(
        self, highpass: np.ndarray, levels: list[np.ndarray], lowpass: np.ndarray
    ) -> np.ndarray:
        p = self._plan
        lead = highpass.shape[:-2]
        hi = np.ascontiguousarray(highpass, dtype=np.float32).reshape((-1,) + self.shape)
        lvls = [
            np.ascontiguousarray(lvl, dtype=np.float32).reshape((-1, self.orientations) + lv.shape)
            for lvl, lv in zip(levels, p.levels, strict=True)
        ]
        los = np.ascontiguousarray(lowpass, dtype=np.float32).reshape((-1,) + p.lowpass_shape)
        out = np.empty(hi.shape, dtype=np.float32)
        for j in range(hi.shape[0]):
            self._collapse_plane(hi[j].view, partial(_band_of, lvls, j), los[j], out[j])
        return out.reshape(lead + self.shape)

    def _collapse_plane(
        self,
        highpass: Callable[[], np.ndarray],
        band: Callable[[int, int], np.ndarray],
        lowpass: np.ndarray,
        out: np.ndarray,
    ) -> None:
        """Collapse one plane into ``out``, asking for each band when its DFT is next.

        ``band(i, b)`` (scale ``i``, orientation ``b``) and ``highpass()`` are called once each,
        coarse to fine, and their result is transformed at once: a band made on demand (matched
        to a histogram, say) is still in the cache when its DFT reads it.
        """
        p = self._plan
        spec = _rfft2(lowpass)
        for i in range(self.n_scales - 1, -1, -1):
            lv = p.levels[i]
            spec *= lv.lo_mask
            spec = _embed(spec, lv.shape)
            # sum_b rfft2(band_b) * conj(mask_b) = unit_conj * sum_b rfft2(band_b) * gain_b:
            # real gains, summed in CCS layout by one fused multiply-add per band
            acc = np.zeros(lv.shape, dtype=np.float32)
            for b in range(self.orientations):
                plane = np.ascontiguousarray(band(i, b), dtype=np.float32)
                cv2.accumulateProduct(cv2.dft(plane, flags=_CV_FORWARD), lv.band_gains[b], acc)
            spec += _ccs_to_half(acc, lv.unit_conj)
        spec *= p.lo0
        hi = np.ascontiguousarray(highpass(), dtype=np.float32)
        hi_spec = cv2.dft(hi, flags=_CV_FORWARD)
        hi_spec *= p.hi0_gain
        spec += _ccs_to_half(hi_spec)
        _irfft_plane(spec, out)

    def collapse_on_demand(
        self,
        highpass: Callable[[], np.ndarray],
        band: Callable[[int, int], np.ndarray],
        lowpass: np.ndarray,
    ) -> np.ndarray:
        """:meth:`collapse_stacked` of one plane whose bands are made on demand.

        Parameters
        ----------
        highpass : callable
            ``highpass()`` gives the (H, W) high-pass residual.
        band : callable
            ``band(i, b)`` gives the band of scale ``i`` and orientation ``b``, shape
            ``(h_i, w_i)``; each is asked for once, coarse to fine, just before its DFT.
        lowpass : (h, w) array
            The low-pass residual.

        Returns
        -------
        (H, W) float32 array, equal to ``collapse_stacked`` of the same bands.
        """
        if not _use_opencv():
            levels = [
                np.stack([band(i, b) for b in range(self.orientations)])
                for i in range(self.n_scales - 1, -1, -1)
            ][::-1]
            return self.collapse_stacked(highpass(), levels, lowpass)
        out = np.empty(self.shape, dtype=np.float32)
        self._collapse_plane(highpass, band, np.asarray(lowpass, dtype=np.float32), out)
        return out
