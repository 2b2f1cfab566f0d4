"""Interpolation weights: partition of unity, exact reproduction, continuity, extrapolation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from processing.btf.interpolation import (
    SPLINE_FADE,
    LightInterpolator,
    TwoLevelInterpolator,
    ViewInterpolator,
    group_rings,
)
from processing.core.directions import BONN81, PAPER13, to_disk

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

thetas = st.floats(0.0, 90.0, allow_nan=False)
phis = st.floats(0.0, 360.0, allow_nan=False, exclude_max=True)


def _random_lights(seed: int, n: int, max_theta: float = 80.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # uniform on the cap, so the disk points are well spread
    cos_t = rng.uniform(np.cos(np.radians(max_theta)), 1.0, n)
    return np.column_stack([np.degrees(np.arccos(cos_t)), rng.uniform(0, 360, n)])


LIGHT_SETS = {
    "bonn81": BONN81,
    "random40": _random_lights(1, 40),
    "random13": _random_lights(7, 13, 70.0),
    # a capture whose flash never went low on one side: the disk centre is inside, the hull is
    # lopsided
    "one_sided": np.array([[5, 0], [40, 10], [50, 80], [45, 170], [30, 250], [55, 300]], float),
}


# ---------------------------------------------------------------- light weights


@SETTINGS
@given(name=st.sampled_from(sorted(LIGHT_SETS)), theta=thetas, phi=phis)
def test_light_weights_are_a_convex_partition_of_unity(name, theta, phi):
    li = LightInterpolator(LIGHT_SETS[name])
    idx, w = li.weights(theta, phi)
    assert len(idx) <= 3
    assert np.all(w >= 0)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(name=st.sampled_from(sorted(LIGHT_SETS)), theta=thetas, phi=phis)
def test_light_weights_reproduce_the_disk_point_inside_the_hull(name, theta, phi):
    # Barycentric weights have linear precision: Σ w_i p_i is the target itself.
    lights = LIGHT_SETS[name]
    li = LightInterpolator(lights)
    xy = to_disk(theta, phi)
    hull = ConvexHull(to_disk(lights[:, 0], lights[:, 1]))
    if np.max(hull.equations[:, :2] @ xy + hull.equations[:, 2]) > -1e-9:
        return  # outside (or on) the hull: the next test
    idx, w = li.weights(theta, phi)
    pts = to_disk(lights[idx, 0], lights[idx, 1])
    np.testing.assert_allclose(w @ pts, xy, atol=1e-10)


def _distance_to_polygon_border(xy: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    s = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    return float(np.min(np.linalg.norm(a + s[:, None] * ab - xy, axis=1)))


@SETTINGS
@given(name=st.sampled_from(sorted(LIGHT_SETS)), theta=st.floats(60.0, 90.0), phi=phis)
def test_a_light_outside_the_hull_is_projected_radially_onto_it(name, theta, phi):
    lights = LIGHT_SETS[name]
    pts = to_disk(lights[:, 0], lights[:, 1])
    hull = ConvexHull(pts)
    xy = to_disk(theta, phi)
    if np.max(hull.equations[:, :2] @ xy + hull.equations[:, 2]) <= 1e-9:
        return
    li = LightInterpolator(lights)
    idx, w = li.weights(theta, phi)
    q = w @ pts[idx]
    # on the hull's border ...
    assert _distance_to_polygon_border(q, pts[hull.vertices]) < 1e-9
    # ... on the ray from the disk centre (which every set here holds) through the target
    assert q[0] * xy[1] - q[1] * xy[0] == pytest.approx(0.0, abs=1e-9)
    assert q @ xy > 0
    assert np.linalg.norm(q) < np.linalg.norm(xy)


def test_hull_projection_hand_example():
    # Square hull of half-width sin 30° around the centre: (80°, 0) lands on its right edge.
    lights = np.array([[0, 0]] + [[30, p] for p in (0, 90, 180, 270)], float)
    li = LightInterpolator(lights)
    q = li.project_onto_hull(to_disk(80, 45))
    # the corner-to-corner edge x + y = sin 30° along the diagonal: x = y = 0.25
    np.testing.assert_allclose(q, [0.25, 0.25], atol=1e-12)
    idx, w = li.weights(80, 45)
    assert sorted(idx.tolist()) == [1, 2] and np.allclose(w, 0.5)


@pytest.mark.parametrize("name", sorted(LIGHT_SETS))
def test_light_weights_are_exact_at_each_sample(name):
    lights = LIGHT_SETS[name]
    li = LightInterpolator(lights)
    for k, (t, p) in enumerate(lights):
        dense = li.dense(t, p)
        expected = np.zeros(len(lights))
        expected[k] = 1.0
        np.testing.assert_allclose(dense, expected, atol=1e-9)


@SETTINGS
@given(
    name=st.sampled_from(sorted(LIGHT_SETS)),
    edge=st.integers(0, 10_000),
    s=st.floats(0.05, 0.95),
)
def test_light_weights_are_continuous_across_triangle_borders(name, edge, s):
    lights = LIGHT_SETS[name]
    li = LightInterpolator(lights)
    tri = li._tri
    # an interior edge: shared by two triangles
    pairs = {}
    for simplex in tri.simplices:
        for a, b in ((0, 1), (1, 2), (2, 0)):
            key = tuple(sorted((simplex[a], simplex[b])))
            pairs[key] = pairs.get(key, 0) + 1
    interior = sorted(k for k, c in pairs.items() if c == 2)
    a, b = interior[edge % len(interior)]
    pa, pb = li.points[a], li.points[b]
    mid = (1 - s) * pa + s * pb
    normal = np.array([-(pb - pa)[1], (pb - pa)[0]])
    normal /= np.linalg.norm(normal)
    eps = 1e-8
    wl = _dense_xy(li, mid + eps * normal)
    wr = _dense_xy(li, mid - eps * normal)
    np.testing.assert_allclose(wl, wr, atol=1e-5)
    # and on the edge itself only its two ends carry weight, in the ratio of s
    w0 = _dense_xy(li, mid)
    assert w0[a] == pytest.approx(1 - s, abs=1e-6) and w0[b] == pytest.approx(s, abs=1e-6)


def _dense_xy(li: LightInterpolator, xy: np.ndarray) -> np.ndarray:
    idx, w = li.weights_xy(xy)
    out = np.zeros(len(li))
    out[idx] = w
    return out


def test_light_weights_degenerate_sets():
    one = LightInterpolator([[20, 40]])
    idx, w = one.weights(70, 200)
    assert idx.tolist() == [0] and w.tolist() == [1.0]
    # collinear on the disk (φ 0 and 180 through the centre): linear along the line, clamped
    line = LightInterpolator([[0, 0], [30, 0], [30, 180]])
    f = np.sin(np.radians(15)) / 0.5
    np.testing.assert_allclose(line.dense(15, 0), [1 - f, f, 0], atol=1e-12)
    np.testing.assert_allclose(line.dense(80, 180), [0, 0, 1], atol=1e-12)


def test_coincident_lights_are_a_clear_error():
    with pytest.raises(ValueError, match="coincide"):
        LightInterpolator([[0, 0], [30, 10], [30, 10], [30, 200]])


# ---------------------------------------------------------------- view weights


def test_rings_of_paper13_and_bonn81():
    rings = group_rings(PAPER13)
    assert [len(r.members) for r in rings] == [1, 4, 8]
    assert [r.mean_theta_deg for r in rings] == [0, 30, 60]
    assert [len(r.members) for r in group_rings(BONN81)] == [1, 6, 12, 18, 20, 24]
    # a real capture: θ scattered by a few degrees still forms the rings
    rng = np.random.default_rng(3)
    noisy = PAPER13 + np.column_stack([rng.uniform(0, 3, 13), rng.uniform(-3, 3, 13)])
    assert [len(r.members) for r in group_rings(noisy)] == [1, 4, 8]

    # the outermost ring's θ at an azimuth: its members' θ, interpolated along the ring between
    # them (a capture's outer ring at 58° and 62°: 60° halfway)
    assert ViewInterpolator(PAPER13).rim_theta_deg(123.0) == 60.0
    assert ViewInterpolator(BONN81).rim_theta_deg(7.0) == 75.0
    tilted = np.array(
        [
            [0.0, 0.0],
            [30.0, 0.0],
            [30.0, 120.0],
            [30.0, 240.0],
            [58.0, 0.0],
            [62.0, 90.0],
            [58.0, 180.0],
            [62.0, 270.0],
        ]
    )
    assert ViewInterpolator(tilted).rim_theta_deg(45.0) == pytest.approx(60.0)
    assert ViewInterpolator(tilted).rim_theta_deg(90.0) == pytest.approx(62.0)


def test_view_weights_hand_example():
    # paper13 at (45°, 45°): halfway between the rings; on ring 30 halfway between φ 0 and 90,
    # on ring 60 one sixth of the way from φ 36 to φ 90.
    vi = ViewInterpolator(PAPER13)
    dense = vi.dense(45, 45)
    expected = np.zeros(13)
    expected[1] = expected[2] = 0.25  # (30, 0), (30, 90)
    expected[6] = 0.5 * 5 / 6  # (60, 36)
    expected[7] = 0.5 * 1 / 6  # (60, 90)
    np.testing.assert_allclose(dense, expected, atol=1e-12)


VIEW_SETS = {
    "paper13": PAPER13,
    "bonn81": BONN81,
    "noisy13": PAPER13
    + np.column_stack(
        [np.random.default_rng(5).uniform(0, 4, 13), np.random.default_rng(6).uniform(-5, 5, 13)]
    ),
}


@SETTINGS
@given(name=st.sampled_from(sorted(VIEW_SETS)), theta=thetas, phi=phis)
def test_view_weights_sum_to_one(name, theta, phi):
    idx, w = ViewInterpolator(VIEW_SETS[name]).weights(theta, phi)
    assert len(idx) <= 4
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    outer = ViewInterpolator(VIEW_SETS[name]).rings[-1]
    if theta <= outer.at(phi)[2]:  # inside the outermost ring: a convex combination
        assert np.all(w >= -1e-15)


@pytest.mark.parametrize("along", ["linear", "spline"])
@pytest.mark.parametrize("name", sorted(VIEW_SETS))
def test_view_weights_are_exact_at_each_view(name, along):
    views = VIEW_SETS[name]
    vi = ViewInterpolator(views)
    for k, (t, p) in enumerate(views):
        expected = np.zeros(len(views))
        expected[k] = 1.0
        np.testing.assert_allclose(vi.dense(t, p, along=along), expected, atol=1e-12)


def test_view_weights_kept_are_those_of_a_fresh_interpolator_and_read_only():
    # a BTF asks for each view's weights once a light: one interpolator asked again and again,
    # the settings interleaved, answers as a new one asked once (nothing stale, nothing mixed)
    targets = [(float(t), float(p)) for t, p in BONN81[::7]] + [(75.0, 10.0), (88.0, 200.0)]
    settings_ = [(r, a) for r in ("theta", "stereographic") for a in ("linear", "spline")]
    kept = ViewInterpolator(PAPER13)
    for _ in range(2):
        for t, p in targets:
            for past_rim, along in settings_:
                idx, w = kept.weights(t, p, past_rim, along)
                fresh = ViewInterpolator(PAPER13).weights(t, p, past_rim, along)
                np.testing.assert_array_equal(idx, fresh[0])
                np.testing.assert_array_equal(w, fresh[1])
                assert not idx.flags.writeable and not w.flags.writeable
    with pytest.raises(ValueError, match="unknown extrapolation"):
        kept.weights(30.0, 0.0, "nearest")


@SETTINGS
@given(theta=st.floats(1.0, 89.0), phi=phis)
def test_view_weights_have_linear_precision_in_theta(theta, phi):
    # Rings of one θ each: Σ w_i θ_i is the target θ, extrapolation past 60° included.
    views = PAPER13
    idx, w = ViewInterpolator(views).weights(theta, phi)
    assert w @ views[idx, 0] == pytest.approx(theta, abs=1e-9)


@SETTINGS
@given(phi=phis, theta=st.floats(60.5, 90.0))
def test_view_weights_extrapolate_linearly_past_the_outer_ring(phi, theta):
    vi = ViewInterpolator(PAPER13)
    at60 = vi.dense(60, phi)
    at30 = vi.dense(30, phi)
    t = (theta - 30) / 30
    np.testing.assert_allclose(vi.dense(theta, phi), (1 - t) * at30 + t * at60, atol=1e-12)
    assert vi.dense(theta, phi).min() < 0  # the inner ring's weights turn negative


@SETTINGS
@given(phi=phis, theta=st.floats(0.0, 90.0))
def test_stereographic_extrapolation_is_linear_in_tan_squared_half_theta(phi, theta):
    # past 60°: linear in tan²(θ/2) between the rings at 30° and 60° (closed form); inside the
    # outermost ring the weights are the paper's, so the two agree at the ring (continuous)
    vi = ViewInterpolator(PAPER13)
    got = vi.dense(theta, phi, past_rim="stereographic")
    assert got.sum() == pytest.approx(1.0, abs=1e-12)
    if theta <= 60:
        np.testing.assert_array_equal(got, vi.dense(theta, phi))
        return
    r2 = np.tan(np.radians([30.0, 60.0, theta]) / 2) ** 2
    t = (r2[2] - r2[0]) / (r2[1] - r2[0])
    np.testing.assert_allclose(got, (1 - t) * vi.dense(30, phi) + t * vi.dense(60, phi), atol=1e-12)


def test_stereographic_extrapolation_hand_example():
    # a view at (75°, 0°): the ring at 60° weighs (tan² 37.5° − tan² 15°) / (tan² 30° − tan² 15°)
    # = 1.977 (the paper's, linear in θ: 1.5), the ring at 30° 1 − 1.977, all on φ = 0
    vi = ViewInterpolator(PAPER13)
    dense = vi.dense(75, 0, past_rim="stereographic")
    expected = np.zeros(13)
    expected[5] = 1.97676
    expected[1] = 1 - 1.97676
    np.testing.assert_allclose(dense, expected, atol=1e-4)
    assert vi.dense(75, 0)[5] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="unknown extrapolation 'cubic'"):
        vi.weights(75, 0, past_rim="cubic")


@SETTINGS
@given(name=st.sampled_from(sorted(VIEW_SETS)), member=st.integers(0, 80), phi=phis)
def test_view_weights_are_continuous_across_rings_and_members(name, member, phi):
    views = VIEW_SETS[name]
    vi = ViewInterpolator(views)
    eps = 1e-7
    # across a ring, at its θ for that φ
    rings = [r for r in vi.rings if len(r.members) > 1]
    ring = rings[member % len(rings)]
    _, _, theta_ring = ring.at(phi)
    np.testing.assert_allclose(
        vi.dense(theta_ring - eps, phi), vi.dense(theta_ring + eps, phi), atol=1e-5
    )
    # across a member of the ring, along φ (wrapping through 0/360 included)
    m = member % len(ring.members)
    pm = ring.phi_deg[m]
    theta = float(np.clip(theta_ring + 3.0, 0, 90))
    np.testing.assert_allclose(
        vi.dense(theta, (pm - eps) % 360), vi.dense(theta, (pm + eps) % 360), atol=1e-5
    )


def test_view_weights_wrap_around_phi():
    vi = ViewInterpolator(PAPER13)
    # on ring 60 between φ 306 and 360 = 0: 342 is two thirds of the way
    dense = vi.dense(60, 342)
    assert dense[12] == pytest.approx(1 / 3) and dense[5] == pytest.approx(2 / 3)


def test_spline_along_a_ring_hand_example():
    # the periodic cubic spline through 4 equally spaced nodes, at the middle of a span: from
    # its second derivatives (M_{j-1} + 4 M_j + M_{j+1} = 6 (y_{j-1} - 2 y_j + y_{j+1}) / h²),
    # 19/32 on the span's two ends and -3/32 on the two nodes across the ring
    vi = ViewInterpolator(PAPER13)
    dense = vi.dense(30, 45, along="spline")
    expected = np.zeros(13)
    expected[[1, 2]] = 19 / 32
    expected[[3, 4]] = -3 / 32
    np.testing.assert_allclose(dense, expected, atol=1e-12)
    np.testing.assert_allclose(vi.dense(30, 45), [0, 0.5, 0.5] + [0] * 10, atol=1e-12)
    with pytest.raises(ValueError, match="unknown interpolation 'akima'"):
        vi.weights(30, 45, along="akima")


@pytest.mark.parametrize("name", sorted(VIEW_SETS))
def test_spline_view_weights_sum_to_one(name):
    vi = ViewInterpolator(VIEW_SETS[name])
    for t, p in np.random.default_rng(3).uniform([0, 0], [90, 360], (40, 2)):
        assert vi.dense(t, p, "stereographic", "spline").sum() == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(name=st.sampled_from(sorted(VIEW_SETS)), member=st.integers(0, 80), phi=phis)
def test_spline_view_weights_are_continuous_across_rings_members_and_the_fade(name, member, phi):
    vi = ViewInterpolator(VIEW_SETS[name])
    eps = 1e-7

    def dense(t: float, p: float) -> np.ndarray:
        return vi.dense(t, p, "stereographic", "spline")

    rings = [r for r in vi.rings if len(r.members) > 1]
    ring = rings[member % len(rings)]
    _, _, theta_ring = ring.spline_at(phi)  # the ring's θ at φ, along the spline
    np.testing.assert_allclose(
        dense(theta_ring - eps, phi), dense(theta_ring + eps, phi), atol=1e-5
    )
    pm = ring.phi_deg[member % len(ring.members)]
    theta = float(np.clip(theta_ring + 3.0, 0, 90))
    np.testing.assert_allclose(
        dense(theta, (pm - eps) % 360), dense(theta, (pm + eps) % 360), atol=1e-5
    )
    # where the spline has faded out past the outermost ring
    ta, tb = vi.rings[-2].spline_at(phi)[2], vi.rings[-1].spline_at(phi)[2]
    end = tb + SPLINE_FADE * (tb - ta)
    if end < 90 - eps:
        np.testing.assert_allclose(dense(end - eps, phi), dense(end + eps, phi), atol=1e-5)


@SETTINGS
@given(phi=phis, theta=st.floats(0.0, 90.0))
def test_spline_view_weights_fade_into_the_linear_past_the_outer_ring(phi, theta):
    # paper13: rings at 30° and 60°, so the spline has faded out by 75°
    vi = ViewInterpolator(PAPER13)
    got = vi.dense(theta, phi, "stereographic", "spline")
    linear = vi.dense(theta, phi, "stereographic")
    if theta >= 60 + SPLINE_FADE * 30:
        np.testing.assert_allclose(got, linear, atol=1e-12)
    elif theta > 60:
        fade = 1 - (theta - 60) / (SPLINE_FADE * 30)
        r2 = np.tan(np.radians([30.0, 60.0, theta]) / 2) ** 2
        t = (r2[2] - r2[0]) / (r2[1] - r2[0])
        spline = (1 - t) * vi.dense(30, phi, along="spline") + t * vi.dense(60, phi, along="spline")
        np.testing.assert_allclose(got, fade * spline + (1 - fade) * linear, atol=1e-12)


def test_stereographic_light_plane_hand_example():
    # two lights at θ 45° and 75° on one azimuth, a target at 60° between them: on the disk
    # (sin 60° - sin 45°) / (sin 75° - sin 45°) = 0.614 of the way, in the stereographic plane
    # (tan 30° - tan 22.5°) / (tan 37.5° - tan 22.5°) = 0.462
    lights = [[45.0, 20.0], [75.0, 20.0]]
    _, w_disk = LightInterpolator(lights).weights(60, 20)
    _, w_st = LightInterpolator(lights, "stereographic").weights(60, 20)
    np.testing.assert_allclose(w_disk, [0.3860, 0.6140], atol=1e-4)
    np.testing.assert_allclose(w_st, [0.5380, 0.4620], atol=1e-4)
    with pytest.raises(ValueError, match="unknown light plane 'gnomonic'"):
        LightInterpolator(lights, "gnomonic")


@SETTINGS
@given(name=st.sampled_from(sorted(LIGHT_SETS)), theta=thetas, phi=phis)
def test_stereographic_light_weights_reproduce_the_point_inside_the_hull(name, theta, phi):
    # linear precision in the stereographic point tan(θ/2) (cos φ, sin φ), computed here
    lights = LIGHT_SETS[name]
    idx, w = LightInterpolator(lights, "stereographic").weights(theta, phi)
    assert np.all(w >= 0) and w.sum() == pytest.approx(1.0, abs=1e-12)
    rho = np.tan(np.radians(lights[:, 0]) / 2)
    pts = np.column_stack(
        [rho * np.cos(np.radians(lights[:, 1])), rho * np.sin(np.radians(lights[:, 1]))]
    )
    xy = np.tan(np.radians(theta) / 2) * np.array(
        [np.cos(np.radians(phi)), np.sin(np.radians(phi))]
    )
    hull = ConvexHull(pts)
    if np.max(hull.equations[:, :2] @ xy + hull.equations[:, 2]) > -1e-9:
        return  # outside (or on) the hull
    np.testing.assert_allclose(w @ pts[idx], xy, atol=1e-10)


# ---------------------------------------------------------------- two-level weights


def _per_view_lights(views: np.ndarray, seed: int) -> list[np.ndarray]:
    return [_random_lights(seed + k, 15 + k % 5) for k in range(len(views))]


@SETTINGS
@given(lt=thetas, lp=phis, vt=thetas, vp=phis)
def test_two_level_weights_sum_to_one_with_views_of_different_lights(lt, lp, vt, vp):
    lights = _per_view_lights(PAPER13, 11)
    tl = TwoLevelInterpolator(PAPER13, lights)
    ws = tl.weights((lt, lp), (vt, vp))
    assert sum(w for _, _, w in ws) == pytest.approx(1.0, abs=1e-12)
    # the view weights are recovered by summing over each view's lights
    vdense = ViewInterpolator(PAPER13).dense(vt, vp)
    per_view = np.zeros(13)
    for v, _, w in ws:
        per_view[v] += w
    np.testing.assert_allclose(per_view, vdense, atol=1e-12)


def test_two_level_weights_are_exact_at_a_measured_pair():
    lights = _per_view_lights(PAPER13, 21)
    tl = TwoLevelInterpolator(PAPER13, lights)
    for v in (0, 3, 9):
        for k in (0, 5):
            ws = [(a, b, w) for a, b, w in tl.weights(tuple(lights[v][k]), tuple(PAPER13[v])) if w]
            assert len(ws) == 1
            assert ws[0][:2] == (v, k) and ws[0][2] == pytest.approx(1.0, abs=1e-9)
