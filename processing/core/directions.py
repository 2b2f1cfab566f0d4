"""Direction sets and conversions between angles, unit vectors and the unit disk.

Conventions (docs/design.md): directions are (θ, φ) in degrees in the board's frame, z = the board's
outward normal, x = from corner 0 to corner 1, y = from corner 0 to corner 3; θ from +z, φ from +x
toward +y. Light and view directions both point from the surface toward the flash / the camera.
The unit-disk projection of a direction is its (x, y): the orthographic view from above.
"""

from __future__ import annotations

import numpy as np

# (θ in degrees, number of φ samples) of the Bonn sampling: 81 directions.
_BONN81_RINGS: tuple[tuple[int, int], ...] = (
    (0, 1),
    (15, 6),
    (30, 12),
    (45, 18),
    (60, 20),
    (75, 24),
)


def _bonn81() -> np.ndarray:
    rows: list[tuple[float, float]] = []
    for theta, count in _BONN81_RINGS:
        step = 360.0 / count
        rows.extend((theta, round(i * step, 6)) for i in range(count))
    return np.asarray(rows, dtype=np.float64)


BONN81: np.ndarray = _bonn81()
"""The 81 (θ, φ) directions of the Bonn BTF database, in degrees, shape (81, 2)."""

PAPER13: np.ndarray = np.asarray(
    [(0, 0)]
    + [(30, p) for p in (0, 90, 180, 270)]
    + [(60, p) for p in (0, 36, 90, 126, 180, 216, 270, 306)],
    dtype=np.float64,
)
"""The 13 view directions of the paper's pyramid target, in degrees, shape (13, 2)."""

NAMED_SETS: dict[str, np.ndarray] = {"bonn81": BONN81, "paper13": PAPER13}


def direction_set(name_or_list: str | np.ndarray | list[tuple[float, float]]) -> np.ndarray:
    """Return a named set (``bonn81``, ``paper13``) or a list of (θ, φ) as an (N, 2) array.

    Raises
    ------
    ValueError
        For an unknown name or angles outside θ ∈ [0, 90].
    """
    if isinstance(name_or_list, str):
        try:
            return NAMED_SETS[name_or_list].copy()
        except KeyError:
            known = ", ".join(sorted(NAMED_SETS))
            raise ValueError(f"unknown direction set {name_or_list!r} (known: {known})") from None
    arr = np.asarray(name_or_list, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"a direction list must have shape (N, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr[:, 0] < 0) or np.any(arr[:, 0] > 90):
        raise ValueError("θ must be finite and within [0, 90] degrees")
    return arr


def to_vector(theta_deg: np.ndarray | float, phi_deg: np.ndarray | float) -> np.ndarray:
    """Unit vectors (..., 3) for directions (θ, φ) in degrees."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    st = np.sin(t)
    return np.stack([st * np.cos(p), st * np.sin(p), np.cos(t)], axis=-1)


def from_vector(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) in degrees for vectors (..., 3), normalised first; φ in [0, 360)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("cannot take the direction of a zero vector")
    u = v / n
    theta = np.degrees(np.arccos(np.clip(u[..., 2], -1.0, 1.0)))
    phi = np.degrees(np.arctan2(u[..., 1], u[..., 0])) % 360.0
    # φ is undefined at the pole: call it 0 there.
    phi = np.where(theta < 1e-9, 0.0, phi)
    return theta, phi


def to_disk(theta_deg: np.ndarray | float, phi_deg: np.ndarray | float) -> np.ndarray:
    """The unit-disk projection (..., 2): (sin θ cos φ, sin θ sin φ)."""
    return to_vector(theta_deg, phi_deg)[..., :2]


def from_disk(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) in degrees for points (..., 2) of the unit disk (clipped to its rim)."""
    xy = np.asarray(xy, dtype=np.float64)
    r = np.minimum(np.linalg.norm(xy, axis=-1), 1.0)
    z = np.sqrt(1.0 - r**2)
    return from_vector(np.concatenate([xy, z[..., None]], axis=-1))


def angular_distance_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors a (..., 3) and b (..., 3)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def slice_name(theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> str:
    """The file stem of a BTF slice, ``tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}``, in degrees."""
    tl, tv = round(theta_i), round(theta_v)
    pl, pv = round(phi_i) % 360, round(phi_v) % 360
    return f"tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}"
