"""Preview renders of a BTF: a sphere and a draped cloth under a key and a fill light (Fig. 12).

Each pixel of an orthographic camera that sees the surface gets a local frame (normal ``n``, the
tangent ``t`` along the texture's u axis, ``b = n × t`` along v: the board frame of docs/design.md),
its light and view directions in that frame, and texture coordinates (u, v). The BTF value there
is interpolated between the sampled slices around the pixel's (ω_i, ω_v) at the texel of (u, v):
barycentric weights of the Delaunay triangle of the sampled light directions on the unit disk
that holds ω_i, times those of the sampled view directions that hold ω_v (up to 9 slices; the
reconstruction's light weights, :class:`processing.btf.interpolation.LightInterpolator`, with
directions past the samples' hull projected onto it). Taking the nearest slice instead
(``interpolation="nearest"``) draws steps where the nearest sample changes. The radiance is

    L = Σ_lights  I_l · cos θ_i,l · BTF(ω_i,l, ω_v, u, v)

(BTF values are π·L/E, so a white Lambertian surface lit head-on by a light of intensity 1
renders as 1.0). Lights below a pixel's horizon add nothing.

Slices come from a :class:`SliceSource`: :class:`ReaderSource` wraps an open BTF file
(:func:`processing.formats.btf_io.open_btf`); :class:`ReconstructionSource` reconstructs slices on
demand (:class:`processing.btf.reconstruct.Reconstructor`). Both cache the slices they hand out,
shrunk to a small texture (``tex_size``), so moving a light re-reads only the slices the render had
not used.

World frame of the renders: x to the right, y up, z toward the camera (which looks along -z).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Protocol

import cv2
import numpy as np

from processing.btf.interpolation import LightInterpolator
from processing.core.color import linear_to_srgb8
from processing.core.directions import direction_set, to_vector

__all__ = [
    "DEFAULT_LIGHTS",
    "Light",
    "ReaderSource",
    "ReconstructionSource",
    "SliceSource",
    "cloth_geometry",
    "cloth_height",
    "auto_exposure",
    "light_from_angles",
    "render",
    "render_cloth",
    "render_previews",
    "render_sphere",
    "sphere_geometry",
    "to_srgb8",
]


@dataclass(frozen=True)
class Light:
    """A distant light: ``direction`` (3,) toward the light in the world frame, ``intensity``
    (scalar or RGB)."""

    direction: tuple[float, float, float]
    intensity: float | tuple[float, float, float] = 1.0

    def unit(self) -> np.ndarray:
        d = np.asarray(self.direction, dtype=np.float64)
        n = float(np.linalg.norm(d))
        if not np.isfinite(n) or n == 0:
            raise ValueError(f"a light direction must be a non-zero vector, got {self.direction}")
        return d / n

    def rgb(self) -> np.ndarray:
        i = np.broadcast_to(np.asarray(self.intensity, dtype=np.float32), (3,))
        if not np.all(np.isfinite(i)) or np.any(i < 0):
            raise ValueError(f"light intensity must be finite and >= 0, got {self.intensity}")
        return i.astype(np.float32)


def light_from_angles(theta_deg: float, phi_deg: float, intensity: Any = 1.0) -> Light:
    """A light at (θ, φ) degrees around the camera axis: θ from +z (toward the camera), φ from
    +x (right) toward +y (up). θ = 0 lights head-on from the camera."""
    if not (np.isfinite(theta_deg) and np.isfinite(phi_deg)) or not 0 <= theta_deg <= 180:
        raise ValueError(f"light θ must be within [0, 180] degrees, got {theta_deg}")
    v = to_vector(theta_deg, phi_deg) if theta_deg <= 90 else _below(theta_deg, phi_deg)
    return Light(tuple(float(x) for x in v), intensity)  # type: ignore[arg-type]


def _below(theta_deg: float, phi_deg: float) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


# A key light from the upper left, in front; a weaker, cooler fill from the right (Fig. 12 style).
DEFAULT_LIGHTS: tuple[Light, ...] = (
    light_from_angles(50.0, 135.0, 0.9),
    light_from_angles(60.0, 350.0, (0.22, 0.24, 0.28)),
)


# ------------------------------------------------------------------------------ slice sources


class SliceSource(Protocol):
    """Where a render gets its slices from."""

    lights: np.ndarray  # (L, 2) sampled light directions (θ, φ) degrees
    views: np.ndarray  # (V, 2) sampled view directions
    tex_size: int

    def slice(self, light_index: int, view_index: int) -> np.ndarray:
        """The slice at (lights[li], views[vi]) as (tex_size, tex_size, 3) float32."""
        ...


class _Cache:
    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._d: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()

    def get(self, key: tuple[int, int]) -> np.ndarray | None:
        img = self._d.get(key)
        if img is not None:
            self._d.move_to_end(key)
        return img

    def put(self, key: tuple[int, int], img: np.ndarray) -> None:
        self._d[key] = img
        self._d.move_to_end(key)
        while len(self._d) > self.capacity:
            self._d.popitem(last=False)

    def __len__(self) -> int:
        return len(self._d)


def _shrink(img: np.ndarray, tex_size: int) -> np.ndarray:
    img = np.asarray(img, dtype=np.float32)
    if img.shape[0] == tex_size and img.shape[1] == tex_size:
        return np.ascontiguousarray(img)
    interp = cv2.INTER_AREA if tex_size < img.shape[0] else cv2.INTER_LINEAR
    return cv2.resize(img, (tex_size, tex_size), interpolation=interp).astype(np.float32)


class ReaderSource:
    """Slices of an open BTF file (``processing.formats.btf_io.BtfReader``), shrunk and cached.

    Pairs the file lacks are replaced by the nearest pair it holds (summed angular distance of
    light and view).
    """

    def __init__(self, reader: Any, tex_size: int = 64, cache_slices: int = 4096) -> None:
        if int(tex_size) < 2:
            raise ValueError(f"tex_size must be >= 2, got {tex_size}")
        self.reader = reader
        self.tex_size = int(tex_size)
        self.lights = np.asarray(reader.lights, dtype=np.float64).reshape(-1, 2)
        self.views = np.asarray(reader.views, dtype=np.float64).reshape(-1, 2)
        if len(self.lights) == 0 or len(self.views) == 0:
            raise ValueError(f"{reader.path}: the BTF holds no slices")
        self._cache = _Cache(cache_slices)
        self._available = {
            (_index_of(self.lights, p[:2]), _index_of(self.views, p[2:])): p for p in reader.pairs
        }
        self.reads = 0

    def _pair(self, li: int, vi: int) -> tuple[float, float, float, float]:
        p = self._available.get((li, vi))
        if p is not None:
            return p
        lv, vv = to_vector(*self.lights[li]), to_vector(*self.views[vi])
        best = min(
            self._available.items(),
            key=lambda kv: (
                -float(
                    to_vector(*self.lights[kv[0][0]]) @ lv + to_vector(*self.views[kv[0][1]]) @ vv
                )
            ),
        )
        self._available[(li, vi)] = best[1]
        return best[1]

    def slice(self, light_index: int, view_index: int) -> np.ndarray:
        key = (int(light_index), int(view_index))
        img = self._cache.get(key)
        if img is None:
            img = _shrink(self.reader.read(*self._pair(*key)), self.tex_size)
            self.reads += 1
            self._cache.put(key, img)
        return img


def _index_of(dirs: np.ndarray, d: Sequence[float]) -> int:
    hit = np.flatnonzero((np.abs(dirs[:, 0] - d[0]) < 1e-9) & (np.abs(dirs[:, 1] - d[1]) < 1e-9))
    return int(hit[0]) if hit.size else -1


class ReconstructionSource:
    """Slices reconstructed on demand from a measured set, shrunk and cached.

    Parameters
    ----------
    reconstructor : processing.btf.reconstruct.Reconstructor
    lights, views : str or (N, 2)
        The directions the render snaps to (default ``bonn81``). Each slice costs one
        reconstruction at the measured size, so a coarser set renders faster.
    method : str
        A reconstruction method (``ours`` by default; a baseline for comparisons).
    """

    def __init__(
        self,
        reconstructor: Any,
        lights: Any = "bonn81",
        views: Any = "bonn81",
        tex_size: int = 64,
        method: str = "ours",
        cache_slices: int = 4096,
    ) -> None:
        self.reconstructor = reconstructor
        self.lights = direction_set(lights)
        self.views = direction_set(views)
        self.tex_size = int(tex_size)
        self.method = method
        self._cache = _Cache(cache_slices)
        self.reads = 0

    def slice(self, light_index: int, view_index: int) -> np.ndarray:
        key = (int(light_index), int(view_index))
        img = self._cache.get(key)
        if img is None:
            light = tuple(float(x) for x in self.lights[key[0]])
            view = tuple(float(x) for x in self.views[key[1]])
            img = _shrink(self.reconstructor.slice(light, view, self.method), self.tex_size)
            self.reads += 1
            self._cache.put(key, img)
        return img


# ------------------------------------------------------------------------------ geometry


@dataclass(frozen=True)
class Geometry:
    """What the camera sees, per pixel: ``mask`` (H, W) bool, and for the M pixels inside it
    ``normal``, ``tangent`` (M, 3) unit world vectors and ``uv`` (M, 2) texture coordinates in
    tiles (1.0 = one BTF tile)."""

    mask: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    uv: np.ndarray


@lru_cache(maxsize=8)
def sphere_geometry(size: int, tiles: float = 4.0) -> Geometry:
    """A unit sphere filling a ``size`` × ``size`` orthographic image.

    Texture: u along the longitude (around the vertical y axis), v along the latitude, ``tiles``
    tiles over half a turn (the visible hemisphere), so texels keep their aspect ratio at the
    equator.
    """
    size = _check_size(size)
    c = (np.arange(size, dtype=np.float64) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)  # row 0 at the top: y = +1
    r2 = x * x + y * y
    mask = r2 < 1.0
    x, y = x[mask], y[mask]
    z = np.sqrt(1.0 - r2[mask])
    n = np.stack([x, y, z], -1)
    lon = np.arctan2(x, z)
    lat = np.arcsin(np.clip(y, -1.0, 1.0))
    t = np.stack([np.cos(lon), np.zeros_like(lon), -np.sin(lon)], -1)
    # u, v: arc length in tiles; v grows upward with the frame's b = n × t (board frame: y is
    # corner 0 -> 3, and the corners run counter-clockwise as seen from outside)
    uv = np.stack([lon / np.pi * tiles, lat / np.pi * tiles], -1)
    return _frozen(Geometry(mask, n, t, uv))


def cloth_height(
    x: np.ndarray, y: np.ndarray, folds: float = 3.0, depth: float = 0.22
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The drape's height field and its exact gradient at (x, y) ∈ [-1, 1]².

    ``z = a(y) sin(π f x + 0.6 sin(1.3 π y))`` with ``a(y) = d (0.35 + 0.65 (1 - y) / 2)``:
    ``f`` vertical folds that deepen toward the bottom and sway with height, as a curtain hangs.

    Returns
    -------
    z, dz/dx, dz/dy : arrays shaped like ``x``
    """
    k = np.pi * folds
    amp = depth * (0.35 + 0.65 * (1.0 - y) / 2.0)
    damp_dy = -depth * 0.65 / 2.0
    phase = 0.6 * np.sin(1.3 * np.pi * y)
    dphase_dy = 0.6 * 1.3 * np.pi * np.cos(1.3 * np.pi * y)
    arg = k * x + phase
    z = amp * np.sin(arg)
    zx = amp * k * np.cos(arg)
    zy = damp_dy * np.sin(arg) + amp * np.cos(arg) * dphase_dy
    return z, zx, zy


@lru_cache(maxsize=8)
def cloth_geometry(
    size: int, tiles: float = 4.0, folds: float = 3.0, depth: float = 0.22
) -> Geometry:
    """A draped cloth (:func:`cloth_height`) seen orthographically from the front over [-1, 1]².

    Texture coordinates follow the surface (u is arc length across the folds), so the texture
    is not stretched on the slopes; ``tiles`` tiles across the width. Cached (read-only arrays).
    """
    size = _check_size(size)
    c = (np.arange(size, dtype=np.float64) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    z, zx, zy = cloth_height(x, y, folds, depth)
    n = np.stack([-zx, -zy, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    t = np.stack([np.ones_like(z), np.zeros_like(z), zx], -1)
    t -= np.sum(t * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    dx = 2.0 / size
    ds = np.sqrt(1.0 + zx * zx) * dx
    arc = np.cumsum(ds, axis=1) - 0.5 * ds
    u = arc / 2.0 * tiles
    v = (y + 1.0) / 2.0 * tiles  # v grows upward, along b = n × t (see sphere_geometry)
    mask = np.ones((size, size), dtype=bool)
    return _frozen(
        Geometry(mask, n.reshape(-1, 3), t.reshape(-1, 3), np.stack([u.ravel(), v.ravel()], -1))
    )


def _frozen(g: Geometry) -> Geometry:
    for a in (g.mask, g.normal, g.tangent, g.uv):
        a.setflags(write=False)
    return g


def _check_size(size: int) -> int:
    if int(size) != size or not 8 <= size <= 4096:
        raise ValueError(f"render size must be an integer in [8, 4096], got {size!r}")
    return int(size)


# ------------------------------------------------------------------------------ rendering


INTERPOLATIONS = ("barycentric", "nearest")


@lru_cache(maxsize=16)
def _interpolator(dirs_bytes: bytes) -> LightInterpolator:
    return LightInterpolator(np.frombuffer(dirs_bytes, dtype=np.float64).reshape(-1, 2))


def _weights(dirs_deg: np.ndarray, local: np.ndarray, how: str) -> tuple[np.ndarray, np.ndarray]:
    """Sample indices (M, k) and weights (M, k) for local unit vectors (M, 3)."""
    if how == "nearest":
        return _nearest(dirs_deg, local)[:, None], np.ones((len(local), 1))
    dirs = np.ascontiguousarray(dirs_deg, dtype=np.float64)
    # the local vector's first two components are its unit-disk point; a vector below the
    # horizon (only for views, whose pixels are masked anyway) lands on the rim
    xy = local[:, :2].astype(np.float64)
    r = np.linalg.norm(xy, axis=1, keepdims=True)
    xy = np.where((local[:, 2:3] < 0) & (r > 0), xy / np.maximum(r, 1e-12), xy)
    return _interpolator(dirs.tobytes()).weights_many(xy)


def _nearest(dirs_deg: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Index of the nearest sampled direction (by angle) for each local unit vector (M, 3)."""
    vecs = to_vector(dirs_deg[:, 0], dirs_deg[:, 1]).astype(np.float32)  # (K, 3)
    # local vectors above 90° (grazing) snap to the most grazing sample automatically
    return np.argmax(local.astype(np.float32) @ vecs.T, axis=1)


def render(
    source: SliceSource,
    geometry: Geometry,
    lights: Sequence[Light] = DEFAULT_LIGHTS,
    view: Sequence[float] = (0.0, 0.0, 1.0),
    background: float = 0.0,
    interpolation: str = "barycentric",
) -> np.ndarray:
    """Render ``geometry`` with the BTF of ``source`` under ``lights``.

    Parameters
    ----------
    source : SliceSource
        Slices by sampled (light, view) index.
    geometry : Geometry
        From :func:`sphere_geometry` or :func:`cloth_geometry`.
    lights : sequence of Light
        Distant lights (world frame).
    view : (3,)
        Direction toward the camera (orthographic), world frame.
    background : float
        The value where the camera sees no surface (0 by default; a little above 0 shows the
        silhouette of regions that neither light reaches).
    interpolation : {"barycentric", "nearest"}
        Between the sampled slices (see the module docstring).

    Returns
    -------
    (H, W, 3) float32
        Linear radiance (see the module docstring); ``background`` where there is no surface.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(
            f"unknown interpolation {interpolation!r} (known: {', '.join(INTERPOLATIONS)})"
        )
    n, t = geometry.normal.astype(np.float32), geometry.tangent.astype(np.float32)
    b = np.cross(n, t)
    frame = np.stack([t, b, n], axis=1)  # (M, 3, 3): rows are the local axes
    vdir = np.asarray(view, dtype=np.float32)
    vdir = vdir / np.linalg.norm(vdir)
    local_v = frame @ vdir  # (M, 3)
    vi, vw = _weights(source.views, local_v, interpolation)
    ts = int(source.tex_size)
    uv = geometry.uv
    tx = (np.floor(np.mod(uv[:, 0], 1.0) * ts).astype(np.intp)) % ts
    # texel row j is v = (j + 0.5) / size (Material.render), column i is u
    ty = (np.floor(np.mod(uv[:, 1], 1.0) * ts).astype(np.intp)) % ts
    acc = np.zeros((len(n), 3), dtype=np.float32)
    nv = len(source.views)
    for light in lights:
        ldir = light.unit().astype(np.float32)
        local_l = frame @ ldir
        cos_i = local_l[:, 2]
        lit = np.flatnonzero((cos_i > 0) & (local_v[:, 2] > 0))
        if lit.size == 0:
            continue
        li, lw = _weights(source.lights, local_l[lit], interpolation)
        # every (light sample, view sample) pair around each pixel, with the product weight
        key = (li.astype(np.int64)[:, :, None] * nv + vi[lit][:, None, :]).reshape(len(lit), -1)
        w = (lw[:, :, None] * vw[lit][:, None, :]).reshape(len(lit), -1).astype(np.float32)
        used = w > 0
        uniq, inv = np.unique(key[used], return_inverse=True)
        stack = np.stack([source.slice(int(k // nv), int(k % nv)) for k in uniq])  # (P, T, T, 3)
        rows = np.broadcast_to(np.arange(len(lit))[:, None], used.shape)[used]
        val = np.zeros((len(lit), 3), dtype=np.float32)
        np.add.at(
            val,
            rows,
            stack[inv.ravel(), ty[lit][rows], tx[lit][rows]] * w[used][:, None],
        )
        acc[lit] += val * (cos_i[lit, None] * light.rgb()[None, :])
    out = np.full((*geometry.mask.shape, 3), background, dtype=np.float32)
    out[geometry.mask] = acc
    return out


def render_sphere(
    source: SliceSource,
    size: int = 256,
    lights: Sequence[Light] = DEFAULT_LIGHTS,
    tiles: float = 4.0,
    background: float = 0.0,
    interpolation: str = "barycentric",
) -> np.ndarray:
    """The BTF on a sphere, (size, size, 3) float32 linear (see :func:`render`)."""
    return render(
        source,
        sphere_geometry(size, tiles),
        lights,
        background=background,
        interpolation=interpolation,
    )


def render_cloth(
    source: SliceSource,
    size: int = 256,
    lights: Sequence[Light] = DEFAULT_LIGHTS,
    tiles: float = 4.0,
    background: float = 0.0,
    interpolation: str = "barycentric",
) -> np.ndarray:
    """The BTF on a draped cloth, (size, size, 3) float32 linear (see :func:`render`)."""
    return render(
        source,
        cloth_geometry(size, tiles),
        lights,
        background=background,
        interpolation=interpolation,
    )


def render_previews(
    source: SliceSource,
    size: int = 256,
    lights: Sequence[Light] = DEFAULT_LIGHTS,
    background: float = 0.0,
) -> dict[str, np.ndarray]:
    """``{"sphere": ..., "cloth": ...}``, both (size, size, 3) float32 linear."""
    return {
        "sphere": render_sphere(source, size, lights, background=background),
        "cloth": render_cloth(source, size, lights, background=background),
    }


def auto_exposure(image: np.ndarray, target: float = 0.85, percentile: float = 99.0) -> float:
    """The exposure that maps the ``percentile`` of the lit pixels' largest channel to
    ``target`` (for display; 1.0 for an all-black image)."""
    peak = np.asarray(image, dtype=np.float32).max(axis=-1)
    lit = peak[peak > 0]
    if lit.size == 0:
        return 1.0
    p = float(np.percentile(lit, percentile))
    return target / p if p > 0 else 1.0


def to_srgb8(image: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """A linear render as 8-bit sRGB (H, W, 3) uint8, values × ``exposure`` clipped to [0, 1]."""
    return linear_to_srgb8(np.asarray(image, dtype=np.float32) * np.float32(exposure))
