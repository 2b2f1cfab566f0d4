"""The one rotation helper, against closed forms."""

import numpy as np
import pytest

from processing.core.rotations import rotation_between


def test_a_quarter_turn_about_z_in_closed_form():
    R = rotation_between(np.array([2.0, 0, 0]), np.array([0, 0.5, 0]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


@pytest.mark.parametrize("seed", range(5))
def test_random_directions_turned_by_the_angle_between_them_about_their_normal(seed):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=3), rng.normal(size=3)
    R = rotation_between(a, b)
    ua, ub = a / np.linalg.norm(a), b / np.linalg.norm(b)
    np.testing.assert_allclose(R @ ua, ub, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    axis = np.cross(ua, ub)
    np.testing.assert_allclose(R @ axis, axis, atol=1e-12)  # minimal: about a x b
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    assert angle == pytest.approx(np.arccos(ua @ ub), abs=1e-9)


@pytest.mark.parametrize("a", [[0, 0, 1.0], [1.0, 0, 0], [0.3, -0.4, 0.5]])
def test_equal_and_opposite_directions(a):
    a = np.asarray(a)
    np.testing.assert_array_equal(rotation_between(a, 3 * a), np.eye(3))
    R = rotation_between(a, -a)
    np.testing.assert_allclose(R @ a, -a, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
