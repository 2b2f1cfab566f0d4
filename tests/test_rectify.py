"""Rectification: a rendered Lambertian board under a point flash comes back as its albedo."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from processing.acquire.brdf import rescale_to_smooth_brdf, smooth_brdf
from processing.acquire.rectify import board_directions, psnr_db, rectify_board
from processing.core.directions import from_vector, to_vector
from processing.core.errors import InputError

K = np.array([[1000.0, 0, 300], [0, 1000.0, 200], [0, 0, 1]])
SIZE_MM = (80.0, 80.0)


def _albedo(x, y):
    """Smooth albedo on the board (x, y from corner 0, mm), RGB."""
    a = 0.4 + 0.15 * np.sin(2 * np.pi * x / 23.0) * np.cos(2 * np.pi * y / 17.0)
    return np.stack([a, 0.8 * a, 0.5 + 0 * a], -1)


def _pose(tilt_deg, azim_deg, t=(10.0, -5.0, 600.0)):
    flip = np.diag([1.0, -1.0, -1.0])
    a = np.radians(azim_deg)
    Rt, _ = cv2.Rodrigues(np.array([np.cos(a), np.sin(a), 0.0]) * np.radians(tilt_deg))
    return Rt @ flip, np.asarray(t, np.float64)


def _render(R, t, flash, I_rgb, shape=(400, 600), ss=2):
    h, w = shape
    ys, xs = np.mgrid[0 : h * ss, 0 : w * ss].astype(np.float64)
    xs, ys = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    ray = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    n = R[:, 2]
    s = (t @ n) / (ray @ n)
    P = s[..., None] * ray
    loc = (P - t) @ R
    x, y = loc[..., 0] + SIZE_MM[0] / 2, loc[..., 1] + SIZE_MM[1] / 2
    inside = (x >= 0) & (x < SIZE_MM[0]) & (y >= 0) & (y < SIZE_MM[1])
    to_f = flash - P
    d2 = np.sum(to_f**2, -1)
    cos_i = np.clip((to_f @ n) / np.sqrt(d2), 0, None)
    E = cos_i / d2
    L = _albedo(x, y) * E[..., None] * np.asarray(I_rgb) / np.pi
    img = np.where(inside[..., None], L, 0.001)
    return img.reshape(h, ss, w, ss, 3).mean(axis=(1, 3)).astype(np.float32)


def _truth_texture(n):
    c = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(c * SIZE_MM[0], c * SIZE_MM[1])
    return _albedo(x, y).astype(np.float32)


@pytest.mark.parametrize("tilt,azim", [(0, 0), (30, 60), (60, 200)])
def test_rectified_board_is_its_albedo(tilt, azim):
    R, t = _pose(tilt, azim)
    flash = np.array([-300.0, -250.0, 150.0])
    I_rgb = np.array([1.05, 1.0, 0.95]) * 4e5
    img = _render(R, t, flash, I_rgb)
    sl = rectify_board(img, R, t, SIZE_MM, K, None, flash, I_rgb, size=64)
    truth = _truth_texture(64)
    # The texture is smooth: resampling barely loses anything; the white balance is exact. The
    # outermost texels of a board seen at 60° (half a photo pixel each) mix in the background.
    assert psnr_db(sl.image[1:-1, 1:-1], truth[1:-1, 1:-1]) > 40
    assert psnr_db(sl.image, truth) > 30
    np.testing.assert_allclose(sl.image.mean(axis=(0, 1)), truth.mean(axis=(0, 1)), rtol=0.01)
    assert sl.supersample >= 2


def test_directions_in_board_frame():
    R, t = _pose(30, 0)
    flash = np.array([200.0, 0.0, 100.0])
    light, view = board_directions(R, t, flash)
    lv = R.T @ (flash - t)
    np.testing.assert_allclose(to_vector(*light), lv / np.linalg.norm(lv), atol=1e-9)
    th, _ = from_vector(R.T @ (-t))
    assert abs(view[0] - th) < 1e-9
    assert abs(view[0] - 30.0) < 1.5  # the camera sees the 30° board from about 30°


def test_board_outside_photo_and_flash_behind():
    R, t = _pose(0, 0, t=(400.0, 0.0, 600.0))
    img = np.zeros((400, 600, 3), np.float32)
    with pytest.raises(InputError, match="outside"):
        rectify_board(img, R, t, SIZE_MM, K, None, np.zeros(3), np.ones(3), size=16)
    R, t = _pose(0, 0)
    with pytest.raises(InputError, match="behind"):
        rectify_board(img, R, t, SIZE_MM, K, None, t + R[:, 2] * -100, np.ones(3), size=16)


def test_smooth_brdf_removes_per_shot_power_noise():
    # A smooth Lambertian-like BRDF, every slice's mean off by ±5 % (power noise): the rescale
    # brings them back to within 1.5 %.
    rng = np.random.default_rng(0)
    lights = np.c_[rng.uniform(0, 75, 80), rng.uniform(0, 360, 80)]
    views = np.tile([[0.0, 0.0]], (80, 1))
    true = 0.3 + 0.1 * np.cos(np.radians(lights[:, 0]))[:, None] * np.ones((1, 3))
    noisy = true * rng.uniform(0.95, 1.05, (80, 1))
    smooth = smooth_brdf(lights, views, noisy)
    assert np.median(np.abs(smooth / true - 1)) < 0.015
    scales = rescale_to_smooth_brdf(lights, views, noisy)
    assert np.median(np.abs(noisy * scales / true - 1)) < 0.015
