"""Inverse-CDF statistics, blending and histogram transfer, against outside numbers."""

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy import ndimage

from benchmarks import reference_pyrtools as ref
from processing.texture import matching
from processing.texture import statistics as stats_mod
from processing.texture.pyramid import SteerablePyramid
from processing.texture.statistics import SliceStats, analyze, blend, match_histogram, transfer


def _texture(size, seed, sigma=1.0, color=(0.55, 0.35, 0.2)):
    """A periodic coloured texture: band-limited noise shading a fixed albedo, plus a little
    chroma noise (linear RGB, float32)."""
    rng = np.random.default_rng(seed)
    shade = ndimage.gaussian_filter(rng.standard_normal((size, size)), sigma, mode="wrap")
    shade = 0.5 * np.exp(0.3 * shade / shade.std())  # positive, skewed like real shading
    chroma = ndimage.gaussian_filter(rng.standard_normal((size, size, 3)), (2, 2, 0), mode="wrap")
    img = np.asarray(color)[None, None, :] * shade[..., None] * (1.0 + 0.03 * chroma)
    return np.clip(img, 0.0, None).astype(np.float32)


def _psnr(a, b, peak=1.0):
    return 10 * np.log10(peak**2 / np.mean((a.astype(np.float64) - b) ** 2))


def _highfreq_energy(img):
    """Spectral energy above a quarter of the Nyquist radius (plain numpy FFT)."""
    f = np.fft.fft2(img - img.mean(axis=(0, 1)), axes=(0, 1))
    fy = np.fft.fftfreq(img.shape[0])[:, None]
    fx = np.fft.fftfreq(img.shape[1])[None, :]
    mask = np.hypot(fx, fy) > 0.25 * 0.5
    return float(np.sum(np.abs(f[mask]) ** 2))


def test_analyze_agrees_with_the_pyrtools_reference():
    img = _texture(64, 0)
    ours = analyze(img)
    pixel, bands = ref.analyze(img, ours.n_quantiles)
    assert ours.bands.shape == bands.shape == (18, 3, 256)
    np.testing.assert_allclose(ours.pixel, pixel, rtol=0, atol=1e-6)
    for i in range(bands.shape[0]):
        scale = np.abs(bands[i]).max()
        np.testing.assert_allclose(ours.bands[i], bands[i], rtol=0, atol=1e-4 * scale)
    np.testing.assert_allclose(
        ours.mean_rgb, img.reshape(-1, 3).astype(np.float64).mean(0), rtol=1e-9
    )


def test_inverse_cdf_is_numpys_linear_quantile():
    x = np.random.default_rng(1).standard_normal((3, 1001)).astype(np.float32)
    q = stats_mod.inverse_cdf(x, 33)
    np.testing.assert_allclose(q, np.quantile(x, np.linspace(0, 1, 33), axis=-1).T, atol=1e-6)


def test_transfer_of_own_statistics_returns_the_image():
    img = _texture(512, 1)
    out = transfer(img, analyze(img))
    assert out.shape == img.shape and out.dtype == np.float32
    assert _psnr(out, img) >= 45.0


@pytest.mark.parametrize("pca", [False, True])
def test_transfer_of_own_statistics_keeps_the_hue(pca):
    tex = _texture(128, 2)
    base = _texture(128, 3, color=(0.5, 0.5, 0.5))  # another realisation, neutral grey
    basis = stats_mod.color_basis([tex]) if pca else None
    out = transfer(base, analyze(tex, basis=basis))

    def chromaticity(im):
        return im / im.sum(axis=-1, keepdims=True)

    c_tex, c_out = chromaticity(tex), chromaticity(out)
    np.testing.assert_allclose(c_out.mean(axis=(0, 1)), c_tex.mean(axis=(0, 1)), atol=2e-3)
    # per pixel the hue stays the texture's: no colour noise beyond the texture's own
    assert np.all(c_out.std(axis=(0, 1)) < 1.5 * c_tex.std(axis=(0, 1)) + 1e-3)


def test_transfer_of_blurred_statistics_blurs_a_sharp_base():
    sharp = _texture(256, 4, sigma=0.6)
    target = ndimage.gaussian_filter(_texture(256, 5, sigma=0.6), (1.5, 1.5, 0), mode="wrap")
    e_target, e_base = _highfreq_energy(target), _highfreq_energy(sharp)
    assert e_base > 10 * e_target  # the base is many times sharper
    stats = analyze(target)
    ratios = [_highfreq_energy(transfer(sharp, stats, iterations=n)) / e_target for n in (1, 3)]
    assert abs(ratios[0] - 1.0) < 0.5  # the paper's single pass
    assert abs(ratios[1] - 1.0) <= abs(ratios[0] - 1.0) + 0.05  # more passes do not diverge


def test_blend_is_the_weighted_sum_of_inverse_cdfs():
    a, b = analyze(_texture(32, 6)), analyze(_texture(32, 7, color=(0.2, 0.4, 0.6)))
    m = blend([a, b], [0.25, 0.75])
    np.testing.assert_allclose(m.bands, 0.25 * a.bands + 0.75 * b.bands, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(m.pixel, 0.25 * a.pixel + 0.75 * b.pixel, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(m.mean_rgb, 0.25 * a.mean_rgb + 0.75 * b.mean_rgb)
    np.testing.assert_array_equal(blend([a, b], [1.0, 0.0]).bands, a.bands)


def test_blend_extrapolation_stays_valid_and_keeps_the_mean():
    a, b = analyze(_texture(32, 6)), analyze(_texture(32, 7, sigma=3.0))
    m = blend([a, b], [2.5, -1.5])
    assert np.all(np.diff(m.bands, axis=-1) >= 0) and np.all(np.diff(m.pixel, axis=-1) >= 0)
    raw = 2.5 * a.pixel.astype(np.float64) - 1.5 * b.pixel
    np.testing.assert_allclose(m.pixel.mean(axis=-1), raw.mean(axis=-1), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "weights, match",
    [([0.5, 0.6], "sum to 1"), ([1.0], "weights of shape"), ([np.nan, 1.0], "finite")],
)
def test_blend_rejects_bad_weights(weights, match):
    a = analyze(_texture(16, 8))
    with pytest.raises(ValueError, match=match):
        blend([a, a], weights)


def test_blend_rejects_mixed_statistics():
    a, b = analyze(_texture(16, 8)), analyze(_texture(32, 8))
    with pytest.raises(ValueError, match="slice"):
        blend([a, b], [0.5, 0.5])
    c = analyze(_texture(16, 9), basis=stats_mod.color_basis(_texture(16, 9)))
    with pytest.raises(ValueError, match="basis"):
        blend([a, c], [0.5, 0.5])
    with pytest.raises(ValueError, match="at least one"):
        blend([], [])


def test_stats_round_trip_through_npz_without_pickle():
    s = analyze(_texture(32, 10), basis=stats_mod.color_basis(_texture(32, 10)))
    buf = io.BytesIO()
    np.savez(buf, **s.to_arrays())
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as f:
        back = SliceStats.from_arrays(dict(f))
    for name in ("pixel", "bands", "mean_rgb", "basis"):
        np.testing.assert_array_equal(getattr(back, name), getattr(s, name))
    assert back.shape == s.shape == (32, 32)
    assert back.mean_rgb.shape == (3,)
    with pytest.raises(ValueError, match="lack"):
        SliceStats.from_arrays({"pixel": s.pixel})


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((32, 32)), "H x W x 3"),
        (np.zeros((32, 32, 4)), "H x W x 3"),
        (np.zeros((6, 6, 3)), "too small"),
        (np.zeros((33, 32, 3)), "odd"),
    ],
)
def test_analyze_rejects_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        analyze(image)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_pixels_are_named(bad):
    img = _texture(16, 11)
    img[2, 3, 1] = bad
    with pytest.raises(ValueError, match=r"non-finite.*\(2, 3, 1\)"):
        analyze(img)
    with pytest.raises(ValueError, match=r"base has non-finite"):
        transfer(img, analyze(_texture(16, 12)))


def test_transfer_rejects_a_base_of_another_size():
    with pytest.raises(ValueError, match="32x32.*16x16"):
        transfer(_texture(32, 1), analyze(_texture(16, 1)))


@pytest.mark.parametrize("peaked", [False, True])
def test_large_bands_are_matched_through_the_histogram_as_well_as_by_sorting(monkeypatch, peaked):
    # 65536 values > EXACT_MATCH_MAX: the binned path (16384 cells), compared with the exact
    # path (a sort) and with the target. A Laplacian has heavy tails like a subband; the cube of
    # a normal is so peaked that one cell holds a quarter of the values: done exactly instead.
    rng = np.random.default_rng(13)
    x = rng.standard_normal(65536) ** 3 if peaked else rng.laplace(size=65536)
    x = x.astype(np.float32)
    target = np.quantile(rng.laplace(size=50000), np.linspace(0, 1, 256))
    assert x.size > matching.EXACT_MATCH_MAX
    y = match_histogram(x, target)
    monkeypatch.setattr(matching, "EXACT_MATCH_MAX", 10**9)
    y_exact = match_histogram(x, target)
    spread = target[-1] - target[0]
    assert np.abs(y - y_exact).max() < 2e-3 * spread
    got = np.quantile(y.astype(np.float64), np.linspace(0, 1, 256))
    np.testing.assert_allclose(got, target, rtol=0, atol=2e-3 * spread)
    # monotone: the order of the values is kept (ties only within a histogram cell)
    order = np.argsort(x)
    assert np.all(np.diff(y[order]) >= 0)


@pytest.mark.parametrize("n", [100, 20000])
def test_constant_and_offset_inputs_are_matched_sensibly(n):
    target = np.linspace(-1.0, 3.0, 256)
    y = match_histogram(np.full(n, 7.0, dtype=np.float32), target)
    np.testing.assert_allclose(y, 1.0, atol=1e-6)  # a constant maps to the target's mean
    # a large offset relative to the spread must not lose float32 precision
    x = (1000.0 + np.random.default_rng(14).random(n) * 1e-2).astype(np.float32)
    y = match_histogram(x, target)
    got = np.quantile(y.astype(np.float64), [0.0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(got, [-1.0, 0.0, 1.0, 2.0, 3.0], atol=0.02)


# ----------------------------------------------------------------------------- properties

_floats = st.floats(-1e3, 1e3, allow_nan=False, width=32)


@st.composite
def _inverse_cdfs(draw, n_quantiles=8):
    """A random valid SliceStats of an 8x8 slice (6 bands) with Q quantiles."""
    arr = draw(hnp.arrays(np.float32, (6 * 3 + 3, n_quantiles), elements=_floats))
    arr = np.sort(arr, axis=-1)
    return SliceStats(
        pixel=arr[:3],
        bands=arr[3:].reshape(6, 3, n_quantiles),
        shape=(8, 8),
        mean_rgb=arr[:3].mean(axis=-1),
        basis=np.eye(3),
    )


@settings(max_examples=40, deadline=None)
@given(
    st.lists(_inverse_cdfs(), min_size=1, max_size=4),
    st.lists(st.floats(-3, 3, allow_nan=False), min_size=4, max_size=4),
)
def test_blends_of_valid_inverse_cdfs_stay_valid(stats_list, raw_weights):
    w = np.array(raw_weights[: len(stats_list)], dtype=np.float64)
    w[-1] = 1.0 - w[:-1].sum()  # any weights summing to 1, negative ones included
    m = blend(stats_list, w)
    assert np.isfinite(m.bands).all() and np.isfinite(m.pixel).all()
    assert np.all(np.diff(m.bands, axis=-1) >= 0) and np.all(np.diff(m.pixel, axis=-1) >= 0)
    if np.all(w >= 0):  # a convex blend needs no repair
        raw = np.tensordot(w, np.stack([s.bands for s in stats_list]), axes=1)
        np.testing.assert_allclose(m.bands, raw, rtol=1e-5, atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(_floats, min_size=64, max_size=300, unique=True),
    st.lists(_floats, min_size=2, max_size=24),
)
def test_matching_reproduces_the_target_quantiles(xs, ts):
    x = np.array(xs, dtype=np.float32)
    target = np.sort(np.array(ts, dtype=np.float64))
    q = target.size
    # choose n with (n - 1) a multiple of (Q - 1): every level then falls on an order statistic
    n = ((x.size - 1) // (q - 1)) * (q - 1) + 1
    x = x[:n]
    y = match_histogram(x, target)
    got = np.quantile(y.astype(np.float64), np.linspace(0, 1, q))
    span = max(1.0, np.abs(target).max())
    np.testing.assert_allclose(got, target, rtol=0, atol=2e-6 * span)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(_floats, min_size=40, max_size=300, unique=True),
    st.lists(_floats, min_size=2, max_size=24),
)
def test_matched_quantiles_lie_between_the_neighbouring_targets(xs, ts):
    # any n >= Q distinct values: each result quantile is within one target step of its target
    x = np.array(xs, dtype=np.float32)
    target = np.sort(np.array(ts, dtype=np.float64))
    y = match_histogram(x, target)
    got = np.quantile(y.astype(np.float64), np.linspace(0, 1, target.size))
    lower = np.concatenate([[target[0]], target[:-1]])
    upper = np.concatenate([target[1:], [target[-1]]])
    tol = 2e-6 * max(1.0, np.abs(target).max())
    assert np.all(got >= lower - tol) and np.all(got <= upper + tol)


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=70),
        elements=st.floats(width=32, allow_nan=False) | st.sampled_from([0.0, -0.0, 1.0, -1.0]),
    )
)
def test_rows_are_sorted_as_numpy_sorts_them(x):
    # the exact matcher's sort (keys of the float bits) against numpy's, ties and signed zeros
    # included: the permutation must give the sorted rows, and the rows numpy's sorted values
    order, values = matching.sort_rows(x)
    want = np.sort(x, axis=1)
    assert values.dtype == np.float32
    np.testing.assert_array_equal(values, want)
    np.testing.assert_array_equal(np.take_along_axis(x, order, axis=1), want)
    assert (np.sort(order, axis=1) == np.arange(x.shape[1])).all()  # a permutation of each row


@pytest.mark.parametrize("n_knots", [2, 3, 17, 256])
def test_a_reused_interpolation_plan_is_np_interp_bit_for_bit(n_knots):
    # the matching of a base texture to many targets caches np.interp's search; the results must
    # be numpy's to the bit, signed zeros included, or the engine would drift from one-off runs
    rng = np.random.default_rng(n_knots)
    knots = np.cumsum(rng.uniform(0.01, 1.0, n_knots)) - n_knots / 4  # through zero
    x = np.concatenate(
        [
            rng.uniform(knots[0] - 1, knots[-1] + 1, 5000),  # before, between and after
            knots,  # on every knot
            [knots[0] - 3.0, knots[-1], knots[-1] + 7.0, -0.0, 0.0],
        ]
    )
    order = rng.permutation(x.size)
    xs = np.sort(x)
    plan = matching.InterpPlan(xs, knots, order)
    for trial in range(6):
        values = np.sort(rng.standard_normal(n_knots))
        if trial == 1:
            values[:] = 0.0  # flat: zero slopes
            values[: n_knots // 2] = -0.0
        if trial == 2:
            values[n_knots // 2 :] = values[n_knots // 2]  # a flat top
        got = plan(values)
        want = np.empty_like(xs)
        want[order] = np.interp(xs, knots, values)
        assert got is not None
        np.testing.assert_array_equal(got.view(np.uint64), want.view(np.uint64))
    assert plan(values[::-1] - np.arange(n_knots)) is None, "decreasing values: np.interp's job"


def test_rows_matched_again_give_the_bytes_of_a_one_off_match():
    # a peaked row (mostly one value: the exact path) and a spread row (the binned path),
    # matched to several targets: the plans built on the second use change nothing
    rng = np.random.default_rng(4)
    n = 20000
    peaked = np.where(rng.random(n) < 0.8, 0.25, rng.standard_normal(n)).astype(np.float32)
    spread = rng.standard_normal(n).astype(np.float32)
    for row in (peaked, spread):
        xr = row[None, :]
        b = matching.bin_row(row, matching.cells_for(n))
        for _ in range(4):
            target = np.sort(rng.standard_normal(stats_mod.N_QUANTILES) * 2.0 + 1.0)
            cached = matching.match_binned_row(b, xr, target)
            fresh = matching.match_rows(xr, target[None, :])[0]
            np.testing.assert_array_equal(cached.view(np.uint32), fresh.view(np.uint32))
        assert b.peaked(stats_mod.N_QUANTILES) == (row is peaked)
        plans = b._sorted[0]._plans if row is peaked else b._plans
        assert any(p is not None for p in plans.values()), "the plan was used"


def _peaked_rows():
    # rows too peaked for the histogram's equal cells (a cell holds more than a quantile step):
    # a mixture of a narrow and a wide Laplacian, and the high-pass band of a resampled texture
    # (the displaced slice's, where most texels are near zero)
    rng = np.random.default_rng(21)
    n = 65536
    mix = rng.laplace(size=n) * np.where(rng.random(n) < 0.3, 5.0, 0.3)
    tex = ndimage.gaussian_filter(rng.standard_normal((256, 256)), 2.0)
    tex += np.where(rng.random((256, 256)) < 0.02, 3.0, 0.0)
    band = SteerablePyramid((256, 256), 4).highpass(tex.astype(np.float32))
    # two narrow modes far apart on a wide background (a grazing light's band): the dense cells
    # lie in a wide block, which a few times finer cells would not resolve
    u = rng.random(n)
    modes = np.where(u < 0.25, 0.0, 30.0) + rng.laplace(size=n) * 0.05
    two = np.where(u < 0.5, modes, rng.laplace(size=n) * 6.0)
    return {
        "mixture": mix.astype(np.float32),
        "highpass": band.reshape(-1),
        "two modes": two.astype(np.float32),
    }


@pytest.mark.parametrize("name", ["mixture", "highpass", "two modes"])
def test_peaked_rows_on_refined_cells_match_as_exactly_as_a_sort(name):
    # the closed form: knot-to-knot matching through the row's exact quantiles (numpy's own,
    # from a sort), then np.interp; the refined cells must reproduce it and the target quantiles
    x = _peaked_rows()[name]
    rng = np.random.default_rng(22)
    levels = np.linspace(0, 1, stats_mod.N_QUANTILES)
    target = np.quantile(rng.laplace(size=50000) * 0.1, levels)
    b = matching.bin_row(x, matching.cells_for(x.size))
    assert b.peaked(levels.size), "equal cells would have sent the row to the sort"
    y = matching.match_refined_row(b, x[None, :], target)
    assert y is not None, "the refined cells resolve the peak"
    np.testing.assert_array_equal(
        matching.match_rows(x[None, :], target[None, :], refine=True)[0], y
    )
    knots = np.quantile(x.astype(np.float64), levels)
    keep = np.concatenate(([True], np.diff(knots) > 0))
    exact = np.interp(x.astype(np.float64), knots[keep], target[keep])
    spread = target[-1] - target[0]
    assert np.abs(y - exact).max() < 1e-3 * spread
    got = np.quantile(y.astype(np.float64), levels)
    np.testing.assert_allclose(got, target, rtol=0, atol=5e-4 * spread)
    order = np.argsort(x, kind="stable")
    assert np.all(np.diff(y[order]) >= 0), "monotone: the order of the values is kept"


def test_rows_refined_cells_cannot_resolve_are_sorted():
    # ties (a fifth of the values on one value) and two narrow peaks far apart: no grid of
    # cells separates them, so the refined match gives way to the exact one, byte for byte
    rng = np.random.default_rng(23)
    n = 65536
    ties = np.where(rng.random(n) < 0.2, 0.25, rng.standard_normal(n))
    peaks = np.concatenate([rng.laplace(size=n // 2) * 1e-3, 100 + rng.laplace(size=n // 2) * 1e-3])
    target = np.sort(rng.standard_normal((1, stats_mod.N_QUANTILES)))
    for x in (ties.astype(np.float32)[None, :], peaks.astype(np.float32)[None, :]):
        b = matching.bin_row(x, matching.cells_for(n))
        assert matching.match_refined_row(b, x, target[0]) is None
        got = matching.match_rows(x, target, refine=True)
        want = matching.match_rows(x, target)
        np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def _variance_of_icdf(q):
    """Variance of the distribution of a piecewise-linear inverse CDF, by quadrature."""
    u = (np.arange(400_000) + 0.5) / 400_000  # midpoints
    x = np.interp(u, np.linspace(0.0, 1.0, len(q)), np.asarray(q, dtype=np.float64))
    return float(np.var(x))


@pytest.mark.parametrize("weights", [(0.7, 0.3), (1.6, -0.6)])
def test_transfer_of_a_blend_from_its_images_pyramids_is_the_transfer_of_the_blend(weights):
    # the pyramid is linear: the blend of two images' bands is the band of their blend, so
    # the transfer made from the images' decompositions (each decomposed once, blended per
    # target; scale 0 as spectra) is the transfer of the blended image, extrapolating weights
    # included: every band but the finest scales' oriented ones matched, those given their
    # targets' variances (computed here in the image domain, numpy's exact quantiles),
    # corrected by the images' own ratio of variance to inverse-CDF variance
    a, b = _texture(256, 21, sigma=0.8), _texture(256, 22, sigma=1.5, color=(0.3, 0.4, 0.5))
    target = analyze(_texture(256, 23, sigma=1.0))
    blend_img = weights[0] * a + weights[1] * b
    pyr = SteerablePyramid((256, 256))
    k = pyr.orientations
    levels_q = np.linspace(0.0, 1.0, target.n_quantiles)

    gained = stats_mod.GAIN_SCALES
    assert gained >= 1

    def finest(image):  # per channel, the gained scales' bands, scale by scale
        return [
            [band for level in pyr.decompose_stacked(plane)[1][:gained] for band in level]
            for plane in stats_mod.to_channels(image, target.basis)
        ]

    def tail(band):
        x = band.astype(np.float64).ravel()
        return np.mean(x**2) / _variance_of_icdf(np.quantile(x, levels_q))

    tails = [[[tail(band) for band in row] for row in finest(x)] for x in (a, b)]
    channels = stats_mod.to_channels(blend_img, target.basis)
    for ch in range(3):
        hi, levels, lo = pyr.decompose_stacked(channels[ch])
        hi = matching.match_rows(hi.reshape(1, -1), target.bands[0, ch : ch + 1], refine=True)
        hi = hi.reshape(levels[0].shape[1:])
        for j in range(gained * k):
            band = levels[j // k][j % k]
            want_var = _variance_of_icdf(target.bands[1 + j, ch])
            want_var *= weights[0] * tails[0][ch][j] + weights[1] * tails[1][ch][j]
            band *= np.float32(np.sqrt(want_var / np.mean(band.astype(float) ** 2)))
        lo = matching.match_rows(lo.reshape(1, -1), target.bands[-1, ch : ch + 1]).reshape(lo.shape)
        for i in range(gained, len(levels)):
            t = target.bands[1 + i * k : 1 + (i + 1) * k, ch]
            levels[i] = matching.match_rows(levels[i].reshape(k, -1), t).reshape(levels[i].shape)
        channels[ch] = pyr.collapse_stacked(hi, levels, lo)
    channels = matching.match_rows(channels.reshape(3, -1), target.pixel).reshape(channels.shape)
    want = stats_mod.from_channels(channels, target.basis)
    parts = [stats_mod.decompose_channels(x, target.basis) for x in (a, b)]
    got = stats_mod.transfer_blend(parts, weights, target)
    assert got.shape == want.shape and got.dtype == np.float32
    assert _psnr(got, want, peak=float(want.max())) > 90.0
    # and it is a transfer: the result has the target's pixel statistics
    np.testing.assert_allclose(analyze(got).pixel, target.pixel, atol=2e-4 * float(want.max()))


def test_the_variance_of_an_inverse_cdf_is_that_of_its_distribution():
    # uniform on [a, b]: (b - a)^2 / 12 whatever the number of levels
    for q in (2, 7, 256):
        got = stats_mod.inverse_cdf_variance(np.linspace(-1.0, 3.0, q))
        assert got == pytest.approx(16.0 / 12.0, rel=1e-12)
    # a skewed, peaked inverse CDF against quadrature; rows at once; a constant is 0
    rng = np.random.default_rng(5)
    q = np.sort(np.exp(rng.laplace(size=(4, 256))), axis=-1)
    got = stats_mod.inverse_cdf_variance(q)
    want = [_variance_of_icdf(row) for row in q]
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert stats_mod.inverse_cdf_variance(np.full(9, 0.25)) == 0.0


def test_transfer_of_an_image_onto_its_own_statistics_gives_it_back_at_every_scale():
    # a peaked texture (sparse bright fibres) at 256²: 256 levels describe its finest bands'
    # tails coarsely (their inverse CDFs' variance is 4-9 % off the bands'), so a gain taken
    # from the inverse CDFs alone would sharpen it (+1 % of high-frequency energy, 60 dB);
    # the image's own ratio keeps it as it is
    rng = np.random.default_rng(31)
    fibres = ndimage.gaussian_filter(rng.random((256, 256)) ** 40, 0.7, mode="wrap")
    img = (0.2 + 3.0 * fibres)[..., None] * np.array([0.6, 0.4, 0.3])
    img = img.astype(np.float32)
    stats = analyze(img)
    got = stats_mod.transfer_blend([stats_mod.decompose_channels(img, stats.basis)], [1.0], stats)
    assert _psnr(got, img, peak=float(img.max())) > 80.0  # measured 99 dB; 60 dB without
    assert _highfreq_energy(got) / _highfreq_energy(img) == pytest.approx(1.0, abs=0.003)
