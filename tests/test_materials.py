"""Virtual materials: closed forms, shadowing, masking, tileability, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from processing.core.directions import BONN81, to_vector
from processing.synth import materials
from processing.synth.materials import MATERIALS, get_material, write_dense_btf
from tests._box_blur import box_blur

FABRICS = ("knit", "corduroy", "carpet", "plaster")


def test_the_catalogue_has_the_required_materials():
    assert set(MATERIALS) >= {"knit", "corduroy", "carpet", "plaster", "flat"}


def test_unknown_material_lists_the_known_ones():
    with pytest.raises(ValueError, match="knit.*corduroy"):
        get_material("velvet")


def test_bad_directions_and_sizes_are_rejected():
    m = get_material("flat")
    with pytest.raises(ValueError, match="θ"):
        m.render((95, 0), (0, 0), 8)
    with pytest.raises(ValueError, match="size"):
        m.render((0, 0), (0, 0), 0)


def _blinn_phong_reference(light, view):
    # Written out from the documented parameters of `flat` (docs/materials.md): albedo
    # (0.5, 0.4, 0.3) plus 0.25·cos^30 of the half-vector angle, for θ_i ≤ 88°.
    lv = to_vector(*light)
    vv = to_vector(*view)
    h = (lv + vv) / np.linalg.norm(lv + vv)
    return np.array([0.5, 0.4, 0.3]) + 0.25 * h[2] ** 30


@pytest.mark.parametrize(
    ("light", "view"),
    [((0, 0), (0, 0)), ((30, 40), (45, 220)), ((60, 0), (60, 180)), ((75, 90), (15, 300))],
)
def test_flat_slices_equal_their_closed_form(light, view):
    m = get_material("flat")
    img = m.render(light, view, 16)
    closed = m.flat_closed_form(light, view)
    np.testing.assert_allclose(closed, _blinn_phong_reference(light, view), rtol=1e-5)
    np.testing.assert_allclose(img, np.broadcast_to(closed, img.shape), rtol=1e-5, atol=1e-6)


def test_render_many_equals_render_one_by_one():
    m = get_material("knit")
    lights = [(0, 0), (45, 120), (75, 300)]
    many = m.render_many(lights, (30, 60), 32)
    for lt, img in zip(lights, many, strict=True):
        np.testing.assert_allclose(img, m.render(lt, (30, 60), 32), rtol=1e-5, atol=1e-6)


def test_rendering_is_deterministic_in_name_and_seed():
    a = get_material("carpet", seed=3).render((45, 10), (30, 200), 32)
    # a second, independent generation (bypassing the cache) gives the same slice
    fresh = materials._cached_material.__wrapped__("carpet", 3)
    again = fresh.render((45, 10), (30, 200), 32)
    np.testing.assert_array_equal(a, again)
    other = get_material("carpet", seed=4).render((45, 10), (30, 200), 32)
    assert np.abs(a - other).mean() > 0.01


class _ListWriter:
    def __init__(self):
        self.items = []

    def write(self, ti, pi, tv, pv, image):
        self.items.append(((ti, pi, tv, pv), image.shape, image.dtype))


def test_write_dense_btf_streams_every_pair():
    w = _ListWriter()
    seen = []
    n = write_dense_btf(
        get_material("flat"), BONN81[:5], BONN81[:3], 8, w, progress=lambda p: seen.append(p)
    )
    assert n == 15 and len(w.items) == 15
    assert {it[0][2:] for it in w.items} == {tuple(v) for v in BONN81[:3]}
    assert all(s == (8, 8, 3) and d == np.float32 for _, s, d in w.items)
    assert seen[-1].done == seen[-1].total == 15


def _luminance(img):
    return img @ np.array([0.2126, 0.7152, 0.0722], np.float32)


@pytest.mark.parametrize("name", FABRICS)
def test_shadowed_fraction_grows_with_light_theta(name):
    m = get_material(name)
    # light across corduroy's ribs (φ = 0) so that the grooves can be shadowed
    fractions = [
        float((m.light_visibility((t, 0), (0, 0), 48) < 0.5).mean()) for t in (0, 30, 45, 60, 75)
    ]
    assert fractions[0] == 0.0
    assert all(b >= a for a, b in zip(fractions, fractions[1:], strict=False)), fractions
    assert fractions[-1] > 0.015, fractions


def _brute_force_shadowed(m, u, v, light, steps=200, reach=0.25):
    """Independent shadow test: march from each surface point toward the light on the finest
    height field and report whether anything lies above the ray (from one texel out, so that
    a steep flank facing away from the light does not count as its own shadow)."""
    theta, phi = np.radians(light)
    d = np.array([np.cos(phi), np.sin(phi)])
    h0 = m.height_at(u, v)
    blocked = np.zeros(u.shape, bool)
    for s in np.linspace(1.0 / m.resolution, reach, steps):
        ray_h = h0 + s / np.tan(theta)
        blocked |= m.height_at(u + s * d[0], v + s * d[1]) > ray_h + 1e-4
    return blocked


@pytest.mark.parametrize(("name", "light"), [("carpet", (60, 30)), ("corduroy", (60, 0))])
def test_cast_shadows_agree_with_a_brute_force_ray_cast(name, light):
    m = get_material(name)
    size, ss = 128, 2
    vis = m.light_visibility(light, (0, 0), size, supersample=ss)
    c = (np.arange(size * ss) + 0.5) / (size * ss)
    u, v = np.meshgrid(c, c)
    brute = _brute_force_shadowed(m, u, v, light).astype(float)
    brute = brute.reshape(size, ss, size, ss).mean(axis=(1, 3))
    # horizon maps (24 azimuths, sampled distances, a soft 2° edge) against a dense march:
    # the shadowed fractions agree within 7 points, 90 % of the texels agree, and the
    # shadow patterns correlate (measured: 0.93 to 0.95 agreement, 0.92 to 0.93 correlation)
    assert abs((1 - vis).mean() - brute.mean()) < 0.07, ((1 - vis).mean(), brute.mean())
    assert ((vis < 0.5) == (brute > 0.5)).mean() > 0.9
    assert np.corrcoef(1 - vis.ravel(), brute.ravel())[0, 1] > 0.85


@pytest.mark.parametrize("name", ["knit", "carpet"])
@pytest.mark.parametrize("light", [(45, 0), (60, 0)])
def test_masking_at_60_degrees_makes_the_texture_brighter_and_flatter(name, light):
    m = get_material(name)
    top = _luminance(m.render(light, (0, 0), 64))
    side = _luminance(m.render(light, (60, 0), 64))
    # brighter: the shadowed valleys hide behind the yarn / fibre tips
    assert side.mean() > 1.1 * top.mean(), (top.mean(), side.mean())
    # lower contrast: the coefficient of variation drops, the dark tail fills in
    assert side.std() / side.mean() < 0.9 * top.std() / top.mean()
    assert np.percentile(side, 10) > np.percentile(top, 10)


def _high_frequency_fraction(img):
    x = _luminance(img)
    x = x - x.mean()
    n = x.shape[0]
    power = np.abs(np.fft.fft2(x)) ** 2
    f = np.fft.fftfreq(n) * n
    k = np.hypot(*np.meshgrid(f, f))
    return power[k > n / 8].sum() / power.sum()


@pytest.mark.parametrize("name", FABRICS)
def test_high_frequency_energy_drops_toward_grazing_views(name):
    m = get_material(name)
    hf = [_high_frequency_fraction(m.render((30, 90), (tv, 0), 64)) for tv in (0, 30, 60, 75)]
    assert all(b <= a * 1.01 for a, b in zip(hf, hf[1:], strict=False)), hf
    assert hf[-1] < 0.95 * hf[0], hf


def _seam_ratio(img, axis):
    """The wrap-around step over the largest interior step between neighbouring lines."""
    d = np.abs(np.diff(img, axis=axis)).mean(axis=tuple(a for a in (0, 1, 2) if a != axis))
    seam = np.abs(np.take(img, 0, axis=axis) - np.take(img, -1, axis=axis)).mean()
    return seam / d.max()


@pytest.mark.parametrize("name", FABRICS)
def test_slices_tile_without_a_seam(name):
    # a grazing view: the parallax shift and the footprint blur must wrap around too
    img = get_material(name).render((45, 30), (60, 20), 64)
    for axis in (0, 1):
        # the wrap-around step is one more interior step: within the interior's range
        assert _seam_ratio(img, axis) <= 1.05, axis
    # the check can fail: the same texture under a light falloff across the board (as in a
    # photograph, which does not tile) shows a seam
    falloff = np.linspace(0.5, 1.5, 64, dtype=np.float32)[None, :, None]
    assert _seam_ratio(img * falloff, 1) > 1.05


def test_corduroy_is_anisotropic_phi_matters():
    # The ribs run along the board's y axis: a light across them (φ 0 or 180) shadows the
    # grooves, a light along them (φ 90 or 270) meets a profile that does not change along its
    # path, so only the pile can shadow.
    m = get_material("corduroy")
    across = [(m.light_visibility((60, p), (0, 0), 48) < 0.5).mean() for p in (0, 180)]
    along = [(m.light_visibility((60, p), (0, 0), 48) < 0.5).mean() for p in (90, 270)]
    assert min(across) > 0.1, across
    assert max(along) < 0.2 * min(across), (across, along)
    # and the view azimuth matters as well: the ribs mask each other only seen across
    hf = [_high_frequency_fraction(m.render((0, 0), (75, p), 48)) for p in (0, 90)]
    assert hf[0] < hf[1], hf


def test_a_view_renderer_gives_the_slices_render_gives(monkeypatch):
    """One marching of the view rays serves any number of lights, in any order, with the
    horizon lookups evicted and fetched again: always the very slice of render()."""
    m = get_material("knit", seed=2)
    view = (60.0, 126.0)
    lights = [(40.0, 10.0), (70.0, 200.0), (40.0, 10.0), (20.0, 300.0), (55.0, 95.0)]
    renderer = m.view_renderer(view, 32)
    rays = (32 * renderer.supersample) ** 2
    # a cache of one azimuth's lookups: every light evicts what the one before it fetched
    monkeypatch.setattr(materials, "_HORIZON_CACHE_BYTES", rays * 4 * 1.5)
    for light in lights:
        np.testing.assert_array_equal(renderer.render(light), m.render(light, view, 32))
    assert len(renderer._hit.horizon_cache) == 1
    with pytest.raises(ValueError, match="light"):
        renderer.render((95.0, 0.0))


@pytest.mark.parametrize("phi_deg", [0.0, 36.0, 90.0])
def test_the_footprint_factor_blurs_by_its_box_along_the_view_azimuth(phi_deg):
    # a camera of f texels a pixel: a 60° view is the blur-free view blurred by a box of
    # f (1/cos 60° − 1) = f texels along φ_v. Against that box applied exactly on the 32² grid
    # (the rig blurs its supersampled rays, then averages them): measured 0.37-0.52 of the
    # change with f = 1, 0.15-0.36 with f = 2
    light, view = (30.0, 10.0), (60.0, phi_deg)
    free = get_material("knit", footprint_texels=0.0).render(light, view, 32)
    for f, bound in ((1.0, 0.6), (2.0, 0.45)):
        img = get_material("knit", footprint_texels=f).render(light, view, 32)
        change = np.sqrt(((img - free) ** 2).mean())
        err = np.sqrt(((img - box_blur(free, f, phi_deg)) ** 2).mean())
        assert change > 0.005 and err < bound * change, (f, err, change)


def test_the_rigs_camera_is_the_default_and_the_top_view_has_no_footprint():
    assert get_material("knit", footprint_texels=1.0) is get_material("knit")
    free = get_material("knit", footprint_texels=0.0)
    assert free.footprint_texels == 0.0 and "footprint_texels=0.0" in repr(free)
    np.testing.assert_array_equal(
        free.render((30.0, 10.0), (0.0, 0.0), 32),
        get_material("knit").render((30.0, 10.0), (0.0, 0.0), 32),
    )
    with pytest.raises(ValueError, match="footprint_texels"):
        get_material("knit", footprint_texels=-1.0)
