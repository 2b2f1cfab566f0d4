"""The virtual rig's spheres: glossy billiard balls that mirror the flash.

A dark diffuse base under a clear coat of index 1.5 (Fresnel), lit by the flash (a disk of
``FLASH_RADIUS_MM``) and a dim ambient sky; the eye rays that hit a sphere are found once
(:func:`sphere_static`), each shot then paints it (:func:`render_sphere`), supersampled where
it matters: the silhouette and the flash's tiny mirror image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from processing.synth.geometry import (
    PinholeCamera,
    Quad,
    fresnel_dielectric,
    mirror_point_on_sphere,
    quads_near_segments,
    segment_hits_quads,
)
from processing.synth.scene import AMBIENT_E, FLASH_RADIUS_MM, Sphere

SS = 4  # samples per pixel and axis where a sphere is supersampled


def subsamples(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The SS × SS sample points (len · SS², pixel by pixel) of canvas pixels (px, py)."""
    offs = (np.arange(SS) + 0.5) / SS - 0.5
    ox = np.tile(offs, SS)
    oy = np.repeat(offs, SS)
    return (px[:, None] + ox[None, :]).ravel(), (py[:, None] + oy[None, :]).ravel()


@dataclass
class SphereGeo:
    """Eye rays on a sphere: which of the n hit it, and there (H = hits) the point, normal,
    Fresnel reflectance and mirror direction; ``ambient`` (3, n): coverage, ambient diffuse
    and ambient mirror weights."""

    n: int
    hit: np.ndarray
    p: np.ndarray
    nrm: np.ndarray
    fres: np.ndarray
    refl: np.ndarray
    ambient: np.ndarray


@dataclass
class SphereStatic:
    """A sphere's pixels in the canvas: ROI, its pixel centres, their rays, and the 4 × 4
    subsample rays of the silhouette pixels (``edge`` (h, w) bool)."""

    roi: tuple[int, int, int, int]
    gx: np.ndarray
    gy: np.ndarray
    geo: SphereGeo
    edge: np.ndarray
    edge_geo: SphereGeo


def sphere_static(cam: PinholeCamera, s: Sphere) -> SphereStatic | None:
    """What does not change between shots for sphere ``s`` seen by ``cam`` (None if it is not
    in the picture): its pixels in the canvas and the eye rays through them."""
    kc = cam.canvas_K()
    _, _, _, (_, _, cw, ch) = cam.ideal_maps()
    # Bounding box of the silhouette in the ideal canvas.
    c_cam = cam.to_camera(s.center)
    dist = float(np.linalg.norm(c_cam))
    ring = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    u = np.cross(c_cam, [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(c_cam / dist, u)
    rr = s.radius * dist / math.sqrt(max(dist**2 - s.radius**2, 1e-9)) * 1.05
    pts = c_cam + rr * (np.cos(ring)[:, None] * u + np.sin(ring)[:, None] * v)
    proj = (pts / pts[:, 2:3]) @ kc.T
    x0 = max(0, int(np.floor(proj[:, 0].min())) - 3)
    y0 = max(0, int(np.floor(proj[:, 1].min())) - 3)
    x1 = min(cw, int(np.ceil(proj[:, 0].max())) + 4)
    y1 = min(ch, int(np.ceil(proj[:, 1].max())) + 4)
    if x1 <= x0 or y1 <= y0:
        return None
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    geo = sphere_geometry(cam, s, gx.ravel(), gy.ravel())
    h, w = gx.shape
    cov8 = geo.ambient[0].reshape(h, w).astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    edge = cv2.dilate(cov8, kernel) != cv2.erode(cov8, kernel)
    ey, ex = np.nonzero(edge)
    edge_geo = sphere_geometry(cam, s, *subsamples(gx[ey, ex], gy[ey, ex]))
    return SphereStatic((x0, y0, x1, y1), gx, gy, geo, edge, edge_geo)


def sphere_geometry(cam: PinholeCamera, s: Sphere, sx: np.ndarray, sy: np.ndarray) -> SphereGeo:
    """The eye rays of ``cam`` through canvas points (sx, sy) (N,) on sphere ``s``: hits and
    the terms that do not depend on the flash."""
    eye = cam.center_world
    n = sx.size
    ambient = np.zeros((3, n))
    d = cam.canvas_rays(sx, sy).reshape(-1, 3)
    m = eye - s.center
    b = d @ m
    disc = b * b - (m @ m - s.radius**2)
    hit = disc > 0
    dh = d[hit]
    t = -b[hit] - np.sqrt(disc[hit])
    p = eye + t[:, None] * dh
    nrm = (p - s.center) / s.radius
    cos_v = np.clip(-np.einsum("ij,ij->i", dh, nrm), 0, 1)
    fres = fresnel_dielectric(cos_v)
    refl = dh + 2 * cos_v[:, None] * nrm
    ambient[0, hit] = 1.0
    # Ambient: a dim room above (diffuse sky term; its mirror image in the coat).
    ambient[1, hit] = (1 - fres) * (AMBIENT_E * 0.5 * (1 + nrm[:, 2]))
    ambient[2, hit] = fres * (AMBIENT_E / math.pi * 0.3) * np.clip(refl[:, 2], 0, 1)
    return SphereGeo(n, hit, p, nrm, fres, refl, ambient)


def sphere_flash(s: Sphere, geo: SphereGeo, flash: np.ndarray, occluders: list[Quad]) -> np.ndarray:
    """(2, N) flash diffuse and flash mirror weights of the rays of ``geo`` on ``s`` (the
    quads ``occluders`` may hide the flash)."""
    center, radius = s.center, s.radius
    out = np.zeros((2, geo.n))
    if not len(geo.p):
        return out
    to_f = flash - geo.p
    # Only the points that face the flash and see it get any of its light.
    facing = np.nonzero(np.einsum("ij,ij->i", geo.nrm, to_f) > 0)[0]
    near = quads_near_segments(center, radius, flash, occluders)
    if len(facing) and near:
        lit = facing[~segment_hits_quads(geo.p[facing], flash, near)]
    else:
        lit = facing
    if not len(lit):
        return out
    to_f = to_f[lit]
    d2 = np.einsum("ij,ij->i", to_f, to_f)
    df = np.sqrt(d2)
    cos_i = np.einsum("ij,ij->i", geo.nrm[lit], to_f) / df
    where = np.nonzero(geo.hit)[0][lit]  # the samples of the lit hits
    fres = geo.fres[lit]
    out[0, where] = (1 - fres) * cos_i / (df * df)
    # The flash window is a disk of radius FLASH_RADIUS_MM: does the mirror ray hit it?
    along = np.einsum("ij,ij->i", to_f, geo.refl[lit])
    mirror = (along > 0) & (d2 - along * along < FLASH_RADIUS_MM**2)
    out[1, where[mirror]] = fres[mirror]
    return out


def render_sphere(
    canvas: np.ndarray,
    cam: PinholeCamera,
    s: Sphere,
    st: SphereStatic,
    flash: np.ndarray,
    intensity: np.ndarray,
    fired: bool,
    occluders: list[Quad],
) -> None:
    """Paint sphere ``s`` into the ideal canvas: ambient and flash light, diffuse base and
    mirror coat, supersampled at its silhouette and around the flash's mirror image, with
    the lens's bloom around that image."""
    kc = cam.canvas_K()
    eye = cam.center_world
    x0, y0, x1, y1 = st.roi
    h, w = (y1 - y0), (x1 - x0)
    gx, gy = st.gx, st.gy
    # Per sample: coverage, ambient diffuse, ambient mirror, flash diffuse, flash mirror.
    flat = np.zeros((5, h * w))
    flat[:3] = st.geo.ambient
    if fired:
        flat[3:] = sphere_flash(s, st.geo, flash, occluders)
    vals = flat.reshape(5, h, w)
    mirrored = vals[4] > 0
    # One sample per pixel; 4 × 4 where it matters: the silhouette and the flash's tiny
    # mirror image (a pixel or two across).
    edge = st.edge
    sub = np.zeros((5, st.edge_geo.n))
    sub[:3] = st.edge_geo.ambient
    if fired:
        sub[3:] = sphere_flash(s, st.edge_geo, flash, occluders)
    ey, ex = np.nonzero(edge)
    vals[:, ey, ex] = sub.reshape(5, len(ey), SS * SS).mean(axis=2)
    if fired:
        hl = mirror_point_on_sphere(s.center, s.radius, eye, flash)
        hp = kc @ cam.to_camera(hl)
        hx, hy = hp[0] / hp[2] - x0, hp[1] / hp[2] - y0
        rad = 4 + 3 * max(1.0, cam.image_size[0] / 2400)
        near = (gx - x0 - hx) ** 2 + (gy - y0 - hy) ** 2 < rad**2
        kernel = np.ones((3, 3), np.uint8)
        near |= cv2.dilate(mirrored.astype(np.uint8), kernel, iterations=2) > 0
        near &= ~edge
        dy, dx = np.nonzero(near)
        if len(dy):
            geo = sphere_geometry(cam, s, *subsamples(gx[dy, dx], gy[dy, dx]))
            more = np.concatenate([geo.ambient, sphere_flash(s, geo, flash, occluders)])
            vals[:, dy, dx] = more.reshape(5, len(dy), SS * SS).mean(axis=2)
    v32 = vals.astype(np.float32)[..., None]
    cover = v32[0]
    alb = s.albedo.astype(np.float32) / np.float32(math.pi)
    base = alb * (v32[1] + v32[3] * intensity.astype(np.float32))
    l_flash = (intensity / (math.pi * FLASH_RADIUS_MM**2)).astype(np.float32)
    spec_img = v32[2] + v32[4] * l_flash
    # Bloom: the lens spreads a small part of so bright a highlight around it.
    sigma = max(1.0, 1.2 * cam.image_size[0] / 2400)
    bloom = cv2.GaussianBlur(spec_img, (0, 0), sigma)
    roi = canvas[y0:y1, x0:x1]
    roi *= 1 - cover
    roi += base + 0.85 * spec_img + 0.15 * bloom
