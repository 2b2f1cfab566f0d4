"""Rectification: a rendered Lambertian board under a point flash comes back as its albedo."""

from __future__ import annotations

import sys
from pathlib import Path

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


@pytest.mark.parametrize("tilt,azim,vignetting", [(0, 0, False), (60, 200, True)])
def test_board_map_rectifies_as_per_shot_projection(tilt, azim, vignetting):
    # A map computed once (fixed-point remap tables, board-frame irradiance) gives the slice of
    # the per-shot projection bit for bit, for two flashes, through a distorting lens.
    from processing.acquire.board_maps import build_board_map, rectify_mapped
    from processing.formats.photos import PhotoSamples

    R, t = _pose(tilt, azim)
    dist = np.array([-0.08, 0.02, 0.0005, -0.0003, 0.0])
    I_rgb = np.array([1.05, 1.0, 0.95]) * 4e5
    vig = None
    if vignetting:
        ys, xs = np.mgrid[0:400, 0:600].astype(np.float32)
        vig = 1 - 0.2 * ((xs - 300) ** 2 + (ys - 200) ** 2) / 360000
    bmap = build_board_map("b", R, t, SIZE_MM, K, dist, (600, 400), size=48, vignetting=vig)
    for flash in (np.array([-300.0, -250.0, 150.0]), np.array([250.0, 100.0, 400.0])):
        img = _render(R, t, flash, I_rgb)
        ref = rectify_board(img, R, t, SIZE_MM, K, dist, flash, I_rgb, size=48, vignetting=vig)
        got = rectify_mapped(PhotoSamples(img, Path("x")).linear, bmap, flash, I_rgb)
        np.testing.assert_array_equal(got.image, ref.image)
        assert got.light == ref.light and got.view == ref.view
        assert got.supersample == ref.supersample
        assert got.min_cos_i == pytest.approx(ref.min_cos_i, abs=1e-12)
    with pytest.raises(InputError, match="behind"):
        rectify_mapped(PhotoSamples(img, Path("x")).linear, bmap, t + R[:, 2] * -100, I_rgb)
    far = _pose(0, 0, t=(400.0, 0.0, 600.0))
    with pytest.raises(InputError, match="outside"):
        build_board_map("b", *far, SIZE_MM, K, None, (600, 400), size=16)


def test_photo_samples_linearise_as_read_photo(tmp_path):
    # Decoding a JPEG once and linearising boxes of it gives read_photo's floats, bit for bit.
    from processing.formats.photos import read_photo, read_photo_samples

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (90, 130, 3), dtype=np.uint8), (0, 0), 2)
    path = tmp_path / "p.jpg"
    path.write_bytes(cv2.imencode(".jpg", img)[1].tobytes())
    full = read_photo(path).pixels
    samples = read_photo_samples(path, expected_size=(130, 90))
    np.testing.assert_array_equal(samples.linear(), full)
    np.testing.assert_array_equal(samples.linear((7, 11, 60, 50)), full[11:50, 7:60])
    with pytest.raises(InputError, match="expected 64x64"):
        read_photo_samples(path, expected_size=(64, 64))
    path.write_bytes(path.read_bytes()[:500])
    with pytest.raises(InputError, match="truncated"):
        read_photo_samples(path)


@pytest.mark.parametrize("tilt,azim,size", [(0, 0, 64), (60, 200, 64), (30, 60, 128)])
def test_edge_rows_sample_only_inside_the_board(tilt, azim, size, monkeypatch):
    # a uniform board on a dark background: every texel, the outermost rows and columns too,
    # is its albedo (a seam in a tiled render is an edge row unlike the interior)
    from processing.acquire.board_maps import build_board_map, rectify_mapped
    from processing.formats.photos import PhotoSamples

    monkeypatch.setattr(
        sys.modules[__name__], "_albedo", lambda x, y: np.stack([0.33 + 0 * x] * 3, -1)
    )
    R, t = _pose(tilt, azim)
    flash = np.array([-300.0, -250.0, 150.0])
    I_rgb = np.array([1.0, 1.0, 1.0]) * 4e5
    img = _render(R, t, flash, I_rgb)
    direct = rectify_board(img, R, t, SIZE_MM, K, None, flash, I_rgb, size=size).image
    bm = build_board_map("b", R, t, SIZE_MM, K, None, (img.shape[1], img.shape[0]), size=size)
    mapped = rectify_mapped(PhotoSamples(img, Path("x")).linear, bm, flash, I_rgb).image
    for tex in (direct, mapped):
        interior = float(tex[4:-4, 4:-4].mean())
        assert interior == pytest.approx(0.33, rel=0.01)
        for edge in (tex[0], tex[-1], tex[:, 0], tex[:, -1]):
            assert float(edge.mean()) == pytest.approx(interior, rel=0.02)
