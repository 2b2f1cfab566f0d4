import numpy as np

from processing.core import color


def test_srgb_matches_the_standard_at_known_points():
    # IEC 61966-2-1: 0.5 sRGB is 0.214041 linear; 18% gray is sRGB 0.4613 (118/255).
    np.testing.assert_allclose(color.srgb_to_linear(np.float32(0.5)), 0.214041, atol=1e-6)
    np.testing.assert_allclose(color.linear_to_srgb(np.float32(0.18)), 0.46135, atol=1e-4)


def test_8bit_round_trip_is_exact():
    v = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(color.linear_to_srgb8(color.srgb8_to_linear(v)), v)
