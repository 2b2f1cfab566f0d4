"""Camera calibration against published results (OpenCV's sample photos, Zhang's own data)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from processing.acquire.calibration import (
    board_object_points,
    calibrate_images,
    calibrate_points,
    coverage_grid,
    intrinsics_from_dict,
)
from processing.core.errors import InputError

# Real photos and corner data, with their licences (tests/data/calibration/README.md).
DATA = Path(__file__).resolve().parent / "data" / "calibration"
LEFT = DATA / "opencv_left"
ZHANG = DATA / "zhang"


def _left_reference() -> tuple[np.ndarray, float]:
    fs = cv2.FileStorage(str(LEFT / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K = fs.getNode("camera_matrix").mat()
    rms = fs.getNode("avg_reprojection_error").real()
    fs.release()
    return K, rms


def _left_images() -> list[tuple[str, Path]]:
    return [(p.name, p) for p in sorted(LEFT.glob("left*.jpg"))]


def test_opencv_sample_settings_reproduce_left_intrinsics():
    # OpenCV's samples/cpp/calibration.cpp: 11x11 subpixel window, no image rejected.
    K_ref, _ = _left_reference()
    res = calibrate_images(
        _left_images(),
        (9, 6),
        25.0,
        flags=cv2.CALIB_FIX_ASPECT_RATIO,
        subpix_window=11,
        outlier_factor=np.inf,
        max_error_px=None,
    )
    assert res.n_used == 13
    assert abs(res.K[0, 0] - K_ref[0, 0]) < 1.5
    assert abs(res.K[1, 1] - K_ref[1, 1]) < 1.5
    assert abs(res.K[0, 2] - K_ref[0, 2]) < 1.5
    assert abs(res.K[1, 2] - K_ref[1, 2]) < 1.5
    assert res.rms_px < 0.5


def test_default_calibration_is_tight_and_close_to_reference():
    # The default 5 px window keeps every corner on its corner: every image fits to < 0.3 px.
    # The reference's focal length is pulled ~3 px by left02's outer corners (see the module doc
    # of processing.acquire.calibration); ours agrees with it to within 0.7 %.
    K_ref, _ = _left_reference()
    res = calibrate_images(_left_images(), (9, 6), 25.0, flags=cv2.CALIB_FIX_ASPECT_RATIO)
    assert res.n_used == 13
    assert res.rms_px < 0.25
    assert max(r.error_px for r in res.images) < 0.3
    assert abs(res.K[0, 0] / K_ref[0, 0] - 1) < 0.007
    assert abs(res.K[0, 2] - K_ref[0, 2]) < 1.5
    assert abs(res.K[1, 2] - K_ref[1, 2]) < 2.5
    assert 0.5 < res.coverage <= 1.0
    d = res.to_dict()
    json.dumps(d)  # JSON-able as stored in the session
    K, dist, size = intrinsics_from_dict(d)
    np.testing.assert_allclose(K, res.K)
    assert size == (640, 480) and dist.shape == (5,)


def test_outlier_image_rejected_with_reason():
    # With the 11 px window left02's corners are off by up to 6 px: it is rejected and said why.
    res = calibrate_images(
        _left_images(), (9, 6), 25.0, flags=cv2.CALIB_FIX_ASPECT_RATIO, subpix_window=11
    )
    rep = {r.name: r for r in res.images}
    assert not rep["left02.jpg"].used
    assert "median" in rep["left02.jpg"].reason or "px >" in rep["left02.jpg"].reason
    assert res.rms_px < 0.3


def test_unreadable_and_foreign_images_are_reported_not_fatal(tmp_path):
    bad = tmp_path / "truncated.jpg"
    bad.write_bytes((LEFT / "left01.jpg").read_bytes()[:200])
    other = tmp_path / "other_size.png"
    cv2.imwrite(str(other), np.zeros((100, 120), np.uint8))
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    imgs = _left_images()[:5] + [("truncated.jpg", bad), ("other_size.png", other)]
    imgs.append(("blank.png", blank))
    res = calibrate_images(imgs, (9, 6), 25.0)
    rep = {r.name: r for r in res.images}
    assert res.n_used == 5
    assert "cannot be read" in rep["truncated.jpg"].reason
    assert "differs" in rep["other_size.png"].reason
    assert "no 9x6 chessboard" in rep["blank.png"].reason


def test_too_few_images_is_a_clear_error(tmp_path):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((48, 64), 128, np.uint8))
    with pytest.raises(InputError, match="at least 3"):
        calibrate_images([("blank.png", blank)], (9, 6), 25.0)


def _zhang_points() -> tuple[np.ndarray, list[np.ndarray]]:
    model = np.loadtxt(ZHANG / "Model.txt").reshape(-1, 2)
    obj = np.c_[model, np.zeros(len(model))]
    imgs = [np.loadtxt(ZHANG / f"data{i}.txt").reshape(-1, 2) for i in range(1, 6)]
    return obj, imgs


def test_zhang_published_intrinsics_from_his_corners():
    first = (ZHANG / "calibration-result-zhang-withdistortion.txt").read_text().split()
    alpha, _gamma, beta, u0, v0 = (float(v) for v in first[:5])
    obj, imgs = _zhang_points()
    res = calibrate_points(
        [obj] * 5,
        imgs,
        (640, 480),
        flags=cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3,
    )
    assert res.n_used == 5
    np.testing.assert_allclose(res.K[0, 0], alpha, rtol=0.01)
    np.testing.assert_allclose(res.K[1, 1], beta, rtol=0.01)
    np.testing.assert_allclose(res.K[0, 2], u0, rtol=0.01)
    np.testing.assert_allclose(res.K[1, 2], v0, rtol=0.01)
    assert res.rms_px < 0.5


def _synthetic_views(n: int = 6, noise: float = 0.05, seed: int = 0):
    rng = np.random.default_rng(seed)
    K = np.array([[1200.0, 0, 640], [0, 1200.0, 480], [0, 0, 1]])
    obj = board_object_points((9, 6), 30.0) - np.array([120.0, 75.0, 0], np.float32)
    pts = []
    for j in range(n):
        rvec = np.array([0.4 * np.cos(j), 0.4 * np.sin(j), 0.1 * j])
        tvec = np.array([20.0 * j - 50, 10.0, 900.0 + 40 * j])
        p, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
        pts.append(p.reshape(-1, 2) + rng.normal(0, noise, (len(obj), 2)))
    return K, obj, pts


def test_synthetic_outlier_rejected_and_resolved():
    K, obj, pts = _synthetic_views()
    pts[2] = pts[2] + np.random.default_rng(1).normal(0, 3.0, pts[2].shape)
    res = calibrate_points([obj] * len(pts), pts, (1280, 960), flags=cv2.CALIB_FIX_K3)
    assert not res.images[2].used and res.images[2].reason
    assert all(r.used for j, r in enumerate(res.images) if j != 2)
    np.testing.assert_allclose(res.K[0, 0], 1200.0, rtol=0.005)
    assert res.rms_px < 0.1


def test_coverage_counts_cells():
    pts = [np.array([[10.0, 10.0], [15.0, 12.0], [630.0, 470.0]])]
    grid = coverage_grid(pts, (640, 480), (4, 2))
    assert grid.shape == (2, 4)
    assert grid[0, 0] == 2 and grid[1, 3] == 1 and grid.sum() == 3
