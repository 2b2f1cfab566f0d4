"""Reconstruction of slices and whole BTFs from measured statistics; the measured-set file."""

from __future__ import annotations

import hashlib
import zipfile

import numpy as np
import pytest

from processing.btf import reconstruct
from processing.btf.engine import SliceEngine
from processing.btf.footprint import FOOTPRINT_META_KEY
from processing.btf.measured import MeasuredSet, MeasuredSlice, load_measured_npz, save_measured
from processing.btf.reconstruct import (
    METHODS,
    Reconstructor,
    output_pairs,
    reconstruct_slice,
    resize_measured,
)
from processing.core.directions import BONN81, PAPER13
from processing.core.errors import Cancelled, InputError
from processing.formats.btf_io import open_btf
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import SerialExecutor
from processing.outputs.validate import select_lights
from processing.synth.materials import get_material
from processing.texture.statistics import analyze, inverse_cdf
from tests._btf_job_helpers import CancelledDuring

SIZE = 32
LIGHTS = BONN81[select_lights(BONN81, 25)]


def _measured(
    material: str = "knit", views=PAPER13, lights=LIGHTS, size=SIZE, footprint=1.0
) -> MeasuredSet:
    mat = get_material(material, footprint_texels=footprint)
    out = []
    for tv, pv in views:
        imgs = mat.render_many(lights, (tv, pv), size)
        vid = f"v{tv:g}-{pv:g}"
        for (ti, pi), img in zip(lights, imgs, strict=True):
            out.append(MeasuredSlice(ti, pi, tv, pv, analyze(img), img, vid, None))
    # the rig's camera footprint recorded, as btfcap process records the camera's
    return MeasuredSet(out, size, {FOOTPRINT_META_KEY: mat.footprint_texels})


@pytest.fixture(scope="module")
def knit() -> MeasuredSet:
    return _measured("knit")


def _w1(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(np.sort(a.reshape(-1, 3), 0) - np.sort(b.reshape(-1, 3), 0))))


# ---------------------------------------------------------------- the measured-set file


def test_measured_set_round_trips_through_npz_without_pickle(knit, tmp_path):
    small = MeasuredSet(knit.slices[:30], knit.size, {"note": "x"})
    small.slices[3].shot_id = "000004_a.jpg"
    path = save_measured(small, tmp_path / "m.npz")
    # a plain npz: every member loads with pickle forbidden
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    back = load_measured_npz(path)
    assert back.size == small.size and back.meta == {"note": "x"} and len(back) == 30
    for a, b in zip(small, back, strict=True):
        assert (a.theta_i, a.phi_i, a.theta_v, a.phi_v, a.view_id, a.shot_id) == (
            b.theta_i,
            b.phi_i,
            b.theta_v,
            b.phi_v,
            b.view_id,
            b.shot_id,
        )
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.stats.bands, b.stats.bands)
        np.testing.assert_array_equal(a.stats.mean_rgb, b.stats.mean_rgb)
    without = load_measured_npz(save_measured(small, tmp_path / "s.npz", images=False))
    assert all(s.image is None for s in without)


def test_a_memory_mapped_measured_set_is_the_set_read_into_memory(knit, tmp_path):
    # the workers of a job map the images of one file (shared pages) instead of each holding
    # a copy: the same values, read-only, backed by the file rather than by the process
    path = save_measured(knit, tmp_path / "m.npz")
    read, mapped = load_measured_npz(path), load_measured_npz(path, mmap=True)
    assert len(read) == len(mapped)
    for a, b in zip(read.slices, mapped.slices, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.stats.pixel, b.stats.pixel)
        assert a.image.flags.owndata and not b.image.flags.owndata
        assert not b.image.flags.writeable
    light, view = (30.0, 60.0), (45.0, 40.0)
    np.testing.assert_array_equal(
        Reconstructor(read).slice(light, view), Reconstructor(mapped).slice(light, view)
    )


@pytest.mark.parametrize("mmap", [False, True])
def test_damaged_measured_file_is_an_error_naming_it(knit, tmp_path, mmap):
    path = save_measured(MeasuredSet(knit.slices[:3], knit.size), tmp_path / "m.npz")
    data = path.read_bytes()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="bad.npz"):
        load_measured_npz(bad, mmap=mmap)
    # a member's bytes cut short where the zip's directory still stands
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("i0.npy")
    cut = bytearray(data)
    local = info.header_offset
    name_len, extra_len = np.frombuffer(data[local + 26 : local + 30], "<u2")
    start = local + 30 + int(name_len) + int(extra_len)
    short = tmp_path / "short.npz"
    short.write_bytes(bytes(cut[: start + 200]) + bytes(cut[start + info.file_size :]))
    with pytest.raises(InputError, match="short.npz"):
        load_measured_npz(short, mmap=mmap)
    with pytest.raises(InputError, match="nothing.npz"):
        load_measured_npz(tmp_path / "nothing.npz")
    other = tmp_path / "other.npz"
    np.savez(other, header=np.array('{"format": "something else"}'))
    with pytest.raises(InputError, match="not a measured-slices file"):
        load_measured_npz(other)
    assert zipfile.is_zipfile(path)


@pytest.mark.parametrize("mmap", [False, True])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_a_measured_image_that_is_not_finite_is_an_error_naming_the_file_and_slice(
    knit, tmp_path, mmap, value
):
    slices = list(knit.slices[:3])
    image = np.array(slices[1].image)
    image[2, 3, 1] = value
    s = slices[1]
    slices[1] = MeasuredSlice(
        s.theta_i, s.phi_i, s.theta_v, s.phi_v, s.stats, image, s.view_id, s.shot_id
    )
    path = save_measured(MeasuredSet(slices, knit.size), tmp_path / "measured.npz")
    with pytest.raises(InputError, match="slice 1's image .* NaN or infinite") as e:
        load_measured_npz(path, mmap=mmap)
    assert str(path) in str(e.value)
    # the statistics alone (what a reconstruction without images reads) are sound
    assert len(load_measured_npz(path, images=False)) == 3


def test_measured_statistics_that_are_not_finite_are_an_error_naming_the_slice(knit, tmp_path):
    path = save_measured(MeasuredSet(knit.slices[:3], knit.size), tmp_path / "measured.npz")
    with np.load(path) as z:
        arrays = dict(z)
    arrays["s2.pixel"] = arrays["s2.pixel"] * np.nan
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(InputError, match="slice 2's statistics: .*non-finite") as e:
        load_measured_npz(bad, images=False)
    assert str(bad) in str(e.value)


def test_a_referenced_image_scaled_to_infinity_is_an_error(knit, tmp_path):
    from processing.btf.measured import ImageRef
    from processing.formats.btf_io import encode_exr

    top = knit.top_view_id()
    first = knit.views()[top][0]
    other = next(s for s in knit.slices if s.view_id != top)
    data = encode_exr(np.asarray(other.image))
    (tmp_path / "slices").mkdir()
    (tmp_path / "slices" / "1.exr").write_bytes(data)
    ref = ImageRef("slices/1.exr", hashlib.sha256(data).hexdigest(), (1.0, float("inf"), 1.0))
    held = MeasuredSlice(
        other.theta_i, other.phi_i, other.theta_v, other.phi_v, other.stats, None,
        other.view_id, other.shot_id,
    )  # fmt: skip
    path = save_measured(
        MeasuredSet([first, held], knit.size), tmp_path / "measured.npz", image_refs=[None, ref]
    )
    with pytest.raises(InputError, match="slice 1's image .* NaN or infinite") as e:
        load_measured_npz(path)
    assert str(path) in str(e.value)


# ---------------------------------------------------------------- one slice


def test_measured_pair_is_reproduced(knit):
    rec = Reconstructor(knit)
    by_view = knit.views()
    top = by_view[knit.top_view_id()][4]
    # top view at a measured light: base = the slice itself, stats = its own -> the slice
    out = rec.slice(top.light, top.view)
    np.testing.assert_allclose(out, top.image, atol=1e-4)
    side = by_view["v60-126"][7]
    for method in ("ours", "direct_interp"):
        out = rec.slice(side.light, side.view, method)
        # its pixel histogram is the measured slice's: compare against an inverse CDF computed
        # here from the measured image (matched in the slices' decorrelated colour basis, so the
        # RGB quantiles hold to within about half a percent of the range: 0.52 % measured)
        q = inverse_cdf(np.moveaxis(side.image, -1, 0).reshape(3, -1), 64)
        q_out = inverse_cdf(np.moveaxis(out, -1, 0).reshape(3, -1), 64)
        np.testing.assert_allclose(q_out, q, atol=6e-3 * float(side.image.max()))
    np.testing.assert_array_equal(rec.slice(side.light, side.view, "direct_interp"), side.image)
    # brdf_modulated: the top-light texture, scaled to the slice's mean colour
    out = rec.slice(side.light, side.view, "brdf_modulated")
    np.testing.assert_allclose(
        out.reshape(-1, 3).mean(0), side.image.reshape(-1, 3).mean(0), rtol=1e-4
    )


def test_unmeasured_pairs_match_the_truth_better_than_the_base(knit):
    # views that were not inputs; their truth comes from the renderer
    mat = get_material("knit")
    rec = Reconstructor(knit)
    lights = BONN81[[4, 20, 44, 66]]
    ours, base = [], []
    for view in BONN81[[3, 15, 35, 60, 78]]:
        truths = mat.render_many(lights, tuple(view), SIZE)
        for light, truth in zip(lights, truths, strict=True):
            out = rec.slice(tuple(light), tuple(view))
            assert out.shape == (SIZE, SIZE, 3) and out.dtype == np.float32
            ours.append(_w1(out, truth))
            base.append(_w1(rec.slice(tuple(light), tuple(view), "top_view"), truth))
    # measured on knit at 32 px: ours 0.020, top view 0.040 (BTF units)
    assert np.mean(ours) < 0.7 * np.mean(base)


@pytest.mark.parametrize(("material", "most"), [("knit", 0.95), ("plaster", 0.70)])
def test_ours_extrapolates_the_views_past_the_outer_ring_closer_to_the_truth(material, most):
    # Every light measured (so the tone model adds nothing): the target statistics of the views
    # at θ 75°, past paper13's outer ring, against the virtual rig's truth. ours / paper pixel
    # W1, measured: knit 0.91, plaster 0.59 (before ours extrapolated in tan²(θ/2): 1.0)
    lights = BONN81[::4]
    rec = Reconstructor(_measured(material, lights=lights))
    mat = get_material(material)
    err = {"ours": 0.0, "paper": 0.0}
    for view in ((75.0, 45.0), (75.0, 195.0), (75.0, 315.0)):
        for (ti, pi), img in zip(lights, mat.render_many(lights, view, SIZE), strict=True):
            truth = analyze(img).pixel
            for m in err:
                err[m] += float(np.abs(rec.target_stats((ti, pi), view, m).pixel - truth).mean())
    assert err["ours"] < most * err["paper"], err


def test_ours_interpolates_along_rings_and_between_sparse_lights_closer_to_the_truth(monkeypatch):
    # The corduroy (ribs: its tone turns with the view's azimuth) with 20 lights a view: the
    # target statistics of views between paper13's ring members and rings, under lights at θ
    # 60° (three of the 20 are there), against the virtual rig's truth. ours against the same
    # correction on the paper's weights (views linear along the rings, lights triangulated on
    # the disk), pixel W1, measured: 0.83 (ours / paper: 0.50)
    mat = get_material("corduroy")
    rec = Reconstructor(_measured("corduroy", lights=BONN81[select_lights(BONN81, 20)]))
    lights = [tuple(lt) for lt in BONN81 if lt[0] == 60.0][::2]
    views = ((15.0, 120.0), (30.0, 30.0), (30.0, 240.0), (45.0, 320.0))
    truths = {v: [analyze(img).pixel for img in mat.render_many(lights, v, SIZE)] for v in views}

    def err(method: str) -> float:
        return sum(
            float(np.abs(rec.target_stats(lt, v, method).pixel - truth).mean())
            for v in views
            for lt, truth in zip(lights, truths[v], strict=True)
        )

    ours, paper = err("ours"), err("paper")
    monkeypatch.setattr(reconstruct, "OURS_ALONG_RING", "linear")
    monkeypatch.setattr(rec, "stats_weights", rec.two_level)
    linear = err("ours")
    assert ours < 0.90 * linear and ours < 0.60 * paper, (ours, linear, paper)


def test_ours_gives_views_past_the_outer_ring_the_contrast_of_their_footprint(monkeypatch):
    # The corduroy with 20 lights a view: the target statistics of the 75° views (past
    # paper13's outer ring at 60°) under lights from θ 60° on, against the virtual rig's truth.
    # Its grazing views are blurred along their azimuth by the camera pixel's footprint, which
    # takes most of the ribs' contrast across them. Pixel W1, ours against ours without the
    # footprint's contrast, measured: 0.78
    mat = get_material("corduroy")
    rec = Reconstructor(_measured("corduroy", lights=BONN81[select_lights(BONN81, 20)]))
    lights = [tuple(lt) for lt in BONN81 if lt[0] >= 60.0][::2]
    views = ((75.0, 45.0), (75.0, 195.0), (75.0, 315.0))
    truths = {v: [analyze(img).pixel for img in mat.render_many(lights, v, SIZE)] for v in views}

    def err() -> float:
        rec._stats_memo.clear()
        return sum(
            float(np.abs(rec.target_stats(lt, v, "ours").pixel - truth).mean())
            for v in views
            for lt, truth in zip(lights, truths[v], strict=True)
        )

    ours = err()
    monkeypatch.setattr(reconstruct, "footprint_contrast", lambda stats, *_: stats)
    without = err()
    assert ours < 0.85 * without, (ours, without)


def test_a_set_without_a_camera_footprint_is_not_flattened_past_the_outer_ring():
    # The knit rendered in texture space (no camera footprint) with 20 lights a view: its 75°
    # views are as sharp as its 60° ones. Its set records a footprint of 0: ours's target
    # statistics of the 75° views are then the extrapolated blend, as they should be, and
    # nearer the truth than with the rig's one texel a pixel recorded, which a set that
    # records none is assumed to have (pixel W1 measured 0.77 of it). Resampled to half the
    # size, a recorded footprint halves
    mat = get_material("knit", footprint_texels=0.0)
    flat = _measured("knit", lights=BONN81[select_lights(BONN81, 20)], footprint=0.0)
    lights = [tuple(lt) for lt in BONN81 if lt[0] >= 45.0][::2]
    views = ((75.0, 45.0), (75.0, 195.0), (75.0, 315.0))
    truths = {v: [analyze(img).pixel for img in mat.render_many(lights, v, SIZE)] for v in views}

    def err(meta) -> float:
        rec = Reconstructor(MeasuredSet(flat.slices, flat.size, meta))
        return sum(
            float(np.abs(rec.target_stats(lt, v, "ours").pixel - truth).mean())
            for v in views
            for lt, truth in zip(lights, truths[v], strict=True)
        )

    none, zero, wrong = err({}), err({FOOTPRINT_META_KEY: 0.0}), err({FOOTPRINT_META_KEY: 1.0})
    assert none == wrong
    assert zero < 0.9 * wrong, (zero, wrong)
    half = resize_measured(MeasuredSet(flat.slices, flat.size, {FOOTPRINT_META_KEY: 1.0}), 16)
    assert half.meta[FOOTPRINT_META_KEY] == 0.5
    with pytest.raises(InputError, match=FOOTPRINT_META_KEY):
        Reconstructor(MeasuredSet(flat.slices, flat.size, {FOOTPRINT_META_KEY: -1.0}))


def test_ours_target_statistics_are_the_two_level_blend_and_its_correction(knit):
    # ours's target statistics are the blend of the measured statistics with the two-level
    # weights plus the tone model's correction (both linear in the weights): made here from
    # every (view, light) weight at once, in float64, against the reconstructor's sum of its
    # views' shares. Inside the outer ring (no footprint) the two agree to float32 rounding,
    # where the spline's negative weights along a ring make a blend non-monotone too (sorted
    # before the correction and again after it, 9 of these 10752 band quantiles were 0.16 %
    # off); a light's 81 target views need each input view's share once
    rec = Reconstructor(knit)
    light = (float(BONN81[40][0]), float(BONN81[40][1]))
    made = []
    original = rec.tone.correction

    def counted(lt, weights):
        made.append((lt, weights[0][0]))
        return original(lt, weights)

    rec.tone.correction = counted
    for tv, pv in BONN81:
        view = (float(tv), float(pv))
        got = rec.target_stats(light, view, "ours")
        if tv > 60.0:
            continue
        raw = rec.stats_weights.weights(light, view, "stereographic", "spline")
        w = np.array([x for _, _, x in raw])
        stacked = [rec.groups[v].slices[li].stats for v, li, _ in raw]
        pixel = np.tensordot(w, np.stack([s.pixel for s in stacked]).astype(np.float64), 1)
        bands = np.tensordot(w, np.stack([s.bands for s in stacked]).astype(np.float64), 1)
        corr = original(light, raw)
        if corr is not None:
            pixel, bands = pixel + corr[0], bands + corr[1]
        pixel = np.sort(np.maximum(pixel, 0.0), axis=-1)
        bands = np.sort(bands, axis=-1)
        scale = float(np.abs(bands).max())
        np.testing.assert_allclose(got.pixel, pixel, atol=2e-6 * float(pixel.max()))
        np.testing.assert_allclose(got.bands, bands, atol=2e-6 * scale)
    assert len(made) == len(set(made)) <= len(rec.groups)


def test_reconstruct_slice_function_and_resampling(knit):
    light, view = (30.0, 60.0), (30.0, 45.0)
    a = reconstruct_slice(knit, light, view)
    np.testing.assert_array_equal(a, Reconstructor(knit).slice(light, view))
    small = reconstruct_slice(knit, light, view, size=16)
    assert small.shape == (16, 16, 3)
    no_images = MeasuredSet(
        [MeasuredSlice(*s.light, *s.view, s.stats, None, s.view_id) for s in knit],
        knit.size,
    )
    with pytest.raises(InputError, match="hold no images"):
        resize_measured(no_images, 16)
    with pytest.raises(InputError, match="top view"):
        Reconstructor(no_images)
    with pytest.raises(ValueError, match="unknown method 'magic'"):
        Reconstructor(knit).slice(light, view, "magic")


def test_views_need_not_share_lights():
    # each view measured under its own lights, as a real capture is
    mat = get_material("corduroy")
    out = []
    for k, (tv, pv) in enumerate(PAPER13):
        lights = BONN81[select_lights(np.roll(BONN81, -3 * k, axis=0), 9)]
        for (ti, pi), img in zip(lights, mat.render_many(lights, (tv, pv), 16), strict=True):
            out.append(MeasuredSlice(ti, pi, tv, pv, analyze(img), img, f"b{k}"))
    ms = MeasuredSet(out, 16)
    img = Reconstructor(ms).slice((50.0, 33.0), (75.0, 300.0))
    assert img.shape == (16, 16, 3) and np.isfinite(img).all() and img.min() >= 0


# ---------------------------------------------------------------- a whole BTF


SAMPLING_L = BONN81[[0, 3, 9, 30]]
SAMPLING_V = BONN81[[0, 5, 40]]


def test_a_job_streams_every_pair_in_canonical_order_with_progress(knit, tmp_path):
    seen = []
    rep = run_btf_job(
        knit, tmp_path / "a", SAMPLING_L, SAMPLING_V, executor=SerialExecutor(),
        progress=seen.append,
    )  # fmt: skip
    expected = [(tl, pl, tv, pv) for tv, pv in SAMPLING_V for tl, pl in SAMPLING_L]
    assert [tuple(p) for p in open_btf(tmp_path / "a").pairs] == expected
    assert rep.slices == rep.computed == 12
    assert [p.done for p in seen] == list(range(13)) and {p.total for p in seen} == {12}
    engine = SliceEngine(knit)
    with open_btf(tmp_path / "a") as r:
        for p in expected[::5]:
            np.testing.assert_array_equal(
                r.read(*p), engine.slice(p[:2], p[2:]).astype(np.float16).astype(np.float32)
            )


def test_cancel_stops_between_slices_and_a_rerun_resumes(knit, tmp_path):
    out = tmp_path / "btf"
    with pytest.raises(Cancelled):
        run_btf_job(
            knit, out, SAMPLING_L, SAMPLING_V, executor=SerialExecutor(),
            cancel=CancelledDuring(5),
        )  # fmt: skip
    assert len(list(out.glob("*.exr"))) == 5  # the five computed are written and kept
    rep = run_btf_job(knit, out, SAMPLING_L, SAMPLING_V, executor=SerialExecutor())
    assert (rep.reused, rep.computed) == (5, 7)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_gives_finite_non_negative_slices(knit, method):
    engine = SliceEngine(knit)
    images = [engine.slice(light, view, method) for light, view in output_pairs(
        SAMPLING_L, SAMPLING_V)]  # fmt: skip
    assert len(images) == 12
    assert all(i.dtype == np.float32 and i.shape == (SIZE, SIZE, 3) for i in images)
    assert all(np.isfinite(i).all() and i.min() >= 0 for i in images)


# ---------------------------------------------------------------- the command


def _session(path, measured=None):
    from processing.acquire.pipeline import MEASURED_FILE
    from processing.store.session import Session

    with Session.create(path) as s:
        derived = s.derived_dir
    if measured is not None:
        save_measured(measured, derived / MEASURED_FILE)
    return path


def test_reconstruct_command_writes_the_btf_of_a_processed_session(knit, tmp_path, capsys):
    import json

    from app.cli import main
    from processing.formats.btf_io import open_btf

    sess = _session(tmp_path / "s", knit)
    rc = main(["reconstruct", str(sess), "--sampling", "paper13", "--workers", "1", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    btf = open_btf(result["out"])
    assert len(btf.pairs) == 13 * 13 and btf.size == SIZE
    assert btf.meta["provenance"]["method"] == "ours"
    # at a measured pair the slice has the measured slice's pixel histogram (its texture is the
    # top view's, so only the distribution can agree)
    side = knit.views()["v30-90"][2]
    assert _w1(btf.read(*side.light, *side.view), side.image) < 0.004


def test_reconstruct_command_errors(tmp_path, capsys):
    from app.cli import main

    sess = _session(tmp_path / "s")
    assert main(["reconstruct", str(sess)]) == 1
    assert "has not been processed" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path / "nowhere")]) == 1
    assert "no session folder" in capsys.readouterr().err


def test_measured_images_held_by_reference_read_back_bit_for_bit(knit, tmp_path):
    from processing.btf.measured import ImageRef
    from processing.formats.btf_io import decode_exr, encode_exr

    top = knit.top_view_id()
    other = next(v for v in knit.views() if v != top)
    small = MeasuredSet(knit.views()[top][:2] + knit.views()[other][:2], knit.size)
    assert small.top_view_id() == top
    (tmp_path / "slices").mkdir()
    refs, want = [], []
    for k, s in enumerate(small.slices):
        # the file holds the image before a rescale, as process's slices do
        scale = (1.5, 0.75, 1.25)
        data = encode_exr(np.asarray(s.image) / np.float32(2.0))
        (tmp_path / "slices" / f"{k}.exr").write_bytes(data)
        image = decode_exr(data, "x") * np.asarray(scale, np.float32)
        want.append(image if s.view_id != top else s.image)
        refs.append(
            None if s.view_id == top
            else ImageRef(f"slices/{k}.exr", hashlib.sha256(data).hexdigest(), scale)
        )  # fmt: skip
        if s.view_id != top:
            small.slices[k] = MeasuredSlice(
                s.theta_i, s.phi_i, s.theta_v, s.phi_v, s.stats, None, s.view_id, s.shot_id
            )
    path = save_measured(small, tmp_path / "m.npz", image_refs=refs)
    every = load_measured_npz(path)
    for s, w in zip(every, want, strict=True):
        np.testing.assert_array_equal(s.image, w)
    stored = load_measured_npz(path, images="stored")
    assert [s.image is not None for s in stored] == [r is None for r in refs]
    changed = next(k for k, r in enumerate(refs) if r is not None)
    (tmp_path / "slices" / f"{changed}.exr").write_bytes(encode_exr(np.zeros((4, 4, 3), "f4")))
    with pytest.raises(InputError, match=rf"{changed}\.exr.*changed since"):
        load_measured_npz(path)
    assert load_measured_npz(path, images="stored").size == small.size
