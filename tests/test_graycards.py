"""Flash power from gray cards: a rendered Lambertian card, and the session's judgement."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from processing.acquire.graycards import CardGeometry, card_intensity, judge_session
from processing.core.errors import InputError

K = np.array([[2000.0, 0, 800], [0, 2000.0, 600], [0, 0, 1]])


def _card(t=(150.0, 80.0, 1100.0), tilt_deg=10.0) -> CardGeometry:
    R0 = np.diag([1.0, -1.0, -1.0])  # facing the camera
    Rt, _ = cv2.Rodrigues(np.array([np.radians(tilt_deg), 0.0, 0.0]))
    return CardGeometry("g0", Rt @ R0, np.asarray(t, float), (50.0, 50.0), 0.18)


def _render_card(card: CardGeometry, flash, power, rgb, shape=(1200, 1600), shadow_x=None):
    """Exact Lambertian radiance ρ I rgb cos θ / (π d²) per pixel (pixel centres)."""
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    ray = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    n = card.normal
    s = (card.t @ n) / (ray @ n)
    P = s[..., None] * ray
    local = (P - card.t) @ card.R
    inside = (np.abs(local[..., 0]) < 25) & (np.abs(local[..., 1]) < 25)
    to_f = np.asarray(flash, float) - P
    d2 = np.sum(to_f**2, -1)
    cos_t = np.clip((to_f @ n) / np.sqrt(d2), 0, None)
    L = card.reflectance * power * cos_t / (np.pi * d2)
    if shadow_x is not None:
        L = np.where(local[..., 0] < shadow_x, 0.02 * L, L)
    img = np.where(inside[..., None], L[..., None] * np.asarray(rgb)[None, None, :], 0.01)
    return img.astype(np.float32)


def test_card_gives_flash_intensity_and_colour():
    card = _card()
    flash = np.array([-400.0, -300.0, 300.0])
    rgb = np.array([1.03, 1.0, 0.97])
    img = _render_card(card, flash, 5.0e5, rgb)
    est, lit = card_intensity(img, card, flash, K)
    np.testing.assert_allclose(est, 5.0e5 * rgb, rtol=0.01)
    assert lit == 1.0


def test_partly_shadowed_card_still_lit_value():
    card = _card()
    flash = np.array([-400.0, -300.0, 300.0])
    img = _render_card(card, flash, 5.0e5, (1, 1, 1), shadow_x=-8.0)  # ~1/3 in shadow
    est, lit = card_intensity(img, card, flash, K)
    np.testing.assert_allclose(est, 5.0e5, rtol=0.01)
    assert 0.55 < lit < 0.8


def test_card_outside_the_photo_is_an_input_error():
    card = _card(t=(2000.0, 0.0, 1000.0))
    with pytest.raises(InputError, match="outside"):
        card_intensity(np.zeros((100, 100, 3), np.float32), card, np.zeros(3), K)


def _est(p, rgb=(1.03, 1.0, 0.97)):
    return np.asarray(rgb) * p


def test_session_flags_shadowed_card_and_uses_the_rest():
    rng = np.random.default_rng(0)
    shots = []
    for _ in range(20):
        p = 1e6 * rng.uniform(0.9, 1.1)
        shots.append({f"g{i}": _est(p * rng.uniform(0.99, 1.01)) for i in range(4)})
    truth_p = float(np.mean(shots[5]["g0"]))
    shots[5]["g2"] = _est(0.05e6)  # in shadow
    out = judge_session(shots)
    s5 = out.shots[5]
    assert "card_shadowed" in s5.flags and "g2" in s5.flags["card_shadowed"]
    assert s5.used_cards == ["g0", "g1", "g3"]
    assert abs(s5.power / truth_p - 1) < 0.02
    assert sum(1 for s in out.shots if s.flags) == 1
    np.testing.assert_allclose(out.colour, np.array([1.03, 1.0, 0.97]) / 1.0, rtol=0.01)


def test_every_card_shadowed_uses_mean_power_and_flags():
    shots = [{f"g{i}": _est(1e6) for i in range(4)} for _ in range(10)]
    shots[3] = {f"g{i}": _est(0.03e6) for i in range(4)}
    out = judge_session(shots, flash_fired=[True] * 10)
    s = out.shots[3]
    assert "cards_shadowed" in s.flags and s.from_session_mean
    assert abs(s.power - 1e6) < 1e3
    assert not s.misfire


def test_misfire_flagged():
    shots = [{f"g{i}": _est(1e6) for i in range(4)} for _ in range(10)]
    shots[7] = {f"g{i}": _est(0.004e6) for i in range(4)}
    fired = [True] * 10
    fired[7] = False
    out = judge_session(shots, flash_fired=fired)
    assert out.shots[7].misfire and "misfire" in out.shots[7].flags


def test_no_card_lit_anywhere_is_an_error():
    with pytest.raises(InputError, match="no gray card"):
        judge_session([{"g0": None}, {"g0": np.zeros(3)}])
