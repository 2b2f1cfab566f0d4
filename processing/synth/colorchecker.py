"""A ColorChecker Classic for the virtual rig: where it lies on the table and what it looks like.

The chart is a flat Lambertian card on the table beside the target, printed from the published
patch values (:mod:`processing.acquire.colorchecker`: X-Rite's values for charts made after
November 2014, converted to linear Rec.709 reflectance and clipped to [0, 1] as a print must
be), its 24 patches on a black surround. Its size is a scaled Classic: the virtual photos are
small, and a patch should stay several pixels across.

The rig's camera does not see Rec.709: :data:`CAMERA_RGB_FROM_REC709` is the colour response
of its sensor (overlapping channel sensitivities, which desaturate, and a white balance set
for another light, a cast), applied to every photo the rig takes when the chart is in the
scene. The gray cards white-balance the slices; the chart is what undoes the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.acquire.colorchecker import (
    COLS,
    GRID_H,
    GRID_W,
    PATCH_SIDE,
    ROWS,
    reference_rec709,
)
from processing.synth.geometry import Quad

PITCH_MM = 20.0  # patch pitch (the Classic's is ~49 mm; the Mini's ~14 mm)
FRAME_UNITS = 0.3  # black surround beyond the patches' outline, in pitches
SURROUND_ALBEDO = 0.035
TEXELS_PER_PITCH = 50  # PATCH_SIDE and FRAME_UNITS are whole texels
# Where the chart lies (world mm, table plane) and how it is turned: beside the target, clear
# of the 30° and 60° boards, the gray cards and the balls of the pyramid13 layout.
CHART_CENTER_MM = (330.0, 0.0)
CHART_ROTATION_DEG = 90.0

# The virtual camera's colour response: camera RGB = CAMERA_RGB_FROM_REC709 @ scene linear
# Rec.709. Rows: white-balance gains (1.18, 1, 0.84) times a matrix whose rows sum to 1 (each
# channel also sees some of its neighbours', as a Bayer sensor's dyes do).
_MIX = np.array([[0.74, 0.22, 0.04], [0.12, 0.78, 0.10], [0.03, 0.20, 0.77]])
CAMERA_RGB_FROM_REC709 = np.diag([1.18, 1.0, 0.84]) @ _MIX


@dataclass(frozen=True)
class ChartPlacement:
    """The chart on the table: the card (``quad``, surround included) and the outline of its
    patches (``grid_corners`` (4, 3) world mm, corners 0..3 as the acquisition defines them)."""

    quad: Quad
    grid_corners: np.ndarray
    up: np.ndarray  # the printed face's normal (toward the camera)


def place_chart(table_z_mm: float, rng: np.random.Generator) -> ChartPlacement:
    """The chart lying on the table near :data:`CHART_CENTER_MM`, a little off (a few mm, °)."""
    cx, cy = (c + rng.uniform(-3, 3) for c in CHART_CENTER_MM)
    a = math.radians(CHART_ROTATION_DEG + rng.uniform(-3, 3))
    x = np.array([math.cos(a), math.sin(a), 0.0])
    # Rows run down the printed page: seen from above, y is x turned clockwise.
    y = np.array([math.sin(a), -math.cos(a), 0.0])
    w = (GRID_W + 2 * FRAME_UNITS) * PITCH_MM
    h = (GRID_H + 2 * FRAME_UNITS) * PITCH_MM
    centre = np.array([cx, cy, table_z_mm + 0.5])
    quad = Quad(center=centre, X=x, Y=y, w=w, h=h)
    gw, gh = GRID_W * PITCH_MM / 2, GRID_H * PITCH_MM / 2
    grid = np.array([centre + sx * gw * x + sy * gh * y for sx, sy in
                     ((-1, -1), (1, -1), (1, 1), (-1, 1))])  # fmt: skip
    return ChartPlacement(quad, grid, np.array([0.0, 0.0, 1.0]))


def chart_albedo() -> np.ndarray:
    """The printed chart (rows along its y, columns along x) as linear Rec.709 reflectance,
    (H, W, 3) float32, surround included."""
    n = TEXELS_PER_PITCH
    f = int(round(FRAME_UNITS * n))
    side = int(round(PATCH_SIDE * n))
    h = 2 * f + (ROWS - 1) * n + side
    w = 2 * f + (COLS - 1) * n + side
    tex = np.full((h, w, 3), SURROUND_ALBEDO, np.float32)
    ref = np.clip(reference_rec709(), 0.0, 1.0)
    for i in range(ROWS * COLS):
        r, c = divmod(i, COLS)
        y0, x0 = f + r * n, f + c * n
        tex[y0 : y0 + side, x0 : x0 + side] = ref[i]
    return tex
