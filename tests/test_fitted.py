"""What a reconstruction fits to its measured set, fitted once by the job and loaded by every
engine (processing.btf.fitted, MeasuredFile): the same slices, nothing fitted again."""

from __future__ import annotations

import numpy as np
import pytest

from processing.btf import parallax, reconstruct, tone
from processing.btf.fitted import _Buffers, decode_state, encode_state, load_fits, save_fits
from processing.btf.measured import MeasuredSet, MeasuredSlice
from processing.btf.reconstruct import Reconstructor
from processing.core.errors import BtfcapError, InputError
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import SerialExecutor
from processing.jobs.tasks import MeasuredFile
from processing.texture.statistics import analyze
from tests._btf_job_helpers import (
    LIGHTS,
    OUT_LIGHTS,
    OUT_VIEWS,
    VIEWS,
    measured_set,
    texture,
    top_view_images_only,
)


def _dense_set(size: int) -> MeasuredSet:
    """Twelve lights on the top view: the tone models' quadratic terms are fitted too."""
    lights = [(0.0, 0.0)] + [(t, p) for t in (20.0, 40.0, 60.0) for p in (0.0, 100.0, 200.0, 300.0)]
    out = []
    for vi, v in enumerate(VIEWS[:4]):
        for li, lt in enumerate(lights if vi == 0 else LIGHTS):
            img = texture(size, vi * 20 + li, np.cos(np.radians(lt[0])) * (1 + 0.1 * vi))
            out.append(MeasuredSlice(*lt, *v, analyze(img), img, f"v{vi}"))
    return MeasuredSet(out, size)


@pytest.mark.parametrize("every_view", [True, False])
def test_an_engine_on_the_shipped_fits_fits_nothing_and_gives_todays_slices(
    tmp_path, monkeypatch, every_view
):
    # every view's images: ours blends them, each view's per-pixel model fitted; the top
    # view's only: its base is displaced by the relief
    m = _dense_set(32) if every_view else top_view_images_only(_dense_set(32))
    views = [tuple(map(float, v)) for v in OUT_VIEWS]
    lights = [tuple(map(float, lt)) for lt in OUT_LIGHTS[:3]]
    want = {}
    rec = Reconstructor(m)  # what every worker computed on its own
    for lt in lights:
        for v in views:
            want[lt, v] = rec.slice(lt, v)
    if every_view:
        assert rec.blends_views and len(rec._view_tone) == 3, "the oblique views are blended"
    else:
        assert rec.height is not None and len(rec._tables) >= 3, "the relief displaces the views"

    source = MeasuredFile.save(m, tmp_path, fit=True, views=views, threads=2)

    def refit(*_a, **_k):
        raise AssertionError("fitted again")

    # a worker loading the fits runs none of the fits: tone models, relief, ray march
    monkeypatch.setattr(tone, "fit_tone_model", refit)
    monkeypatch.setattr(tone.ImageToneModel, "__init__", refit)
    monkeypatch.setattr(reconstruct, "height_field", refit)
    monkeypatch.setattr(reconstruct, "remap_tables", refit)
    monkeypatch.setattr(parallax, "surface_points", refit)
    for mmap in (True, False):
        engine = source.engine(mmap=mmap)
        for (lt, v), slice_ in want.items():
            np.testing.assert_array_equal(engine.slice(lt, v), slice_)
            np.testing.assert_array_equal(engine.rec.slice(lt, v), slice_)


def test_fits_of_another_measured_set_are_refused_naming_the_file(tmp_path):
    m = measured_set(16)
    source = MeasuredFile.save(m, tmp_path, fit=True)
    with pytest.raises(InputError, match="another measured set") as err:
        load_fits(source.fits, "0" * 64)
    assert str(source.fits) in str(err.value)
    source.fits.write_bytes(source.fits.read_bytes()[:100])  # cut short
    with pytest.raises(InputError, match="damaged") as err:
        load_fits(source.fits, source.digest)
    assert str(source.fits) in str(err.value)


def test_a_resume_with_other_fits_is_refused(tmp_path, monkeypatch):
    m = measured_set(16)
    out = tmp_path / "btf"
    run_btf_job(m, out, OUT_LIGHTS[:2], OUT_VIEWS, executor=SerialExecutor())
    # the same measurements, the models fitted otherwise (another version of the program)
    monkeypatch.setattr(tone, "HUBER_K", 2.0 * tone.HUBER_K)
    with pytest.raises(BtfcapError, match="another reconstruction job"):
        run_btf_job(m, out, OUT_LIGHTS[:2], OUT_VIEWS, executor=SerialExecutor())
    monkeypatch.undo()
    rep = run_btf_job(m, out, OUT_LIGHTS[:2], OUT_VIEWS, executor=SerialExecutor())
    assert rep.computed == 0 and rep.reused == rep.slices


class _Model:  # a class outside the package: not saved
    pass


def test_state_round_trips_exactly_and_what_cannot_be_saved_is_named(tmp_path):
    rec = Reconstructor(measured_set(16))
    model = rec.tone  # an object of the package, walked attribute by attribute
    state = {
        "model": model,
        "tables": {(30.0, 90.0): (np.arange(6, dtype=np.int16), None), (0.0, 0.0): None},
        "scale": 0.1 + 0.2,  # a float JSON must give back exactly
        "f32": np.float32(1.5),
        "flags": [True, "ours", 3],
    }
    path = save_fits(state, tmp_path / "fits.npz", "d" * 64)
    back = load_fits(path, "d" * 64)
    assert back["scale"] == 0.1 + 0.2 and type(back["f32"]) is np.float32
    assert back["flags"] == [True, "ours", 3]
    assert list(back["tables"]) == [(30.0, 90.0), (0.0, 0.0)] and back["tables"][0.0, 0.0] is None
    np.testing.assert_array_equal(back["tables"][30.0, 90.0][0], np.arange(6, dtype=np.int16))
    again = back["model"]
    assert type(again) is tone.ToneModel
    for got, fitted in zip(again.coef, model.coef, strict=True):
        for a, b in zip(got, fitted, strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    weights = rec.two_level.weights((50.0, 10.0), (30.0, 90.0))
    for a, b in zip(
        again.correction((50.0, 10.0), weights), model.correction((50.0, 10.0), weights),
        strict=True,
    ):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    with pytest.raises(TypeError, match=r"state\['model'\]\.extra"):
        model.extra = _Model()
        encode_state({"model": model}, _Buffers())
    with pytest.raises(ValueError, match="not this program's"):
        decode_state({"o": "os:system", "f": {}}, [])
