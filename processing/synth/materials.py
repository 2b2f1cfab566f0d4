"""Virtual materials: procedural mesostructure rendered as ground-truth BTF slices.

Each material is a tileable height field with an albedo (and, for fabrics, a fibre direction) on
a periodic grid covering one board (see :mod:`processing.synth.heightfield`). A slice is
rendered in rectified texture space, the layout of the Bonn BTF data: texel (u, v) holds what the
view ray through the reference-plane point (u, v) sees. The renderer

- marches every view ray into the height field (parallax and masking: at grazing views the ray
  stops on the tops of the yarn, the valleys are hidden),
- looks the light up in horizon maps precomputed for 24 azimuths (cast shadows, with a soft
  edge of a few degrees like a flash of finite size),
- shades with a diffuse albedo plus a mild glossy lobe: a Kajiya–Kay lobe along the fibre
  direction for fabrics, a Blinn–Phong lobe for the flat control and the plaster,
- supersamples every texel and blurs along the view azimuth by the camera pixel's footprint
  (``footprint_texels`` · (1/cos θ_v − 1) texels beyond the top view's; 1 texel per camera
  pixel seen square on unless the material is built with another factor), so grazing views
  blur as they do in rectified photographs.

Values are reflectance factors π·L/E (docs/INTERFACES.md): a flat white Lambertian is 1.0 for
every light and view. Rendering is deterministic in (name, seed).

References
----------
Ngan & Durand, "Statistical Acquisition of Texture Appearance", EGSR 2006, Sec. 4 (validation on
dense BTFs); Kajiya & Kay, "Rendering fur with three dimensional textures", SIGGRAPH 1989;
Sloan & Cohen, "Interactive horizon mapping", EGWR 2000.
"""

from __future__ import annotations

import functools
import math
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from processing.btf.footprint import FOOTPRINT_META_KEY
from processing.core.directions import to_vector
from processing.core.errors import Cancelled
from processing.core.progress import CancelToken, Progress, ProgressCallback
from processing.synth import heightfield
from processing.synth.heightfield import Surface

MATERIALS: tuple[str, ...] = ("knit", "corduroy", "carpet", "plaster", "flat")
"""Names accepted by :func:`get_material`."""

_N_AZIMUTHS = 24  # horizon-map azimuths, every 15°
_SHADOW_SOFTNESS_DEG = 2.0  # half width of the shadow edge (a flash of finite size)
_MAX_THETA_I_DEG = 89.0  # cos θ_i is clamped here so that grazing lights stay finite
_MAX_BLUR = 8.0  # longest footprint blur, in texels (θ_v ≈ 83°)
_MAX_SUPERSAMPLE = 8  # the most rays per texel and axis that small slices get
_STEP_TEXELS = 2.0  # ray-marching step, in grid texels of horizontal travel
_HORIZON_CACHE_BYTES = 24e6  # horizon lookups kept per view (most recently used azimuths)


@dataclass(frozen=True)
class Reflectance:
    """The glossy part of a material's reflectance (the diffuse part is the albedo map).

    Attributes
    ----------
    fibre_ks, fibre_exp : float
        Kajiya–Kay lobe ``fibre_ks · max(0, sin(t,l) sin(t,v) − (t·l)(t·v))^fibre_exp`` around
        the specular cone of the fibre direction t; 0 disables it.
    phong_ks, phong_exp : float
        Blinn–Phong lobe ``phong_ks · max(0, n·h)^phong_exp``; 0 disables it.
    shadow_floor : float
        Light that still reaches a shadowed point of the diffuse term, as a fraction: fibres
        are translucent and scatter light into their own shadows, so a fabric's cast shadows
        are not black.
    """

    fibre_ks: float = 0.0
    fibre_exp: float = 1.0
    phong_ks: float = 0.0
    phong_exp: float = 1.0
    shadow_floor: float = 0.0


@dataclass
class _Level:
    """The material's fields at one grid resolution (a mip level)."""

    res: int
    height: np.ndarray  # (G, G) float32, tile units
    albedo: np.ndarray  # (G, G, 3)
    normal: np.ndarray  # (G, G, 3)
    tangent: np.ndarray | None  # (G, G, 3)
    horizon_mean: list[np.ndarray]  # _N_AZIMUTHS × (G, G): horizon elevation, radians
    horizon_spread: list[np.ndarray]  # same: its spread over the finest texels within
    hmin: float
    hmax: float


@dataclass
class _Hit:
    """Where the view rays of one view landed (supersampled grid of n × n rays)."""

    level: _Level  # the level the attributes and horizons come from
    n: int
    mx: np.ndarray  # (n, n) float32 x of the hit in that level's grid coordinates
    my: np.ndarray
    albedo: np.ndarray  # (3, M)
    normal: np.ndarray  # (3, M), area-averaged (not unit) on coarse levels
    tangent: np.ndarray | None  # (3, M) unit
    view: np.ndarray  # (3,) float32
    theta_v_deg: float
    phi_v_deg: float
    # per azimuth: horizon mean and spread (None on the finest level) at the hits, LRU
    horizon_cache: OrderedDict[int, tuple[np.ndarray, np.ndarray | None]]
    fibre_terms: tuple[np.ndarray, np.ndarray] | None = None  # t·v and sin(t, v)


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear lookup of a periodic grid at float grid coordinates.

    OpenCV's BORDER_WRAP makes the lookup periodic for coordinates a few periods outside the
    grid as well (checked to ±3 periods), so no explicit (slow) modulo is needed.
    """
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def _remap_flat(img: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """:func:`_remap` at 1-D coordinate lists (N,), returning (N,) values."""
    width = 4096  # OpenCV maps must stay under 32767 columns
    pad = (-px.size) % width
    rows_x = np.pad(px, (0, pad)).reshape(-1, width)
    rows_y = np.pad(py, (0, pad)).reshape(-1, width)
    out = _remap(img, rows_x, rows_y).reshape(-1)
    return out[: px.size]


def _wrap_coords(m: np.ndarray, res: int) -> np.ndarray:
    """Grid coordinates as float32, folded into [0, res) only if they stray far (> 2 periods)."""
    m = np.asarray(m, dtype=np.float32)
    if m.size and (float(m.min()) < -2 * res or float(m.max()) > 3 * res):
        m = np.mod(m, np.float32(res)).astype(np.float32)
    return m


def _normals(height: np.ndarray) -> np.ndarray:
    """Unit normals (G, G, 3) of a periodic height field in tile units (central differences)."""
    g = height.shape[0]
    hx = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * (g / 2.0)
    hy = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) * (g / 2.0)
    n = np.stack([-hx, -hy, np.ones_like(height)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


def _horizons(height: np.ndarray) -> list[np.ndarray]:
    """Horizon maps: for each of _N_AZIMUTHS azimuths, the horizon's elevation (radians, ≥ 0).

    Sampled at every texel out to 24 texels, then at geometrically spaced distances out to where
    an 8° light could still be blocked by the highest relief, capped at half a tile.
    """
    g = height.shape[0]
    relief = float(height.max() - height.min())
    if relief <= 0:
        return [np.zeros_like(height) for _ in range(_N_AZIMUTHS)]
    r_max = min(g / 2.0, relief * g / math.tan(math.radians(8.0)))
    # every texel out to 24 (thin fibres must not slip between samples), then geometric
    near = np.arange(1.0, min(24.0, r_max) + 1.0)
    far = np.geomspace(25.0, r_max, 12) if r_max > 25.0 else np.zeros(0)
    radii = np.unique(np.concatenate([near, np.round(far)]))
    gx, gy = np.meshgrid(np.arange(g, dtype=np.float32), np.arange(g, dtype=np.float32))
    out = []
    for k in range(_N_AZIMUTHS):
        a = 2 * math.pi * k / _N_AZIMUTHS
        ca, sa = math.cos(a), math.sin(a)
        best = np.zeros_like(height)
        for r in radii:
            shifted = _remap(height, _wrap_coords(gx + r * ca, g), _wrap_coords(gy + r * sa, g))
            np.maximum(best, (shifted - height) * np.float32(g / r), out=best)
        out.append(np.arctan(best).astype(np.float32))
    return out


def _line_kernel(length: float, dx: float, dy: float) -> np.ndarray:
    """A normalised box filter of ``length`` samples along (dx, dy), splatted bilinearly."""
    half = int(math.ceil(length / 2)) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.float64)
    ts = np.linspace(-length / 2, length / 2, max(8, int(length * 8)))
    for t in ts:
        x, y = half + t * dx, half + t * dy
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        k[y0, x0] += (1 - fx) * (1 - fy)
        k[y0, x0 + 1] += fx * (1 - fy)
        k[y0 + 1, x0] += (1 - fx) * fy
        k[y0 + 1, x0 + 1] += fx * fy
    return (k / k.sum()).astype(np.float32)


def _check_direction(d: Sequence[float], what: str) -> tuple[float, float]:
    try:
        theta, phi = float(d[0]), float(d[1])
    except (TypeError, IndexError, ValueError):
        raise ValueError(f"{what} must be (θ, φ) in degrees, got {d!r}") from None
    if not (math.isfinite(theta) and math.isfinite(phi)) or not 0.0 <= theta <= 90.0:
        raise ValueError(f"{what} θ must be within [0, 90] degrees, got {d!r}")
    return theta, phi


def _check_size(size: int, supersample: int) -> None:
    if int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer, got {size!r}")
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample!r}")


def _dot(planar: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Dot products (M,) of planar vectors (3, M) with one vector (3,)."""
    return np.einsum("i,ij->j", vec, planar)


def _power(x: np.ndarray, exponent: float) -> np.ndarray:
    """x ** exponent, by repeated squaring for whole exponents (much faster than np.power)."""
    e = float(exponent)
    if e != int(e) or not 0 < e <= 256:
        return np.power(x, np.float32(e))
    k = int(e)
    out = None
    base = x
    own = False  # whether base is a temporary of ours (squared in place)
    while k:
        if k & 1:
            if out is None:
                out = base.copy() if k > 1 else base
            else:
                out *= base
        k >>= 1
        if k:
            if own:
                np.multiply(base, base, out=base)
            else:
                base = base * base
                own = True
    assert out is not None
    return out


def _smoothstep01(x: np.ndarray) -> np.ndarray:
    """3x² − 2x³ of x clipped to [0, 1]; ``x`` (float32) is overwritten."""
    np.clip(x, 0.0, 1.0, out=x)
    y = x * x
    x *= np.float32(-2.0)
    x += np.float32(3.0)
    y *= x
    return y


class Material:
    """A virtual material that renders ground-truth BTF slices.

    Build one with :func:`get_material`. Rendering is deterministic: the same (name, seed)
    always gives the same slices.

    Parameters
    ----------
    name : str
        The material's name (one of :data:`MATERIALS`).
    seed : int
        The seed its mesostructure was generated from.
    surface : Surface
        Height, albedo and fibre direction on the finest grid.
    reflectance : Reflectance
        The glossy lobes.
    description : str
        One line for people.
    footprint_texels : float
        Texels one camera pixel covers seen square on: a view at θ_v is blurred along its
        azimuth by ``footprint_texels (1/cos θ_v − 1)`` texels (at most 8). 1 is the rig's
        camera; 0 renders in texture space with no footprint blur at all.
    """

    def __init__(
        self,
        name: str,
        seed: int,
        surface: Surface,
        reflectance: Reflectance,
        description: str = "",
        footprint_texels: float = 1.0,
    ) -> None:
        r = surface.height.shape[0]
        if surface.height.shape != (r, r) or surface.albedo.shape != (r, r, 3):
            raise ValueError(f"surface grids must be square, got {surface.height.shape}")
        self.name = name
        self.seed = seed
        self.surface = surface
        self.reflectance = reflectance
        self.description = description
        if not (math.isfinite(footprint_texels) and footprint_texels >= 0.0):
            raise ValueError(f"footprint_texels must be >= 0, got {footprint_texels!r}")
        self.footprint_texels = float(footprint_texels)
        self.reference_height = float(surface.height.mean())
        self._levels: dict[int, _Level] = {}
        # materials are shared (get_material caches them): build each level once, even when
        # several threads render at the same time
        self._levels_lock = threading.RLock()

    def __repr__(self) -> str:
        extra = (
            "" if self.footprint_texels == 1.0 else f", footprint_texels={self.footprint_texels}"
        )
        return f"Material({self.name!r}, seed={self.seed}{extra})"

    # ----------------------------------------------------------------------------- fields
    @property
    def resolution(self) -> int:
        """Side of the finest grid of the mesostructure, in grid points per tile."""
        return int(self.surface.height.shape[0])

    def _level(self, res: int) -> _Level:
        """The fields at grid resolution ``res`` (the finest, or a power-of-two mip level).

        A coarser level holds area averages of the finest one: albedo, fibre direction, the
        unnormalised normal (so that its dot product with a light is the texel's average
        Lambertian shading), and for each azimuth the mean and spread of the finest texels'
        horizon angles, from which a texel's lit fraction follows (not the horizon of a
        smoothed height field, which would lose the small shadows).
        """
        lv = self._levels.get(res)
        if lv is not None:
            return lv
        with self._levels_lock:
            lv = self._levels.get(res)
            if lv is None:
                lv = self._build_level(res)
                self._levels[res] = lv
            return lv

    def _build_level(self, res: int) -> _Level:
        s = self.surface
        r = self.resolution
        if res == r:
            h = np.ascontiguousarray(s.height, dtype=np.float32)
            horizon = _horizons(h)
            lv = _Level(
                res=res,
                height=h,
                albedo=np.ascontiguousarray(s.albedo, dtype=np.float32),
                normal=_normals(h),
                tangent=(
                    None if s.tangent is None else np.ascontiguousarray(s.tangent, np.float32)
                ),
                horizon_mean=horizon,
                horizon_spread=[np.zeros_like(h) for _ in horizon],
                hmin=float(h.min()),
                hmax=float(h.max()),
            )
        else:
            fine = self._level(r)

            def down(a: np.ndarray) -> np.ndarray:
                return np.ascontiguousarray(
                    cv2.resize(a, (res, res), interpolation=cv2.INTER_AREA), dtype=np.float32
                )

            tan = None
            if fine.tangent is not None:
                tan = down(fine.tangent)
                tan /= np.maximum(np.linalg.norm(tan, axis=-1, keepdims=True), 1e-6)
            means = [down(a) for a in fine.horizon_mean]
            spreads = [
                np.sqrt(np.maximum(down(a * a) - m * m, 0.0)).astype(np.float32)
                for a, m in zip(fine.horizon_mean, means, strict=True)
            ]
            h = down(fine.height)
            lv = _Level(
                res=res,
                height=h,
                albedo=down(fine.albedo),
                normal=down(fine.normal),
                tangent=tan,
                horizon_mean=means,
                horizon_spread=spreads,
                hmin=float(h.min()),
                hmax=float(h.max()),
            )
        return lv

    def _level_for(self, n: int) -> _Level:
        """The coarsest mip level with at least one grid point per ray (or the finest)."""
        res = self.resolution
        while res % 2 == 0 and res // 2 >= n:
            res //= 2
        return self._level(res)

    def height_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Height (tile units) of the finest grid at tile coordinates (u, v), bilinear, periodic."""
        g = self.resolution
        mx = _wrap_coords(np.asarray(u, np.float32) * g, g)
        my = _wrap_coords(np.asarray(v, np.float32) * g, g)
        return _remap_flat(self.surface.height, mx.reshape(-1), my.reshape(-1)).reshape(mx.shape)

    # ----------------------------------------------------------------------------- rays
    def _trace(self, view: tuple[float, float], size: int, ss: int) -> _Hit:
        theta_v, phi_v = view
        n = size * ss
        # Rays march through the finest height field (masking by small features is kept at
        # any slice size); what they find is shaded from the level that matches the ray density.
        lv = self._level(self.resolution)
        g = lv.res
        c = ((np.arange(n, dtype=np.float32) + 0.5) * np.float32(g / n)).astype(np.float32)
        x0, y0 = np.meshgrid(c, c)
        tan_g = math.tan(math.radians(min(theta_v, 89.0))) * g
        dx, dy = math.cos(math.radians(phi_v)), math.sin(math.radians(phi_v))
        z0 = self.reference_height
        span = (lv.hmax - lv.hmin) * tan_g
        if span < 1e-3:
            # No parallax worth marching: the ray lands where it crosses the reference plane,
            # shifted by the (nearly constant) height.
            off = (0.5 * (lv.hmax + lv.hmin) - z0) * tan_g
            mx = _wrap_coords(x0 + np.float32(off * dx), g)
            my = _wrap_coords(y0 + np.float32(off * dy), g)
        else:
            steps = max(1, int(math.ceil(span / _STEP_TEXELS)))
            dz = (lv.hmax - lv.hmin) / steps

            def lookup(offset: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
                if np.ndim(offset) == 0:
                    # fold the scalar shift into one period: the lookup stays within 2 periods
                    ox = np.float32((float(offset) * dx) % g)
                    oy = np.float32((float(offset) * dy) % g)
                    px, py = x0 + ox, y0 + oy
                else:
                    px, py = x0 + offset * np.float32(dx), y0 + offset * np.float32(dy)
                return _remap(lv.height, px, py), px, py

            # March only the rays still in flight: most stop on the first yarn tops they meet,
            # so the lookups shrink step by step (they go through flat index lists).
            x0f, y0f = x0.reshape(-1), y0.reshape(-1)
            active = np.arange(n * n)
            # highest z known below the surface
            z_lo: np.ndarray = np.full(n * n, lv.hmin, np.float32)
            f_lo: np.ndarray = np.zeros(n * n, np.float32)  # z - h there (≤ 0)
            f_hi: np.ndarray = np.ones(n * n, np.float32)  # z - h one step above (> 0)
            f_prev = np.zeros(0, np.float32)
            for k in range(steps + 1):
                z = lv.hmax - k * dz
                offset = (z - z0) * tan_g
                # fold the scalar shift into one period: the lookup stays within 2 periods
                ox = np.float32((offset * dx) % g)
                oy = np.float32((offset * dy) % g)
                if active.size == n * n:
                    h = _remap(lv.height, x0 + ox, y0 + oy).reshape(-1)
                else:
                    h = _remap_flat(lv.height, x0f[active] + ox, y0f[active] + oy)
                f = np.subtract(np.float32(z), h, out=h)
                if k > 0:
                    hit = f <= 0
                    if hit.any():
                        where = active[hit]
                        z_lo[where] = np.float32(z)
                        f_lo[where] = f[hit]
                        f_hi[where] = f_prev[hit]
                        keep = ~hit
                        active = active[keep]
                        f = f[keep]
                        if active.size == 0:
                            break
                f_prev = f
            z_lo, f_lo, f_hi = (a.reshape(n, n) for a in (z_lo, f_lo, f_hi))
            # Regula falsi inside each ray's bracket [z_lo, z_lo + dz], two rounds.
            z_hi = z_lo + np.float32(dz)
            for _ in range(2):
                w = np.clip(f_hi / np.maximum(f_hi - f_lo, np.float32(1e-12)), 0, 1)
                zr = z_hi - w * (z_hi - z_lo)
                h, _, _ = lookup((zr - np.float32(z0)) * np.float32(tan_g))
                fr = zr - h
                above = fr > 0
                z_hi = np.where(above, zr, z_hi)
                f_hi = np.where(above, fr, f_hi)
                z_lo = np.where(above, z_lo, zr)
                f_lo = np.where(above, f_lo, fr)
            w = np.clip(f_hi / np.maximum(f_hi - f_lo, np.float32(1e-12)), 0, 1)
            zhit = z_hi - w * (z_hi - z_lo)
            _, mx, my = lookup((zhit - np.float32(z0)) * np.float32(tan_g))
            mx = _wrap_coords(mx, g)
            my = _wrap_coords(my, g)
        m = n * n
        la = self._level_for(n)
        if la.res != g:
            # a coarse texel j averages the fine texels j·f … j·f + f − 1
            factor = g // la.res
            scale, shift = np.float32(1.0 / factor), np.float32(0.5 / factor - 0.5)
            mx = (mx * scale + shift).astype(np.float32)
            my = (my * scale + shift).astype(np.float32)
        albedo = np.ascontiguousarray(_remap(la.albedo, mx, my).reshape(m, 3).T)
        # normals and fibre directions planar (3, M): dot products are then three fast
        # multiply-adds instead of a strided matrix-vector product
        normal = np.ascontiguousarray(_remap(la.normal, mx, my).reshape(m, 3).T)
        tangent = None
        if la.tangent is not None:
            tangent = np.ascontiguousarray(_remap(la.tangent, mx, my).reshape(m, 3).T)
            norm = np.sqrt(tangent[0] ** 2 + tangent[1] ** 2 + tangent[2] ** 2)
            tangent /= np.maximum(norm, np.float32(1e-6))
        return _Hit(
            level=la,
            n=n,
            mx=mx,
            my=my,
            albedo=albedo,
            normal=normal,
            tangent=tangent,
            view=to_vector(theta_v, phi_v).astype(np.float32),
            theta_v_deg=theta_v,
            phi_v_deg=phi_v,
            horizon_cache=OrderedDict(),
        )

    def _horizon_at(self, hit: _Hit, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Horizon mean and spread (None: the finest level has none) at the hits, azimuth k."""
        cache = hit.horizon_cache
        cols = cache.get(k)
        if cols is not None:
            cache.move_to_end(k)
            return cols
        mean = _remap(hit.level.horizon_mean[k], hit.mx, hit.my).reshape(-1)
        spread = None
        if hit.level.res != self.resolution:
            spread = _remap(hit.level.horizon_spread[k], hit.mx, hit.my).reshape(-1)
        cols = (mean, spread)
        per_entry = mean.nbytes * (1 if spread is None else 2)
        while cache and (len(cache) + 1) * per_entry > _HORIZON_CACHE_BYTES:
            cache.popitem(last=False)  # the least recently used azimuth
        cache[k] = cols
        return cols

    def _visibility(self, hit: _Hit, theta_i: float, phi_i: float) -> np.ndarray | None:
        """Fraction (M,) of the light that reaches each hit point; None where all of it does.

        The light's elevation against the horizon angle at the hit (interpolated between the
        two nearest azimuths), through a smooth step as wide as the flash's soft edge plus the
        spread of the horizon within the texel.
        """
        if theta_i <= 0.0:
            return None
        a = (phi_i % 360.0) / 360.0 * _N_AZIMUTHS
        k0 = int(math.floor(a)) % _N_AZIMUTHS
        w = np.float32(a - math.floor(a))
        k1 = (k0 + 1) % _N_AZIMUTHS
        m0, s0 = self._horizon_at(hit, k0)
        m1, s1 = self._horizon_at(hit, k1)
        elev = np.float32(math.radians(90.0 - theta_i))
        soft = np.float32(math.radians(_SHADOW_SOFTNESS_DEG))
        # x = (elev − mean) / (2 · half) + ½, mean interpolated between the azimuths
        x = m0 * (w - 1)
        x -= w * m1
        x += elev
        if s0 is None or s1 is None:  # no spread: the half width is the soft edge alone
            x *= np.float32(0.5) / soft
        else:
            # a uniform spread of half width √3·σ around the mean, plus the soft edge
            spread = (1 - w) * s0 + w * s1
            half = np.sqrt(soft * soft + np.float32(3.0) * spread * spread)
            x /= 2 * half
        x += np.float32(0.5)
        return _smoothstep01(x)

    def _shade(self, hit: _Hit, theta_i: float, phi_i: float) -> np.ndarray:
        """Supersampled slice (n, n, 3) for one light."""
        lvec = to_vector(theta_i, phi_i).astype(np.float32)
        nrm = hit.normal
        cos_i = max(math.cos(math.radians(theta_i)), math.cos(math.radians(_MAX_THETA_I_DEG)))
        # lam = max(n·l, 0) / cos θ_i, computed in place
        lam = _dot(nrm, lvec)
        np.maximum(lam, np.float32(0), out=lam)
        lam *= np.float32(1.0 / cos_i)
        vis = self._visibility(hit, theta_i, phi_i)
        refl = self.reflectance
        if vis is not None:
            floor = np.float32(refl.shadow_floor)
            lam_d = lam * (floor + (np.float32(1) - floor) * vis)
            lam *= vis
        else:
            lam_d = lam
        spec = None
        if refl.fibre_ks > 0 and hit.tangent is not None:
            tv, sin_tv = self._fibre_view_terms(hit)
            tl = _dot(hit.tangent, lvec)
            kk = np.sqrt(np.clip(np.float32(1) - tl * tl, 0, 1))
            kk *= sin_tv
            kk -= tl * tv
            np.clip(kk, 0, 1, out=kk)
            spec = _power(kk, refl.fibre_exp)
            spec *= np.float32(refl.fibre_ks)
        if refl.phong_ks > 0:
            hv = lvec + hit.view
            hv = hv / np.linalg.norm(hv)
            nh = np.clip(_dot(nrm, hv), 0, 1)
            ph = _power(nh, refl.phong_exp)
            ph *= np.float32(refl.phong_ks)
            spec = ph if spec is None else spec + ph
        if spec is not None:
            spec *= lam
        out = np.empty((lam.size, 3), np.float32)
        for c in range(3):  # planar albedo into interleaved channels: one pass each
            np.multiply(hit.albedo[c], lam_d, out=out[:, c])
            if spec is not None:
                np.add(out[:, c], spec, out=out[:, c])
        return out.reshape(hit.n, hit.n, 3)

    @staticmethod
    def _fibre_view_terms(hit: _Hit) -> tuple[np.ndarray, np.ndarray]:
        """t·v and sin(t, v) of the fibre lobe: the same for every light of a view."""
        cached = hit.fibre_terms
        if cached is None:
            assert hit.tangent is not None
            tv = _dot(hit.tangent, hit.view)
            cached = (tv, np.sqrt(np.clip(np.float32(1) - tv * tv, 0, 1)))
            hit.fibre_terms = cached
        return cached

    def _finish(self, img: np.ndarray, hit: _Hit, ss: int) -> np.ndarray:
        """Blur along the view azimuth by the pixel footprint, then average ss × ss samples."""
        cos_v = math.cos(math.radians(hit.theta_v_deg))
        stretch = min(self.footprint_texels * (1.0 / max(cos_v, 1e-6) - 1.0), _MAX_BLUR)
        length = stretch * ss
        if length > 0.25:
            dx = math.cos(math.radians(hit.phi_v_deg))
            dy = math.sin(math.radians(hit.phi_v_deg))
            kern = _line_kernel(length, dx, dy)
            p = kern.shape[0] // 2
            padded = cv2.copyMakeBorder(img, p, p, p, p, cv2.BORDER_WRAP)  # periodic tile
            img = cv2.filter2D(padded, -1, kern, borderType=cv2.BORDER_CONSTANT)[p:-p, p:-p]
        size = hit.n // ss
        if ss > 1:
            # INTER_AREA with a whole factor is the exact ss × ss box average (and fast)
            img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(img, dtype=np.float32)

    # ----------------------------------------------------------------------------- public
    def render(
        self,
        light: Sequence[float],
        view: Sequence[float],
        size: int,
        supersample: int = 2,
    ) -> np.ndarray:
        """Render one BTF slice.

        Parameters
        ----------
        light, view : (θ, φ)
            Directions in degrees in the board frame, pointing from the surface toward the light
            and the camera; θ ∈ [0, 90].
        size : int
            Side of the slice in texels; the slice covers the whole tile, texel (u, v) ∈ [0, 1)².
        supersample : int
            Rays per texel along each axis, at least; small slices get more (up to 8), so that
            the rays resolve half the mesostructure's finest grid and a slice looks the same at
            every size.

        Returns
        -------
        (size, size, 3) float32
            Reflectance factors π·L/E, linear Rec.709; row j is v = (j + 0.5)/size, column i is
            u = (i + 0.5)/size.
        """
        return self.render_many([light], view, size, supersample)[0]

    def render_many(
        self,
        lights: Sequence[Sequence[float]] | np.ndarray,
        view: Sequence[float],
        size: int,
        supersample: int = 2,
    ) -> np.ndarray:
        """Render the slices of N lights for one view, marching the view rays once.

        Returns
        -------
        (N, size, size, 3) float32
            As :meth:`render`, one slice per light, in the order given.
        """
        return self.view_renderer(view, size, supersample).render_many(lights)

    def view_renderer(self, view: Sequence[float], size: int, supersample: int = 2) -> ViewRenderer:
        """A renderer of this view's slices for any light, its view rays marched once.

        ``view_renderer(view, size).render(light)`` equals ``render(light, view, size)``;
        keep one per view when many lights follow one by one (a camera that does not move).
        """
        return ViewRenderer(self, view, size, supersample)

    def _effective_supersample(self, size: int, supersample: int) -> int:
        """At least ``supersample``, and enough rays that they see texels of half the finest
        grid's resolution: the shading then keeps the correlation between what a view sees
        and how it is lit, and a slice looks the same at every size (to within a few %)."""
        need = math.ceil(self.resolution / (2 * size))
        return int(max(supersample, min(need, _MAX_SUPERSAMPLE)))

    def light_visibility(
        self,
        light: Sequence[float],
        view: Sequence[float],
        size: int,
        supersample: int = 2,
    ) -> np.ndarray:
        """Fraction of the light that reaches the visible surface in each texel (size, size).

        1 where the surface seen through a texel is fully lit, 0 where it lies in a cast shadow
        (before the footprint blur). A diagnostic for tests and documentation.
        """
        _check_size(size, supersample)
        v = _check_direction(view, "view")
        ti, pi = _check_direction(light, "light")
        ss = self._effective_supersample(int(size), int(supersample))
        hit = self._trace(v, int(size), ss)
        vis = self._visibility(hit, ti, pi)
        m = np.ones(hit.n * hit.n, np.float32) if vis is None else vis
        return m.reshape(size, ss, size, ss).mean(axis=(1, 3)).astype(np.float32)

    def flat_closed_form(self, light: Sequence[float], view: Sequence[float]) -> np.ndarray:
        """The exact slice value (3,) of the ``flat`` control for one light and view.

        ``albedo · c + phong_ks · (h_z)^phong_exp · c`` with ``h`` the unit half vector and
        ``c = s(θ_i) · cos θ_i / max(cos θ_i, cos 89°)``, where ``s`` is the soft shadow edge of
        the flash at the horizon (1 for θ_i ≤ 88°, smoothstep to 0 at 90°). For θ_i ≤ 88° this
        is simply ``albedo + phong_ks · cos^phong_exp θ_h``.

        Raises
        ------
        ValueError
            For any material but ``flat``.
        """
        if self.name != "flat":
            raise ValueError(f"only the 'flat' material has a closed form, not {self.name!r}")
        ti, pi = _check_direction(light, "light")
        tv, pv = _check_direction(view, "view")
        lvec = to_vector(ti, pi)
        vvec = to_vector(tv, pv)
        hv = (lvec + vvec) / np.linalg.norm(lvec + vvec)
        cos_i = math.cos(math.radians(ti))
        c = cos_i / max(cos_i, math.cos(math.radians(_MAX_THETA_I_DEG)))
        if ti > 0:
            soft = math.radians(_SHADOW_SOFTNESS_DEG)
            x = min(max(math.radians(90.0 - ti) / (2 * soft) + 0.5, 0.0), 1.0)
            c *= x * x * (3 - 2 * x)
        albedo = self.surface.albedo[0, 0].astype(np.float64)
        spec = self.reflectance.phong_ks * max(hv[2], 0.0) ** self.reflectance.phong_exp
        return ((albedo + spec) * c).astype(np.float32)


class ViewRenderer:
    """The slices of one view of a material, for lights given one at a time.

    The view rays are marched once, here (the costly part of :meth:`Material.render`); each
    :meth:`render` then only shades and filters. Built by :meth:`Material.view_renderer`.
    Holds about 13 float32 values per ray ((size · supersample)² rays), plus the horizon
    lookups of the most recently used light azimuths (at most ~24 MB).

    Parameters
    ----------
    material : Material
        What to render.
    view : (θ, φ)
        The view direction, degrees, board frame.
    size, supersample : int
        As :meth:`Material.render`.
    """

    def __init__(
        self, material: Material, view: Sequence[float], size: int, supersample: int = 2
    ) -> None:
        _check_size(size, supersample)
        self.material = material
        self.view = _check_direction(view, "view")
        self.size = int(size)
        self.supersample = material._effective_supersample(self.size, int(supersample))
        self._hit = material._trace(self.view, self.size, self.supersample)

    def render(self, light: Sequence[float]) -> np.ndarray:
        """The slice (size, size, 3) float32 for ``light`` (θ, φ) degrees, as
        :meth:`Material.render`."""
        ti, pi = _check_direction(light, "light")
        m = self.material
        return m._finish(m._shade(self._hit, ti, pi), self._hit, self.supersample)

    def render_many(self, lights: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
        """The slices (N, size, size, 3) float32 of N lights, in the order given."""
        ls = [_check_direction(lt, "light") for lt in lights]
        out = np.empty((len(ls), self.size, self.size, 3), np.float32)
        for i, light in enumerate(ls):
            out[i] = self.render(light)
        return out


_DESCRIPTIONS = {
    "knit": "stockinette knit of a red-and-cream marled two-ply wool, 8 × 10 stitches a board",
    "corduroy": "brown corduroy, 10 pile ribs a board running along the board's y axis",
    "carpet": "beige cut-pile carpet: ~13 000 fine fibres in 20 × 20 tufts, strong masking",
    "plaster": "off-white sprayed wall plaster with trowel-flattened bumps",
    "flat": "flat control: uniform albedo (0.5, 0.4, 0.3) + Blinn-Phong lobe, closed form",
}

_BUILDERS: dict[str, tuple[Callable[[np.random.Generator], Surface], Reflectance]] = {
    "knit": (heightfield.knit, Reflectance(fibre_ks=0.10, fibre_exp=20.0, shadow_floor=0.12)),
    "corduroy": (
        heightfield.corduroy,
        Reflectance(fibre_ks=0.18, fibre_exp=12.0, shadow_floor=0.10),
    ),
    "carpet": (heightfield.carpet, Reflectance(fibre_ks=0.08, fibre_exp=10.0, shadow_floor=0.12)),
    "plaster": (heightfield.plaster, Reflectance(phong_ks=0.02, phong_exp=6.0, shadow_floor=0.04)),
    "flat": (heightfield.flat, Reflectance(phong_ks=0.25, phong_exp=30.0)),
}


@functools.lru_cache(maxsize=8)
def _cached_material(name: str, seed: int) -> Material:
    build, refl = _BUILDERS[name]
    rng = np.random.default_rng([zlib.crc32(name.encode()), seed])
    return Material(name, seed, build(rng), refl, _DESCRIPTIONS[name])


def get_material(name: str, seed: int = 0, footprint_texels: float = 1.0) -> Material:
    """The virtual material ``name`` generated from ``seed`` (deterministic, cached), its
    views blurred by a camera pixel of ``footprint_texels`` texels seen square on
    (:class:`Material`; 1 is the rig's camera, 0 no footprint blur).

    Raises
    ------
    ValueError
        For an unknown name (the message lists the known ones) or a negative seed.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown material {name!r} (known: {', '.join(MATERIALS)})")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    base = _cached_material(name, int(seed))
    if footprint_texels == 1.0:
        return base
    # the same mesostructure and lobes (shared, read-only), another camera
    return Material(
        base.name, base.seed, base.surface, base.reflectance, base.description, footprint_texels
    )


class SliceWriter(Protocol):
    """What :func:`write_dense_btf` needs of a writer (the BTF writers of
    processing.formats.btf_io)."""

    def write(
        self, theta_i: float, phi_i: float, theta_v: float, phi_v: float, image: np.ndarray
    ) -> None: ...


def write_dense_btf(
    material: Material,
    lights: np.ndarray | Sequence[Sequence[float]],
    views: np.ndarray | Sequence[Sequence[float]],
    size: int,
    writer: SliceWriter,
    progress: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    supersample: int = 2,
) -> int:
    """Render every (light, view) pair of a sampling and stream it to a BTF writer.

    One view at a time is rendered (all its lights share the view rays) and each slice goes to
    ``writer.write(θ_i, φ_i, θ_v, φ_v, image)`` at once, so at most one view's slices are held
    in memory. The writer is not closed here. Where the writer keeps a ``provenance`` dict
    (the BTF writers do), the material's camera footprint goes into it
    (:data:`processing.btf.footprint.FOOTPRINT_META_KEY`): validation corrects for it.

    Parameters
    ----------
    material : Material
        What to render.
    lights, views : (N, 2) and (V, 2) arrays of (θ, φ) in degrees
        The sampling, e.g. ``BONN81`` × ``BONN81``.
    size : int
        Slice side in texels.
    writer
        An object with ``write(theta_i, phi_i, theta_v, phi_v, image)``, such as
        :class:`processing.formats.btf_io.ExrBtfWriter`.
    progress, cancel
        Progress callback (stage ``"render"``, one unit per slice) and cancel token, checked
        between views.

    Returns
    -------
    int
        The number of slices written.
    """
    ls = np.asarray(lights, dtype=np.float64).reshape(-1, 2)
    vs = np.asarray(views, dtype=np.float64).reshape(-1, 2)
    provenance = getattr(writer, "provenance", None)
    if isinstance(provenance, dict):
        provenance[FOOTPRINT_META_KEY] = material.footprint_texels
    total = len(ls) * len(vs)
    done = 0
    if progress is not None:
        progress(Progress("render", 0, total, material.name))
    for tv, pv in vs:
        if cancel is not None and cancel.cancelled:
            raise Cancelled("cancelled by the user")
        imgs = material.render_many(ls, (tv, pv), size, supersample)
        for (ti, pi), img in zip(ls, imgs, strict=True):
            writer.write(float(ti), float(pi), float(tv), float(pv), img)
            done += 1
        if progress is not None:
            progress(Progress("render", done, total, f"{material.name} view ({tv:g}, {pv:g})"))
    return done
