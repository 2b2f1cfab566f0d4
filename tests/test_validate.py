"""Validation against dense ground truth: metrics, input selection, the report, the command."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from processing.btf.engine import SliceEngine
from processing.core.directions import BONN81, PAPER13, to_vector
from processing.core.errors import InputError
from processing.formats.btf_io import ExrBtfWriter, open_btf
from processing.outputs.validate import (
    high_frequency_energy,
    measured_from_btf,
    select_lights,
    ssim,
    validate_btf,
    wasserstein1,
)
from processing.synth.materials import get_material, write_dense_btf
from tests._btf_files import edit_btf_json, write_raw_exr


class MaterialBtf:
    """A dense BTF rendered on demand from a virtual material (one view's slices cached)."""

    def __init__(self, name: str, lights: np.ndarray, views: np.ndarray, size: int) -> None:
        self.material = get_material(name)
        self.lights = np.asarray(lights, float)
        self.size = size
        self.meta = {"material": name}
        self.pairs = [(*l, *v) for v in np.asarray(views, float) for l in self.lights]
        self._view = None
        self._cache: dict = {}

    def read(self, tl, pl, tv, pv):
        if self._view != (tv, pv):
            imgs = self.material.render_many(self.lights, (tv, pv), self.size)
            self._cache = {
                (float(a), float(b)): i for (a, b), i in zip(self.lights, imgs, strict=True)
            }
            self._view = (tv, pv)
        return self._cache[(float(tl), float(pl))]


# views that were not inputs, spread over the rings of bonn81
EVAL_VIEWS = BONN81[[3, 8, 15, 22, 35, 45, 60, 70, 78]]
VIEWS = np.concatenate([PAPER13, EVAL_VIEWS])
FAST_EVAL_VIEWS = BONN81[[8, 22, 45, 60, 78]]
# the baselines' comparisons need no second statistical method
BASELINE_RUN = ("ours", "top_view", "brdf_modulated", "direct_interp")


# ---------------------------------------------------------------- metrics and choices


def test_wasserstein1_closed_forms():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 4096))
    # a shift by c moves every quantile by c
    assert wasserstein1(a, a + 0.25) == pytest.approx(0.25)
    # U(0,1) against U(0,2) sorted samples: E|x - 2x| = 1/2 (up to sampling)
    u = np.linspace(0, 1, 10001)
    assert wasserstein1(u[None], 2 * u[None]) == pytest.approx(0.5, rel=1e-3)
    # a permutation of the pixels is the same distribution
    assert wasserstein1(a, rng.permuted(a, axis=1)) == 0.0


def test_high_frequency_energy_of_sinusoids():
    y, x = np.mgrid[0:64, 0:64]
    low = np.cos(2 * np.pi * 4 * x / 64)  # 1/16 cycle/px: below the cut
    high = np.cos(2 * np.pi * 24 * x / 64)  # 3/8 cycle/px: above it
    img = lambda c: np.repeat(c[..., None], 3, axis=-1)  # noqa: E731
    assert high_frequency_energy(img(low)) == pytest.approx(0.0, abs=1e-9)
    # Parseval: sum |F|^2 / N = sum x^2 = N/2 per channel for a unit cosine
    assert high_frequency_energy(img(high)) == pytest.approx(3 * 64 * 64 / 2, rel=1e-9)


def _ssim_by_the_definition(a, b, data_range=1.0):
    # Wang et al. 2004, eqs. (14)-(16) with Gaussian weights w (σ 1.5, 11 x 11, normalised),
    # evaluated window by window on the periodic image, one channel at a time
    g = np.exp(-0.5 * (np.arange(-5, 6) / 1.5) ** 2)
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    h, wd, _ = a.shape
    vals = []
    for c in range(3):
        for i in range(h):
            for j in range(wd):
                rows = (i + np.arange(-5, 6)) % h
                cols = (j + np.arange(-5, 6)) % wd
                x, y = a[np.ix_(rows, cols, [c])][..., 0], b[np.ix_(rows, cols, [c])][..., 0]
                mx, my = np.sum(w * x), np.sum(w * y)
                vx, vy = np.sum(w * (x - mx) ** 2), np.sum(w * (y - my) ** 2)
                cov = np.sum(w * (x - mx) * (y - my))
                vals.append(
                    (2 * mx * my + c1) * (2 * cov + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
                )
    return float(np.mean(vals))


def test_ssim_follows_its_definition():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 0.8, size=(12, 10, 3))
    b = np.clip(a + rng.normal(0, 0.1, size=a.shape), 0, None)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert ssim(a, b) == pytest.approx(_ssim_by_the_definition(a, b), rel=1e-9)
    # two constant images: only the luminance term, (2 m n + C1) / (m² + n² + C1)
    c1 = 0.01**2
    const = ssim(np.full((8, 8, 3), 0.3), np.full((8, 8, 3), 0.5))
    assert const == pytest.approx((2 * 0.3 * 0.5 + c1) / (0.3**2 + 0.5**2 + c1), rel=1e-12)
    # a texture against its negative about the same mean: structure anti-correlated
    assert ssim(a, a.mean() * 2 - a) < 0


def test_selected_lights_spread_over_the_hemisphere():
    idx = select_lights(BONN81, 13)
    assert len(idx) == 13 and len(set(idx.tolist())) == 13
    chosen = to_vector(BONN81[idx, 0], BONN81[idx, 1])
    allv = to_vector(BONN81[:, 0], BONN81[:, 1])
    # every bonn81 light lies within 30° of a chosen one: 13 caps need a radius of at least
    # 22.6° to cover the hemisphere (by area), and the first 13 bonn81 lights leave 60° uncovered
    nearest = np.degrees(np.arccos(np.clip(allv @ chosen.T, -1, 1))).min(axis=1)
    assert nearest.max() < 30.5
    assert BONN81[idx[0], 0] == 0  # starts at the zenith
    np.testing.assert_array_equal(select_lights(BONN81, 13), idx)  # deterministic
    np.testing.assert_array_equal(select_lights(BONN81[:5], 13), np.arange(5))


def test_missing_input_view_is_a_clear_error():
    src = MaterialBtf("flat", BONN81[:3], BONN81[:7], 16)
    with pytest.raises(InputError, match=r"input view \(30°, 0°\) is not among"):
        measured_from_btf(src, "paper13")


# ---------------------------------------------------------------- the whole validation


def _distances(report, method):
    r = report["methods"][method]
    return r["w1_pixel"], r["w1_subband"]


def test_validation_on_knit_writes_btfs_and_a_report_where_ours_wins(tmp_path):
    lights = BONN81[select_lights(BONN81, 25)]
    src = MaterialBtf("knit", lights, np.concatenate([PAPER13, FAST_EVAL_VIEWS]), 32)
    rep = validate_btf(src, tmp_path, views="paper13", label="knit")
    # the BTFs: every pair of the ground truth, readable
    for m in ("ours", "paper", "top_view", "brdf_modulated", "direct_interp"):
        btf = open_btf(tmp_path / m)
        assert len(btf.pairs) == len(src.pairs) and btf.size == 32
    stored = json.loads((tmp_path / "report.json").read_text())
    assert stored["evaluated_views"] == len(FAST_EVAL_VIEWS) == rep["evaluated_views"]
    assert stored["methods"]["ours"]["slices"] == len(FAST_EVAL_VIEWS) * len(lights)
    ours = _distances(rep, "ours")
    for other in ("top_view", "brdf_modulated"):
        theirs = _distances(rep, other)
        assert ours[0] < 0.8 * theirs[0], (other, ours, theirs)
        assert ours[1] < 0.8 * theirs[1], (other, ours, theirs)
    # position-aware distances beside W1, and every distance per ring of θ_v and θ_i
    for m in rep["methods"]:
        assert 0 < rep["methods"][m]["ssim"] <= 1 and rep["methods"][m]["rmse"] > 0
    assert rep["methods"]["ours"]["ssim"] > rep["methods"]["brdf_modulated"]["ssim"]
    rings_v = {r["theta_v"] for r in rep["per_theta_v"]["ours"]}
    assert rings_v == {float(t) for t in FAST_EVAL_VIEWS[:, 0]}
    rings_i = rep["per_theta_i"]["paper"]
    assert {r["theta_i"] for r in rings_i} == {float(t) for t in lights[:, 0]}
    assert sum(r["slices"] for r in rings_i) == rep["methods"]["paper"]["slices"]
    assert set(rep["ours_vs"]["paper"]) == {"w1_pixel", "w1_subband", "rmse", "ssim"}
    # ours corrects the paper's tone, so it is at least as close on what the inputs decide
    assert rep["methods"]["ours"]["w1_pixel"] <= rep["methods"]["paper"]["w1_pixel"] * 1.01
    page = (tmp_path / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 5 * 6 + 1
    assert "Pixel histograms" in page and "knit" in page
    assert "By ring of light elevation" in page and "SSIM" in page


@pytest.mark.slow
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("material", ["knit", "corduroy", "carpet", "plaster"])
def test_ours_beats_the_simple_baselines(material, tmp_path):
    # 41 lights (every other bonn81 one), 13 input views, 9 views that were not inputs, 32 px.
    # Measured margins (baseline / ours), pixels and subbands: knit 3.2/2.1 (top view),
    # 3.5/3.7 (BRDF-modulated); carpet 4.7/2.0, 2.2/2.6; plaster 3.4/1.6, 6.0/7.7;
    # corduroy 2.4/1.19, 1.6/1.7: its subband statistics vary with φ between the sparse views.
    src = MaterialBtf(material, BONN81[::2], VIEWS, 32)
    rep = validate_btf(
        src, tmp_path, views="paper13", html=False, label=material, methods=BASELINE_RUN
    )
    ours = _distances(rep, "ours")
    for other in ("top_view", "brdf_modulated"):
        theirs = _distances(rep, other)
        assert ours[0] < 0.8 * theirs[0], (other, ours, theirs)
        assert ours[1] < 0.95 * theirs[1], (other, ours, theirs)
        if material != "corduroy":
            assert ours[1] < 0.8 * theirs[1], (other, ours, theirs)


@pytest.mark.slow
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("material", ["knit", "corduroy", "carpet", "plaster"])
def test_with_13_lights_ours_does_not_cross_fade(material, tmp_path):
    src = MaterialBtf(material, BONN81[::2], VIEWS, 32)
    # the statistical transfer against the blend of images (parallax resamples the texture
    # afterwards, which is another matter)
    rep = validate_btf(
        src,
        tmp_path,
        views="paper13",
        lights=13,
        html=False,
        label=material,
        methods=("ours", "direct_interp"),
        parallax=False,
    )
    # blending images lit from lights ~30° apart averages shadows and highlights away: the fine
    # bands lose energy against the blended statistics; ours transfers those statistics
    for block in ("methods", "held_out_lights"):
        kept = {m: rep[block][m]["detail_retention"] for m in rep[block]}
        # measured (non-input views / held-out lights): knit 0.86 / 0.83 against ours 0.98 /
        # 0.99; corduroy, whose pile shadows move least, 0.92 against 0.99
        assert kept["direct_interp"] < kept["ours"] - 0.05, (block, kept)
        assert abs(kept["ours"] - 1) < 0.05, (block, kept)


@pytest.mark.slow
def test_with_sparse_lights_ours_beats_the_paper(tmp_path):
    # 13 of 41 lights per input view on the knit, 32 px, the paper's reconstruction beside ours
    # in one run (about 40 CPU-s). Measured: ours / paper 0.64 on pixel W1 overall and 0.56 at
    # θ_i >= 60°, 0.52 on RMSE; SSIM 0.921 against 0.808, higher on every ring of view
    # elevation. (Without the footprint's contrast past the outer ring: 0.66, 0.58, 0.57, SSIM
    # 0.910; with the statistics' views linear along the rings and the lights triangulated
    # on the disk: 0.675, 0.60, 0.571; before the base was blended from the views' own images:
    # RMSE 0.78; with the views past 60° extrapolated in θ, as the paper: 0.69, 0.66, 0.81; with
    # the tone model on the paper's disk point too: 0.82, 0.80, 0.88.)
    src = MaterialBtf("knit", BONN81[::2], np.concatenate([PAPER13, FAST_EVAL_VIEWS]), 32)
    rep = validate_btf(
        src, tmp_path, views="paper13", lights=13, html=False, methods=("ours", "paper")
    )
    ours, paper = rep["methods"]["ours"], rep["methods"]["paper"]
    assert ours["w1_pixel"] < 0.70 * paper["w1_pixel"]
    assert ours["rmse"] < 0.62 * paper["rmse"]
    assert ours["ssim"] > paper["ssim"]
    grazing = [
        (o, p)
        for o, p in zip(rep["per_theta_i"]["ours"], rep["per_theta_i"]["paper"], strict=True)
        if o["theta_i"] >= 60
    ]
    assert sum(o["w1_pixel"] for o, _ in grazing) < 0.61 * sum(p["w1_pixel"] for _, p in grazing)
    for o, p in zip(rep["per_theta_v"]["ours"], rep["per_theta_v"]["paper"], strict=True):
        assert o["ssim"] > p["ssim"], (o, p)


def test_the_views_own_images_as_base_bring_the_slices_closer_to_the_truth():
    # The carpet (its tufts look different from the side), 16 px, 13 of 21 lights per input
    # view, RMSE against the virtual rig's renders on 5 views that were not inputs (about 10
    # CPU-s). Measured: ours with every view's images 0.0203, ours with the top view's images
    # only (its base displaced by the relief) 0.0296, the paper 0.0339: 0.69 and 0.60 of them.
    import dataclasses

    from processing.btf.reconstruct import with_relief_scale
    from processing.outputs.validate import measured_from_btf

    lights = BONN81[::4]
    src = MaterialBtf("carpet", lights, np.concatenate([PAPER13, FAST_EVAL_VIEWS]), 16)
    measured = with_relief_scale(measured_from_btf(src, "paper13", 13, 16))
    top = measured.top_view_id()
    top_only = dataclasses.replace(
        measured,
        slices=[s if s.view_id == top else dataclasses.replace(s, image=None) for s in measured],
    )
    views, top_view = SliceEngine(measured), SliceEngine(top_only)
    assert views.rec.blends_views and not top_view.rec.blends_views
    err: dict[str, list[float]] = {"views": [], "top": [], "paper": []}
    for view in FAST_EVAL_VIEWS:
        for light in lights:
            gt = src.read(*light, *view)
            for name, engine, method in (
                ("views", views, "ours"), ("top", top_view, "ours"), ("paper", views, "paper")
            ):  # fmt: skip
                got = engine.slice(tuple(light), tuple(view), method)
                err[name].append(float(np.sqrt(np.mean((got - gt) ** 2))))
    rmse = {k: float(np.mean(v)) for k, v in err.items()}
    assert rmse["views"] < 0.78 * rmse["top"], rmse
    assert rmse["views"] < 0.70 * rmse["paper"], rmse


# ---------------------------------------------------------------- the command


def _btfcap(*args):
    return subprocess.run(
        [sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=2300
    )


def test_command_usage_errors(tmp_path):
    r = _btfcap("validate", str(tmp_path), "--out", str(tmp_path / "o"), "--lights", "some")
    assert r.returncode == 2 and "expected 'all' or a number of lights" in r.stderr
    r = _btfcap("validate", str(tmp_path), "--out", str(tmp_path / "o"), "--methods", "ours,x")
    assert r.returncode == 2 and "unknown method(s) x" in r.stderr
    r = _btfcap("validate", str(tmp_path / "none"), "--out", str(tmp_path / "o"))
    assert r.returncode == 1 and "none" in r.stderr


@pytest.fixture(scope="module")
def small_gt(tmp_path_factory):
    """A dense exr BTF of the knit: 4 lights under the 13 views of paper13, 16 px."""
    gt = tmp_path_factory.mktemp("gt") / "knit-gt"
    lights = BONN81[select_lights(BONN81, 4)]
    with ExrBtfWriter(gt, size=16, lights=lights, views=PAPER13) as w:
        write_dense_btf(get_material("knit"), lights, PAPER13, 16, w)
    return gt


def _damage_exr(folder, value):
    victim = sorted(folder.glob("*.exr"))[0]
    image = np.full((16, 16, 3), 0.3, np.float32)
    image[3, 4, 0] = value
    write_raw_exr(victim, image)
    return victim


def _far_light(meta):
    meta["sampling"]["lights"][0] = [1e308, 0]


@pytest.mark.parametrize(
    ("damage", "problem"),
    [
        (lambda f: _damage_exr(f, np.nan), "NaN or infinite"),
        (lambda f: _damage_exr(f, -1e4), "down to -10000"),
        (
            lambda f: edit_btf_json(f, lambda m: m["provenance"].update(footprint_texels=-5)),
            "footprint_texels",
        ),
        (
            lambda f: edit_btf_json(f, lambda m: m["provenance"].update(footprint_texels="a")),
            "footprint_texels",
        ),
        (lambda f: edit_btf_json(f, _far_light), "sampling.lights[0]"),
    ],
    ids=["nan-slice", "negative-slice", "footprint<0", "footprint-text", "light-1e308"],
)  # fmt: skip
def test_a_damaged_ground_truth_is_refused_naming_its_file(
    small_gt, tmp_path, capsys, damage, problem
):
    from app.cli import main

    gt = tmp_path / "gt"
    shutil.copytree(small_gt, gt)
    bad = damage(gt)
    out = tmp_path / "val"
    code = main(["validate", str(gt), "--out", str(out), "--lights", "all", "--methods", "ours"])
    err = capsys.readouterr().err
    assert code == 1, err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and str(bad) in errors[0] and problem in errors[0], err
    assert "Traceback" not in err and "internal error" not in err, err
    assert not (out / "report.html").exists()


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_bonn81_validation_end_to_end(tmp_path):
    # The whole command on a dense bonn81 x bonn81 ground truth. At 64 px with all four methods
    # it takes about 4 CPU-minutes (a figure for the issue, measured by hand); the suite runs it
    # at 32 px with two methods to stay within its time budget.
    gt = tmp_path / "knit-gt"
    with ExrBtfWriter(gt, size=32, lights=BONN81, views=BONN81) as w:
        write_dense_btf(get_material("knit"), BONN81, BONN81, 32, w)
    out = tmp_path / "val"
    r = _btfcap(
        "validate",
        str(gt),
        "--views",
        "paper13",
        "--out",
        str(out),
        "--json",
        "--methods",
        "ours,top_view",
    )
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["pairs"] == 81 * 81 and rep["evaluated_views"] == 81 - 13
    assert len(open_btf(out / "ours").pairs) == 81 * 81
    ours = _distances(rep, "ours")
    assert ours[0] < 0.8 * _distances(rep, "top_view")[0]
    assert re.search(r"<h1>", (out / "report.html").read_text())
