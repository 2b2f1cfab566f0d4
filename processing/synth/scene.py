"""The virtual rig's scene: the target as placed, the operator's flash path, its radiometry.

The boards, spheres and gray cards of a layout placed a little off their nominal poses
(:func:`place_target`), the flash's spiral over the hemisphere (:func:`flash_path`), the photo
size that resolves a texture size (:func:`image_size_for_texture`), and the constants of the
rig's radiometry (docs in :mod:`processing.synth.rig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from processing.acquire.layout import aimed_board_frame
from processing.synth import materials
from processing.synth.geometry import Quad

FLASH_RADIUS_MM = 15.0  # a 30 mm flash window, seen as a disk
NOMINAL_POWER = 0.10 * math.pi * 1e6 / 0.18  # an 18% card 1 m away, head on, reads 0.10 linear
AMBIENT_E = 0.008 * NOMINAL_POWER / 1e6  # ambient irradiance: 0.8% of the flash at 1 m
FULL_WELL_E = 12000.0  # electrons at linear 1.0 (ISO 100 on an APS-C sensor)
READ_NOISE_E = 3.0
CLOTH_ALBEDO = 0.03
MISFIRE_EVERY = 33  # one misfire in every block of 33 shots (3%)


def load_material(name: str, seed: int) -> Any:
    """The virtual material of :mod:`processing.synth.materials`; ValueError if unknown."""
    return materials.get_material(name, seed=seed)


@dataclass
class Board:
    """A backing board as placed: its quad (camera-facing normal) and nominal view (θ, φ) deg."""

    id: str
    quad: Quad  # centre at the board's centre; X, Y the board axes; normal toward the camera
    view_nominal: tuple[float, float]

    @property
    def frame(self) -> np.ndarray:
        """Board-to-world rotation (columns x, y, z of the board frame), (3, 3)."""
        return np.stack([self.quad.X, self.quad.Y, self.quad.normal], axis=1)


@dataclass
class Sphere:
    """A billiard ball as placed: centre (world mm), radius mm, diffuse albedo (RGB)."""

    id: str
    center: np.ndarray
    radius: float
    albedo: np.ndarray


@dataclass
class Card:
    """A gray card as placed on the table: its quad and reflectance."""

    id: str
    quad: Quad
    reflectance: float


def small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A random rotation (3, 3) of at most ``max_deg`` about each axis."""
    r, _ = cv2.Rodrigues(np.radians(rng.uniform(-max_deg, max_deg, 3)))
    return r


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


def place_target(
    layout: dict[str, Any], table_z: float, rng: np.random.Generator
) -> tuple[list[Board], list[Sphere], list[Card]]:
    """The layout's boards, spheres and cards as placed on the table at ``table_z`` mm (each a
    little off its nominal pose, drawn from ``rng``)."""
    eye = np.asarray(layout.get("camera_mm", [0, 0, 1000.0]), np.float64)
    boards: list[Board] = []
    for b in layout["boards"]:
        w, h = (float(v) for v in b["size_mm"])
        view = (float(b["view_deg"][0]), float(b["view_deg"][1]))
        center = np.asarray(b["center_mm"], np.float64)
        frame = aimed_board_frame(center, view, eye)
        frame = small_rotation(rng, 1.5) @ frame
        center = center + rng.uniform(-1.0, 1.0, 3)
        quad = Quad(center=center, X=frame[:, 0], Y=frame[:, 1], w=w, h=h)
        boards.append(Board(id=str(b["id"]), quad=quad, view_nominal=view))
    spheres: list[Sphere] = []
    for s in layout["spheres"]:
        r = float(s["diameter_mm"]) / 2
        c = np.asarray(s["center_mm"], np.float64).copy()
        c[:2] += rng.uniform(-2, 2, 2)
        c[2] = table_z + r
        alb = np.asarray(s.get("albedo_rgb", [0.03, 0.03, 0.03]), np.float64)
        spheres.append(Sphere(id=str(s["id"]), center=c, radius=r, albedo=alb))
    cards: list[Card] = []
    for g in layout["gray_cards"]:
        w, h = (float(v) for v in g["size_mm"])
        c = np.asarray(g["center_mm"], np.float64).copy()
        c[:2] += rng.uniform(-2, 2, 2)
        c[2] = table_z + 0.5
        a = math.radians(float(g.get("rotation_deg", 0.0)) + rng.uniform(-2, 2))
        x = np.array([math.cos(a), math.sin(a), 0.0])
        y = np.array([-math.sin(a), math.cos(a), 0.0])
        quad = Quad(center=c, X=x, Y=y, w=w, h=h)
        cards.append(Card(id=str(g["id"]), quad=quad, reflectance=float(g["reflectance"])))
    return boards, spheres, cards
