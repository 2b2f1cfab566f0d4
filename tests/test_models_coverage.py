"""Coverage model: equal-area projection, per-ring points, bin shading, next-flash direction."""

from __future__ import annotations

import numpy as np
import pytest

from app.models.coverage import (
    COVERED_DEG,
    BoardFrame,
    CoverageModel,
    bin_scores,
    equal_area_inverse,
    equal_area_xy,
    ring_of_tilt,
)
from processing.core.directions import BONN81, angular_distance_deg, to_vector


def test_equal_area_projection_preserves_area():
    # Lambert: the disk area inside θ equals the solid angle of the cap, 2π(1 - cos θ), / 2 for
    # the unit disk (area π) mapping the hemisphere (solid angle 2π).
    for theta in (10.0, 30.0, 60.0, 90.0):
        r = np.linalg.norm(equal_area_xy(theta, 0.0))
        cap = 2 * np.pi * (1 - np.cos(np.radians(theta)))
        assert np.pi * r**2 == pytest.approx(cap / 2, rel=1e-12)
    rng = np.random.default_rng(0)
    t, p = rng.uniform(0, 90, 50), rng.uniform(0, 360, 50)
    t2, p2 = equal_area_inverse(equal_area_xy(t, p))
    np.testing.assert_allclose(
        angular_distance_deg(to_vector(t, p), to_vector(t2, p2)), 0, atol=1e-6
    )


def test_ring_of_tilt():
    assert [ring_of_tilt(t) for t in (0, 31, 58)] == ["top", "30", "60"]
    with pytest.raises(ValueError, match="tilt"):
        ring_of_tilt(120)


def _tilted(board_id, tilt, azimuth, ring):
    # board z tilted by `tilt` toward `azimuth`; x kept horizontal-ish
    z = to_vector(tilt, azimuth)
    x = np.cross([0, 0, 1.0], z) if tilt > 0 else np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return BoardFrame(board_id, ring, np.stack([x, y, z], axis=1), np.zeros(3))


def test_flash_directions_in_board_frames():
    top = _tilted("top", 0, 0, "top")
    b30 = _tilted("n30", 30, 90, "30")
    model = CoverageModel.from_poses([top, b30])
    # a flash straight above the pyramid at 1 m: θ 0 on top, θ 30 on the tilted board
    model.add_flash("s1", np.array([0, 0, 1000.0]))
    assert model.ring("top").directions[0, 0] == pytest.approx(0, abs=1e-9)
    assert model.ring("30").directions[0, 0] == pytest.approx(30, abs=1e-9)
    # along the tilted board's normal: θ 0 on it
    model.add_flash("s2", 1000 * to_vector(30, 90))
    assert model.ring("30").directions[1, 0] == pytest.approx(0, abs=1e-9)
    assert model.ring("top").directions[1, 0] == pytest.approx(30, abs=1e-9)


def test_bin_scores_and_next_direction():
    score, nearest = bin_scores(np.empty((0, 2)))
    assert np.all(score == 0) and np.all(np.isinf(nearest))
    model = CoverageModel(ring_of_board={"top": "top"})
    rng = np.random.default_rng(1)
    # cover every bin but the θ=60, φ=180 one
    target = np.array([60.0, 180.0])
    lights = [
        tuple(b) for b in BONN81 if angular_distance_deg(to_vector(*b), to_vector(*target)) > 30
    ]
    for i, d in enumerate(lights):
        model.add_directions(f"s{i}", {"top": (d[0] + rng.uniform(-1, 1), d[1])})
    ring = model.ring("top")
    assert len(ring.points) == len(lights)
    covered = ring.bin_score == 1.0
    assert covered.sum() >= 60
    nd = ring.next_direction
    assert nd is not None
    assert angular_distance_deg(to_vector(*nd), to_vector(*target)) < 20
    # the shading follows the nearest light: a bin at a light is full, far ones empty
    assert (
        ring.bin_score[
            np.argmin(
                angular_distance_deg(to_vector(BONN81[:, 0], BONN81[:, 1]), to_vector(*target))
            )
        ]
        == 0.0
    )
    model.remove("s0")
    assert len(model.ring("top").points) == len(lights) - 1


def test_fully_covered_has_no_next_and_events_fire():
    model = CoverageModel(ring_of_board={"top": "top"})
    seen = []
    unsub = model.subscribe(seen.append)
    for i, d in enumerate(BONN81):
        model.add_directions(f"s{i}", {"top": (float(d[0]), float(d[1]))})
    assert model.ring("top").next_direction is None
    assert model.ring("top").covered_fraction == 1.0
    assert len(seen) == 81
    unsub()
    model.add_directions("x", {"top": (10.0, 0.0)})
    assert len(seen) == 81
    assert COVERED_DEG < 15


def test_bad_input_is_named():
    model = CoverageModel(ring_of_board={"top": "top"})
    with pytest.raises(ValueError, match="unknown board 'nope'"):
        model.add_directions("s", {"nope": (1.0, 2.0)})
    with pytest.raises(ValueError, match="no board poses"):
        model.add_flash("s", np.array([0, 0, 1.0]))
    with pytest.raises(ValueError, match="unknown ring"):
        model.ring("45")
    # below the horizon: not lit, left out
    model.add_directions("s", {"top": (95.0, 0.0)})
    assert len(model.ring("top").points) == 0
