"""Hemisphere coverage of the flash directions, per board ring (Qt-free).

Every shot lights each board from one direction in that board's frame. The Capture page shows,
for the top board and for the 30° and 60° rings, every shot's light direction on the hemisphere
seen from above in the Lambert equal-area projection (so equal areas on the plot are equal solid
angles), the ``bonn81`` bins shaded by how well they are covered, and the bin the next flash would
help most.

Projection: a direction (θ, φ) maps to the point ``r (cos φ, sin φ)`` with
``r = √2 sin(θ / 2)``, so the pole is the centre and the horizon (θ = 90°) the unit circle.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from processing.core.directions import BONN81, angular_distance_deg, from_vector, to_vector

RINGS: tuple[str, ...] = ("top", "30", "60")
"""The rings of the pyramid target, by nominal tilt: the top board, the 30° and the 60° boards."""

RING_TITLES: dict[str, str] = {"top": "Top board", "30": "30° ring", "60": "60° ring"}

#: A bin counts as fully covered when a measured light lies within this angle of it (degrees).
#: Half the bonn81 spacing at θ = 60..75° (15–18° steps), so neighbouring bins do not share a shot.
COVERED_DEG = 9.0
#: Beyond this angle a measured light does nothing for a bin (degrees).
USELESS_DEG = 25.0


def equal_area_xy(theta_deg: np.ndarray | float, phi_deg: np.ndarray | float) -> np.ndarray:
    """Lambert equal-area projection of directions onto the unit disk.

    Parameters
    ----------
    theta_deg, phi_deg : array_like
        Directions in degrees, θ ∈ [0, 90] from the normal, φ from +x toward +y.

    Returns
    -------
    np.ndarray
        (..., 2) points; the horizon maps to the unit circle.
    """
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    r = np.sqrt(2.0) * np.sin(t / 2.0)
    return np.stack([r * np.cos(p), r * np.sin(p)], axis=-1)


def equal_area_inverse(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ, φ) in degrees of points (..., 2) of the equal-area disk (clipped to its rim)."""
    xy = np.asarray(xy, dtype=np.float64)
    r = np.minimum(np.linalg.norm(xy, axis=-1), 1.0)
    theta = np.degrees(2.0 * np.arcsin(r / np.sqrt(2.0)))
    phi = np.degrees(np.arctan2(xy[..., 1], xy[..., 0])) % 360.0
    return theta, np.where(theta < 1e-9, 0.0, phi)


def ring_of_tilt(tilt_deg: float) -> str:
    """The ring a board belongs to from its nominal tilt in degrees (0 → top, ~30, ~60)."""
    if not np.isfinite(tilt_deg) or tilt_deg < -1 or tilt_deg > 90:
        raise ValueError(f"board tilt must be within [0, 90] degrees, got {tilt_deg}")
    return "top" if tilt_deg < 15 else ("30" if tilt_deg < 45 else "60")


@dataclass(frozen=True)
class BoardFrame:
    """A board's pose in the world frame.

    ``R`` (3, 3): its columns are the board's x, y, z axes; ``centre_mm`` (3,): its centre.
    """

    board_id: str
    ring: str
    R: np.ndarray
    centre_mm: np.ndarray

    def light_direction(self, flash_mm: np.ndarray) -> tuple[float, float]:
        """(θ, φ) in degrees of the direction from the board's centre toward a flash at (3,) mm."""
        d = np.asarray(flash_mm, dtype=np.float64) - self.centre_mm
        theta, phi = from_vector(self.R.T @ d)
        return float(theta), float(phi)


@dataclass(frozen=True)
class ShotPoint:
    """One shot's light direction on one board, in degrees in the board's frame."""

    shot_id: str
    board_id: str
    theta_deg: float
    phi_deg: float


@dataclass(frozen=True)
class RingCoverage:
    """A snapshot of one ring's plot.

    Attributes
    ----------
    points : (N, 2) float
        Equal-area (x, y) of every (shot, board) light direction of the ring.
    directions : (N, 2) float
        The same as (θ, φ) degrees.
    shot_ids : tuple[str, ...]
        The shot of each point.
    bins : (81, 2) float
        The bonn81 (θ, φ) directions, degrees.
    bin_xy : (81, 2) float
        Their equal-area positions.
    bin_score : (81,) float
        Coverage of each bin in [0, 1], averaged over the ring's boards (1 = a light within
        ``COVERED_DEG`` of the bin on every board of the ring).
    next_direction : (2,) float or None
        (θ, φ) degrees of the bin the next flash would help most; None when all are covered.
    """

    ring: str
    points: np.ndarray
    directions: np.ndarray
    shot_ids: tuple[str, ...]
    bins: np.ndarray
    bin_xy: np.ndarray
    bin_score: np.ndarray
    next_direction: np.ndarray | None

    @property
    def covered_fraction(self) -> float:
        """Mean bin score in [0, 1]."""
        return float(self.bin_score.mean())


def bin_scores(
    light_dirs_deg: np.ndarray, bins_deg: np.ndarray = BONN81
) -> tuple[np.ndarray, np.ndarray]:
    """Coverage score of each bin from one board's measured lights.

    Parameters
    ----------
    light_dirs_deg : (N, 2) float
        Measured light directions (θ, φ) in degrees; N may be 0.
    bins_deg : (B, 2) float
        Bin directions (θ, φ) in degrees.

    Returns
    -------
    score : (B,) float
        1 within ``COVERED_DEG`` of the nearest light, falling linearly to 0 at ``USELESS_DEG``.
    nearest_deg : (B,) float
        Angle to the nearest light (``inf`` with no light).
    """
    bins_v = to_vector(bins_deg[:, 0], bins_deg[:, 1])
    light_dirs_deg = np.asarray(light_dirs_deg, dtype=np.float64).reshape(-1, 2)
    if len(light_dirs_deg) == 0:
        nearest = np.full(len(bins_deg), np.inf)
    else:
        lv = to_vector(light_dirs_deg[:, 0], light_dirs_deg[:, 1])
        nearest = angular_distance_deg(bins_v[:, None, :], lv[None, :, :]).min(axis=1)
    score = np.clip((USELESS_DEG - nearest) / (USELESS_DEG - COVERED_DEG), 0.0, 1.0)
    return score, nearest


Listener = Callable[[str], None]


@dataclass
class CoverageModel:
    """The shots' light directions per board, and per-ring coverage snapshots.

    Directions come either from a flash position and the board poses (:meth:`add_flash`) or
    directly per board (:meth:`add_directions`, e.g. from the light estimation's output).
    Listeners are called with the shot id after each change.
    """

    boards: dict[str, BoardFrame] = field(default_factory=dict)
    ring_of_board: dict[str, str] = field(default_factory=dict)
    _points: dict[str, list[ShotPoint]] = field(default_factory=dict)
    _listeners: list[Listener] = field(default_factory=list)
    _version: int = 0
    _cache: dict = field(default_factory=dict)

    @classmethod
    def from_poses(cls, poses: Iterable[BoardFrame]) -> CoverageModel:
        """A model for boards with known poses."""
        frames = {b.board_id: b for b in poses}
        return cls(boards=frames, ring_of_board={k: b.ring for k, b in frames.items()})

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(shot_id)`` after each change; returns the unsubscribe function."""
        self._listeners.append(listener)
        return lambda: self._listeners.remove(listener) if listener in self._listeners else None

    def _emit(self, shot_id: str) -> None:
        self._version += 1
        for cb in list(self._listeners):
            cb(shot_id)

    @property
    def shot_ids(self) -> list[str]:
        return list(self._points)

    def add_flash(self, shot_id: str, flash_mm: np.ndarray) -> list[ShotPoint]:
        """Add a shot from its flash position (3,) in world millimetres; needs board poses."""
        flash_mm = np.asarray(flash_mm, dtype=np.float64)
        if flash_mm.shape != (3,) or not np.all(np.isfinite(flash_mm)):
            raise ValueError(f"flash position must be 3 finite numbers (mm), got {flash_mm!r}")
        if not self.boards:
            raise ValueError("no board poses: mark the target and calibrate first")
        dirs = {bid: b.light_direction(flash_mm) for bid, b in self.boards.items()}
        return self.add_directions(shot_id, dirs)

    def add_directions(
        self, shot_id: str, per_board: Mapping[str, tuple[float, float]]
    ) -> list[ShotPoint]:
        """Add (or replace) a shot from its light direction (θ, φ) degrees on each board.

        Directions below a board's horizon (θ > 90°: the board is not lit) are left out.
        """
        pts = []
        for bid, (theta, phi) in per_board.items():
            if bid not in self.ring_of_board:
                raise ValueError(f"unknown board {bid!r} (known: {', '.join(self.ring_of_board)})")
            if not (np.isfinite(theta) and np.isfinite(phi)):
                raise ValueError(f"direction of board {bid!r} is not finite: {(theta, phi)}")
            if theta <= 90.0:
                pts.append(ShotPoint(shot_id, bid, float(theta), float(phi) % 360.0))
        self._points[shot_id] = pts
        self._emit(shot_id)
        return pts

    def remove(self, shot_id: str) -> None:
        """Forget a shot (deleted or rejected); unknown ids are ignored."""
        if self._points.pop(shot_id, None) is not None:
            self._emit(shot_id)

    def clear(self) -> None:
        self._points.clear()
        self._emit("")

    def ring(self, ring: str) -> RingCoverage:
        """The snapshot of one ring's plot (``"top"``, ``"30"`` or ``"60"``).

        Vectorised over bins × lights and cached until the next change: a few milliseconds for
        100 shots on 13 boards, so the GUI thread can redraw at every shot.
        """
        if ring not in RINGS:
            raise ValueError(f"unknown ring {ring!r} (known: {', '.join(RINGS)})")
        key = (ring, self._version)
        if key in self._cache:
            return self._cache[key]
        board_ids = [b for b, r in self.ring_of_board.items() if r == ring]
        index = {b: j for j, b in enumerate(board_ids)}
        pts = [p for shot in self._points.values() for p in shot if p.board_id in index]
        dirs = np.array([(p.theta_deg, p.phi_deg) for p in pts], dtype=np.float64).reshape(-1, 2)
        bins = BONN81
        score = np.zeros(len(bins))
        next_dir = None
        if board_ids:
            bins_v = to_vector(bins[:, 0], bins[:, 1])
            best = np.full((len(bins), len(board_ids)), -1.0)  # cos of the nearest light
            if pts:
                cos = bins_v @ to_vector(dirs[:, 0], dirs[:, 1]).T  # (bins, lights)
                bidx = np.array([index[p.board_id] for p in pts])
                for j in range(len(board_ids)):
                    sel = bidx == j
                    if sel.any():
                        best[:, j] = cos[:, sel].max(axis=1)
            nearest = np.degrees(np.arccos(np.clip(best, -1.0, 1.0)))
            nearest = np.where(best <= -1.0, np.inf, nearest)
            score = np.clip((USELESS_DEG - nearest) / (USELESS_DEG - COVERED_DEG), 0, 1).mean(1)
            if score.min() < 1.0:
                # The least covered bin; among equals, the one farthest from every light so far
                # (lights near the horizon are the hardest to reach, which this favours too).
                far = np.where(best.max(axis=1) <= -1.0, 1e9, -best.max(axis=1))
                order = np.lexsort((-far, score))
                next_dir = bins[order[0]].copy()
        snap = RingCoverage(
            ring=ring,
            points=equal_area_xy(dirs[:, 0], dirs[:, 1]).reshape(-1, 2),
            directions=dirs,
            shot_ids=tuple(p.shot_id for p in pts),
            bins=bins.copy(),
            bin_xy=equal_area_xy(bins[:, 0], bins[:, 1]),
            bin_score=score,
            next_direction=next_dir,
        )
        self._cache = {k: v for k, v in self._cache.items() if k[1] == self._version}
        self._cache[key] = snap
        return snap
