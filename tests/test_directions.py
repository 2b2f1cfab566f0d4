import numpy as np
import pytest

from processing.core import directions as d


def test_bonn81_has_the_published_rings():
    assert d.BONN81.shape == (81, 2)
    thetas, counts = np.unique(d.BONN81[:, 0], return_counts=True)
    assert thetas.tolist() == [0, 15, 30, 45, 60, 75]
    assert counts.tolist() == [1, 6, 12, 18, 20, 24]
    ring60 = d.BONN81[d.BONN81[:, 0] == 60, 1]
    np.testing.assert_allclose(np.diff(ring60), 18.0)


def test_paper13_matches_design():
    assert d.PAPER13.shape == (13, 2)
    assert sorted(d.PAPER13[d.PAPER13[:, 0] == 60, 1].tolist()) == [
        0,
        36,
        90,
        126,
        180,
        216,
        270,
        306,
    ]


def test_vector_round_trip_and_axes():
    np.testing.assert_allclose(d.to_vector(0, 123), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(d.to_vector(90, 0), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d.to_vector(90, 90), [0, 1, 0], atol=1e-12)
    t, p = d.from_vector(d.to_vector(d.BONN81[:, 0], d.BONN81[:, 1]))
    np.testing.assert_allclose(t, d.BONN81[:, 0], atol=1e-9)
    np.testing.assert_allclose(p, d.BONN81[:, 1], atol=1e-9)
    t, p = d.from_disk(d.to_disk(d.BONN81[:, 0], d.BONN81[:, 1]))
    np.testing.assert_allclose(t, d.BONN81[:, 0], atol=1e-6)


def test_slice_name_follows_design():
    assert d.slice_name(15, 300, 60, 18) == "tl015 pl300 tv060 pv018"


def test_unknown_set_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown direction set 'bonn82'"):
        d.direction_set("bonn82")
