"""Procedural, tileable mesostructure for the virtual materials.

Every generator returns a :class:`Surface` sampled on a periodic ``R × R`` grid that covers one
texture tile (the board's whole square, texel (u, v) ∈ [0, 1)²). Array index ``[j, i]`` is the
grid point ``(u, v) = (i / R, j / R)``: columns run along u (the board's x axis, corner 0 → 1),
rows along v (the board's y axis, corner 0 → 3). Heights are in tile units (1.0 = the board's
width), so that a slope of 1 is 45°. Everything is periodic with period R in both axes: the tile
repeats without a seam.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Surface:
    """One material's mesostructure on a periodic grid.

    Attributes
    ----------
    height : (R, R) float32
        Height above the material's base, tile units.
    albedo : (R, R, 3) float32
        Linear Rec.709 diffuse albedo in [0, 1].
    tangent : (R, R, 3) float32 or None
        Unit fibre direction (board frame) for the fibre lobe; None for materials without fibres.
    """

    height: np.ndarray
    albedo: np.ndarray
    tangent: np.ndarray | None = None


def grid(res: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile coordinates (u, v) of an ``res × res`` grid, each (res, res) float32 in [0, 1)."""
    t = np.arange(res, dtype=np.float32) / res
    u, v = np.meshgrid(t, t)
    return u, v


def periodic_noise(
    rng: np.random.Generator,
    res: int,
    *,
    beta: float = 2.0,
    fmin: float = 1.0,
    fmax: float | None = None,
    aniso: tuple[float, float] = (1.0, 1.0),
) -> np.ndarray:
    """Tileable fractal noise, zero mean and unit standard deviation, shape (res, res) float32.

    White noise shaped in the Fourier domain by a power spectrum ``|k|^-beta`` between ``fmin``
    and ``fmax`` cycles per tile; being a sum of whole-period sinusoids it is exactly periodic.
    ``aniso`` stretches the frequencies along (u, v): (1, 4) makes streaks that run along u.
    """
    if fmax is None:
        fmax = res / 2
    ku = np.fft.fftfreq(res, 1.0 / res)[None, :] * aniso[0]
    kv = np.fft.fftfreq(res, 1.0 / res)[:, None] * aniso[1]
    k = np.sqrt(ku**2 + kv**2)
    amp = np.zeros_like(k)
    band = (k >= fmin) & (k <= fmax)
    amp[band] = k[band] ** (-beta / 2.0)
    spec = np.fft.fft2(rng.standard_normal((res, res))) * amp
    out = np.real(np.fft.ifft2(spec))
    out -= out.mean()
    sd = out.std()
    return (out / sd if sd > 0 else out).astype(np.float32)


def _wrap(d: np.ndarray) -> np.ndarray:
    """Wrap coordinate differences into [-0.5, 0.5): distances on the torus."""
    return d - np.round(d)


def _smooth_cap(x: np.ndarray) -> np.ndarray:
    """A round yarn/fibre cross-section: sqrt(1 - x²) for |x| < 1, else 0."""
    return np.sqrt(np.clip(1.0 - x * x, 0.0, None))


def knit(rng: np.random.Generator, res: int = 256) -> Surface:
    """Stockinette knit: rows of V-shaped loops of a two-ply, two-tone (marled) yarn.

    8 stitches across and 10 rows along each tile; each stitch is two yarn legs leaning ±22°
    from the wale direction (v), arching up in the middle where the loop passes over the row
    below, with a twisted ply structure along the yarn. The fibre tangent follows the plies.
    """
    cols, rows = 8, 10
    u, v = grid(res)
    su, sv = u * cols, v * rows  # stitch coordinates
    height = np.zeros((res, res), np.float32)
    albedo = np.zeros((res, res, 3), np.float32)
    tangent = np.zeros((res, res, 3), np.float32)
    tangent[..., 0] = 1.0
    # two-tone: courses (stitch rows) of madder red and natural cream wool in bands of two
    wool_a = np.array([0.42, 0.05, 0.045], np.float32)
    wool_b = np.array([0.60, 0.53, 0.40], np.float32)
    gap = np.array([0.02, 0.015, 0.012], np.float32)
    albedo[:] = gap
    yarn_r = 0.26  # half width of a leg, in stitch widths
    yarn_h = 0.032  # tile units
    # Per-stitch jitter of leg height and tone, so the loops are not perfectly identical.
    jit_h = 1.0 + 0.12 * rng.standard_normal((rows, cols, 2)).astype(np.float32)
    jit_c = 1.0 + 0.10 * rng.standard_normal((rows, cols, 2)).astype(np.float32)
    twist_phase = rng.uniform(0, 1, (rows, cols, 2)).astype(np.float32)
    fuzz = periodic_noise(rng, res, beta=1.2, fmin=40)
    twist = np.radians(50.0)
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            ci = np.floor(su).astype(np.int64) + di
            cj = np.floor(sv).astype(np.int64) + dj
            # stitch-local coordinates: x across in [0, 1), y along the wale
            x = su - ci
            y = (sv - cj) * (cols / rows)  # in stitch-width units
            ci_m, cj_m = ci % cols, cj % rows
            stitch_len = 1.25 * cols / rows  # a leg reaches into the next row
            for leg, sgn in enumerate((-1.0, 1.0)):
                # leg from (0.5, 0) to (0.5 + sgn*0.36, stitch_len)
                ax, ay = 0.5, 0.0
                bx, by = 0.5 + sgn * 0.36, stitch_len
                dx, dy = bx - ax, by - ay
                length = np.hypot(dx, dy)
                tx, ty = dx / length, dy / length
                px, py = x - ax, y - ay
                tau = np.clip((px * tx + py * ty) / length, 0.0, 1.0)
                across = (px * -ty + py * tx) / yarn_r  # signed, in half widths
                along = np.hypot(px - tau * dx, py - tau * dy) / yarn_r
                prof = _smooth_cap(along)
                arch = 0.55 + 0.45 * np.sin(np.pi * tau)
                # twisted plies: stripes at the twist angle to the yarn axis, 0.13 wide
                a_len = tau * length
                c_len = across * yarn_r
                q = (
                    (a_len * np.sin(twist) + c_len * np.cos(twist)) / 0.13
                    + twist_phase[cj_m, ci_m, leg]
                ) % 2.0
                ply = np.abs(np.sin(np.pi * q))
                h = yarn_h * jit_h[cj_m, ci_m, leg] * arch * prof * (0.86 + 0.14 * ply)
                h = h * (1.0 + 0.03 * fuzz)
                win = h > height
                height = np.where(win, h, height)
                band = ((cj_m // 2) % 2 == 0)[..., None]
                col = np.where(band, wool_a, wool_b) * np.where(q < 1.0, 1.0, 0.82)[..., None]
                shade = (0.55 + 0.45 * prof) * jit_c[cj_m, ci_m, leg]
                albedo = np.where(win[..., None], col * shade[..., None], albedo)
                # the visible fibres run along the ply stripes
                nx, ny = -ty, tx
                tvec = np.stack(
                    [
                        np.full_like(x, np.cos(twist) * tx - np.sin(twist) * nx),
                        np.full_like(x, np.cos(twist) * ty - np.sin(twist) * ny),
                        np.zeros_like(x),
                    ],
                    axis=-1,
                )
                tangent = np.where(win[..., None], tvec, tangent)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    albedo *= (1.0 + 0.05 * fuzz)[..., None]
    return Surface(height.astype(np.float32), np.clip(albedo, 0, 1).astype(np.float32), tangent)


def corduroy(rng: np.random.Generator, res: int = 256) -> Surface:
    """Corduroy: 10 rounded pile ribs (wales) per tile running along v, separated by grooves.

    The ribs make the material anisotropic: light across the ribs (φ near 0° or 180°) casts
    shadows into the grooves, light along them (φ near 90°) does not. The cut pile leans toward
    +v, which gives the velvet sheen of the fibre lobe its direction.
    """
    ribs = 10
    u, v = grid(res)
    s = (u * ribs) % 1.0
    rib = _smooth_cap((s - 0.5) / 0.44) ** 0.6
    pile = periodic_noise(rng, res, beta=1.0, fmin=60, aniso=(0.35, 1.0))
    wobble = periodic_noise(rng, res, beta=3.0, fmin=2, fmax=12)
    rib_h = 0.022
    height = rib_h * rib * (1.0 + 0.02 * wobble) + 0.0011 * pile * rib
    height = np.maximum(height, 0.0)
    base = np.array([0.32, 0.17, 0.075], np.float32)
    tone = (0.93 + 0.04 * periodic_noise(rng, res, beta=2.0, fmin=1, fmax=6))[..., None]
    fibre = (1.0 + 0.2 * pile)[..., None]
    shade = (0.35 + 0.65 * rib)[..., None]
    albedo = np.clip(base * tone * fibre * shade, 0, 1).astype(np.float32)
    lean = np.radians(55.0)
    tangent = np.zeros((res, res, 3), np.float32)
    tangent[..., 1] = np.cos(lean)
    tangent[..., 2] = np.sin(lean)
    return Surface(height.astype(np.float32), albedo, tangent)


def carpet(rng: np.random.Generator, res: int = 256) -> Surface:
    """Cut-pile carpet: ~13 000 fine fibres in 20 × 20 tufts, tall compared with their spacing.

    Each fibre is a thin strand leaning in a random direction and rising from the backing to its
    tip; the roots are darker than the tips. Seen from a grazing view only the tips show
    (masking), so the texture gets brighter and flatter; seen from above, the dark gaps between
    tufts show through.
    """
    tufts_per_side = 20
    fibres_per_tuft = 32
    n_tufts = tufts_per_side**2
    spacing = 1.0 / tufts_per_side
    g = (np.arange(tufts_per_side) + 0.5) * spacing
    cu, cv = np.meshgrid(g, g)
    # rows of tufts, slightly staggered as a tufting machine leaves them
    cu = (cu + 0.5 * spacing * (np.arange(tufts_per_side)[:, None] % 2)).ravel()
    cu = (cu + rng.normal(0, 0.12 * spacing, n_tufts)) % 1.0
    cv = (cv.ravel() + rng.normal(0, 0.12 * spacing, n_tufts)) % 1.0
    n = n_tufts * fibres_per_tuft
    rr = 0.36 * spacing * np.sqrt(rng.uniform(0, 1, n))
    ra = rng.uniform(0, 2 * np.pi, n)
    root_u = np.repeat(cu, fibres_per_tuft) + rr * np.cos(ra)
    root_v = np.repeat(cv, fibres_per_tuft) + rr * np.sin(ra)
    # the fibres of a tuft splay out around a common lean
    tuft_az = rng.uniform(0, 2 * np.pi, n_tufts)
    az = np.repeat(tuft_az, fibres_per_tuft) + rng.normal(0, 0.6, n)
    length = spacing * rng.uniform(0.3, 0.7, n)  # horizontal reach of the lean, tile units
    tuft_h = rng.uniform(0.9, 1.1, n_tufts)
    tip_h = rng.uniform(0.032, 0.042, n) * np.repeat(tuft_h, fibres_per_tuft)
    hue = rng.normal(0, 1, (n_tufts, 1)) * 0.05
    fib_col = np.array([0.62, 0.50, 0.34]) * (1 + np.repeat(hue, fibres_per_tuft, 0))
    fib_col = fib_col * (1 + 0.08 * rng.standard_normal((n, 1)))
    steps = 28
    fibre_r = max(1.1, 1.8 * res / 512)  # fibre radius in grid texels (≈ 0.35 % of the tile)
    tau = np.linspace(0.0, 1.0, steps)
    pu = (root_u[:, None] + np.cos(az)[:, None] * length[:, None] * tau) * res
    pv = (root_v[:, None] + np.sin(az)[:, None] * length[:, None] * tau) * res
    ph = tip_h[:, None] * (0.25 + 0.75 * np.sqrt(tau))
    height = np.zeros(res * res, np.float64)
    owner = np.full(res * res, -1, np.int64)
    owner_tau = np.zeros(res * res, np.float64)
    fid = np.broadcast_to(np.arange(n)[:, None], pu.shape)
    taus = np.broadcast_to(tau[None, :], pu.shape)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            iu = np.round(pu).astype(np.int64) + du
            iv = np.round(pv).astype(np.int64) + dv
            d = np.hypot(iu - pu, iv - pv)
            w = _smooth_cap(d / fibre_r)
            h = ph * (0.8 + 0.2 * w)
            ok = w > 0
            flat_idx = (iv % res) * res + (iu % res)
            idx, hh = flat_idx[ok], h[ok]
            np.maximum.at(height, idx, hh)
            # which fibre owns the texel: the one whose height won
            won = hh >= height[idx] - 1e-12
            owner[idx[won]] = fid[ok][won]
            owner_tau[idx[won]] = taus[ok][won]
    height_2d = height.reshape(res, res)
    owner_2d = owner.reshape(res, res)
    owner_tau_2d = owner_tau.reshape(res, res)
    backing = np.array([0.035, 0.028, 0.02])
    has = owner_2d >= 0
    col = np.where(has[..., None], fib_col[np.maximum(owner_2d, 0)], backing)
    root_dark = np.where(has, 0.35 + 0.65 * owner_tau_2d**0.7, 1.0)
    albedo = col * root_dark[..., None]
    fuzz = periodic_noise(rng, res, beta=0.8, fmin=80)
    albedo = albedo * (1 + 0.08 * fuzz)[..., None]
    # fibre tangent: lean direction plus the rise along the strand
    rise = tip_h * 0.75 / np.maximum(length, 1e-6)
    t = np.stack([np.cos(az), np.sin(az), rise], axis=-1)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    tangent = np.where(has[..., None], t[np.maximum(owner_2d, 0)], np.array([0.0, 0.0, 1.0]))
    return Surface(
        height_2d.astype(np.float32),
        np.clip(albedo, 0, 1).astype(np.float32),
        tangent.astype(np.float32),
    )


def plaster(rng: np.random.Generator, res: int = 256) -> Surface:
    """Rough wall plaster (sprayed stucco): fractal bumps with trowel-flattened tops."""
    base = periodic_noise(rng, res, beta=3.2, fmin=3, fmax=120)
    grit = periodic_noise(rng, res, beta=1.5, fmin=40)
    h = base + 0.15 * grit
    # the trowel flattens the highest bumps: a soft cap near the 80th percentile
    cap = np.percentile(h, 80)
    h = np.where(h > cap, cap + 0.25 * np.tanh((h - cap) / 0.25), h)
    h = h - h.min()
    height = (0.02 * h / h.max()).astype(np.float32)
    tone = 0.93 + 0.04 * periodic_noise(rng, res, beta=2.5, fmin=2, fmax=40) + 0.03 * grit
    albedo = np.array([0.74, 0.71, 0.66], np.float32) * tone[..., None]
    return Surface(height, np.clip(albedo, 0, 1).astype(np.float32), None)


def flat(rng: np.random.Generator, res: int = 64) -> Surface:
    """The flat control: no relief, a uniform albedo."""
    del rng
    height = np.zeros((res, res), np.float32)
    albedo = np.broadcast_to(np.array([0.50, 0.40, 0.30], np.float32), (res, res, 3)).copy()
    return Surface(height, albedo, None)
