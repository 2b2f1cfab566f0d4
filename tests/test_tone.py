"""The per-view model of the statistics against light direction, and the method that uses it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from processing.btf import tone
from processing.btf.interpolation import LightInterpolator
from processing.btf.tone import ToneModel, design, fit_tone_model
from processing.core.directions import BONN81

Q = 8


def _reflectance(lights_deg: np.ndarray) -> np.ndarray:
    """A smooth, anisotropic reflectance (N, Q): a polynomial in the stereographic point
    tan(θ/2) (cos φ, sin φ) that the model can represent exactly, growing toward +x, darkening
    toward the rim and leaning toward -y there."""
    t = np.radians(lights_deg[:, 0]) / 2
    p = np.radians(lights_deg[:, 1])
    x, y = np.tan(t) * np.cos(p), np.tan(t) * np.sin(p)
    r2 = x * x + y * y
    base = (
        0.4 + 0.1 * x - 0.05 * y - 0.2 * x * x + 0.08 * x * y - 0.12 * y * y - 0.1 * r2 * r2
        + 0.05 * x * r2 - 0.08 * y * r2
    )  # fmt: skip
    levels = np.linspace(0.5, 1.5, Q)  # quantiles: one shape, scaled by the tone
    return base[:, None] * levels[None, :]


def _stats(values: np.ndarray) -> list[SimpleNamespace]:
    bands = np.zeros((2, 3, Q))
    return [
        SimpleNamespace(pixel=np.repeat(v[None], 3, axis=0), bands=bands, mean_rgb=v[:3].copy())
        for v in values
    ]


def _blend_plus_model(model: ToneModel, interp: LightInterpolator, values, light):
    idx, w = interp.weights(*light)
    blended = w @ values[idx]
    corr = model.correction(light, [(0, int(i), float(wi)) for i, wi in zip(idx, w, strict=True)])
    return blended, blended + (0.0 if corr is None else corr[0][0])


# the lights of a board tilted 60°: nothing measured past θ 60 in its own frame
HULL60 = BONN81[BONN81[:, 0] <= 60.0]


@pytest.mark.parametrize("light", [(75.0, 0.0), (75.0, 105.0), (70.0, 200.0), (52.0, 9.0)])
def test_a_reflectance_the_model_can_represent_is_reproduced_past_the_hull(light, monkeypatch):
    truth_all = _reflectance(HULL60)
    interp = LightInterpolator(HULL60)
    truth = _reflectance(np.array([light]))[0]
    # without the ridge, a reflectance of the model's form is extrapolated exactly
    with monkeypatch.context() as mp:
        mp.setattr(tone, "RIDGE", 0.0)
        model = ToneModel([HULL60], [_stats(truth_all)])
        paper, exact = _blend_plus_model(model, interp, truth_all, light)
    np.testing.assert_allclose(exact, truth, atol=1e-9)
    # the ridge that keeps thin hulls stable costs a few per cent of it
    model = ToneModel([HULL60], [_stats(truth_all)])
    _, ours = _blend_plus_model(model, interp, truth_all, light)
    np.testing.assert_allclose(ours, truth, rtol=0.05)
    if light[0] > 60:
        # the paper's projection onto the hull's edge misses by far more
        assert np.abs(paper - truth).max() > 3 * np.abs(ours - truth).max()


def test_a_measured_light_is_reproduced_by_its_own_slice():
    rng = np.random.default_rng(1)
    values = _reflectance(HULL60) + 0.02 * rng.normal(size=(len(HULL60), Q))  # not a polynomial
    model = ToneModel([HULL60], [_stats(values)])
    interp = LightInterpolator(HULL60)
    for k in (0, 7, 30, len(HULL60) - 1):
        _, ours = _blend_plus_model(model, interp, values, tuple(HULL60[k]))
        np.testing.assert_allclose(ours, values[k], atol=1e-12)


def test_a_spoilt_slice_barely_moves_the_robust_fit():
    truth = _reflectance(HULL60)
    spoilt = truth.copy()
    spoilt[20] *= 4.0  # a glint over one slice
    coef = fit_tone_model(HULL60, spoilt)
    target = np.array([[75.0, 30.0], [75.0, 200.0]])
    pred = design(target, coef.shape[0]) @ coef
    want = _reflectance(target)
    # plain least squares spreads the glint over the whole fit
    a = design(HULL60, coef.shape[0])
    plain = design(target, coef.shape[0]) @ np.linalg.lstsq(a, spoilt, rcond=None)[0]
    assert np.abs(pred - want).max() < 0.1 * np.abs(plain - want).max()
    assert np.abs(pred - want).max() < 0.03 * want.max()


def test_extrapolation_is_continuous_and_bounded_when_the_hull_is_thin():
    # lights along one great circle and two barely off it: a thin hull
    lights = np.array(
        [[t, 0.0] for t in (0, 15, 30, 45, 60)] + [[t, 180.0] for t in (15, 30, 45, 60)]
    )
    lights = np.concatenate([lights, [[20.0, 88.0], [20.0, 272.0]]])
    values = _reflectance(lights)
    model = ToneModel([lights], [_stats(values)])
    interp = LightInterpolator(lights)
    phis = np.arange(0.0, 360.0, 0.5)
    out = np.array([_blend_plus_model(model, interp, values, (75.0, p))[1] for p in phis])
    assert np.isfinite(out).all()
    # bounded: within the measured range widened by its own spread
    lo, hi = values.min(), values.max()
    assert out.min() > lo - (hi - lo) and out.max() < hi + (hi - lo)
    # continuous: a 0.5° step in azimuth moves the statistics by a small fraction of their range
    assert np.abs(np.diff(out, axis=0)).max() < 0.02 * (hi - lo)


def test_too_few_lights_fall_back_to_affine_or_nothing():
    few = np.array([[0.0, 0.0], [45.0, 0.0], [45.0, 120.0], [45.0, 240.0]])
    coef = fit_tone_model(few, _reflectance(few))
    assert coef.shape[0] == 3
    two = np.array([[0.0, 0.0], [45.0, 0.0]])
    model = ToneModel([two], [_stats(_reflectance(two))])
    assert model.correction((60.0, 0.0), [(0, 1, 1.0)]) is None


@pytest.mark.parametrize("terms", [1, 3, 9])
def test_the_batched_solve_matches_lapack(terms):
    # every series' normal equations solved at once, against LAPACK one system at a time, on
    # systems as ill-conditioned as a view's (a light set's design, a ridge of 1e-6)
    rng = np.random.default_rng(terms)
    d = 500
    m = rng.standard_normal((d, terms, 14)) * rng.uniform(0.01, 10.0, (d, terms, 1))
    a = np.einsum("dtn,dsn->dts", m, m) + 1e-6 * np.eye(terms)
    b = rng.standard_normal((d, terms))
    want = np.linalg.solve(a, b[..., None])[..., 0]
    got = tone.solve_spd(np.ascontiguousarray(a.transpose(1, 2, 0)), np.ascontiguousarray(b.T))
    np.testing.assert_allclose(got.T, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
