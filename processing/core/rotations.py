"""Rotations of 3-D frames: the one place the project turns a vector onto another."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["rotation_between"]


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal rotation taking the direction ``a`` to the direction ``b``.

    Parameters
    ----------
    a, b : (3,) array
        Directions (any non-zero length; normalised here).

    Returns
    -------
    (3, 3) float64
        ``R`` with ``R @ a / |a| == b / |b|``: a turn about ``a × b`` by the angle between them
        (Rodrigues' formula). Opposite directions: a half turn about an axis perpendicular to
        ``a``; equal ones: the identity.
    """
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    c = float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0, 1.0, 0])
        rot, _ = cv2.Rodrigues(perp / np.linalg.norm(perp) * np.pi)
        return np.asarray(rot, np.float64)
    rot, _ = cv2.Rodrigues(axis / s * np.arctan2(s, c))
    return np.asarray(rot, np.float64)
