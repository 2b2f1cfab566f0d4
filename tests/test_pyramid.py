"""The steerable pyramid against pyrtools, closed forms and its own inverse."""

import numpy as np
import pyrtools as pt
import pytest

from processing.texture.pyramid import SteerablePyramid, pyramid_height


def _pyrtools_bands(x):
    pyr = pt.pyramids.SteerablePyramidFreq(x.astype(np.float64), height="auto", order=3)
    keys = ["residual_highpass"]
    keys += [(s, b) for s in range(pyr.num_scales) for b in range(4)]
    return [pyr.pyr_coeffs[k] for k in keys + ["residual_lowpass"]]


@pytest.mark.parametrize("shape", [(64, 64), (128, 96), (100, 100), (48, 80)])
def test_subbands_agree_with_pyrtools(shape):
    # pyrtools evaluates its masks through 256-entry lookup tables, we in closed form: the two
    # agree to ~1e-5 of each band's peak; we state 1e-4.
    rng = np.random.default_rng(3)
    x = rng.random(shape).astype(np.float32)
    ours = SteerablePyramid(shape).decompose(x)
    theirs = _pyrtools_bands(x)
    assert len(ours) == len(theirs) == 2 + 4 * (int(np.log2(min(shape))) - 2)
    for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
        assert a.shape == b.shape, i
        assert a.dtype == np.float32
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4 * np.abs(b).max(), err_msg=f"band {i}")


@pytest.mark.parametrize("shape", [(256, 256), (100, 100), (64, 96)])
def test_collapse_inverts_decompose_in_float32(shape):
    rng = np.random.default_rng(4)
    x = (rng.random((3,) + shape) * 2.0 + 0.1).astype(np.float32)  # batch axis of 3 channels
    pyr = SteerablePyramid(shape)
    y = pyr.collapse(pyr.decompose(x))
    assert y.shape == x.shape and y.dtype == np.float32
    assert np.linalg.norm(y - x) / np.linalg.norm(x) < 1e-5


def test_tight_frame_conserves_energy():
    # Parseval for a tight frame, with pyrtools' scaling: a band of scale s is sampled 4^s times
    # more sparsely and carries 4^s times the amplitude, so sum_b ||b||^2 / 4^s = ||x||^2.
    rng = np.random.default_rng(5)
    x = rng.standard_normal((128, 128)).astype(np.float32)
    pyr = SteerablePyramid(x.shape)
    bands = pyr.decompose(x)
    scales = [0] + [s for s in range(pyr.n_scales) for _ in range(4)] + [pyr.n_scales]
    energy = sum(
        np.sum(b.astype(np.float64) ** 2) / 4.0**s for b, s in zip(bands, scales, strict=True)
    )
    np.testing.assert_allclose(energy, np.sum(x.astype(np.float64) ** 2), rtol=1e-5)


def test_constant_image_puts_everything_in_the_lowpass():
    c = 0.37
    pyr = SteerablePyramid((64, 64))
    bands = pyr.decompose(np.full((64, 64), c, dtype=np.float32))
    for b in bands[:-1]:
        assert np.abs(b).max() < 1e-6
    # the low-pass keeps the constant, times 4 per halving (pyrtools' scaling)
    np.testing.assert_allclose(bands[-1], c * 4.0**pyr.n_scales, rtol=1e-5)


@pytest.mark.parametrize("scale", [1, 2])
@pytest.mark.parametrize("orientation", [0, 1, 2, 3])
def test_oriented_sinusoid_lands_in_its_band(scale, orientation):
    # Band (s, b) passes radius r = 2^-(s+1) (Nyquist = 1) with angular mask peaking at θ = πb/4,
    # θ measured from the column-frequency axis toward the row-frequency axis.
    n = 128
    k = n * 2.0 ** -(scale + 1) / 2.0  # cycles per image width at radius 2^-(s+1)
    theta = np.pi * orientation / 4
    kx, ky = round(k * np.cos(theta)), round(k * np.sin(theta))
    rows, cols = np.mgrid[0:n, 0:n]
    x = np.cos(2 * np.pi * (kx * cols + ky * rows) / n).astype(np.float32)
    pyr = SteerablePyramid((n, n))
    bands = pyr.decompose(x)
    scales = [0] + [s for s in range(pyr.n_scales) for _ in range(4)] + [pyr.n_scales]
    energy = np.array(
        [np.sum(b.astype(np.float64) ** 2) / 4.0**s for b, s in zip(bands, scales, strict=True)]
    )
    target = 1 + 4 * scale + orientation
    assert int(np.argmax(energy)) == target
    # cos^6 weighting: 80 % in its own orientation, 10 % in each neighbour
    assert energy[target] / energy.sum() > 0.7


def test_height_is_pyrtools_auto():
    assert pyramid_height((512, 512)) == 7
    assert SteerablePyramid((512, 512)).n_bands == 30
    assert SteerablePyramid((64, 200)).n_scales == 4
    assert SteerablePyramid((8, 8)).n_scales == 1


@pytest.mark.parametrize(
    "shape, match",
    [
        ((6, 6), "too small"),
        ((4, 100), "too small"),
        ((65, 64), "odd"),
        ((64, 63), "odd"),
        ((64,), "2-D"),
    ],
)
def test_bad_shapes_raise_value_error(shape, match):
    with pytest.raises(ValueError, match=match):
        SteerablePyramid(shape)


def test_bad_images_raise_value_error():
    pyr = SteerablePyramid((16, 16))
    x = np.zeros((16, 16), dtype=np.float32)
    with pytest.raises(ValueError, match=r"shape \(16, 16\).*\(16, 12\)"):
        pyr.decompose(np.zeros((16, 12)))
    for bad in (np.nan, np.inf):
        y = x.copy()
        y[3, 5] = bad
        with pytest.raises(ValueError, match=r"non-finite.*\(3, 5\)"):
            pyr.decompose(y)
    with pytest.raises(ValueError, match="subbands"):
        pyr.collapse(pyr.decompose(x)[:-1])
    bands = pyr.decompose(x)
    bands[2] = bands[2][:4]
    with pytest.raises(ValueError, match="subband 2"):
        pyr.collapse(bands)
    with pytest.raises(ValueError, match="orientations"):
        SteerablePyramid((16, 16), orientations=0)


def test_decomposition_is_bit_identical_across_processes():
    # Worker processes must compute the same bytes as the parent (the BTF is checksummed and
    # compared byte for byte between local and cluster runs): no timing-dependent FFT plans.
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np\n"
        "from processing.texture.pyramid import SteerablePyramid\n"
        "x = np.random.default_rng(3).random((3, 128, 128)).astype(np.float32)\n"
        "h = hashlib.sha256()\n"
        "for b in SteerablePyramid((128, 128)).decompose(x[0]): h.update(b.tobytes())\n"
        "print(h.hexdigest())\n"
    )
    digests = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.strip()
        for _ in range(3)
    }
    assert len(digests) == 1, digests


@pytest.mark.parametrize("shape", [(8, 8), (7, 8), (8, 7), (13, 13), (12, 26), (2, 5, 16, 10)])
def test_opencv_real_ffts_equal_numpys(shape):
    # OpenCV's packed CCS spectra, unpacked to numpy's rfft2 layout and back: numpy's float64
    # transforms are the reference, for every parity of height and width.
    from processing.texture import pyramid

    rng = np.random.default_rng(5)
    x = rng.random(shape).astype(np.float32)
    spec = pyramid._rfft2(x)
    ref = np.fft.rfft2(x.astype(np.float64))
    assert spec.shape == ref.shape and spec.dtype == np.complex64
    np.testing.assert_allclose(spec, ref, rtol=0, atol=1e-6 * np.abs(ref).max())
    # any half spectrum, also one whose self-conjugate columns are not Hermitian: irfft2's result
    z = (rng.standard_normal(ref.shape) + 1j * rng.standard_normal(ref.shape)).astype(np.complex64)
    ref_inv = np.fft.irfft2(z.astype(np.complex128), s=shape[-2:])
    np.testing.assert_allclose(pyramid._irfft2(z, shape[-2:]), ref_inv, rtol=0, atol=1e-6)


@pytest.mark.parametrize("backend", ["fftw", "pocketfft"])
@pytest.mark.parametrize("orientations", [3, 4])  # odd and even angular order
def test_fft_backends_give_the_same_pyramid(backend, orientations, monkeypatch):
    # OpenCV's path works plane by plane in its packed layout, with the masks folded into the
    # packing; the numpy-layout path of FFTW / pocketfft is the reference, both ways.
    from processing.texture import pyramid

    rng = np.random.default_rng(6)
    x = rng.random((2, 64, 96)).astype(np.float32)
    pyr = SteerablePyramid((64, 96), orientations)
    ours = pyr.decompose(x)
    ours_back = pyr.collapse(ours)
    monkeypatch.setattr(pyramid, "FFT_BACKEND", backend)
    other = pyr.decompose(x)
    for a, b in zip(ours, other, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-6 * np.abs(b).max())
    np.testing.assert_allclose(ours_back, pyr.collapse(ours), rtol=0, atol=2e-6)
    np.testing.assert_allclose(ours_back, x, rtol=0, atol=2e-5)


@pytest.mark.parametrize("backend", ["opencv", "pocketfft"])
def test_collapse_on_demand_asks_for_each_band_once_coarse_to_fine(backend, monkeypatch):
    # the reconstruction engine matches each band just before its DFT: the result must be the
    # stacked collapse's, every band asked for once, the coarsest scale first
    from processing.texture import pyramid

    monkeypatch.setattr(pyramid, "FFT_BACKEND", backend)
    rng = np.random.default_rng(8)
    x = rng.random((64, 96)).astype(np.float32)
    pyr = SteerablePyramid((64, 96), 4)
    hi, levels, lo = pyr.decompose_stacked(x)
    asked: list[tuple[int, int]] = []

    def band(i, b):
        asked.append((i, b))
        return levels[i][b]

    got = pyr.collapse_on_demand(lambda: hi, band, lo)
    np.testing.assert_array_equal(got, pyr.collapse_stacked(hi, levels, lo))
    want = [(i, b) for i in range(pyr.n_scales - 1, -1, -1) for b in range(4)]
    assert asked == want
    np.testing.assert_allclose(got, x, rtol=0, atol=2e-5)


@pytest.mark.parametrize("orientations", [1, 2, 3, 4, 5])  # every unit the masks' parity gives
@pytest.mark.parametrize("shape", [(64, 64), (34, 18), (48, 80)])
@pytest.mark.parametrize("scales", [1, 2])
def test_finest_scales_as_spectra_are_the_same_transform(orientations, shape, scales):
    # the finest scales' spectra carry the same bands: Parseval gives each band's mean square
    # (against numpy's, in float64), an edited spectrum collapses as the edited band would
    # (scaled here, per band), and untouched they collapse back to the image; (34, 18) has
    # odd sizes from scale 1 on (17 x 9)
    rng = np.random.default_rng(8)
    x = rng.random(shape).astype(np.float32)
    pyr = SteerablePyramid(shape, orientations)
    hs, levels, lo = pyr.decompose_spectral(x, scales)
    hi, bands, lo2 = pyr.decompose_stacked(x)
    np.testing.assert_array_equal(lo, lo2)
    np.testing.assert_array_equal(hs, hi)
    for i in range(pyr.n_scales):
        if i >= scales:
            np.testing.assert_array_equal(levels[i], bands[i])
            continue
        for spectrum, band in zip(levels[i], bands[i], strict=True):
            want = float(np.mean(band.astype(np.float64) ** 2))
            assert pyr.spectral_mean_square(spectrum) == pytest.approx(want, rel=1e-5)
            np.testing.assert_allclose(pyr.spectral_band(spectrum), band, atol=1e-6)
    gains = rng.uniform(0.5, 1.5, (scales, orientations)).astype(np.float32)
    hi_gain = np.float32(rng.uniform(0.5, 1.5))
    # two planes at once: the image with its bands scaled, and the image untouched
    got, back = pyr.collapse_spectral(
        lambda: np.stack([hs * hi_gain, hs]),
        lambda i: np.stack([levels[i] * gains[i][:, None, None], levels[i]]),
        lambda i: np.stack([levels[i], levels[i]]),
        np.stack([lo, lo]),
        scales,
    )
    for i in range(scales):
        bands[i] *= gains[i][:, None, None]
    want = pyr.collapse_stacked(hi * hi_gain, bands, lo)
    np.testing.assert_allclose(got, want, atol=2e-6)
    np.testing.assert_allclose(back, x, atol=2e-6)


def test_spectra_are_asked_for_once_and_bands_only_below_them():
    x = np.random.default_rng(3).random((64, 64)).astype(np.float32)
    pyr = SteerablePyramid((64, 64), 4)
    hs, levels, lo = pyr.decompose_spectral(x, 2)
    asked: list[tuple[str, int]] = []

    def spectra(i):
        asked.append(("spectra", i))
        return levels[i][None]

    def bands(i):
        asked.append(("bands", i))
        return levels[i][None]

    pyr.collapse_spectral(lambda: hs[None], spectra, bands, lo[None], 2)
    want = [("bands", i) for i in range(pyr.n_scales - 1, 1, -1)]
    assert asked == [*want, ("spectra", 1), ("spectra", 0)]
    with pytest.raises(ValueError, match="scales as spectra"):
        pyr.decompose_spectral(x, pyr.n_scales + 1)
