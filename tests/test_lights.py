"""Spheres and flash: rendered spheres with known lights, closed-form ray intersections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from processing.acquire.lights import (
    SphereGeometry,
    closest_point_to_rays,
    estimate_flash,
    find_highlight,
    fit_circle,
    light_direction_from_sphere,
    refine_sphere_circle,
    sphere_center_from_rim,
)
from processing.core.directions import angular_distance_deg
from processing.core.errors import InputError

K = np.array([[2400.0, 0, 1200], [0, 2400.0, 800], [0, 0, 1]])
SHAPE = (1600, 2400)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _render_spheres(
    spheres, light_pos=None, light_dir=None, *, K=K, shape=SHAPE, gain=1.0, lobe_deg=1.5, ss=3
):
    """Perspective (K) or orthographic (K None, sphere (cx, cy, r) in px) glossy spheres.

    Intensity = 0.1 + 0.05 diffuse + gain · exp(-(angle between mirror direction and light)² /
    lobe²), supersampled ss×ss, on a dark background at 0.02; only each sphere's box is rendered.
    """
    img = np.full(shape, 0.02, np.float32)
    for sph in spheres:
        if K is None:
            cx, cy, r_px = sph
        else:
            c, R = np.asarray(sph[0], float), sph[1]
            cx, cy = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
            r_px = K[0, 0] * R / np.sqrt(c @ c - R**2) * 1.2
        x0, y0 = max(0, int(cx - r_px - 3)), max(0, int(cy - r_px - 3))
        x1, y1 = min(shape[1], int(cx + r_px + 4)), min(shape[0], int(cy + r_px + 4))
        ys, xs = np.mgrid[y0 * ss : y1 * ss, x0 * ss : x1 * ss].astype(np.float64)
        xs = (xs + 0.5) / ss - 0.5
        ys = (ys + 0.5) / ss - 0.5
        if K is None:
            nx, ny = (xs - cx) / r_px, (ys - cy) / r_px
            inside = nx**2 + ny**2 < 1
            N = np.stack([nx, ny, -np.sqrt(np.clip(1 - nx**2 - ny**2, 0, 1))], -1)
            v = np.array([0, 0, -1.0])
            P = None
        else:
            ray = np.stack(
                [(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1
            )
            ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
            b = ray @ c
            disc = b**2 - (c @ c - R**2)
            inside = disc > 0
            s = b - np.sqrt(np.clip(disc, 0, None))
            P = s[..., None] * ray
            N = (P - c) / R
            v = -ray
        ndv = np.sum(N * v, -1, keepdims=True)
        refl = 2 * ndv * N - v
        if light_dir is not None:
            L = _unit(light_dir)[None, None, :]
        else:
            L = np.asarray(light_pos, float) - P
            L /= np.linalg.norm(L, axis=-1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip(np.sum(refl * L, -1), -1, 1)))
        val = 0.05 * np.clip(np.sum(N * L, -1), 0, None) + gain * np.exp(-((ang / lobe_deg) ** 2))
        box = np.where(inside, 0.1 + val, 0.02)
        hh, ww = y1 - y0, x1 - x0
        img[y0:y1, x0:x1] = box.reshape(hh, ss, ww, ss).mean(axis=(1, 3))
    return np.clip(img, 0, 1).astype(np.float32)


@pytest.mark.parametrize("light", [(0.3, -0.2, -1.0), (-0.6, 0.1, -0.8), (0.0, 0.0, -1.0)])
def test_light_direction_orthographic(light):
    img = _render_spheres([(100.0, 100.0, 80.0)], light_dir=light, shape=(200, 200), K=None)
    d = light_direction_from_sphere(img, (100.0, 100.0), 80.0)
    assert abs(np.linalg.norm(d) - 1) < 1e-9
    assert angular_distance_deg(d, _unit(light)) < 0.5


def test_light_direction_perspective_and_saturated():
    c = np.array([150.0, -80.0, 900.0])
    light = (0.4, -0.5, -1.0)
    img = _render_spheres([(c, 30.0)], light_dir=light, gain=4.0)  # clipped highlight
    # The circle an operator would click: the outline's fit.
    out = refine_sphere_circle(img, (1200 + 2400 * c[0] / c[2], 800 + 2400 * c[1] / c[2], 80))
    cx, cy, r = out.circle_px
    assert find_highlight(img, out.circle_px).saturated
    d = light_direction_from_sphere(img, (cx, cy), r, K)
    assert angular_distance_deg(d, _unit(light)) < 0.5


def test_sphere_without_highlight_is_an_error_saying_so():
    img = _render_spheres([(100.0, 100.0, 80.0)], light_dir=(0, 0, 1.0), shape=(200, 200), K=None)
    with pytest.raises(InputError, match="no highlight"):
        light_direction_from_sphere(img, (100.0, 100.0), 80.0)


def test_overexposed_sphere_is_reported():
    img = _render_spheres(
        [(100.0, 100.0, 80.0)], light_dir=(0.2, 0, -1.0), shape=(200, 200), K=None
    )
    img = np.clip(img * 20, 0, 1)
    hl = find_highlight(img, (100.0, 100.0, 80.0))
    assert hl.xy_px is None and "overexposed" in hl.reason


def test_two_highlights_are_ambiguous():
    a = _render_spheres([(100.0, 100.0, 80.0)], light_dir=(0.3, 0, -1.0), shape=(200, 200), K=None)
    b = _render_spheres([(100.0, 100.0, 80.0)], light_dir=(-0.3, 0, -1.0), shape=(200, 200), K=None)
    hl = find_highlight(np.maximum(a, b), (100.0, 100.0, 80.0))
    assert hl.xy_px is None and "ambiguous" in hl.reason


def test_sphere_centre_from_its_outline():
    c = np.array([300.0, 200.0, 1000.0])  # well off-axis: its image is an ellipse
    img = _render_spheres([(c, 28.6)], light_dir=(0, 0, -1.0))
    u = 1200 + 2400 * c[0] / c[2]
    v = 800 + 2400 * c[1] / c[2]
    out = refine_sphere_circle(img, (u + 2.0, v - 1.5, 2400 * 28.6 / 1000 + 2))
    est = sphere_center_from_rim(out.rim_px, 57.2, K)
    assert np.linalg.norm(est - c) < 0.002 * np.linalg.norm(c)


def test_closest_point_of_rays_closed_form():
    x = np.array([10.0, -20.0, 300.0])
    rng = np.random.default_rng(0)
    o = rng.normal(0, 100, (5, 3))
    p, res = closest_point_to_rays(o, x - o)
    np.testing.assert_allclose(p, x, atol=1e-9)
    assert res < 1e-9
    # Two skew lines: the midpoint of their common perpendicular, residual half the gap.
    p, res = closest_point_to_rays(
        np.array([[0, 0, 0.0], [0, 0, 2.0]]), np.array([[1, 0, 0.0], [0, 1, 0.0]])
    )
    np.testing.assert_allclose(p, [0, 0, 1.0], atol=1e-12)
    assert abs(res - 1.0) < 1e-12
    with pytest.raises(ValueError, match="parallel"):
        closest_point_to_rays(np.array([[0, 0, 0.0], [0, 1, 0.0]]), np.array([[1, 0, 0.0]] * 2))


def test_flash_position_from_three_spheres():
    spheres_true = [
        (np.array([-250.0, 150.0, 1000.0]), 28.6),
        (np.array([250.0, 160.0, 1010.0]), 28.6),
        (np.array([0.0, -180.0, 950.0]), 28.6),
    ]
    flash = np.array([400.0, -600.0, 300.0])
    img = _render_spheres(spheres_true, light_pos=flash, gain=3.0)
    geo = []
    for j, (c, R) in enumerate(spheres_true):
        click = (1200 + 2400 * c[0] / c[2] + 1, 800 + 2400 * c[1] / c[2] - 1, 2400 * R / c[2])
        out = refine_sphere_circle(img, click)
        geo.append(
            SphereGeometry(f"s{j}", out.circle_px, sphere_center_from_rim(out.rim_px, 2 * R, K), R)
        )
    est = estimate_flash(img, geo, K)
    assert est.position_mm is not None, est.reason
    assert np.linalg.norm(est.position_mm - flash) < 0.02 * np.linalg.norm(
        flash - spheres_true[0][0]
    )
    assert all(s["used"] for s in est.spheres.values())


def test_flash_needs_two_highlights():
    c = np.array([0.0, 0.0, 1000.0])
    img = _render_spheres([(c, 28.6)], light_pos=(300.0, -300.0, 200.0), gain=3.0)
    r = 2400 * 28.6 / 1000
    geo = [
        SphereGeometry("s0", (1200.0, 800.0, r), c, 28.6),
        SphereGeometry("s1", (300.0, 300.0, r), c + [-375, -200, 0], 28.6),
    ]
    est = estimate_flash(img, geo, K)
    assert est.position_mm is None and "2 are needed" in est.reason
    assert est.spheres["s0"]["used"] and not est.spheres["s1"]["used"]
    assert "no highlight" in est.spheres["s1"]["reason"]


def test_fit_circle_ignores_outliers():
    t = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    p = np.c_[50 + 20 * np.cos(t), 40 + 20 * np.sin(t)]
    p[:8] += 6.0
    cx, cy, r = fit_circle(p)
    np.testing.assert_allclose([cx, cy, r], [50, 40, 20], atol=0.05)


def test_jpeg_decoded_sphere_still_found(tmp_path):
    img = _render_spheres(
        [(100.0, 100.0, 80.0)], light_dir=(0.3, -0.2, -1.0), shape=(200, 200), K=None
    )
    ok, buf = cv2.imencode(
        ".jpg", np.round(img * 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90]
    )
    dec = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    d = light_direction_from_sphere(dec, (100.0, 100.0), 80.0)
    assert angular_distance_deg(d, _unit((0.3, -0.2, -1.0))) < 1.0


def test_sphere_centres_refined_on_many_shots():
    from processing.acquire.lights import flash_from_highlights, refine_sphere_centers

    R = 28.6
    true_c = [
        np.array([-250.0, 150.0, 1000.0]),
        np.array([250.0, 160.0, 1000.0]),
        np.array([240.0, -170.0, 1000.0]),
        np.array([-240.0, -160.0, 1000.0]),
    ]
    flashes = [np.array(f) for f in ([400, -600, 300.0], [-500, 300, 200.0], [100, 700, 400.0],
                                     [-300, -500, 100.0], [600, 200, 250.0])]  # fmt: skip
    geo = [SphereGeometry(f"s{j}", (0, 0, 1), c, R) for j, c in enumerate(true_c)]
    shots = []
    for f in flashes:
        img = _render_spheres([(c, R) for c in true_c], light_pos=f, gain=3.0, ss=2)
        h = {}
        for sp in geo:
            c = sp.center_mm
            circle = (1200 + 2400 * c[0] / c[2], 800 + 2400 * c[1] / c[2], 2400 * R / c[2])
            h[sp.id] = find_highlight(img, circle).xy_px
        shots.append(h)
    rng = np.random.default_rng(0)
    off = [SphereGeometry(s.id, s.circle_px, s.center_mm + np.r_[rng.uniform(-1, 1, 2), 0], R)
           for s in geo]  # fmt: skip

    def err(spheres):
        e = [np.linalg.norm(flash_from_highlights(h, spheres, K).position_mm - f)
             for h, f in zip(shots, flashes, strict=True)]  # fmt: skip
        return float(np.median(e))

    refined, info = refine_sphere_centers(off, shots, K, None, np.array([0, 0, -1.0]))
    assert info["shots_used"] == 5 and info["rms_after_mm"] < info["rms_before_mm"]
    assert err(refined) < 0.5 * err(off)


def test_dark_balls_outlines_on_the_virtual_rig(tmp_path):
    """The rig's dark glossy balls darken toward their limb, against a dark cloth: their steepest
    fall lies inside the silhouette (a gradient peak found them 2.5-3.4 px too small, which the
    silhouette cone turns into centres 53-80 mm too far). Truth: the rig's own projection."""
    from processing.formats.photos import read_photo
    from processing.synth.rig import VirtualRig

    rig = VirtualRig("knit", seed=11, image_size=(1600, 1072), texture_size=32, path_shots=30)
    data, _ = rig.capture(0)
    (tmp_path / "shot.jpg").write_bytes(data)
    photo = read_photo(tmp_path / "shot.jpg").pixels
    truth, clicks = rig.truth(), rig.clicked_target(1.0)
    K, dist = np.array(truth["K"]), np.array(truth["dist"])
    for s, c in zip(truth["spheres"], clicks["spheres"], strict=True):
        out = refine_sphere_circle(photo, tuple(c["circle_px"]))
        assert not out.notes
        assert abs(out.circle_px[2] - s["circle_px"][2]) < 0.6, s["id"]
        centre = np.array(s["center_camera_mm"])
        est = sphere_center_from_rim(out.rim_px, s["diameter_mm"], K, dist)
        depth_err = (est - centre) @ centre / np.linalg.norm(centre)
        assert abs(depth_err) < 8.0, (s["id"], depth_err)  # of 1100 mm, from the outline alone
        assert np.hypot(*(np.array(out.circle_px[:2]) - s["circle_px"][:2])) < 0.8


def test_a_sphere_the_table_and_its_outline_disagree_on_is_named():
    from processing.acquire.lights import locate_sphere

    c = np.array([200.0, -150.0, 1000.0])
    img = _render_spheres([(c, 28.6)], light_dir=(0.2, 0.1, -1.0))
    click = (1200 + 2400 * c[0] / c[2] + 1.5, 800 + 2400 * c[1] / c[2] - 1.0, 2400 * 28.6 / 1000)
    table = (c + [0, 0, 28.6], np.array([0, 0, -1.0]), 0.0)  # the plane it rests on
    geo, notes = locate_sphere(img, "s0", click, 57.2, K, None, table=table)
    assert np.linalg.norm(geo.center_mm - c) < 0.5
    assert not any("outline puts it" in n for n in notes), notes
    # a wrong diameter: the table still places it, the outline says it is elsewhere
    _, notes = locate_sphere(img, "s0", click, 50.0, K, None, table=table)
    assert any("outline puts it" in n and "nearer" in n and "50 mm" in n for n in notes), notes


def test_no_edge_keeps_the_click_with_a_note():
    rng = np.random.default_rng(4)
    for img in (np.full((300, 300), 0.2, np.float32),
                (0.2 + 0.01 * rng.standard_normal((300, 300))).astype(np.float32)):  # fmt: skip
        out = refine_sphere_circle(img, (150.0, 150.0, 50.0))
        assert out.circle_px == (150.0, 150.0, 50.0)
        assert out.notes and "not clear" in out.notes[0]
