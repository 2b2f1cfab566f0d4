"""Virtual materials: closed forms, shadowing, masking, tileability, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from processing.directions import BONN81, to_vector
from processing.synth import materials
from processing.synth.materials import MATERIALS, get_material, write_dense_btf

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
