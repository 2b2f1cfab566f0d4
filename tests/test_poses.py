"""Board poses: IPPE + LM on synthetic projections, refinement on a rendered board, bad clicks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from processing.acquire.poses import (
    BoardPose,
    board_corners_3d,
    board_pose,
    check_quad,
    refine_corners,
    signed_area_px,
)
from processing.core.directions import angular_distance_deg
from processing.core.errors import InputError

K = np.array([[2400.0, 0, 1200], [0, 2400.0, 800], [0, 0, 1]])
SIZE = (200.0, 200.0)


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([ax, 0, 0.0]))
    R2, _ = cv2.Rodrigues(np.array([0, ay, 0.0]))
    R3, _ = cv2.Rodrigues(np.array([0, 0, az]))
    return R3 @ R2 @ R


def _pose(tilt_deg: float, azim_deg: float, t=(30.0, -20.0, 1000.0)):
    # A board facing the camera (its +z toward -z_cam), tilted by tilt_deg about an axis.
    flip = np.diag([1.0, -1.0, -1.0])  # board z toward the camera
    a = np.radians(azim_deg)
    axis = np.array([np.cos(a), np.sin(a), 0.0]) * np.radians(tilt_deg)
    Rt, _ = cv2.Rodrigues(axis)
    return Rt @ flip, np.asarray(t, np.float64)


def _project(R, t, dist=None):
    obj = board_corners_3d(SIZE)
    rvec, _ = cv2.Rodrigues(R)
    p, _ = cv2.projectPoints(obj, rvec, t, K, dist)
    return p.reshape(-1, 2)


@pytest.mark.parametrize("tilt,azim", [(0, 0), (30, 0), (30, 90), (60, 45), (60, 200)])
def test_ippe_recovers_exact_pose(tilt, azim):
    R, t = _pose(tilt, azim)
    px = _project(R, t)
    assert signed_area_px(px) < 0  # counter-clockwise as the camera sees it
    pose = board_pose(px, SIZE, K)
    assert pose.ok, pose.problems
    assert angular_distance_deg(pose.normal, R[:, 2]) < 1e-4
    np.testing.assert_allclose(pose.t, t, atol=1e-3)
    np.testing.assert_allclose(pose.R, R, atol=1e-6)
    assert pose.rms_px < 1e-6


def test_distortion_is_undone():
    dist = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    R, t = _pose(45, 30, t=(250.0, 150.0, 900.0))
    px = _project(R, t, dist)
    assert angular_distance_deg(board_pose(px, SIZE, K).normal, R[:, 2]) > 0.1
    pose = board_pose(px, SIZE, K, dist)
    assert angular_distance_deg(pose.normal, R[:, 2]) < 1e-3


def _render_board(R, t, shape=(1600, 2400), seed=0):
    """A textured bright board on a dark, textured background."""
    rng = np.random.default_rng(seed)
    h, w = shape
    bg = (0.05 + 0.03 * rng.random((h // 8, w // 8))).astype(np.float32)
    img = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    tex = (0.5 + 0.25 * rng.random((64, 64))).astype(np.float32)
    tex = cv2.resize(tex, (1024, 1024), interpolation=cv2.INTER_CUBIC)
    src = np.array([[0, 0], [1024, 0], [1024, 1024], [0, 1024]], np.float32) - 0.5
    # Supersample 4x for a properly antialiased edge.
    dst = (_project(R, t) * 4 + 1.5).astype(np.float32)  # output pixel s is 4s + 1.5
    H = cv2.getPerspectiveTransform(src, dst)
    big_w, big_h = w * 4, h * 4
    board = cv2.warpPerspective(tex, H, (big_w, big_h), flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.ones_like(tex), H, (big_w, big_h), flags=cv2.INTER_LINEAR)
    board = cv2.resize(board, (w, h), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_AREA)
    return img * (1 - mask) + board


@pytest.mark.parametrize("tilt,azim", [(30, 0), (60, 120)])
def test_refinement_beats_noisy_clicks(tilt, azim):
    R, t = _pose(tilt, azim)
    true_px = _project(R, t)
    img = _render_board(R, t)
    rng = np.random.default_rng(3)
    errs_click, errs_ref = [], []
    for _ in range(4):
        clicks = true_px + rng.normal(0, 1.5, (4, 2))
        ref, notes = refine_corners(img, clicks)
        assert not notes
        errs_ref.append(np.abs(ref - true_px).max())
        pose = board_pose(clicks, SIZE, K, image=img)
        assert pose.ok
        n_click = board_pose(clicks, SIZE, K).normal
        errs_click.append(angular_distance_deg(n_click, R[:, 2]))
        assert angular_distance_deg(pose.normal, R[:, 2]) < 0.15
    # Along the foreshortened axis this renderer's edge sits ~0.2 px off its corners (the
    # sides across it are found to 0.01 px): the corners are held to 0.4 px, the pose to 0.15°.
    assert max(errs_ref) < 0.4
    assert max(errs_click) > 0.3  # the noisy clicks alone would not do


def test_clockwise_clicks_reported_not_used():
    R, t = _pose(30, 0)
    px = _project(R, t)[::-1]
    assert "clockwise" in " ".join(check_quad(px))
    pose = board_pose(px, SIZE, K)
    assert not pose.ok and "clockwise" in pose.problems[0]


def test_out_of_order_clicks_reported_not_used():
    R, t = _pose(30, 0)
    px = _project(R, t)[[0, 2, 1, 3]]  # a bow-tie
    pose = board_pose(px, SIZE, K)
    assert not pose.ok and "not convex" in pose.problems[0]


def test_coincident_and_malformed_corners():
    assert "coincide" in check_quad(np.array([[0, 0], [0, 0], [10, 10], [0, 10.0]]))[0]
    with pytest.raises(InputError, match="4 corners"):
        board_pose(np.zeros((3, 2)), SIZE, K)


def test_pose_round_trips_through_dict():
    R, t = _pose(30, 90)
    pose = board_pose(_project(R, t), SIZE, K)
    back = BoardPose.from_dict(pose.to_dict())
    np.testing.assert_allclose(back.R, pose.R)
    assert back.ok
