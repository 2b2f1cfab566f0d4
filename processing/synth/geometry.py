"""Camera and ray helpers of the virtual rig.

Conventions (docs/design.md, docs/INTERFACES.md): millimetres; the camera frame is OpenCV's (x
right, y down, z forward); the world frame is the target's (origin at the top board's centre, z up).
Pixel coordinates are OpenCV's: the centre of pixel ``[row, col]`` is at ``(x, y) = (col, row)``.
Projection is exactly ``cv2.projectPoints`` with the 5-term distortion ``(k1, k2, p1, p2, k3)``,
so that a calibration by OpenCV recovers the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# An APS-C sensor (Canon 22.3 mm, Nikon/Sony 23.5 mm): 23.5 × 15.67 mm at 3:2.
SENSOR_WIDTH_MM = 23.5


@dataclass
class PinholeCamera:
    """A pinhole camera with radial distortion, OpenCV's model.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsics, pixels.
    dist : (5,) float64
        ``(k1, k2, p1, p2, k3)``.
    image_size : (int, int)
        ``(width, height)`` in pixels.
    R : (3, 3) float64
        World-to-camera rotation: ``X_cam = R @ X_world + t``.
    t : (3,) float64
        World-to-camera translation, mm.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    R: np.ndarray
    t: np.ndarray
    _maps: tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]] | None = field(
        default=None, repr=False, compare=False
    )

    @property
    def center_world(self) -> np.ndarray:
        """The camera's optical centre in world coordinates, mm, (3,)."""
        return -self.R.T @ self.t

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) mm to camera coordinates (..., 3) mm."""
        p = np.asarray(points_world, np.float64)
        return p @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates (N, 2) of world points (N, 3), as cv2.projectPoints."""
        p = np.asarray(points_world, np.float64).reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        img, _ = cv2.projectPoints(p, rvec, self.t.reshape(3, 1), self.K, self.dist)
        return img.reshape(-1, 2)

    def project_camera(self, points_cam: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates (N, 2) of camera-frame points (N, 3)."""
        p = np.asarray(points_cam, np.float64).reshape(-1, 3)
        img, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)
        return img.reshape(-1, 2)

    def undistort_normalized(self, xy_px: np.ndarray, iterations: int = 12) -> np.ndarray:
        """Ideal normalised coordinates (N, 2) of distorted pixels (N, 2) (fixed-point inverse)."""
        k1, k2, p1, p2, k3 = (float(v) for v in self.dist)
        p = np.asarray(xy_px, np.float64).reshape(-1, 2)
        xd = (p[:, 0] - self.K[0, 2]) / self.K[0, 0]
        yd = (p[:, 1] - self.K[1, 2]) / self.K[1, 1]
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        return np.stack([x, y], axis=-1)

    def ideal_maps(
        self, margin_px: int = 4, step: int = 4
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]]:
        """Maps from the distorted photo into an ideal (undistorted) canvas, cached.

        Returns
        -------
        map_x, map_y : (H, W) float32
            For each photo pixel, its position in the ideal canvas (``cv2.remap`` maps).
        field_cos : (H, W) float32
            Cosine of each photo pixel's field angle (for vignetting).
        canvas : (ox, oy, width, height)
            Canvas pixel ``(i, j)`` is the ideal image point ``(i + ox, j + oy)``; the canvas
            covers every point the photo samples.
        """
        if self._maps is not None:
            return self._maps
        w, h = self.image_size
        # The inverse distortion is smooth: solve on a coarse grid, interpolate bilinearly.
        gx = np.arange(0, w + step, step, dtype=np.float64)
        gy = np.arange(0, h + step, step, dtype=np.float64)
        xx, yy = np.meshgrid(gx, gy)
        n = self.undistort_normalized(np.stack([xx.ravel(), yy.ravel()], -1))
        ux = (n[:, 0] * self.K[0, 0] + self.K[0, 2]).reshape(xx.shape).astype(np.float32)
        uy = (n[:, 1] * self.K[1, 1] + self.K[1, 2]).reshape(xx.shape).astype(np.float32)
        cosf = (1.0 / np.sqrt(1.0 + n[:, 0] ** 2 + n[:, 1] ** 2)).reshape(xx.shape)
        # Coarse grid node (a, b) sits at photo pixel (a*step, b*step): sample it at px/step.
        px = np.arange(w, dtype=np.float32) / step
        py = np.arange(h, dtype=np.float32) / step
        mx, my = np.meshgrid(px, py)
        full = [
            cv2.remap(a.astype(np.float32), mx, my, cv2.INTER_LINEAR)
            for a in (ux, uy, cosf.astype(np.float32))
        ]
        ox = int(np.floor(full[0].min())) - margin_px
        oy = int(np.floor(full[1].min())) - margin_px
        cw = int(np.ceil(full[0].max())) + margin_px - ox + 1
        ch = int(np.ceil(full[1].max())) + margin_px - oy + 1
        map_x = full[0] - np.float32(ox)
        map_y = full[1] - np.float32(oy)
        self._maps = (map_x, map_y, full[2], (ox, oy, cw, ch))
        return self._maps

    def canvas_K(self) -> np.ndarray:
        """Intrinsics of the ideal canvas (:meth:`ideal_maps`), (3, 3)."""
        ox, oy, _, _ = self.ideal_maps()[3]
        k = self.K.copy()
        k[0, 2] -= ox
        k[1, 2] -= oy
        return k

    def canvas_rays(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """World directions (..., 3), unit, of the rays through ideal-canvas points (xs, ys)."""
        kc = self.canvas_K()
        x = (np.asarray(xs, np.float64) - kc[0, 2]) / kc[0, 0]
        y = (np.asarray(ys, np.float64) - kc[1, 2]) / kc[1, 1]
        d = np.stack([x, y, np.ones_like(x)], -1) @ self.R  # camera -> world: R.T @ d
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def make_camera(
    image_size: tuple[int, int],
    *,
    focal_mm: float = 30.0,
    height_mm: float = 1000.0,
    rng: np.random.Generator | None = None,
) -> PinholeCamera:
    """A camera on a tripod ``height_mm`` above the target's origin, looking straight down.

    Square pixels, principal point a few pixels off centre, mild barrel distortion, a tilt of a
    fraction of a degree: what a calibration of a real APS-C camera with a prime lens gives.

    Parameters
    ----------
    image_size : (int, int)
        (width, height), pixels.
    focal_mm : float
        Lens focal length (on a 23.5 mm wide sensor).
    height_mm : float
        Height of the optical centre above the top board's centre.
    rng : Generator, optional
        Jitters the principal point, distortion and tilt.
    """
    w, h = (int(v) for v in image_size)
    if w < 16 or h < 16:
        raise ValueError(f"image size must be at least 16×16 pixels, got {image_size}")
    rng = rng or np.random.default_rng(0)
    f = focal_mm / SENSOR_WIDTH_MM * w
    scale = w / 2400.0
    cx = (w - 1) / 2 + rng.uniform(-12, 12) * scale
    cy = (h - 1) / 2 + rng.uniform(-8, 8) * scale
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], np.float64)
    dist = np.array([rng.uniform(-0.10, -0.06), rng.uniform(0.02, 0.05), 0.0, 0.0, 0.0])
    # Looking down: camera x = world x, camera y = world -y, camera z = world -z; then a small tilt.
    base = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], np.float64)
    tilt, _ = cv2.Rodrigues(np.radians(rng.uniform(-0.5, 0.5, 3)))
    R = tilt @ base
    center = np.array([0.0, 0.0, height_mm])
    t = -R @ center
    return PinholeCamera(K=K, dist=dist, image_size=(w, h), R=R, t=t)


@dataclass(frozen=True)
class Quad:
    """A planar rectangle in the world: ``centre + x*X + y*Y`` for |x| ≤ w/2, |y| ≤ h/2 (mm)."""

    center: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    w: float
    h: float

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.X, self.Y)
        return n / np.linalg.norm(n)

    def corners(self) -> np.ndarray:
        """Corners 0..3 (4, 3): (-w/2,-h/2), (w/2,-h/2), (w/2,h/2), (-w/2,h/2) in the quad frame."""
        hw, hh = self.w / 2, self.h / 2
        return np.array(
            [self.center + sx * hw * self.X + sy * hh * self.Y for sx, sy in _CORNER_SIGNS]
        )

    def point(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """World points (..., 3) at quad coordinates measured from its centre."""
        x = np.asarray(x_mm, np.float64)[..., None]
        y = np.asarray(y_mm, np.float64)[..., None]
        return self.center + x * self.X + y * self.Y


_CORNER_SIGNS = ((-1, -1), (1, -1), (1, 1), (-1, 1))


def segment_hits_quads(
    starts: np.ndarray, end: np.ndarray, quads: list[Quad], eps_mm: float = 0.5
) -> np.ndarray:
    """Whether each segment ``starts[i] → end`` crosses any of ``quads``.

    Parameters
    ----------
    starts : (N, 3)
        Segment starts, mm (e.g. surface points).
    end : (3,)
        The common end (the flash), mm.
    quads : list of Quad
        Occluders.
    eps_mm : float
        Crossings within this distance of either end are ignored (a surface does not shadow
        itself).

    Returns
    -------
    (N,) bool
    """
    s_all = np.asarray(starts, np.float64).reshape(-1, 3)
    e = np.asarray(end, np.float64)
    hit = np.zeros(len(s_all), bool)
    if len(s_all) == 0:
        return hit
    quads = _near_quads(s_all, e, quads)
    chunk = 4096
    for i0 in range(0, len(s_all), chunk):
        s = s_all[i0 : i0 + chunk]
        # Quick reject: every segment of the chunk lies within `spread` of the segment from the
        # chunk's centre to the end, so a quad farther than that plus its half diagonal misses.
        near = _near_quads(s, e, quads) if len(quads) and len(s_all) > chunk else quads
        if near:
            hit[i0 : i0 + chunk] = _segments_hit_quads(s, e, near, eps_mm)
    return hit


def _near_quads(s: np.ndarray, e: np.ndarray, quads: list[Quad]) -> list[Quad]:
    """The quads that segments from ``s`` (N, 3) to ``e`` could cross: those within the
    segments' spread (plus their half diagonal) of the segment from the starts' mean to e."""
    if not quads:
        return quads
    c = s.mean(axis=0)
    spread = float(np.sqrt(np.max(np.sum((s - c) ** 2, axis=-1))))
    return quads_near_segments(c, spread, e, quads)


def quads_near_segments(c: np.ndarray, spread: float, e: np.ndarray, quads: list[Quad]):
    """The quads that a segment from any start within ``spread`` mm of ``c`` to ``e`` could
    cross (a superset: those near the segment c → e)."""
    if not quads:
        return quads
    centers = np.array([q.center for q in quads], np.float64)
    reach = np.array([0.5 * math.hypot(q.w, q.h) for q in quads]) + spread + 1
    ab = e - c
    t = np.clip((centers - c) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(centers - (c + t[:, None] * ab), axis=-1)
    return [q for q, near in zip(quads, dist <= reach, strict=True) if near]


def _segments_hit_quads(s: np.ndarray, e: np.ndarray, quads: list[Quad], eps_mm: float):
    d = e - s
    length = np.linalg.norm(d, axis=-1)
    hit = np.zeros(len(s), bool)
    for q in quads:
        n = q.normal
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((q.center - s) @ n) / denom
        ok = np.abs(denom) > 1e-12
        ok &= (lam * length > eps_mm) & ((1 - lam) * length > eps_mm)
        p = s + lam[:, None] * d
        rel = p - q.center
        ok &= np.abs(rel @ q.X) <= q.w / 2
        ok &= np.abs(rel @ q.Y) <= q.h / 2
        hit |= ok
    return hit


def segment_hits_spheres(
    starts: np.ndarray,
    end: np.ndarray,
    centers: np.ndarray,
    radius_mm: float,
    eps_mm: float = 0.5,
) -> np.ndarray:
    """Whether each segment ``starts[i] → end`` passes through any sphere, (N,) bool."""
    s = np.asarray(starts, np.float64).reshape(-1, 3)
    e = np.asarray(end, np.float64)
    d = e - s
    length = np.linalg.norm(d, axis=-1)
    u = d / length[:, None]
    hit = np.zeros(len(s), bool)
    for c in np.asarray(centers, np.float64).reshape(-1, 3):
        m = s - c
        b = np.sum(m * u, -1)
        cc = np.sum(m * m, -1) - radius_mm**2
        disc = b * b - cc
        ok = disc > 0
        sq = np.sqrt(np.maximum(disc, 0))
        t0 = -b - sq
        t1 = -b + sq
        # The segment overlaps the chord [t0, t1] (starting inside counts only past eps).
        ok &= (t1 > eps_mm) & (t0 < length - eps_mm)
        ok &= ~((t0 < eps_mm) & (cc <= 0))  # a start on/inside the sphere: it is its own surface
        hit |= ok
    return hit


def mirror_point_on_sphere(
    center: np.ndarray, radius: float, eye: np.ndarray, light: np.ndarray, iterations: int = 60
) -> np.ndarray:
    """The point of a mirror sphere where the eye sees the light's reflection, (3,) mm.

    The normal there bisects the directions to the eye and to the light; found by fixed-point
    iteration from the point facing their mean direction.
    """
    c = np.asarray(center, np.float64)
    n = (eye - c) / np.linalg.norm(eye - c) + (light - c) / np.linalg.norm(light - c)
    n /= np.linalg.norm(n)
    for _ in range(iterations):
        p = c + radius * n
        a = (eye - p) / np.linalg.norm(eye - p)
        b = (light - p) / np.linalg.norm(light - p)
        new = a + b
        new /= np.linalg.norm(new)
        if np.linalg.norm(new - n) < 1e-13:
            n = new
            break
        n = new
    return c + radius * n


def fresnel_dielectric(cos_i: np.ndarray, ior: float = 1.5) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric for incidence cosines ``cos_i``."""
    c = np.clip(np.asarray(cos_i, np.float64), 0.0, 1.0)
    g = np.sqrt(np.maximum(ior**2 - 1 + c * c, 0))
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1) / (c * (g - c) + 1)
    return 0.5 * a * a * (1 + b * b)
