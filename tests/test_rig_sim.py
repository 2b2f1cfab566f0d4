"""The virtual rig: geometry and radiometry of its photos against closed forms and its truth."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from processing.core.color import srgb8_to_linear
from processing.core.directions import PAPER13, angular_distance_deg, to_vector
from processing.synth.checkerboard import PATTERN, board_points_mm
from processing.synth.rig import AMBIENT_E, VirtualRig, flash_path, load_layout

SIZE = (900, 600)


@pytest.fixture(scope="module")
def rig() -> VirtualRig:
    return VirtualRig("flat", seed=3, image_size=SIZE, texture_size=48)


def _decode_tiff(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16
    return img[..., ::-1].astype(np.float64) / 65535.0


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_layout_has_13_boards_spheres_and_cards():
    lay = load_layout()
    views = sorted(tuple(b["view_deg"]) for b in lay["boards"])
    assert views == sorted(tuple(v) for v in PAPER13.tolist())
    assert 3 <= len(lay["spheres"]) <= 4 and 3 <= len(lay["gray_cards"]) <= 4
    assert all(s["diameter_mm"] == 57.2 for s in lay["spheres"])
    assert all(g["reflectance"] == 0.18 for g in lay["gray_cards"])


def test_board_views_are_paper13_within_the_pose_jitter(rig):
    truth = rig.shot_truth(0)
    for b in rig.truth()["boards"]:
        d = truth["boards"][b["id"]]
        got = to_vector(d["theta_v"], d["phi_v"])
        want = to_vector(*b["view_nominal_deg"])
        # Poses are jittered by up to 1.5° per axis; the camera is tilted by up to 0.5°.
        assert angular_distance_deg(got, want) < 3.5, b["id"]


def test_clicked_corners_match_the_projected_truth_and_run_counter_clockwise(rig):
    truth = rig.truth()
    target = rig.clicked_target(click_noise_px=1.0)
    assert [b["id"] for b in target["boards"]] == [b["id"] for b in truth["boards"]]
    for tb, cb in zip(truth["boards"], target["boards"], strict=True):
        want = np.array(tb["corners_px"])
        got = np.array(cb["corners_px"])
        assert np.max(np.abs(got - want)) <= 1.0 + 1e-6
        # Counter-clockwise as the camera sees it: negative shoelace area with y down.
        assert _signed_area(got) < 0
        # Independent check of the projection: OpenCV's own projectPoints of the camera-frame
        # corners.
        img, _ = cv2.projectPoints(
            np.array(tb["corners_camera_mm"]),
            np.zeros(3),
            np.zeros(3),
            np.array(truth["K"]),
            np.array(truth["dist"]),
        )
        np.testing.assert_allclose(img.reshape(-1, 2), want, atol=1e-6)
    zero = rig.clicked_target(click_noise_px=0.0)
    for tb, cb in zip(truth["boards"], zero["boards"], strict=True):
        np.testing.assert_allclose(cb["corners_px"], tb["corners_px"], atol=0.01)


def test_board_poses_are_consistent_with_their_corners(rig):
    for b in rig.truth()["boards"]:
        R, t = np.array(b["R"]), np.array(b["t_mm"])
        w, h = b["size_mm"]
        local = np.array(
            [[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]]
        )
        np.testing.assert_allclose(local @ R.T + t, b["corners_camera_mm"], atol=1e-9)
        # The outward normal faces the camera (it sees the front).
        assert np.dot(R[:, 2], -t) > 0


def test_sphere_highlights_are_where_the_mirror_geometry_puts_them(rig):
    found = 0
    for k in (2, 17, 40, 71):
        photo, truth = rig.render_linear(k, noise=False)
        if truth["misfire"]:
            continue
        for s in rig.truth()["spheres"]:
            h = truth["sphere_highlights"][s["id"]]
            if not h["visible"]:
                continue
            cx, cy, r = s["circle_px"]
            yy, xx = np.mgrid[0 : photo.shape[0], 0 : photo.shape[1]]
            inside = (xx - cx) ** 2 + (yy - cy) ** 2 < (0.95 * r) ** 2
            lum = photo.mean(axis=2)
            peak = lum[inside].max()
            blob = inside & (lum > 0.5 * peak)
            w = lum * blob
            got = np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])
            assert np.linalg.norm(got - h["px"]) < 2.0, (k, s["id"], got, h["px"])
            assert peak > 0.9  # a mirror image of the flash saturates
            found += 1
    assert found >= 10


def _expected_card_value(rig, truth, shot, card, px):
    """ρ · I · cos θ / (π d²) · flash_rgb · vignetting + ambient, at photo pixel ``px``."""
    cam = rig.camera
    flash = np.array(shot["flash_world_mm"])
    n = cam.undistort_normalized(np.array([px]))[0]
    ray = np.array([n[0], n[1], 1.0]) @ cam.R
    eye = cam.center_world
    lam = (card["center_world_mm"][2] - eye[2]) / ray[2]
    p = eye + lam * ray  # the card point that pixel sees
    d = flash - p
    dist = np.linalg.norm(d)
    cos_i = d[2] / dist
    rho = card["reflectance"]
    e = shot["power"] * np.array(shot["flash_rgb"]) * cos_i / dist**2
    field_cos = 1 / math.sqrt(1 + n @ n)
    vig = 1 - rig.vignetting * (1 - field_cos**4)
    return vig * rho * (e + AMBIENT_E) / math.pi


def test_gray_card_pixels_equal_albedo_times_irradiance_over_pi(rig):
    truth = rig.truth()
    checked = 0
    for k in (5, 30, 55):
        data, shot = rig.capture(k, fmt="tiff")
        assert b"btfcap linear" in data
        if shot["misfire"]:
            continue
        photo = _decode_tiff(data)
        for card in truth["gray_cards"]:
            if shot["card_shadow_fraction"][card["id"]] > 0:
                continue
            c = np.array(card["corners_px"]).mean(axis=0)
            x, y = int(round(c[0])), int(round(c[1]))
            got = photo[y - 3 : y + 4, x - 3 : x + 4].reshape(-1, 3).mean(axis=0)
            want = _expected_card_value(rig, truth, shot, card, (x, y))
            # 49 pixels of shot noise (σ ≈ 0.4% each at this level): agreement within 1.5%.
            np.testing.assert_allclose(got, want, rtol=0.015)
            checked += 1
    assert checked >= 8


def test_gray_card_in_jpeg_matches_closed_form_after_srgb_decoding(rig):
    truth = rig.truth()
    data, shot = rig.capture(8)
    assert data[:2] == b"\xff\xd8" and b"Exif" in data[:64]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    lin = srgb8_to_linear(np.ascontiguousarray(img)).astype(np.float64)
    for card in truth["gray_cards"]:
        if shot["misfire"] or shot["card_shadow_fraction"][card["id"]] > 0:
            continue
        c = np.array(card["corners_px"]).mean(axis=0)
        x, y = int(round(c[0])), int(round(c[1]))
        got = lin[y - 3 : y + 4, x - 3 : x + 4].reshape(-1, 3).mean(axis=0)
        want = _expected_card_value(rig, truth, shot, card, (x, y))
        np.testing.assert_allclose(got, want, rtol=0.03)


def test_shadowed_cards_are_dark_and_misfires_are_dark(rig):
    truth = rig.truth()
    shots = [rig.shot_truth(k) for k in range(rig.n_default_shots)]
    shadowed = [t["k"] for t in shots if t["shadowed_cards"]]
    misfires = [t["k"] for t in shots if t["misfire"]]
    assert len(shadowed) >= 3, "the flash path should let the pyramid shadow some cards"
    assert 2 <= len(misfires) <= 5  # about 3%
    full = [k for k in shadowed if 1.0 in shots[k]["card_shadow_fraction"].values()]
    assert full
    k = full[0]
    photo, shot = rig.render_linear(k, noise=False)
    dark = 0
    for card in truth["gray_cards"]:
        c = np.array(card["corners_px"]).mean(axis=0)
        x, y = int(round(c[0])), int(round(c[1]))
        got = photo[y - 2 : y + 3, x - 2 : x + 3].mean()
        lit = _expected_card_value(rig, truth, shot, card, (x, y)).mean()
        frac = shot["card_shadow_fraction"][card["id"]]
        if frac == 1.0:
            assert got < 0.1 * lit
            dark += 1
        elif frac == 0.0:
            assert got == pytest.approx(lit, rel=0.02)
    assert dark >= 1
    photo, shot = rig.render_linear(misfires[0], noise=False)
    assert shot["power"] == 0 and shot["misfire"]
    assert all(not h["visible"] for h in shot["sphere_highlights"].values())
    fired, _ = rig.render_linear(misfires[0] + 1, noise=False)
    assert photo.mean() < 0.05 * fired.mean()


def test_photos_are_deterministic_per_seed(rig):
    a, ta = rig.capture(4)
    b, tb = rig.capture(4)
    assert a == b and ta == tb
    other = VirtualRig("flat", seed=4, image_size=SIZE, texture_size=48)
    c, tc = other.capture(4)
    assert c != a and tc["flash_world_mm"] != ta["flash_world_mm"]


def test_flash_path_covers_the_hemisphere_out_of_the_picture():
    th, ph, d = flash_path(100, np.random.default_rng(0))
    assert th.min() < 12 and 72 < th.max() < 77
    assert np.all((d >= 800) & (d <= 1200))
    # Every quarter of azimuth is visited at every elevation band.
    for lo, hi in ((15, 45), (45, 77)):
        band = ph[(th >= lo) & (th < hi)]
        assert len(np.unique((band // 90).astype(int))) == 4


def test_power_jitter_is_within_ten_percent(rig):
    powers = [rig.shot_truth(k)["power_if_fired"] for k in range(60)]
    rel = np.array(powers) / np.mean(powers)
    assert rel.min() > 0.85 and rel.max() < 1.15 and rel.std() > 0.02


def test_checkerboard_photo_corners_are_found_where_the_truth_says():
    cam_rig = VirtualRig("flat", seed=5, image_size=(1200, 800), texture_size=16)
    errs = []
    for j in (0, 7, 14):
        data = cam_rig.calibration_photo(j)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
        ok, corners = cv2.findChessboardCorners(img, PATTERN)
        assert ok, j
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
        corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)
        want = np.array(cam_rig.calibration_truth(j)["corners_px"])
        if np.linalg.norm(corners[0] - want[0]) > np.linalg.norm(corners[0] - want[-1]):
            corners = corners[::-1]  # OpenCV may start from either end
        errs.append(np.linalg.norm(corners - want, axis=1))
    assert np.mean(np.concatenate(errs)) < 0.25
    assert board_points_mm().shape == (54, 3)


def test_prefetched_textures_give_the_same_photo():
    a = VirtualRig("flat", seed=3, image_size=(600, 400), texture_size=32)
    b = VirtualRig("flat", seed=3, image_size=(600, 400), texture_size=32)
    b.prefetch_textures([1, 2])
    assert a.capture(2)[0] == b.capture(2)[0]
    assert a.capture(1)[0] == b.capture(1)[0]


def test_geometry_helpers_against_closed_forms():
    from processing.synth.geometry import (
        Quad,
        _segments_hit_quads,
        fresnel_dielectric,
        mirror_point_on_sphere,
        segment_hits_quads,
        segment_hits_spheres,
    )

    q = Quad(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 10.0, 10.0)
    starts = np.array([[0, 0, -5.0], [16, 0, -5.0], [9.8, -9.8, -5.0]])  # cross at x/2, y/2
    assert segment_hits_quads(starts, np.array([0, 0, 5.0]), [q]).tolist() == [True, False, True]
    # The culled path agrees with testing every segment.
    rng = np.random.default_rng(0)
    many = rng.uniform(-30, 30, (9000, 3)) - [0, 0, 40]
    end = np.array([3.0, -2.0, 50.0])
    np.testing.assert_array_equal(
        segment_hits_quads(many, end, [q]), _segments_hit_quads(many, end, [q], 0.5)
    )
    assert segment_hits_spheres(starts, np.array([0, 0, 5.0]), np.array([[0, 0, 0.0]]), 1.0)[0]
    # Fresnel of glass (n = 1.5): 4% head on, 5.03% at 45° (Rs 0.0920, Rp 0.0085), 1 at grazing.
    np.testing.assert_allclose(fresnel_dielectric(1.0), 0.04, atol=1e-12)
    np.testing.assert_allclose(fresnel_dielectric(np.cos(np.radians(45))), 0.0503, atol=2e-4)
    np.testing.assert_allclose(fresnel_dielectric(0.0), 1.0, atol=1e-12)
    # Mirror point: the normal there bisects the directions to the eye and to the light.
    c, eye, light = np.array([10.0, -5, 0]), np.array([0, 0, 1000.0]), np.array([700, 300, 500.0])
    p = mirror_point_on_sphere(c, 28.6, eye, light)
    n = (p - c) / 28.6
    a, b = (eye - p) / np.linalg.norm(eye - p), (light - p) / np.linalg.norm(light - p)
    np.testing.assert_allclose(2 * np.dot(a, n) * n - a, b, atol=1e-9)


def test_undistortion_inverts_opencv_projection(rig):
    cam = rig.camera
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-0.35, 0.35, (200, 2)), np.ones(200)]
    px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    back = cam.undistort_normalized(px.reshape(-1, 2))
    np.testing.assert_allclose(back, pts[:, :2], atol=1e-9)


class _PatternMaterial:
    """A test material: a fixed texture for every light and view (BTF values)."""

    def __init__(self, tex: np.ndarray) -> None:
        self.tex = tex

    def render(self, light, view, size, supersample=2):
        if size == self.tex.shape[0]:
            return self.tex
        return cv2.resize(self.tex, (size, size), interpolation=cv2.INTER_AREA)

    def render_many(self, lights, view, size, supersample=2):
        return np.stack([self.render(li, view, size) for li in lights])


def test_boards_are_antialiased_when_minified():
    """A checker at the texture's Nyquist rate must average out, not alias into moiré."""
    n = 128
    fine = np.indices((n, n)).sum(axis=0) % 2
    checker = np.where(fine[..., None] == 1, 0.8, 0.2).astype(np.float32) * np.ones(3, np.float32)
    flat = np.full((n, n, 3), 0.5, np.float32)
    photos = []
    for tex in (checker, flat):
        r = VirtualRig("flat", seed=3, image_size=(900, 600), texture_size=n, vignetting=0.0)
        r.material = _PatternMaterial(tex)
        photos.append(r.render_linear(7, noise=False)[0].mean(axis=2))
    truth = r.truth()
    for b in truth["boards"]:
        if not b["id"].startswith("t60"):
            continue
        corners = np.array(b["corners_px"])
        c = corners.mean(axis=0)
        inner = (c + 0.6 * (corners - c)).astype(np.float32)  # the board's middle, clear of edges
        mask = np.zeros(photos[0].shape, np.uint8)
        cv2.fillConvexPoly(mask, np.round(inner).astype(np.int32), 1)
        sel = mask > 0
        lit = photos[1][sel] > 1e-3
        if lit.mean() < 0.9:
            continue  # the flash is behind this board
        ratio = photos[0][sel][lit] / photos[1][sel][lit]
        assert abs(ratio.mean() - 1) < 0.02, b["id"]
        assert ratio.std() < 0.02, b["id"]  # bilinear warping alone leaves 4-11% moiré


def test_board_irradiance_in_closed_form_equals_the_pointwise_one(rig):
    from processing.synth.rig import _irradiance, _quad_irradiance, _quad_texel_points

    flash = np.array(rig.shot_truth(11)["flash_world_mm"])
    for q in [b.quad for b in rig.boards] + [c.quad for c in rig.cards]:
        want = _irradiance(_quad_texel_points(q, 24), q.normal, flash).reshape(24, 24)
        np.testing.assert_allclose(_quad_irradiance(q, 24, flash), want, rtol=1e-6, atol=1e-12)
    # A flash behind a board lights none of it.
    b = rig.boards[0].quad
    assert not _quad_irradiance(b, 8, b.center - 500 * b.normal).any()


def test_photos_developed_strip_by_strip_equal_the_whole_frame_encoded(rig):
    from processing.synth.camera_files import encode_photo

    data, shot = rig.capture(9)
    photo, _ = rig.render_linear(9)
    assert data == encode_photo(photo)
    tif, _ = rig.capture(9, fmt="tiff")
    assert tif == encode_photo(photo, "tiff")
    # The noise is drawn per shot: another shot's noise differs, the same shot's never.
    again, _ = rig.render_linear(9)
    np.testing.assert_array_equal(again, photo)
    quiet, _ = rig.render_linear(9, noise=False)
    # Shot noise of 12 000 electrons at 1.0 (read noise is negligible here), unsaturated.
    sel = (quiet > 0.05) & (quiet < 0.8)
    resid = (photo - quiet)[sel] / np.sqrt(quiet[sel] / 12000.0)
    assert abs(resid.mean()) < 0.02 and 0.97 < resid.std() < 1.03


def test_table_shadows_from_shadow_boxes_equal_testing_every_point(rig):
    """The fast path tests each occluder only inside its shadow's box: the same answer."""
    _, _, pts, _ = rig._table_grid()
    shadowed = 0
    for k in range(0, rig.n_default_shots, 7):
        flash = np.array(rig.shot_truth(k)["flash_world_mm"])
        want = rig._shadow_fraction(pts, flash)
        np.testing.assert_array_equal(rig._table_shadow(pts, flash), want)
        shadowed += int(want.sum())
    assert shadowed > 1000
