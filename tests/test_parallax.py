"""Parallax: relief from photometric stereo, and the texture displaced for a view."""

from __future__ import annotations

import numpy as np
import pytest

from processing.btf.parallax import displace, height_field, remap_tables
from processing.core.directions import BONN81, to_vector

S = 64


def _relief():
    """A periodic relief (texels) and its exact slopes: two sinusoids, 3 texels of amplitude."""
    y, x = np.mgrid[0:S, 0:S].astype(np.float64)
    kx, ky = 2 * np.pi * 2 / S, 2 * np.pi * 3 / S
    h = 3.0 * np.sin(kx * x) + 2.0 * np.cos(ky * y + 0.5)
    hx = 3.0 * kx * np.cos(kx * x)
    hy = -2.0 * ky * np.sin(ky * y + 0.5)
    return h - h.mean(), hx, hy


def _lambertian_slices(hx, hy, lights, albedo=0.6):
    n = np.stack([-hx, -hy, np.ones_like(hx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    out = []
    for lt in lights:
        lv = to_vector(lt[0], lt[1])
        # BTF values are pi L / E: rho (n . l) / cos theta_i
        v = albedo * np.maximum(n @ lv, 0.0) / lv[2]
        out.append(np.repeat(v[..., None], 3, -1).astype(np.float32))
    return out


def test_photometric_stereo_recovers_a_known_relief():
    h, hx, hy = _relief()
    lights = BONN81[(BONN81[:, 0] > 0) & (BONN81[:, 0] <= 45)]
    got = height_field(_lambertian_slices(hx, hy, lights), lights)
    assert got is not None
    np.testing.assert_allclose(got, h, atol=0.02 * np.ptp(h))


def test_flat_or_underdetermined_gives_no_relief():
    flat = [np.full((S, S, 3), 0.5, np.float32) for _ in range(20)]
    h = height_field(flat, BONN81[1:21])
    assert h is not None and np.abs(h).max() < 1e-6
    img = np.random.default_rng(0).uniform(size=(S, S, 3)).astype(np.float32)
    assert displace(img, h, (60.0, 30.0)) is img
    # collinear lights: no normal can be solved for
    line = np.array([[30.0, 0.0], [45.0, 0.0], [60.0, 0.0]])
    assert height_field(flat[:3], line) is None


@pytest.mark.parametrize("view", [(45.0, 0.0), (60.0, 90.0), (60.0, 200.0)])
def test_displacement_follows_the_ray_to_the_surface(view):
    h, _, _ = _relief()
    h = (0.4 * h).astype(np.float32)  # gentle enough that nothing is occluded at 60°
    y, x = np.mgrid[0:S, 0:S].astype(np.float64)
    # images holding their own (periodic) coordinates show where each texel was sampled
    a = 2 * np.pi / S
    got = []
    for c in (x, y):
        img = np.stack([np.cos(a * c), np.sin(a * c), np.zeros_like(c)], -1).astype(np.float32)
        out = displace(img, h, view)
        got.append(np.arctan2(out[..., 1], out[..., 0]) / a)
    t = np.tan(np.radians(view[0]))
    d = np.array([np.cos(np.radians(view[1])), np.sin(np.radians(view[1]))]) * t
    shift = np.stack([got[0] - x, got[1] - y], -1)
    shift = (shift + S / 2) % S - S / 2  # wrapped around the tile
    tau = shift @ d / (d @ d)  # the height at which each ray met the surface
    # along the view azimuth only (remap's sub-texel grid is 1/32), and the surface is there
    np.testing.assert_allclose(shift, tau[..., None] * d, atol=0.05)
    from scipy.ndimage import map_coordinates

    h_hit = map_coordinates(
        h, [(y + shift[..., 1]) % S, (x + shift[..., 0]) % S], order=1, mode="grid-wrap"
    )
    assert np.abs(h_hit - tau).max() < 0.1
    # and the displacement is as large as the relief: tan θ times the height
    assert np.abs(tau).max() > 0.8 * np.abs(h).max()


def test_shadowed_observations_do_not_flatten_the_relief():
    h, hx, hy = _relief()
    lights = BONN81[(BONN81[:, 0] > 0) & (BONN81[:, 0] <= 60)]
    slices = _lambertian_slices(hx, hy, lights)
    # cast shadows: a fifth of the (texel, light) observations get only a translucent floor
    rng = np.random.default_rng(3)
    for img in slices:
        img[rng.uniform(size=(S, S)) < 0.2] *= 0.12
    lum = np.stack([im[..., 0] for im in slices]).reshape(len(lights), -1).astype(np.float64)
    lv = to_vector(lights[:, 0], lights[:, 1])
    plain = np.linalg.lstsq(lv, lum * lv[:, 2, None], rcond=None)[0]
    from processing.btf.parallax import _normals_robust

    robust = _normals_robust(lv, lum)
    n_true = np.stack([-hx, -hy, np.ones_like(hx)]).reshape(3, -1)
    n_true /= np.linalg.norm(n_true, axis=0)

    def err_deg(g):
        n = g / np.linalg.norm(g, axis=0)
        return np.degrees(np.arccos(np.clip((n * n_true).sum(axis=0), -1, 1)))

    assert np.median(err_deg(plain)) > 2.0  # least squares is pulled off by the shadows
    assert np.percentile(err_deg(robust), 95) < 0.5
    got = height_field(slices, lights)
    np.testing.assert_allclose(got, h, atol=0.03 * np.ptp(h))


@pytest.mark.parametrize("true_scale", [2.0, 0.7])
def test_the_relief_is_calibrated_by_the_parallax_between_views(true_scale):
    from processing.btf.parallax import relief_scale

    h, _, _ = _relief()
    h = (0.4 * h).astype(np.float32)
    rng = np.random.default_rng(5)
    # a textured top view; the oblique views see it over the true relief (the ray geometry
    # that test_displacement_follows_the_ray_to_the_surface checks)
    top = np.repeat(rng.uniform(0.1, 0.9, size=(S, S, 1)), 3, axis=-1).astype(np.float32)
    import cv2

    top = cv2.GaussianBlur(top, (0, 0), 1.0)
    views = [(45.0, 30.0), (60.0, 150.0), (60.0, 270.0)]
    pairs = [(top, displace(top, np.float32(true_scale) * h, v), v) for v in views]
    assert relief_scale(h, pairs) == pytest.approx(true_scale, rel=0.05)
    assert relief_scale(h, []) == 1.0
    # views that show no parallax at all (a relief the photometric stereo made up) turn it off
    assert relief_scale(h, [(top, top, v) for v in views]) == 0.0


def test_each_views_remap_tables_are_computed_once_and_change_nothing(monkeypatch):
    from processing.btf import reconstruct
    from tests._btf_job_helpers import measured_set, top_view_images_only

    # the top view's images only: the displaced top view is ours's base (with every view's
    # images, the views' own blend is)
    measured = top_view_images_only(measured_set(16))
    calls = []

    def counted(height, view):
        calls.append(view)
        return remap_tables(height, view)

    monkeypatch.setattr(reconstruct, "remap_tables", counted)
    lights = [(30.0, 45.0), (60.0, 200.0)]
    views = [(60.0, 0.0), (60.0, 120.0), (75.0, 300.0)]
    kept = reconstruct.Reconstructor(measured)
    got = [kept.slice(lt, v) for lt in lights for v in views]
    assert len(calls) == len(views)  # once a view, for every light
    assert all(kept.remap_tables(v) is not None for v in views)  # there is relief to displace
    assert len(calls) == len(views)
    calls.clear()
    afresh = reconstruct.Reconstructor(measured)
    afresh.tables_budget_bytes = 0  # nothing kept: every slice computes its view's tables
    for g, (lt, v) in zip(got, [(lt, v) for lt in lights for v in views], strict=True):
        assert np.array_equal(afresh.slice(lt, v), g)
    assert len(calls) == len(lights) * len(views)


def test_the_calibration_travels_with_the_set_to_engines_without_the_oblique_images():
    # A reconstruction loads the top view's images only, and a stats BTF keeps only those: the
    # relief's calibration, made from a few oblique images, must travel in the set, or those
    # faces would displace by another height than the engine that saw every image.
    import dataclasses

    from processing.btf import reconstruct
    from processing.core.errors import InputError
    from tests._btf_job_helpers import measured_set

    full = measured_set(16)
    top = full.top_view_id()
    only_top = dataclasses.replace(
        full,
        slices=[s if s.view_id == top else dataclasses.replace(s, image=None) for s in full.slices],
    )
    pairs = [((30.0, 45.0), (60.0, 0.0)), ((60.0, 200.0), (75.0, 300.0))]
    assert reconstruct.Reconstructor(full).height is not None  # there is relief to displace
    # the calibration the engine that saw every image makes, on the top view's images
    calibrated = reconstruct.with_relief_scale(full)
    want = [
        reconstruct.Reconstructor(dataclasses.replace(only_top, meta=calibrated.meta)).slice(*p)
        for p in pairs
    ]
    carried = reconstruct.with_relief_scale(only_top, lambda i: full.slices[i].image)
    assert carried.meta["relief_scale"] == calibrated.meta["relief_scale"]
    assert carried.meta["relief_scale"] != 1.0  # the calibration did move the relief
    for p, w in zip(pairs, want, strict=True):
        assert np.array_equal(reconstruct.Reconstructor(carried).slice(*p), w)
    # without it, the top view alone cannot calibrate: another relief, other slices
    assert not np.array_equal(reconstruct.Reconstructor(only_top).slice(*pairs[0]), want[0])
    bad = dataclasses.replace(full, meta={**full.meta, "relief_scale": "tall"})
    with pytest.raises(InputError, match="relief_scale"):
        _ = reconstruct.Reconstructor(bad).height
