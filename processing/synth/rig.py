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
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from processing.acquire.layout import load_layout
from processing.core.directions import from_vector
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
    make_camera,
    mirror_point_on_sphere,
    segment_hits_quads,
)
from processing.synth.raster import QuadPlan as _QuadPlan
from processing.synth.raster import composite as _composite
from processing.synth.raster import irradiance as _irradiance
from processing.synth.raster import plan_quad as _plan_quad
from processing.synth.raster import quad_grid as _quad_grid
from processing.synth.raster import quad_irradiance as _quad_irradiance
from processing.synth.raster import quad_texel_points as _quad_texel_points
from processing.synth.raster import tile_order as _tile_order
from processing.synth.scene import (
    AMBIENT_E,
    CLOTH_ALBEDO,
    FLASH_RADIUS_MM,
    FULL_WELL_E,
    MISFIRE_EVERY,
    NOMINAL_POWER,
    READ_NOISE_E,
    Board,
    Card,
    Sphere,
    flash_path,
    image_size_for_texture,
    load_material,
    place_target,
)
from processing.synth.sensor import Sensor
from processing.synth.shadows import shadow_fraction, table_shadow
from processing.synth.spheres import SphereStatic, render_sphere, sphere_static

# The rig and the names of its scene that the simulator, the faces, tests and tools take from here.
__all__ = [
    "AMBIENT_E",
    "CLOTH_ALBEDO",
    "FLASH_RADIUS_MM",
    "FULL_WELL_E",
    "MISFIRE_EVERY",
    "NOMINAL_POWER",
    "READ_NOISE_E",
    "Board",
    "Card",
    "Sphere",
    "VirtualRig",
    "flash_path",
    "image_size_for_texture",
    "load_layout",
]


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
        self.material = load_material(material, self.seed)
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
        self.boards, self.spheres, self.cards = place_target(self.layout, self.table_z, rng)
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
        return shadow_fraction(
            points, flash, self._occluders, self._sphere_centers, self._sphere_radius, skip
        )

    def _table_shadow(self, points: np.ndarray, flash: np.ndarray) -> np.ndarray:
        """:meth:`_shadow_fraction` of ``points`` (N, 3) on the table plane: the same answer,
        faster (:func:`processing.synth.shadows.table_shadow`)."""
        return table_shadow(
            points, flash, self._occluders, self._sphere_centers, self._sphere_radius, self.table_z
        )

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

    def _sphere_static(self, si: int) -> SphereStatic | None:
        """What does not change between shots for sphere ``si`` (None if not in the picture)."""
        s = self.spheres[si]
        return self._cached(("sphere", s.id), lambda: sphere_static(self.camera, s))

    def _render_sphere(
        self, canvas: np.ndarray, si: int, flash: np.ndarray, intensity: np.ndarray, fired: bool
    ) -> None:
        st = self._sphere_static(si)
        if st is None:
            return
        s = self.spheres[si]
        render_sphere(canvas, self.camera, s, st, flash, intensity, fired, self._occluders)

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

    def _sphere_circle(self, s: Sphere) -> tuple[float, float, float]:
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


def _blur_periodic(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a periodic tile (no seam when the tile repeats)."""
    n0, n1 = a.shape[:2]
    big = cv2.GaussianBlur(np.tile(a, (3, 3)), (0, 0), sigma)
    return big[n0 : 2 * n0, n1 : 2 * n1].copy()
