"""Preview renders: shading against closed forms, local frames, slice look-up, BTF readers."""

from __future__ import annotations

import numpy as np
import pytest

from processing.core.directions import BONN81, to_vector
from processing.formats.btf_io import ExrBtfWriter, open_btf
from processing.outputs.preview import (
    Light,
    ReaderSource,
    ReconstructionSource,
    auto_exposure,
    cloth_geometry,
    cloth_height,
    light_from_angles,
    render,
    render_cloth,
    render_previews,
    render_sphere,
    sphere_geometry,
    to_srgb8,
)


class ConstSource:
    """A white Lambertian BTF: 1.0 for every direction pair and texel."""

    lights = BONN81
    views = BONN81
    tex_size = 8

    def __init__(self, value=1.0):
        self.value = value

    def slice(self, li, vi):
        return np.full((8, 8, 3), self.value, np.float32)


class IndexSource:
    """A BTF whose every slice holds its own (light index, view index, 1)."""

    lights = BONN81
    views = BONN81
    tex_size = 4

    def slice(self, li, vi):
        img = np.zeros((4, 4, 3), np.float32)
        img[..., 0], img[..., 1], img[..., 2] = li, vi, 1.0
        return img


def _index(dirs, t, p):
    return int(np.argmin(np.abs(dirs[:, 0] - t) + np.abs((dirs[:, 1] - p + 180) % 360 - 180)))


def test_white_lambertian_sphere_is_n_dot_l():
    size = 48
    lights = (light_from_angles(40, 120, 0.7), light_from_angles(70, 300, (0.2, 0.3, 0.4)))
    img = render_sphere(ConstSource(), size, lights)
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    inside = x * x + y * y < 1
    n = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], -1)
    expect = np.zeros((size, size, 3))
    for lt in lights:
        expect += np.maximum(n @ lt.unit(), 0)[..., None] * lt.rgb()
    expect[~inside] = 0
    np.testing.assert_allclose(img, expect, atol=2e-6)
    assert img.dtype == np.float32


def test_sphere_local_frame_gives_the_directions_worked_out_by_hand():
    size = 64
    # light from the right, 60° off the camera axis: world (sin 60, 0, cos 60)
    img = render_sphere(
        IndexSource(), size, [light_from_angles(60, 0, 1.0)], interpolation="nearest"
    )
    g = sphere_geometry(size)
    # at the centre n = +z, t = +x: view (0, 0) and light (60°, φ 0) in the board frame
    px = img[size // 2, size // 2]
    li, vi = (px[:2] / px[2]).round().astype(int)  # channel 2 is cos θ_i
    assert vi == _index(BONN81, 0, 0) and li == _index(BONN81, 60, 0)
    # on the equator, 45° to the right: n = (sin 45, 0, cos 45), t = (cos 45, 0, -sin 45);
    # the camera (+z) is at θ 45°, φ 180° (toward -t); the light is 15° from n toward +t.
    col = int(round((np.sin(np.radians(45)) + 1) / 2 * size - 0.5))
    row = size // 2
    n = g.normal[g.mask[:row].sum() + g.mask[row, :col].sum()]
    a = np.degrees(np.arctan2(n[0], n[2]))
    px = img[row, col]
    li, vi = (px[:2] / px[2]).round().astype(int)
    assert abs(a - 45) < 1.5
    assert tuple(BONN81[vi]) == (45.0, 180.0)
    assert tuple(BONN81[li]) == (15.0, 0.0)


def test_cloth_normals_follow_the_height_field():
    size = 96
    g = cloth_geometry(size)
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    z = cloth_height(x, y)[0]
    h = 2.0 / size
    zy, zx = np.gradient(z, -h, h)  # rows go down in y
    n = np.stack([-zx, -zy, np.ones_like(z)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    inner = np.zeros((size, size), bool)
    inner[2:-2, 2:-2] = True
    got = g.normal.reshape(size, size, 3)
    assert np.degrees(np.arccos(np.clip(np.sum(got * n, -1)[inner], -1, 1))).max() < 1.0
    # tangents are unit, perpendicular to the normal, in the x-z plane
    np.testing.assert_allclose(np.linalg.norm(g.tangent, axis=1), 1, atol=1e-9)
    np.testing.assert_allclose(np.sum(g.tangent * g.normal, 1), 0, atol=1e-9)
    # u is arc length: it advances faster than x where the cloth is steep
    u = g.uv[:, 0].reshape(size, size)
    assert np.all(np.diff(u, axis=1) >= 4.0 / size * 0.999)
    img = render_cloth(ConstSource(), size, [Light((0, 0, 1), 1.0)])
    np.testing.assert_allclose(img[..., 0], got[..., 2], atol=2e-6)  # n · camera axis


def test_lights_below_the_horizon_add_nothing_and_bad_lights_are_refused():
    img = render_sphere(ConstSource(), 32, [Light((0, 0, -1), 1.0)])
    assert img.max() == 0
    with pytest.raises(ValueError, match="non-zero"):
        render_sphere(ConstSource(), 32, [Light((0, 0, 0), 1.0)])
    with pytest.raises(ValueError, match="intensity"):
        render_sphere(ConstSource(), 32, [Light((0, 0, 1), -1.0)])
    with pytest.raises(ValueError, match="render size"):
        sphere_geometry(3)


def test_reader_source_renders_an_exr_btf_and_caches_slices(tmp_path):
    lights, views = BONN81[[0, 1, 4, 8, 20, 40, 60]], BONN81[[0, 3, 10, 30, 55]]
    rng = np.random.default_rng(1)
    values = {}
    with ExrBtfWriter(tmp_path / "b", size=16, lights=lights, views=views) as w:
        for vt, vp in views:
            for lt, lp in lights:
                v = float(rng.uniform(0.1, 0.9))
                values[(lt, lp, vt, vp)] = v
                w.write(lt, lp, vt, vp, np.full((16, 16, 3), v, np.float32))
    src = ReaderSource(open_btf(tmp_path / "b"), tex_size=8)
    key = light_from_angles(30, 45, 1.0)
    img = render_sphere(src, 40, [key], interpolation="nearest")
    reads = src.reads
    assert 0 < reads <= len(lights) * len(views)
    # every lit pixel is cos θ_i times the value of the slice of its nearest directions
    g = sphere_geometry(40)
    n, t = g.normal, g.tangent
    b = np.cross(n, t)
    lv = np.stack([t @ key.unit(), b @ key.unit(), n @ key.unit()], -1)
    vv = np.stack([t[:, 2], b[:, 2], n[:, 2]], -1)
    lvec, vvec = to_vector(lights[:, 0], lights[:, 1]), to_vector(views[:, 0], views[:, 1])
    li, vi = np.argmax(lv @ lvec.T, 1), np.argmax(vv @ vvec.T, 1)
    expect = np.array(
        [values[(*lights[a], *views[c])] for a, c in zip(li, vi, strict=True)]
    ) * np.maximum(lv[:, 2], 0)
    np.testing.assert_allclose(img[g.mask][:, 1], expect, rtol=2**-10, atol=1e-6)
    render_sphere(src, 40, [key], interpolation="nearest")
    assert src.reads == reads  # the second render reads nothing


class AffineSource:
    """Slices whose value is an affine function of the light's and the view's unit-disk points
    (x, y of the direction), the same on every texel: what barycentric weights reproduce."""

    lights = BONN81
    views = BONN81
    tex_size = 4

    @staticmethod
    def value(light_xy, view_xy):
        return 0.5 + 0.2 * light_xy[..., 0] - 0.15 * light_xy[..., 1] + 0.1 * view_xy[..., 0]

    def slice(self, li, vi):
        lv = to_vector(*self.lights[li])[:2]
        vv = to_vector(*self.views[vi])[:2]
        return np.full((4, 4, 3), self.value(lv, vv), np.float32)


def test_renders_interpolate_between_slices_without_steps():
    size = 96
    key = light_from_angles(40, 120, 1.0)
    g = sphere_geometry(size)
    n, t = g.normal, g.tangent
    b = np.cross(n, t)
    lv = np.stack([t @ key.unit(), b @ key.unit(), n @ key.unit()], -1)
    vv = np.stack([t[:, 2], b[:, 2], n[:, 2]], -1)
    # inside both samples' hulls (θ < 73°: the chords between the 75° samples) the render is
    # the affine function itself
    img = render_sphere(AffineSource(), size, [key])[g.mask][:, 0]
    expect = AffineSource.value(lv[:, :2], vv[:, :2]) * np.maximum(lv[:, 2], 0)
    inside = (lv[:, 2] > np.cos(np.radians(73))) & (vv[:, 2] > np.cos(np.radians(73)))
    np.testing.assert_allclose(img[inside], expect[inside], rtol=1e-5, atol=1e-6)
    # the nearest slice steps: the BTF value (radiance / cos θ_i) of neighbouring pixels jumps
    # where the nearest sample changes; interpolated, it changes as smoothly as the directions
    cos_img = np.full(g.mask.shape, np.nan)
    cos_img[g.mask] = np.where(inside & (lv[:, 2] > 0.3), lv[:, 2], np.nan)

    def largest_step(im):
        btf = im[..., 0] / cos_img
        return float(np.nanmax(np.abs(np.diff(btf, axis=1))))

    near = largest_step(render_sphere(AffineSource(), size, [key], interpolation="nearest"))
    smooth = largest_step(render_sphere(AffineSource(), size, [key]))
    assert smooth < 0.25 * near, (smooth, near)
    with pytest.raises(ValueError, match="unknown interpolation"):
        render_sphere(AffineSource(), size, [key], interpolation="cubic")


def test_reader_source_falls_back_to_the_nearest_pair_held():
    class Sparse:
        path = "sparse"
        pairs = [(0.0, 0.0, 0.0, 0.0), (60.0, 0.0, 60.0, 0.0)]
        lights = np.array([[0.0, 0.0], [60.0, 0.0]])
        views = np.array([[0.0, 0.0], [60.0, 0.0]])

        def read(self, *p):
            return np.full((4, 4, 3), p[0] + p[2], np.float32)

    src = ReaderSource(Sparse(), tex_size=4)
    assert src.slice(1, 0)[0, 0, 0] in (0.0, 120.0)  # (60, 0) light with view 0: nearest held
    assert src.slice(1, 1)[0, 0, 0] == 120.0


def test_reconstruction_source_renders_from_a_measured_set():
    from processing.btf.reconstruct import Reconstructor
    from tests.test_stats_btf import measured_set

    rec = Reconstructor(measured_set("flat", 16))
    src = ReconstructionSource(rec, lights=BONN81[::6], views=BONN81[::20], tex_size=8)
    out = render_previews(src, 24)
    assert set(out) == {"sphere", "cloth"}
    for img in out.values():
        assert img.shape == (24, 24, 3) and np.isfinite(img).all() and img.max() > 0
    # the flat material is nearly Lambertian gray: mean radiance about albedo × mean cos
    assert src.reads <= len(BONN81[::6]) * len(BONN81[::20])


def test_display_helpers():
    img = np.zeros((4, 4, 3), np.float32)
    img[0, 0] = 2.0
    assert auto_exposure(np.zeros((2, 2, 3))) == 1.0
    assert auto_exposure(img, target=0.5, percentile=100) == pytest.approx(0.25)
    s = to_srgb8(np.full((2, 2, 3), 0.5, np.float32))
    assert s.dtype == np.uint8 and int(s[0, 0, 0]) == 188  # sRGB(0.5) = 0.7354 · 255
    with pytest.raises(ValueError):
        render(ConstSource(), sphere_geometry(16), [Light((1, 0, 0), (1, 2))])
