"""The camera pixel's footprint: its length, and its effect on a slice's pixel contrast."""

from __future__ import annotations

import math

import numpy as np
import pytest

from processing.btf.footprint import (
    ASSUMED_TEXELS_PER_PIXEL,
    FOOTPRINT_META_KEY,
    band_gains,
    footprint_contrast,
    footprint_of,
    footprint_texels,
)
from processing.core.errors import InputError
from processing.synth.materials import get_material
from processing.texture.statistics import analyze
from tests._box_blur import box_blur

SIZE = 64


def test_footprint_length_is_the_secant_less_one():
    # one texel a pixel (the virtual rig's camera): 1/cos θ - 1 beyond the top view
    assert footprint_texels(0.0, 1.0) == 0.0
    assert footprint_texels(60.0, 1.0) == pytest.approx(1.0)
    sec75 = 1.0 / math.cos(math.radians(75.0))
    assert footprint_texels(75.0, 1.0) == pytest.approx(sec75 - 1.0)
    assert math.isfinite(footprint_texels(90.0, 1.0))
    # in proportion to the pixel, as the virtual rig blurs its views
    assert footprint_texels(75.0, 2.0) == pytest.approx(2.0 * (sec75 - 1.0))
    assert footprint_texels(75.0, 0.5) == pytest.approx(0.5 * (sec75 - 1.0))
    assert footprint_texels(75.0, 0.0) == 0.0


def test_the_footprint_is_what_the_data_records_and_nothing_else():
    assert footprint_of({}) == ASSUMED_TEXELS_PER_PIXEL == 1.0  # not recorded: one assumed
    assert footprint_of({FOOTPRINT_META_KEY: 1}) == 1.0
    for bad in (-1.0, float("nan"), "1", True):
        with pytest.raises(InputError, match=FOOTPRINT_META_KEY):
            footprint_of({FOOTPRINT_META_KEY: bad}, "x.npz")


@pytest.fixture(scope="module")
def corduroy_slice() -> np.ndarray:
    # ribs along the board's y axis: the tone varies along x (the image's columns)
    return get_material("corduroy").render((30.0, 0.0), (0.0, 0.0), SIZE)


@pytest.mark.parametrize("phi_deg", [0.0, 45.0, 195.0])
def test_predicted_contrast_matches_the_blurred_image(corduroy_slice, phi_deg):
    # the pixel standard deviation footprint_contrast predicts from the statistics alone,
    # against the one of the image itself blurred by the box, per channel. Measured: the
    # prediction is off by 4 % (across the ribs) to 14 % (diagonal) of what the blur takes
    stats = analyze(corduroy_slice)
    length = footprint_texels(75.0, 1.0) - footprint_texels(60.0, 1.0)
    out = footprint_contrast(stats, length, phi_deg)
    blurred = analyze(box_blur(corduroy_slice, length, phi_deg))
    predicted, measured = out.pixel.std(axis=-1), blurred.pixel.std(axis=-1)
    loss = stats.pixel.std(axis=-1) - measured
    assert np.all(loss > 0.1 * measured)
    assert np.all(np.abs(predicted - measured) < 0.25 * loss), (predicted, measured, loss)
    # the subbands' inverse CDFs against the blurred image's: W1 measured 0.41-0.46 of the
    # unscaled bands'; the low-pass residual (the mean) untouched
    before = np.abs(stats.bands - blurred.bands).mean()
    assert np.abs(out.bands - blurred.bands).mean() < 0.55 * before
    np.testing.assert_array_equal(out.bands[-1], stats.bands[-1])


def test_blur_along_the_ribs_is_predicted_to_cost_little(corduroy_slice):
    # along the ribs the blur takes nothing (0.1 %); a spectrum flat within each subband
    # makes the model take 6 %: its error there, bounded
    stats = analyze(corduroy_slice)
    length = footprint_texels(75.0, 1.0) - footprint_texels(60.0, 1.0)
    predicted = footprint_contrast(stats, length, 90.0).pixel.std(axis=-1)
    measured = analyze(box_blur(corduroy_slice, length, 90.0)).pixel.std(axis=-1)
    assert np.all(np.abs(predicted - measured) < 0.08 * measured)
    np.testing.assert_array_equal(footprint_contrast(stats, 0.0, 90.0).pixel, stats.pixel)


def test_band_gains_are_one_without_blur_and_fall_with_it():
    g0 = band_gains((SIZE, SIZE), 0.0, 30.0)
    np.testing.assert_allclose(g0, 1.0, atol=1e-12)
    g1, g2 = band_gains((SIZE, SIZE), 1.0, 30.0), band_gains((SIZE, SIZE), 3.0, 30.0)
    assert np.all(g2 <= g1 + 1e-12) and np.all(g1 <= 1.0 + 1e-12)
    # a blur turned by 180° is the same blur
    np.testing.assert_allclose(band_gains((SIZE, SIZE), 3.0, 210.0), g2, atol=1e-12)
    # along y: of the finest scale's bands (frequencies along 0°, 45°, 90°, 135°) the one along
    # y loses most, the one along x least
    finest = band_gains((SIZE, SIZE), 1.0, 90.0)[1:5]
    assert np.argmin(finest) == 2 and np.argmax(finest) == 0
