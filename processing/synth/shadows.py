"""The virtual rig's shadows: what hides the point flash from a point of the scene.

The boards (quads) and the spheres occlude the flash; a point is in shadow when the segment to
the flash crosses one of them (:func:`shadow_fraction`). On the table, where most points lie,
:func:`table_shadow` gives the same answer faster, testing each occluder only against the points
in the box its shadow can reach (:func:`shadow_box`).
"""

from __future__ import annotations

import numpy as np

from processing.synth.geometry import Quad, segment_hits_quads, segment_hits_spheres

CUBE_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def shadow_box(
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


def shadow_fraction(
    points: np.ndarray,
    flash: np.ndarray,
    quads: list[Quad],
    sphere_centers: np.ndarray,
    sphere_radius: float,
    skip: int | None = None,
) -> np.ndarray:
    """1 where the flash is hidden from ``points`` (N, 3) by a quad (but quad ``skip``) or a
    sphere (centres (M, 3), one radius)."""
    quads = [q for i, q in enumerate(quads) if i != skip]
    hit = segment_hits_quads(points, flash, quads)
    if len(sphere_centers):
        hit |= segment_hits_spheres(points, flash, sphere_centers, sphere_radius)
    return hit


def table_shadow(
    points: np.ndarray,
    flash: np.ndarray,
    quads: list[Quad],
    sphere_centers: np.ndarray,
    sphere_radius: float,
    table_z: float,
) -> np.ndarray:
    """:func:`shadow_fraction` of ``points`` (N, 3) on the table plane: the same answer,
    faster. Each occluder is tested only against the points in the bounding box of its
    shadow (the central projection from the flash of its corners, or of a sphere's
    bounding cube, onto the table), which holds every point it can hide."""
    hit = np.zeros(len(points), bool)
    px, py = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])

    def candidates(corners: np.ndarray) -> np.ndarray | None:
        box = shadow_box(corners, flash, table_z)
        if box is None:
            return None  # no finite shadow: test every point
        (x0, y0), (x1, y1) = box
        inside = (px >= x0) & (px <= x1)
        inside &= (py >= y0) & (py <= y1)
        return np.nonzero(inside)[0]

    for q in quads:
        idx = candidates(q.corners())
        if idx is None:
            hit |= segment_hits_quads(points, flash, [q])
        elif len(idx):
            hit[idx] |= segment_hits_quads(points[idx], flash, [q])
    r = sphere_radius
    for c in sphere_centers:
        idx = candidates(c + r * CUBE_CORNERS)
        if idx is None:
            hit |= segment_hits_spheres(points, flash, c[None], r)
        elif len(idx):
            hit[idx] |= segment_hits_spheres(points[idx], flash, c[None], r)
    return hit
