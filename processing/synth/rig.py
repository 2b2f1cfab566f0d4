"""The virtual rig: the photos the paper's capture rig would take, with their ground truth.

A camera on a tripod about 1 m above the ``pyramid13`` target (13 boards covered with a virtual
material, billiard balls and 18% gray cards on a dark cloth, :mod:`resources/layouts/
pyramid13.json`), and an operator who moves a handheld flash around the hemisphere (Ngan &
Durand 2006, Section 2 and Fig. 2). :meth:`VirtualRig.capture` renders shot ``k`` as the camera
would deliver it (sRGB JPEG, or 16-bit linear TIFF) and returns its truth;
:meth:`VirtualRig.truth` gives the camera and the board poses; :meth:`VirtualRig.clicked_target`
the target marks as an operator would click them.

Radiometry
----------
Linear pixel values are radiance times a fixed exposure, which is folded into the flash's
*power* ``I`` (units: linear pixel value × mm²): a Lambertian surface of albedo ρ at distance
``d`` mm from the flash, lit at incidence θ, reads ``ρ · I · cos θ / (π d²)`` (times the flash's
colour ``flash_rgb``, mean 1, and the vignetting ``V``). Each board shows
``material.render(light, view)`` (BTF values: π L / E) times the irradiance ``E = I cos θ / d²``
of its every texel (E varies over the board as it physically does; the light and view
*directions* are those at the board's centre, the paper's approximation), divided by π. The
pyramid casts shadows on the cards, the table and the spheres (soft: evaluated on a grid).
Spheres are glossy dielectrics (dark diffuse base under a clear coat of index 1.5) that mirror
the flash, a disk of 30 mm; the reflection of so bright a source saturates and blooms.
Then: a little ambient light, natural vignetting ``V = 1 − s (1 − cos⁴ α)`` (α the field angle,
``s`` = :attr:`VirtualRig.vignetting`), shot and read noise, clipping at 1, sRGB encoding.

Texture convention (as :mod:`processing.synth.materials`): texel ``[row, col]`` of an N × N
texture is the board point ``(x, y) = ((col + ½) / N · w, (row + ½) / N · h)`` measured from
corner 0 along the board's x (corner 0 → 1) and y (corner 0 → 3) axes.

References
----------
Ngan & Durand, "Statistical Acquisition of Texture Appearance", EGSR 2006, Section 2.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.layout import aimed_board_frame, load_layout
from processing.core.directions import from_vector
from processing.synth import materials
from processing.synth.camera_files import encode_jpeg, encode_linear_tiff
from processing.synth.checkerboard import checkerboard_canvas, checkerboard_truth
from processing.synth.colorchecker import (
    CAMERA_RGB_FROM_REC709,
    ChartPlacement,
    chart_albedo,
    place_chart,
)
from processing.synth.geometry import (
    PinholeCamera,
    Quad,
    fresnel_dielectric,
    make_camera,
    mirror_point_on_sphere,
    quads_near_segments,
    segment_hits_quads,
    segment_hits_spheres,
)
from processing.synth.sensor import Sensor

FLASH_RADIUS_MM = 15.0  # a 30 mm flash window, seen as a disk
NOMINAL_POWER = 0.10 * math.pi * 1e6 / 0.18  # an 18% card 1 m away, head on, reads 0.10 linear
AMBIENT_E = 0.008 * NOMINAL_POWER / 1e6  # ambient irradiance: 0.8% of the flash at 1 m
FULL_WELL_E = 12000.0  # electrons at linear 1.0 (ISO 100 on an APS-C sensor)
READ_NOISE_E = 3.0
CLOTH_ALBEDO = 0.03
MISFIRE_EVERY = 33  # one misfire in every block of 33 shots (3%)


# ----------------------------------------------------------------------------- materials
def _load_material(name: str, seed: int) -> Any:
    """The virtual material of :mod:`processing.synth.materials`; ValueError if unknown."""
    return materials.get_material(name, seed=seed)


@dataclass
class _Board:
    id: str
    quad: Quad  # centre at the board's centre; X, Y the board axes; normal toward the camera
    view_nominal: tuple[float, float]

    @property
    def frame(self) -> np.ndarray:
        """Board-to-world rotation (columns x, y, z of the board frame), (3, 3)."""
        return np.stack([self.quad.X, self.quad.Y, self.quad.normal], axis=1)


@dataclass
class _Sphere:
    id: str
    center: np.ndarray
    radius: float
    albedo: np.ndarray


@dataclass
class _Card:
    id: str
    quad: Quad
    reflectance: float


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.radians(rng.uniform(-max_deg, max_deg, 3)))
    return r


# ----------------------------------------------------------------------------- flash path
def flash_path(
    n_shots: int, rng: np.random.Generator, theta_max_deg: float = 75.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The operator's flash positions: a spiral of even spacing over the hemisphere.

    Returns
    -------
    theta_deg, phi_deg, distance_mm : (n_shots,) each
        Spherical coordinates of the flash about the target's origin (θ from world +z).
    """
    if n_shots < 1:
        raise ValueError(f"the flash path needs at least 1 shot, got {n_shots}")
    tmax = math.radians(theta_max_deg)

    def walk(s: float) -> tuple[list[float], list[float]]:
        th, ph = [s / 2], [0.0]
        while th[-1] < tmax and len(th) < 100 * n_shots + 10:
            st = max(math.sin(th[-1]), s)
            ph.append(ph[-1] + s / st)
            th.append(th[-1] + s * s / (2 * math.pi * st))
        return th, ph

    lo, hi = 1e-3, 2.0
    for _ in range(60):  # the step that makes the spiral end at θ_max after n_shots
        mid = 0.5 * (lo + hi)
        if len(walk(mid)[0]) > n_shots:
            lo = mid
        else:
            hi = mid
    th, ph = walk(hi)
    th_a = np.array(th[:n_shots] + [th[-1]] * max(0, n_shots - len(th)))
    ph_a = np.array(ph[:n_shots] + [ph[-1]] * max(0, n_shots - len(ph)))
    th_a = th_a * (tmax / max(th_a.max(), 1e-9)) if n_shots > 1 else th_a
    th_a = th_a + np.radians(rng.uniform(-1.5, 1.5, n_shots))
    ph_a = ph_a + rng.uniform(-0.08, 0.08, n_shots) + rng.uniform(0, 2 * np.pi)
    # The operator's arm: 0.8-1.2 m, drifting slowly, closer near the top (under the camera).
    wave = np.sin(np.linspace(0, 5 * np.pi, n_shots) + rng.uniform(0, 2 * np.pi))
    dist = 1000 + 150 * wave + rng.uniform(-40, 40, n_shots)
    dist = np.where(np.degrees(th_a) < 20, np.minimum(dist, 880), dist)
    dist = np.clip(dist, 800, 1200)
    # Never in the picture: at least 110 mm beside the lens axis.
    th_a = np.maximum(th_a, np.arcsin(np.minimum(1.0, 110.0 / dist)))
    return np.degrees(th_a), np.degrees(ph_a) % 360.0, dist


def image_size_for_texture(texture_size: int, focal_mm: float = 30.0) -> tuple[int, int]:
    """Photo size (w, h) at which the top board is about ``texture_size`` pixels across."""
    if texture_size < 8:
        raise ValueError(f"texture size must be at least 8, got {texture_size}")
    # Top board: 80 mm at 1000 mm; f_px = focal / sensor_width * w.
    w = texture_size * 1000.0 / 80.0 * 23.5 / focal_mm
    w = int(round(w / 16.0)) * 16
    return w, int(round(w * 2 / 3 / 8.0)) * 8


# ----------------------------------------------------------------------------- the rig
class VirtualRig:
    """The paper's capture rig, simulated: camera, pyramid target, spheres, cards and flash.

    Parameters
    ----------
    material : str
        A name in ``processing.synth.materials.MATERIALS``.
    seed : int
        Everything random (camera, board poses, flash path, noise) follows from it.
    image_size : (int, int)
        Photo (width, height), pixels.
    texture_size : int
        Size of each board's rendered texture, texels (render at least the board's footprint;
        see :func:`image_size_for_texture`).
    layout : str, Path or dict, optional
        The target (default: ``resources/layouts/pyramid13.json``).
    path_shots : int
        Shots over which the operator's flash covers the hemisphere once
        (:attr:`n_default_shots`); shot ``k ≥ path_shots`` starts another pass.
    vignetting : float
        Strength ``s`` of the natural vignetting ``1 − s (1 − cos⁴ α)``; 0 for none.
    bump_at_shot : int, optional
        The operator knocks the tripod just before shot ``bump_at_shot``: from it on, the
        camera is turned by ``bump_deg`` (about an axis through its centre) and moved by
        ``bump_mm`` (directions drawn from the seed); its truth is in :meth:`truth`'s
        ``bump``, and each shot's truth (directions, highlights) follows the moved camera.
    """

    def __init__(
        self,
        material: str = "knit",
        *,
        seed: int = 0,
        image_size: tuple[int, int] = (2400, 1600),
        texture_size: int = 256,
        layout: str | Path | dict[str, Any] | None = None,
        path_shots: int = 100,
        vignetting: float = 0.15,
        bump_at_shot: int | None = None,
        bump_deg: float = 0.25,
        bump_mm: float = 1.5,
        color_chart: bool = False,
    ) -> None:
        if int(texture_size) < 8:
            raise ValueError(f"texture_size must be at least 8, got {texture_size}")
        if not 0 <= vignetting < 1:
            raise ValueError(f"vignetting must be in [0, 1), got {vignetting}")
        self.material_name = material
        self.seed = int(seed)
        self.texture_size = int(texture_size)
        self.vignetting = float(vignetting)
        self.n_default_shots = int(path_shots)
        self.material = _load_material(material, self.seed)
        self.layout = load_layout(layout)
        self.camera: PinholeCamera = make_camera(
            image_size, rng=np.random.default_rng([self.seed, 11])
        )
        self.table_z = float(self.layout.get("table_z_mm", -112.0))
        self._build_target(np.random.default_rng([self.seed, 12]))
        self.chart: ChartPlacement | None = None
        self.camera_rgb: np.ndarray | None = None
        if color_chart:
            self.chart = place_chart(self.table_z, np.random.default_rng([self.seed, 14]))
            self.camera_rgb = CAMERA_RGB_FROM_REC709.copy()
        th, ph, d = flash_path(self.n_default_shots, np.random.default_rng([self.seed, 13]))
        self._path = (th, ph, d)
        self.flash_rgb = np.array([1.03, 1.0, 0.97]) / np.mean([1.03, 1.0, 0.97])
        self._sensor = Sensor(
            self.camera, self.vignetting, FULL_WELL_E, READ_NOISE_E, camera_rgb=self.camera_rgb
        )
        self._static: dict[Any, Any] = {}  # geometry-only results, see _cached
        self._static_lock = threading.RLock()
        self._local = threading.local()  # per-thread canvas buffer
        self._texture_cache: dict[tuple[int, str], np.ndarray] = {}
        self.bump_at_shot = None if bump_at_shot is None else int(bump_at_shot)
        self._after_bump: VirtualRig | None = None
        self._bump_info: dict[str, Any] = {}
        if self.bump_at_shot is not None:
            if self.bump_at_shot < 0:
                raise ValueError(f"bump_at_shot must be ≥ 0, got {bump_at_shot}")
            self._after_bump = self._bumped(float(bump_deg), float(bump_mm))

    # ------------------------------------------------------------------ target
    def _build_target(self, rng: np.random.Generator) -> None:
        eye = np.asarray(self.layout.get("camera_mm", [0, 0, 1000.0]), np.float64)
        self.boards: list[_Board] = []
        for b in self.layout["boards"]:
            w, h = (float(v) for v in b["size_mm"])
            view = (float(b["view_deg"][0]), float(b["view_deg"][1]))
            center = np.asarray(b["center_mm"], np.float64)
            frame = aimed_board_frame(center, view, eye)
            frame = _small_rotation(rng, 1.5) @ frame
            center = center + rng.uniform(-1.0, 1.0, 3)
            quad = Quad(center=center, X=frame[:, 0], Y=frame[:, 1], w=w, h=h)
            self.boards.append(_Board(id=str(b["id"]), quad=quad, view_nominal=view))
        self.spheres: list[_Sphere] = []
        for s in self.layout["spheres"]:
            r = float(s["diameter_mm"]) / 2
            c = np.asarray(s["center_mm"], np.float64).copy()
            c[:2] += rng.uniform(-2, 2, 2)
            c[2] = self.table_z + r
            alb = np.asarray(s.get("albedo_rgb", [0.03, 0.03, 0.03]), np.float64)
            self.spheres.append(_Sphere(id=str(s["id"]), center=c, radius=r, albedo=alb))
        self.cards: list[_Card] = []
        for g in self.layout["gray_cards"]:
            w, h = (float(v) for v in g["size_mm"])
            c = np.asarray(g["center_mm"], np.float64).copy()
            c[:2] += rng.uniform(-2, 2, 2)
            c[2] = self.table_z + 0.5
            a = math.radians(float(g.get("rotation_deg", 0.0)) + rng.uniform(-2, 2))
            x = np.array([math.cos(a), math.sin(a), 0.0])
            y = np.array([-math.sin(a), math.cos(a), 0.0])
            quad = Quad(center=c, X=x, Y=y, w=w, h=h)
            self.cards.append(
                _Card(id=str(g["id"]), quad=quad, reflectance=float(g["reflectance"]))
            )
        self._occluders = [b.quad for b in self.boards]
        self._sphere_centers = np.array([s.center for s in self.spheres]).reshape(-1, 3)
        self._sphere_radius = self.spheres[0].radius if self.spheres else 1.0

    def _bumped(self, deg: float, mm: float) -> VirtualRig:
        """This rig with the camera knocked: turned by ``deg`` and moved by ``mm``."""
        rng = np.random.default_rng([self.seed, 61])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        shift = rng.normal(size=3)
        shift *= mm / np.linalg.norm(shift)
        cam = self.camera
        turn, _ = cv2.Rodrigues(axis * math.radians(deg))
        R = turn @ cam.R
        centre = cam.center_world + shift
        moved = PinholeCamera(K=cam.K.copy(), dist=cam.dist.copy(), image_size=cam.image_size,
                              R=R, t=-R @ centre)  # fmt: skip
        other = copy.copy(self)
        other.camera = moved
        other._sensor = Sensor(
            moved, self.vignetting, FULL_WELL_E, READ_NOISE_E, camera_rgb=self.camera_rgb
        )
        other._static = {}
        other._static_lock = threading.RLock()
        other._local = threading.local()
        other._texture_cache = {}
        other.bump_at_shot = None
        other._after_bump = None
        other._bump_info = {"rotation_deg": deg, "axis": axis.tolist(), "shift_mm": shift.tolist()}
        return other

    def _rig_for(self, k: int) -> VirtualRig:
        """The rig as it stands at shot ``k`` (knocked from ``bump_at_shot`` on)."""
        if (
            self._after_bump is not None
            and self.bump_at_shot is not None
            and k >= self.bump_at_shot
        ):
            return self._after_bump
        return self

    # ------------------------------------------------------------------ shots
    def shot_parameters(self, k: int) -> dict[str, Any]:
        """Flash position (world mm), power, misfire of shot ``k``; deterministic in (seed, k)."""
        if int(k) != k or k < 0:
            raise ValueError(f"shot index must be a non-negative integer, got {k!r}")
        k = int(k)
        n = self.n_default_shots
        lap, j = divmod(k, n)
        th, ph, d = (float(a[j]) for a in self._path)
        rng = np.random.default_rng([self.seed, 21, k])
        if lap:  # another pass: the operator starts elsewhere and wanders a little differently
            ph = (ph + 137.508 * lap + rng.uniform(-10, 10)) % 360
            th = float(np.clip(th + rng.uniform(-3, 3), 8, 76))
            d = float(np.clip(d + rng.uniform(-50, 50), 800, 1200))
        t, p = math.radians(th), math.radians(ph)
        pos = d * np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])
        power = NOMINAL_POWER * (1 + rng.uniform(-0.10, 0.10))
        block = k // MISFIRE_EVERY
        misfire_at = int(np.random.default_rng([self.seed, 22, block]).integers(MISFIRE_EVERY))
        misfire = (k % MISFIRE_EVERY) == misfire_at
        return {"k": k, "flash_world_mm": pos, "power": power, "misfire": bool(misfire)}

    def _board_directions(self, flash: np.ndarray) -> list[dict[str, float]]:
        eye = self.camera.center_world
        out = []
        for b in self.boards:
            fr = b.frame
            lt, lp = from_vector(fr.T @ (flash - b.quad.center))
            vt, vp = from_vector(fr.T @ (eye - b.quad.center))
            out.append(
                {
                    "theta_i": float(lt),
                    "phi_i": float(lp),
                    "theta_v": float(vt),
                    "phi_v": float(vp),
                }
            )
        return out

    def _shadow_fraction(self, points: np.ndarray, flash: np.ndarray, skip: int | None = None):
        """1 where the flash is hidden from ``points`` (N, 3) by a board or a sphere."""
        quads = [q for i, q in enumerate(self._occluders) if i != skip]
        hit = segment_hits_quads(points, flash, quads)
        if len(self._sphere_centers):
            hit |= segment_hits_spheres(points, flash, self._sphere_centers, self._sphere_radius)
        return hit

    def _table_shadow(self, points: np.ndarray, flash: np.ndarray) -> np.ndarray:
        """:meth:`_shadow_fraction` of ``points`` (N, 3) on the table plane: the same answer,
        faster. Each occluder is tested only against the points in the bounding box of its
        shadow (the central projection from the flash of its corners, or of a sphere's
        bounding cube, onto the table), which holds every point it can hide."""
        hit = np.zeros(len(points), bool)
        px, py = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])

        def candidates(corners: np.ndarray) -> np.ndarray | None:
            box = _shadow_box(corners, flash, self.table_z)
            if box is None:
                return None  # no finite shadow: test every point
            (x0, y0), (x1, y1) = box
            inside = (px >= x0) & (px <= x1)
            inside &= (py >= y0) & (py <= y1)
            return np.nonzero(inside)[0]

        for q in self._occluders:
            idx = candidates(q.corners())
            if idx is None:
                hit |= segment_hits_quads(points, flash, [q])
            elif len(idx):
                hit[idx] |= segment_hits_quads(points[idx], flash, [q])
        r = self._sphere_radius
        for c in self._sphere_centers:
            idx = candidates(c + r * _CUBE_CORNERS)
            if idx is None:
                hit |= segment_hits_spheres(points, flash, c[None], r)
            elif len(idx):
                hit[idx] |= segment_hits_spheres(points[idx], flash, c[None], r)
        return hit

    def shot_truth(self, k: int) -> dict[str, Any]:
        """The ground truth of shot ``k`` (JSON-ready; see :meth:`capture`)."""
        if self._rig_for(k) is not self:
            return self._rig_for(k).shot_truth(k)
        sp = self.shot_parameters(k)
        flash = sp["flash_world_mm"]
        cam = self.camera
        dirs = self._board_directions(flash)
        cards = {}
        for c in self.cards:
            frac = float(np.mean(self._shadow_fraction(_quad_grid(c.quad, 9), flash)))
            cards[c.id] = frac
        highlights = {}
        for s in self.spheres:
            p = mirror_point_on_sphere(s.center, s.radius, cam.center_world, flash)
            blocked = bool(segment_hits_quads(p[None], flash, self._occluders)[0])
            px = cam.project(p[None])[0]
            entry: dict[str, Any] = {
                "px": [float(px[0]), float(px[1])],
                "point_world_mm": p.tolist(),
            }
            entry["visible"] = not (blocked or sp["misfire"])
            entry["reason"] = "misfire" if sp["misfire"] else ("occluded" if blocked else "")
            highlights[s.id] = entry
        return {
            "k": sp["k"],
            "flash_world_mm": flash.tolist(),
            "flash_camera_mm": cam.to_camera(flash).tolist(),
            "power": 0.0 if sp["misfire"] else sp["power"],
            "power_if_fired": sp["power"],
            "flash_rgb": self.flash_rgb.tolist(),
            "misfire": sp["misfire"],
            "shadowed_cards": [cid for cid, f in cards.items() if f >= 0.5 and not sp["misfire"]],
            "card_shadow_fraction": cards,
            "boards": {b.id: d for b, d in zip(self.boards, dirs, strict=True)},
            "sphere_highlights": highlights,
        }

    # ------------------------------------------------------------------ rendering
    # Everything that depends on the geometry alone (the camera and the target do not move)
    # is computed once and kept: texel grids, warps, coverage masks, the eye rays on the
    # spheres, the table's grid, the boards' marched view rays. A shot then costs its lighting.
    def _cached(self, key: Any, build: Any) -> Any:
        """``self._static[key]``, built by ``build()`` on first use (thread-safe)."""
        value = self._static.get(key)
        if value is None:
            with self._static_lock:
                value = self._static.get(key)
                if value is None:
                    value = build()
                    self._static[key] = value
        return value

    def _cloth_albedo(self) -> np.ndarray:
        def build() -> np.ndarray:
            _, _, _, (_, _, cw, ch) = self.camera.ideal_maps()
            rng = np.random.default_rng([self.seed, 31])
            # Fine weave: a periodic tile (its period is invisible at this scale); blotches of
            # the pile: a smooth random field over the whole table, so nothing repeats.
            tile = rng.standard_normal((256, 256)).astype(np.float32)
            weave = _blur_periodic(tile, 0.8)
            reps = (ch // 256 + 1, cw // 256 + 1)
            weave = np.tile(weave / weave.std(), reps)[:ch, :cw]
            cell = max(8, cw // 150)
            coarse = rng.standard_normal((ch // cell + 2, cw // cell + 2)).astype(np.float32)
            blotch = np.asarray(
                cv2.resize(coarse, (cw, ch), interpolation=cv2.INTER_CUBIC), np.float32
            )
            blotch /= max(float(blotch.std()), 1e-6)
            pat = 1 + 0.25 * weave + 0.10 * blotch
            return (CLOTH_ALBEDO * np.clip(pat, 0.2, None)).astype(np.float32)

        return self._cached("cloth", build)

    def _cloth3(self) -> np.ndarray:
        """The cloth's albedo (ch, cw, 3) float32, one copy per channel."""
        return self._cached("cloth3", lambda: cv2.merge([self._cloth_albedo()] * 3))

    def _view_renderer(self, bi: int, view: tuple[float, float]) -> Any:
        """Board ``bi``'s :class:`processing.synth.materials.ViewRenderer` (None for a
        material without one)."""
        make = getattr(self.material, "view_renderer", None)
        if make is None:
            return None
        key = ("view", bi, self.material, view)
        return self._cached(key, lambda: make(view, self.texture_size))

    def _board_texture(self, k: int, bi: int, light: tuple[float, float], view) -> np.ndarray:
        cached = self._texture_cache.pop((k, self.boards[bi].id), None)
        if cached is not None:
            return cached
        renderer = self._view_renderer(bi, view)
        if renderer is not None:
            return renderer.render(light)
        return np.asarray(self.material.render(light, view, self.texture_size), np.float32)

    def prefetch_textures(self, ks: list[int]) -> None:
        """Render the board textures of shots ``ks`` ahead (several boards side by side).

        :meth:`capture` uses (and drops) them; this only saves time, results are identical.
        """
        params = [self.shot_parameters(k) for k in ks]
        jobs = []
        for bi, b in enumerate(self.boards):
            todo, lights = [], []
            for sp in params:
                d = self._board_directions(sp["flash_world_mm"])[bi]
                if not sp["misfire"] and d["theta_i"] < 89.5:
                    todo.append(sp["k"])
                    lights.append((d["theta_i"], d["phi_i"]))
            if todo:
                jobs.append((bi, b.id, todo, lights, (d["theta_v"], d["phi_v"])))

        def run(job: tuple[int, str, list[int], list[tuple[float, float]], tuple[float, float]]):
            bi, bid, todo, lights, view = job
            renderer = self._view_renderer(bi, view)
            if renderer is not None:
                return bid, todo, renderer.render_many(lights)
            return bid, todo, self.material.render_many(lights, view, self.texture_size)

        # The renderer is vectorised numpy (it releases the GIL): boards render side by side.
        workers = max(1, min(len(jobs), os.cpu_count() or 1, 4))
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for bid, todo, many in pool.map(run, jobs):
                for k, tex in zip(todo, many, strict=True):
                    self._texture_cache[(k, bid)] = np.asarray(tex, np.float32)

    def _ambient_texture(self, bi: int, view: tuple[float, float]) -> np.ndarray:
        b = self.boards[bi]

        def build() -> np.ndarray:
            # Sky-like ambient from above: the material lit from its normal, times the view
            # factor of the sky.
            # It is under 1% of the flash: a coarse render, upsampled, shows it well enough.
            small = np.asarray(self.material.render((0.0, 0.0), view, 32), np.float32)
            n = self.texture_size
            tex = cv2.resize(small, (n, n), interpolation=cv2.INTER_LINEAR)
            sky = 0.5 * (1 + float(b.quad.normal[2]))
            return (tex * (AMBIENT_E * sky / math.pi)).astype(np.float32)

        return self._cached(("ambient", b.id, self.material, view), build)

    def _table_grid(self) -> tuple[int, int, np.ndarray, np.ndarray]:
        """The table's coarse grid: (gh, gw, world points (gh·gw, 3) in tile order, order)."""

        def build() -> tuple[int, int, np.ndarray, np.ndarray]:
            cam = self.camera
            _, _, _, (_, _, cw, ch) = cam.ideal_maps()
            step = 12
            gw, gh = max(2, -(-cw // step)), max(2, -(-ch // step))
            gx = (np.arange(gw) + 0.5) * cw / gw - 0.5
            gy = (np.arange(gh) + 0.5) * ch / gh - 0.5
            xx, yy = np.meshgrid(gx, gy)
            rays = cam.canvas_rays(xx, yy)
            eye = cam.center_world
            lam = (self.table_z - eye[2]) / rays[..., 2]
            pts = eye + lam[..., None] * rays
            order = _tile_order(gh, gw, 16)  # spatially compact chunks for the occlusion test
            return gh, gw, np.ascontiguousarray(pts.reshape(-1, 3)[order]), order

        return self._cached("table", build)

    def _quad_plan(self, key: Any, q: Quad, n: int) -> _QuadPlan:
        cam = self.camera
        return self._cached(("plan", key, n), lambda: _plan_quad(cam.canvas_K(), cam, q, n, n))

    def _board_order(self) -> list[int]:
        """Board indices, far first (the order they are painted in)."""
        cam = self.camera
        return self._cached(
            "board_order",
            lambda: sorted(
                range(len(self.boards)),
                key=lambda i: -cam.to_camera(self.boards[i].quad.center)[2],
            ),
        )

    def render_linear(self, k: int, *, noise: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
        """Shot ``k`` as linear pixel values (H, W, 3) float32, clipped to [0, 1], and its truth.

        With ``noise=False`` the photo has no sensor noise (and is not clipped).
        """
        if self._rig_for(k) is not self:
            return self._rig_for(k).render_linear(k, noise=noise)
        truth = self.shot_truth(k)
        sp = self.shot_parameters(k)
        canvas = self._render_canvas(sp, truth)
        rng = np.random.default_rng([self.seed, 41, int(k)]) if noise else None
        return self.sensor.develop(canvas, rng, "linear"), truth

    def _canvas_buffer(self, shape: tuple[int, int, int]) -> np.ndarray:
        """A canvas-sized float32 buffer, one per thread, reused shot after shot."""
        buf = getattr(self._local, "canvas", None)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape, np.float32)
            self._local.canvas = buf
        return buf

    def _render_canvas(self, sp: dict[str, Any], truth: dict[str, Any]) -> np.ndarray:
        """The ideal canvas (ch, cw, 3) of a shot: linear radiance before the sensor.

        The array is this thread's reusable buffer: valid until the thread's next shot.
        """
        cam = self.camera
        _, _, _, (_, _, cw, ch) = cam.ideal_maps()
        flash = sp["flash_world_mm"]
        fired = not sp["misfire"]
        intensity = sp["power"] * self.flash_rgb if fired else np.zeros(3)
        k_rad = (intensity / math.pi).astype(np.float32)

        # Table (dark cloth): irradiance and shadows on a coarse grid, then upsampled.
        gh, gw, pts, order = self._table_grid()
        e_tab = _irradiance(pts, np.array([0, 0, 1.0]), flash)
        e_table = np.empty_like(e_tab)
        e_table[order] = e_tab
        e_table = e_table.reshape(gh, gw).astype(np.float32)
        if fired:
            shadow = np.empty(len(pts), np.float32)
            shadow[order] = self._table_shadow(pts, flash)
            # The flash is 30 mm wide: shadow edges are soft (a penumbra of a few mm).
            lit = cv2.GaussianBlur(1 - shadow.reshape(gh, gw), (0, 0), 0.8)
            e_table *= lit
        # Radiance per unit albedo (flash + ambient), upsampled, times the cloth's albedo.
        rad = e_table[..., None] * k_rad + np.float32(AMBIENT_E / math.pi)
        canvas = self._canvas_buffer((ch, cw, 3))
        canvas = cv2.resize(rad, (cw, ch), dst=canvas, interpolation=cv2.INTER_LINEAR)
        cv2.multiply(canvas, self._cloth3(), dst=canvas)

        # Gray cards.
        n = 32
        for card in self.cards:
            pts = self._cached(("card_pts", card.id), lambda q=card.quad: _quad_texel_points(q, n))
            e = _irradiance(pts, card.quad.normal, flash)
            e = e.reshape(n, n)
            if fired:
                sh = self._shadow_fraction(pts, flash).reshape(n, n).astype(np.float32)
                if sh.any():  # a soft penumbra, as the 30 mm flash casts
                    sh = cv2.GaussianBlur(sh, (0, 0), 0.8, borderType=cv2.BORDER_REPLICATE)
                e = e * (1.0 - sh)
            tex = card.reflectance * (e[..., None] * intensity + AMBIENT_E) / math.pi
            _composite(canvas, self._quad_plan(card.id, card.quad, n), tex.astype(np.float32))

        if self.chart is not None:
            self._render_chart(canvas, flash, intensity, fired)

        # Spheres.
        for si in range(len(self.spheres)):
            self._render_sphere(canvas, si, flash, intensity, fired)

        # Boards, far first.
        dirs = truth["boards"]
        nt = self.texture_size
        g = 24
        for bi in self._board_order():
            b = self.boards[bi]
            d = dirs[b.id]
            view = (d["theta_v"], d["phi_v"])
            rad = self._ambient_texture(bi, view)
            if fired and d["theta_i"] < 89.5:
                light = (d["theta_i"], d["phi_i"])
                btf = self._board_texture(sp["k"], bi, light, view)
                # irradiance cos θ / d² at every texel, times the light let through
                e = _quad_irradiance(b.quad, nt, flash)
                grid = self._cached(("shadow_pts", b.id), lambda q=b.quad: _quad_texel_points(q, g))
                sh = self._shadow_fraction(grid, flash, skip=bi)
                if sh.any():
                    lit = cv2.GaussianBlur((1.0 - sh.astype(np.float32)).reshape(g, g), (0, 0), 0.7)
                    e *= cv2.resize(lit, (nt, nt), interpolation=cv2.INTER_LINEAR)
                lit_rad = btf * e[..., None]
                lit_rad *= k_rad
                lit_rad += rad
                rad = lit_rad
            _composite(canvas, self._quad_plan(b.id, b.quad, nt), rad)
        return canvas

    def _render_chart(
        self, canvas: np.ndarray, flash: np.ndarray, intensity: np.ndarray, fired: bool
    ) -> None:
        """The colour chart, lit as the gray cards are (irradiance and soft shadows on a coarse
        grid over it, upsampled to its print)."""
        chart = self.chart
        assert chart is not None
        albedo = self._cached("chart_albedo", chart_albedo)
        th, tw = albedo.shape[:2]
        q = chart.quad
        g = 16
        pts = self._cached("chart_pts", lambda: _quad_texel_points(q, g))
        e = _irradiance(pts, chart.up, flash).reshape(g, g).astype(np.float32)
        if fired:
            sh = self._shadow_fraction(pts, flash).reshape(g, g).astype(np.float32)
            if sh.any():
                sh = cv2.GaussianBlur(sh, (0, 0), 0.8, borderType=cv2.BORDER_REPLICATE)
            e = e * (1.0 - sh)
        e_full = cv2.resize(e, (tw, th), interpolation=cv2.INTER_LINEAR)
        light = e_full[..., None] * intensity.astype(np.float32) + np.float32(AMBIENT_E)
        tex = (albedo * light / np.float32(math.pi)).astype(np.float32)
        cam = self.camera
        plan = self._cached(("plan", "chart"), lambda: _plan_quad(cam.canvas_K(), cam, q, th, tw))
        _composite(canvas, plan, tex)

    def _sphere_static(self, si: int) -> _SphereStatic | None:
        """What does not change between shots for sphere ``si`` (None if not in the picture)."""
        s = self.spheres[si]

        def build() -> _SphereStatic | None:
            cam = self.camera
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
            gx, gy = np.meshgrid(
                np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64)
            )
            geo = self._sphere_geometry(s, gx.ravel(), gy.ravel())
            h, w = gx.shape
            cov8 = geo.ambient[0].reshape(h, w).astype(np.uint8)
            kernel = np.ones((3, 3), np.uint8)
            edge = cv2.dilate(cov8, kernel) != cv2.erode(cov8, kernel)
            ey, ex = np.nonzero(edge)
            edge_geo = self._sphere_geometry(s, *_subsamples(gx[ey, ex], gy[ey, ex]))
            return _SphereStatic((x0, y0, x1, y1), gx, gy, geo, edge, edge_geo)

        return self._cached(("sphere", s.id), build)

    def _sphere_geometry(self, s: _Sphere, sx: np.ndarray, sy: np.ndarray) -> _SphereGeo:
        """The eye rays through canvas points (sx, sy) (N,) on sphere ``s``: hits and the
        terms that do not depend on the flash."""
        cam = self.camera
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
        return _SphereGeo(n, hit, p, nrm, fres, refl, ambient)

    def _sphere_flash(self, s: _Sphere, geo: _SphereGeo, flash: np.ndarray) -> np.ndarray:
        """(2, N) flash diffuse and flash mirror weights of the rays of ``geo`` on ``s``."""
        center, radius = s.center, s.radius
        out = np.zeros((2, geo.n))
        if not len(geo.p):
            return out
        to_f = flash - geo.p
        # Only the points that face the flash and see it get any of its light.
        facing = np.nonzero(np.einsum("ij,ij->i", geo.nrm, to_f) > 0)[0]
        near = quads_near_segments(center, radius, flash, self._occluders)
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

    def _render_sphere(
        self, canvas: np.ndarray, si: int, flash: np.ndarray, intensity: np.ndarray, fired: bool
    ) -> None:
        st = self._sphere_static(si)
        if st is None:
            return
        s = self.spheres[si]
        cam = self.camera
        kc = cam.canvas_K()
        eye = cam.center_world
        x0, y0, x1, y1 = st.roi
        h, w = (y1 - y0), (x1 - x0)
        gx, gy = st.gx, st.gy
        # Per sample: coverage, ambient diffuse, ambient mirror, flash diffuse, flash mirror.
        flat = np.zeros((5, h * w))
        flat[:3] = st.geo.ambient
        if fired:
            flat[3:] = self._sphere_flash(s, st.geo, flash)
        vals = flat.reshape(5, h, w)
        mirrored = vals[4] > 0
        # One sample per pixel; 4 × 4 where it matters: the silhouette and the flash's tiny
        # mirror image (a pixel or two across).
        edge = st.edge
        sub = np.zeros((5, st.edge_geo.n))
        sub[:3] = st.edge_geo.ambient
        if fired:
            sub[3:] = self._sphere_flash(s, st.edge_geo, flash)
        ey, ex = np.nonzero(edge)
        vals[:, ey, ex] = sub.reshape(5, len(ey), _SS * _SS).mean(axis=2)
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
                geo = self._sphere_geometry(s, *_subsamples(gx[dy, dx], gy[dy, dx]))
                more = np.concatenate([geo.ambient, self._sphere_flash(s, geo, flash)])
                vals[:, dy, dx] = more.reshape(5, len(dy), _SS * _SS).mean(axis=2)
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

    @property
    def sensor(self) -> Sensor:
        """The camera's sensor (distortion, vignetting, noise, quantisation)."""
        return self._sensor

    # ------------------------------------------------------------------ public API
    def capture(self, k: int, fmt: str = "jpeg") -> tuple[bytes, dict[str, Any]]:
        """Shot ``k`` of the operator's flash path, encoded, and its truth.

        Parameters
        ----------
        k : int
            Shot index (≥ 0); deterministic in (seed, k).
        fmt : {"jpeg", "tiff"}
            sRGB JPEG (quality 92) or 16-bit linear TIFF (ImageDescription ``btfcap linear``).

        Returns
        -------
        data : bytes
            The photo file as the camera delivers it.
        truth : dict
            ``flash_world_mm`` / ``flash_camera_mm`` (3,), ``power`` (see the module docstring;
            0 for a misfire), ``power_if_fired``, ``flash_rgb``, ``misfire``, ``shadowed_cards``
            (ids, ≥ half the card in shadow), ``card_shadow_fraction``, ``boards`` ({id: θ_i,
            φ_i, θ_v, φ_v} degrees at the board's centre), ``sphere_highlights`` ({id: px
            (distorted pixel of the mirror point), visible, reason}).
        """
        if fmt not in ("jpeg", "tiff"):
            raise ValueError(f"fmt must be 'jpeg' or 'tiff', got {fmt!r}")
        if self._rig_for(k) is not self:
            return self._rig_for(k).capture(k, fmt)
        truth = self.shot_truth(k)
        canvas = self._render_canvas(self.shot_parameters(k), truth)
        rng = np.random.default_rng([self.seed, 41, int(k)])
        truth["format"] = fmt
        # The same photo as render_linear(k), quantised strip by strip as it develops.
        if fmt == "jpeg":
            return encode_jpeg(self.sensor.develop(canvas, rng, "srgb8")), truth
        return encode_linear_tiff(self.sensor.develop(canvas, rng, "linear16")), truth

    def calibration_photo(self, j: int, fmt: str = "jpeg") -> bytes:
        """Checkerboard photo ``j`` (9 × 6 inner corners, 25 mm squares) with this camera."""
        if fmt not in ("jpeg", "tiff"):
            raise ValueError(f"fmt must be 'jpeg' or 'tiff', got {fmt!r}")
        canvas, rng = checkerboard_canvas(self.camera, j, seed=self.seed)
        if fmt == "jpeg":
            return encode_jpeg(self.sensor.develop(canvas, rng, "srgb8"))
        return encode_linear_tiff(self.sensor.develop(canvas, rng, "linear16"))

    def flat_field_photo(self, fmt: str = "jpeg", level: float = 0.45) -> bytes:
        """A flat field: a uniform gray card filling the frame, evenly lit (``level`` linear
        before the lens), through this camera's vignetting, noise and colour response."""
        if fmt not in ("jpeg", "tiff"):
            raise ValueError(f"fmt must be 'jpeg' or 'tiff', got {fmt!r}")
        if not 0 < level < 1:
            raise ValueError(f"level must be in (0, 1), got {level}")
        _, _, _, (_, _, cw, ch) = self.camera.ideal_maps()
        canvas = np.full((ch, cw, 3), np.float32(level), np.float32)
        rng = np.random.default_rng([self.seed, 71])
        if fmt == "jpeg":
            return encode_jpeg(self.sensor.develop(canvas, rng, "srgb8"))
        return encode_linear_tiff(self.sensor.develop(canvas, rng, "linear16"))

    def relative_illumination(self) -> np.ndarray:
        """The lens's true relative illumination ``V`` at every photo pixel (H, W) float32."""
        return self.sensor._vignetting3()[..., 0].copy()

    def calibration_truth(self, j: int) -> dict[str, Any]:
        """Pose and projected inner corners of checkerboard photo ``j``."""
        return checkerboard_truth(self.camera, j, seed=self.seed)

    def truth(self) -> dict[str, Any]:
        """Camera (K, distortion, pose), board poses, spheres, cards and layout; JSON-ready.

        Board poses are board-to-camera: ``X_cam = R @ X_board + t`` with the board frame's
        origin at the board's centre (``t_mm``); ``corners_camera_mm`` are corners 0..3.
        """
        cam = self.camera
        boards = []
        for b in self.boards:
            r_cam = cam.R @ b.frame
            boards.append(
                {
                    "id": b.id,
                    "size_mm": [b.quad.w, b.quad.h],
                    "view_nominal_deg": list(b.view_nominal),
                    "R": r_cam.tolist(),
                    "t_mm": cam.to_camera(b.quad.center).tolist(),
                    "normal_camera": (cam.R @ b.quad.normal).tolist(),
                    "center_world_mm": b.quad.center.tolist(),
                    "frame_world": b.frame.tolist(),
                    "corners_camera_mm": cam.to_camera(b.quad.corners()).tolist(),
                    "corners_px": cam.project(b.quad.corners()).tolist(),
                }
            )
        spheres = [
            {
                "id": s.id,
                "diameter_mm": 2 * s.radius,
                "center_world_mm": s.center.tolist(),
                "center_camera_mm": cam.to_camera(s.center).tolist(),
                "circle_px": list(self._sphere_circle(s)),
            }
            for s in self.spheres
        ]
        cards = [
            {
                "id": c.id,
                "reflectance": c.reflectance,
                "size_mm": [c.quad.w, c.quad.h],
                "center_world_mm": c.quad.center.tolist(),
                "normal_camera": (cam.R @ c.quad.normal).tolist(),
                "corners_camera_mm": cam.to_camera(c.quad.corners()).tolist(),
                "corners_px": cam.project(c.quad.corners()).tolist(),
            }
            for c in self.cards
        ]
        return {
            "material": self.material_name,
            "seed": self.seed,
            "image_size": list(cam.image_size),
            "texture_size": self.texture_size,
            "K": cam.K.tolist(),
            "dist": cam.dist.tolist(),
            "camera_R_world": cam.R.tolist(),
            "camera_t_mm": cam.t.tolist(),
            "camera_center_world_mm": cam.center_world.tolist(),
            "table_z_world_mm": self.table_z,
            "flash_radius_mm": FLASH_RADIUS_MM,
            "nominal_power": NOMINAL_POWER,
            "ambient_irradiance": AMBIENT_E,
            "vignetting": {"model": "1 - s * (1 - cos(field_angle)**4)", "s": self.vignetting},
            "noise": {"full_well_e": FULL_WELL_E, "read_noise_e": READ_NOISE_E},
            "radiometry": (
                "linear pixel = V * rho * power * flash_rgb * cos(theta) / (pi * d_mm**2)"
                " for a Lambertian surface of albedo rho"
            ),
            "texture_convention": (
                "texel [row, col] of N x N is board point ((col + 0.5) / N * w, "
                "(row + 0.5) / N * h) from corner 0 along x (0->1) and y (0->3)"
            ),
            "boards": boards,
            "spheres": spheres,
            "gray_cards": cards,
            "layout": copy.deepcopy(self.layout),
            "bump": self._bump_truth(),
            "color_chart": self._chart_truth(),
        }

    def _chart_truth(self) -> dict[str, Any] | None:
        """The colour chart's outline in the photo and the camera's colour response."""
        if self.chart is None or self.camera_rgb is None:
            return None
        return {
            "corners_px": self.camera.project(self.chart.grid_corners).tolist(),
            "camera_rgb_from_rec709": self.camera_rgb.tolist(),
            "reference": "X-Rite ColorChecker Classic, after November 2014 (xyY, D50)",
        }

    def _bump_truth(self) -> dict[str, Any] | None:
        """Where the knocked camera stands (None when the tripod is not knocked)."""
        after = self._after_bump
        if after is None:
            return None
        t = after.truth()
        return {
            "at_shot": self.bump_at_shot,
            **after._bump_info,
            "camera_R_world": t["camera_R_world"],
            "camera_t_mm": t["camera_t_mm"],
            "boards": [
                {k: b[k] for k in ("id", "R", "t_mm", "normal_camera", "corners_px")}
                for b in t["boards"]
            ],
            "spheres": t["spheres"],
            "gray_cards": t["gray_cards"],
        }

    def _sphere_circle(self, s: _Sphere) -> tuple[float, float, float]:
        """Least-squares circle (cx, cy, r) px through the distorted image of the silhouette."""
        cam = self.camera
        eye = cam.center_world
        m = s.center - eye
        dist = np.linalg.norm(m)
        axis = m / dist
        u = np.cross(axis, [0, 0, 1.0])
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(axis, [0, 1.0, 0])
        u /= np.linalg.norm(u)
        v = np.cross(axis, u)
        # The silhouette: tangent points of the cone from the eye.
        sin_a = s.radius / dist
        cos_a = math.sqrt(1 - sin_a**2)
        ring = np.linspace(0, 2 * np.pi, 180, endpoint=False)
        dirs = cos_a * axis + sin_a * (np.cos(ring)[:, None] * u + np.sin(ring)[:, None] * v)
        pts = eye + dirs * (dist * cos_a)
        px = cam.project(pts)
        a = np.c_[2 * px, np.ones(len(px))]
        sol, *_ = np.linalg.lstsq(a, (px**2).sum(1), rcond=None)
        cx, cy = sol[0], sol[1]
        r = math.sqrt(sol[2] + cx * cx + cy * cy)
        return float(cx), float(cy), float(r)

    def clicked_target(self, click_noise_px: float = 1.0) -> dict[str, Any]:
        """The target dict (docs/INTERFACES.md) as an operator would click it.

        Board and card corners are the distorted projections of the true corners, sphere
        circles the least-squares circles of the projected silhouettes; each coordinate is off
        by up to ``click_noise_px`` (uniform), as a careful click is.
        """
        if click_noise_px < 0:
            raise ValueError(f"click noise must be ≥ 0, got {click_noise_px}")
        rng = np.random.default_rng([self.seed, 51])
        cam = self.camera

        def jitter(p: np.ndarray) -> list[list[float]]:
            q = p + rng.uniform(-click_noise_px, click_noise_px, p.shape)
            return [[round(float(x), 2), round(float(y), 2)] for x, y in q]

        boards = [
            {
                "id": b.id,
                "size_mm": [b.quad.w, b.quad.h],
                "corners_px": jitter(cam.project(b.quad.corners())),
            }
            for b in self.boards
        ]
        spheres = []
        for s in self.spheres:
            cx, cy, r = self._sphere_circle(s)
            n = rng.uniform(-click_noise_px, click_noise_px, 3)
            spheres.append(
                {
                    "id": s.id,
                    "diameter_mm": round(2 * s.radius, 3),
                    "circle_px": [round(cx + n[0], 2), round(cy + n[1], 2), round(r + n[2], 2)],
                }
            )
        cards = [
            {
                "id": c.id,
                "reflectance": c.reflectance,
                "size_mm": [c.quad.w, c.quad.h],
                "corners_px": jitter(cam.project(c.quad.corners())),
            }
            for c in self.cards
        ]
        out: dict[str, Any] = {
            "layout": str(self.layout.get("layout", "pyramid13")),
            "boards": boards,
            "spheres": spheres,
            "gray_cards": cards,
        }
        if self.chart is not None:
            out["color_chart"] = {"corners_px": jitter(cam.project(self.chart.grid_corners))}
        return out


# ----------------------------------------------------------------------------- helpers
def _blur_periodic(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a periodic tile (no seam when the tile repeats)."""
    n0, n1 = a.shape[:2]
    big = cv2.GaussianBlur(np.tile(a, (3, 3)), (0, 0), sigma)
    return big[n0 : 2 * n0, n1 : 2 * n1].copy()


_CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def _shadow_box(
    corners: np.ndarray, flash: np.ndarray, plane_z: float, margin_mm: float = 1.0
) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) (2,) each: a box in the plane z = plane_z that holds the shadow a convex
    occluder with these corners (M, 3) casts from the point light ``flash`` (None where there
    is no finite one: a corner level with or above the flash).

    The shadow is the central projection of the occluder's part above the plane: the hull of
    the projections of the corners above it and of the points where its edges cross the
    plane; those lie between corners, so the box of the projected corners above the plane
    and of all corners' (x, y) holds them all.
    """
    dz = corners[:, 2] - flash[2]
    if np.any(dz > -1e-6):
        return None
    above = corners[corners[:, 2] >= plane_z]
    t = (plane_z - flash[2]) / (above[:, 2] - flash[2])  # ≥ 1: beyond the corner
    p = np.concatenate([flash[:2] + t[:, None] * (above[:, :2] - flash[:2]), corners[:, :2]])
    return p.min(axis=0) - margin_mm, p.max(axis=0) + margin_mm


def _irradiance(points: np.ndarray, normal: np.ndarray, flash: np.ndarray) -> np.ndarray:
    """cos θ / d² (1/mm²) at ``points`` (N, 3) facing ``normal``; 0 where the flash is behind."""
    d = flash - points
    d2 = np.sum(d * d, axis=-1)
    cos = (d @ normal) / np.sqrt(d2)
    return np.maximum(cos, 0.0) / d2


def _quad_texel_points(q: Quad, n: int) -> np.ndarray:
    """World points (n*n, 3) of the texel centres of an n × n texture on ``q`` (row-major)."""
    t = (np.arange(n) + 0.5) / n - 0.5
    xx, yy = np.meshgrid(t * q.w, t * q.h)
    return q.point(xx, yy).reshape(-1, 3)


def _tile_order(rows: int, cols: int, tile: int) -> np.ndarray:
    """Indices of a row-major (rows, cols) grid, reordered tile by tile."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    parts = [
        idx[r : r + tile, c : c + tile].ravel()
        for r in range(0, rows, tile)
        for c in range(0, cols, tile)
    ]
    return np.concatenate(parts)


def _quad_grid(q: Quad, n: int) -> np.ndarray:
    return _quad_texel_points(q, n)


def _quad_irradiance(q: Quad, n: int, flash: np.ndarray) -> np.ndarray:
    """cos θ / d² (1/mm²) at the texel centres of an n × n texture on ``q``, (n, n) float32.

    The same values as :func:`_irradiance` at :func:`_quad_texel_points`, in closed form over
    the texel grid: with ``f`` the flash relative to the centre and the texel at ``xX + yY``,
    ``cos θ · d = (f − xX − yY)·n`` and ``d² = |f|² − 2x f·X − 2y f·Y + |xX + yY|²``.
    """
    t = (np.arange(n) + 0.5) / n - 0.5
    x = t * q.w  # along the columns
    y = t * q.h  # along the rows
    f = np.asarray(flash, np.float64) - q.center
    nrm = q.normal
    x_, y_ = np.asarray(q.X, np.float64), np.asarray(q.Y, np.float64)
    d2 = (
        float(f @ f)
        + (y * y * float(y_ @ y_) - 2 * y * float(f @ y_))[:, None]
        + (x * x * float(x_ @ x_) - 2 * x * float(f @ x_))[None, :]
        + 2 * float(x_ @ y_) * np.outer(y, x)
    )
    num = float(f @ nrm) - (y * float(y_ @ nrm))[:, None] - (x * float(x_ @ nrm))[None, :]
    return (np.maximum(num, 0.0) / (d2 * np.sqrt(d2))).astype(np.float32)


@dataclass
class _QuadPlan:
    """Where an n × n texture on a quad lands in the ideal canvas (the same every shot)."""

    roi: tuple[int, int, int, int] | None  # x0, y0, x1, y1; None: not in the picture
    hmat: np.ndarray  # (3, 3) texture pixel -> ROI pixel
    kernel: np.ndarray | None  # the anti-aliasing prefilter (see _prefilter_kernel)
    keep: np.ndarray  # (h, w, 3) float32: 1 − the quad's coverage of each ROI pixel


def _prefilter_kernel(jac: np.ndarray) -> np.ndarray | None:
    """The anisotropic Gaussian that keeps a minified texture free of aliasing (or None).

    ``jac`` (2, 2) maps texture pixels to canvas pixels at the quad's centre. Where the map
    shrinks a direction by s < 1, the texture is blurred along it to a Gaussian of σ = 0.5 / s
    texels (≈ half a photo pixel), less the half texel it already has.
    """
    _, sv, vt = np.linalg.svd(jac)
    var = np.maximum((0.5 / np.maximum(sv, 1e-6)) ** 2 - 0.25, 0.0)
    if var.max() < 0.05:
        return None
    cov = vt.T @ np.diag(var) @ vt
    rad = int(math.ceil(3 * math.sqrt(var.max())))
    g = np.arange(-rad, rad + 1, dtype=np.float64)
    gx, gy = np.meshgrid(g, g)
    pts = np.stack([gx, gy], -1)
    inv = np.linalg.inv(cov + np.eye(2) * 1e-6)
    k = np.exp(-0.5 * np.einsum("...i,ij,...j->...", pts, inv, pts))
    return (k / k.sum()).astype(np.float32)


def _prefilter(tex: np.ndarray, jac: np.ndarray) -> np.ndarray:
    """Blur ``tex`` so that its minified image has no aliasing (see :func:`_prefilter_kernel`)."""
    k = _prefilter_kernel(jac)
    if k is None:
        return tex
    return cv2.filter2D(tex, -1, k, borderType=cv2.BORDER_REFLECT)


def _plan_quad(kc: np.ndarray, cam: PinholeCamera, q: Quad, n_rows: int, n_cols: int) -> _QuadPlan:
    """The warp of an (n_rows, n_cols) texture of quad ``q`` into the canvas (intrinsics kc)."""
    none = _QuadPlan(None, np.eye(3), None, np.zeros((0, 0, 3), np.float32))
    corners_cam = cam.to_camera(q.corners())
    if np.any(corners_cam[:, 2] <= 1.0):
        return none
    proj = corners_cam @ kc.T
    dst = (proj[:, :2] / proj[:, 2:3]).astype(np.float32)
    src = np.array(
        [[-0.5, -0.5], [n_cols - 0.5, -0.5], [n_cols - 0.5, n_rows - 0.5], [-0.5, n_rows - 0.5]],
        np.float32,
    )
    hmat = cv2.getPerspectiveTransform(src, dst)
    _, _, _, (_, _, cw, ch) = cam.ideal_maps()
    x0 = max(0, int(np.floor(dst[:, 0].min())) - 2)
    y0 = max(0, int(np.floor(dst[:, 1].min())) - 2)
    x1 = min(cw, int(np.ceil(dst[:, 0].max())) + 3)
    y1 = min(ch, int(np.ceil(dst[:, 1].max())) + 3)
    if x1 <= x0 or y1 <= y0:
        return none
    # Local Jacobian of the homography at the texture's centre.
    c = np.array([(n_cols - 1) / 2, (n_rows - 1) / 2, 1.0])
    hc = hmat @ c
    jac = (hmat[:2, :2] * hc[2] - np.outer(hc[:2], hmat[2, :2])) / hc[2] ** 2
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
    hm = shift @ hmat
    ones = np.ones((n_rows, n_cols), np.float32)
    alpha = cv2.warpPerspective(ones, hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderValue=0)
    keep = cv2.merge([1 - alpha] * 3)
    return _QuadPlan((x0, y0, x1, y1), hm, _prefilter_kernel(jac), keep)


def _composite(canvas: np.ndarray, plan: _QuadPlan, tex: np.ndarray) -> None:
    """Warp a quad's texture (n, n, 3 radiance) into the ideal canvas, antialiased."""
    if plan.roi is None:
        return
    x0, y0, x1, y1 = plan.roi
    tex = np.ascontiguousarray(tex, np.float32)
    if plan.kernel is not None:
        tex = cv2.filter2D(tex, -1, plan.kernel, borderType=cv2.BORDER_REFLECT)
    size = (x1 - x0, y1 - y0)
    warped = cv2.warpPerspective(tex, plan.hmat, size, flags=cv2.INTER_LINEAR, borderValue=0)
    roi = canvas[y0:y1, x0:x1]
    cv2.multiply(roi, plan.keep, dst=roi)
    cv2.add(roi, warped, dst=roi)


def _composite_quad(
    canvas: np.ndarray, kc: np.ndarray, cam: PinholeCamera, q: Quad, tex: np.ndarray
) -> None:
    """Warp the texture of quad ``q`` (n, n, 3 radiance) into the ideal canvas, antialiased."""
    _composite(canvas, _plan_quad(kc, cam, q, tex.shape[0], tex.shape[1]), tex)


_SS = 4  # samples per pixel and axis where a sphere is supersampled


def _subsamples(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The _SS × _SS sample points (len · _SS², pixel by pixel) of canvas pixels (px, py)."""
    offs = (np.arange(_SS) + 0.5) / _SS - 0.5
    ox = np.tile(offs, _SS)
    oy = np.repeat(offs, _SS)
    return (px[:, None] + ox[None, :]).ravel(), (py[:, None] + oy[None, :]).ravel()


@dataclass
class _SphereGeo:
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
class _SphereStatic:
    """A sphere's pixels in the canvas: ROI, its pixel centres, their rays, and the 4 × 4
    subsample rays of the silhouette pixels (``edge`` (h, w) bool)."""

    roi: tuple[int, int, int, int]
    gx: np.ndarray
    gy: np.ndarray
    geo: _SphereGeo
    edge: np.ndarray
    edge_geo: _SphereGeo
