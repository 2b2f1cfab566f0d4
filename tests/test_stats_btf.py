"""The compact statistical BTF: layout without pickle, identical rebuilds, bad files."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile

import numpy as np
import pytest

from app.cli import main
from processing.btf.engine import SliceEngine
from processing.btf.measured import MeasuredSet, MeasuredSlice, save_measured
from processing.btf.reconstruct import Reconstructor, output_pairs, with_relief_scale
from processing.btf.stats_btf import StatsBtf, read_stats_btf, write_stats_btf
from processing.core.directions import BONN81, PAPER13
from processing.core.errors import InputError
from processing.formats.btf_io import open_btf
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import SerialExecutor
from processing.synth.materials import get_material
from processing.texture.statistics import analyze

SIZE = 16
LIGHTS = BONN81[[0, 2, 5, 8, 11, 14, 20, 27, 33, 40, 47, 53, 60, 66, 72, 78]]
VIEWS = PAPER13[[0, 1, 2, 3, 4, 5, 7, 9, 11]]


def measured_set(material: str = "corduroy", size: int = SIZE) -> MeasuredSet:
    """Slices of a virtual material (ground truth renders) as a capture would measure them."""
    mat = get_material(material)
    out = []
    for tv, pv in VIEWS:
        imgs = mat.render_many(LIGHTS, (tv, pv), size)
        for k, ((ti, pi), img) in enumerate(zip(LIGHTS, imgs, strict=True)):
            out.append(
                MeasuredSlice(ti, pi, tv, pv, analyze(img), img, f"v{tv:g}-{pv:g}", f"{k:06d}")
            )
    return MeasuredSet(out, size, {"source": "test", "flash_colour": [1.0, 0.9, 0.8]})


@pytest.fixture(scope="module")
def measured() -> MeasuredSet:
    return measured_set()


def top_images_only(measured: MeasuredSet) -> MeasuredSet:
    """What a stats BTF holds of ``measured``: the top view's images (and the relief's
    calibration, made where the oblique images were at hand); ``ours`` rebuilds from it with
    the top view's base displaced, where every view's images give the views' own blend."""
    calibrated = with_relief_scale(measured)
    top = calibrated.top_view_id()
    return dataclasses.replace(
        calibrated,
        slices=[
            s if s.view_id == top else dataclasses.replace(s, image=None) for s in calibrated.slices
        ],
    )


@pytest.fixture(scope="module")
def stats_file(measured, tmp_path_factory):
    path = tmp_path_factory.mktemp("stats") / "s.btfstats.npz"
    write_stats_btf(measured, path, {"session_id": "abc123"}, lights=LIGHTS, views=VIEWS)
    return path


class Digest:
    def __init__(self):
        self.h = hashlib.sha256()
        self.pairs = []

    def write(self, tl, pl, tv, pv, image):
        self.pairs.append((tl, pl, tv, pv))
        self.h.update(np.ascontiguousarray(image).tobytes())


def test_file_is_a_plain_npz_with_the_documented_members(measured, stats_file):
    with np.load(stats_file, allow_pickle=False) as z:
        assert set(z.files) == {
            "header", "base_images", "base_index", "directions", "pixel", "bands", "mean_rgb",
            "basis", "sampling_lights", "sampling_views",
        }  # fmt: skip
        assert all(z[k].dtype != object for k in z.files)
        header = json.loads(str(z["header"][()]))
        n = len(measured)
        top = [k for k, s in enumerate(measured.slices) if s.view_id == "v0-0"]
        assert header["format"] == "btfcap-stats" and header["version"] == 1
        assert header["top_view"] == "v0-0" and len(header["slices"]) == n
        assert z["base_images"].shape == (len(top), SIZE, SIZE, 3)
        assert z["base_images"].dtype == np.float32
        np.testing.assert_array_equal(z["base_index"], top)
        assert z["pixel"].shape == (n, 3, 256) and z["bands"].shape[0] == n
        np.testing.assert_array_equal(z["sampling_lights"], LIGHTS)
        # the base textures are the top view's images, exactly
        np.testing.assert_array_equal(z["base_images"][3], measured.slices[top[3]].image)
    with zipfile.ZipFile(stats_file) as zf:
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())


def test_read_back_equals_what_was_written(measured, stats_file):
    back = read_stats_btf(stats_file)
    assert isinstance(back, StatsBtf) and isinstance(back, MeasuredSet)
    assert back.size == SIZE and len(back) == len(measured)
    # the set's meta, and the relief's calibration made from its oblique images
    assert back.meta == with_relief_scale(measured).meta != measured.meta
    assert back.provenance["session_id"] == "abc123"
    np.testing.assert_array_equal(back.sampling_views, VIEWS)
    for a, b in zip(measured, back, strict=True):
        assert (a.theta_i, a.phi_i, a.theta_v, a.phi_v) == (b.theta_i, b.phi_i, b.theta_v, b.phi_v)
        assert (a.view_id, a.shot_id) == (b.view_id, b.shot_id)
        for key in ("pixel", "bands", "mean_rgb", "basis"):
            x, y = getattr(a.stats, key), getattr(b.stats, key)
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        if a.view_id == "v0-0":
            np.testing.assert_array_equal(a.image, b.image)
        else:
            assert b.image is None  # only the base textures are kept


@pytest.mark.parametrize("method", ["ours", "top_view", "brdf_modulated"])
def test_the_stats_file_alone_rebuilds_the_btf_bit_for_bit(measured, stats_file, method):
    lights, views = BONN81[::9], BONN81[[0, 4, 13, 30, 50, 70]]
    ref, got = Digest(), Digest()
    engine = SliceEngine(top_images_only(measured))
    for light, view in output_pairs(lights, views):
        ref.write(*light, *view, engine.slice(light, view, method))
    stats_engine = SliceEngine(read_stats_btf(stats_file))
    for light, view in output_pairs(lights, views):
        got.write(*light, *view, stats_engine.slice(light, view, method))
    assert got.pairs == ref.pairs and len(ref.pairs) == 9 * 6
    assert got.h.hexdigest() == ref.h.hexdigest()


def test_direct_interp_needs_images_the_stats_file_does_not_keep(stats_file):
    with pytest.raises(InputError, match="direct_interp"):
        Reconstructor(read_stats_btf(stats_file)).slice((30, 0), (60, 90), "direct_interp")


def test_cli_from_stats_rebuilds_one_slice_and_the_whole_btf(measured, stats_file, tmp_path):
    from processing.formats.btf_io import decode_exr

    one = tmp_path / "one.exr"
    assert main(["reconstruct", "--from-stats", str(stats_file), "--slice", "40", "100",
                 "45", "10", "--out", str(one)]) == 0  # fmt: skip
    ref = Reconstructor(top_images_only(measured)).slice((40, 100), (45, 10))
    np.testing.assert_allclose(decode_exr(one.read_bytes(), one), ref, rtol=2**-11, atol=1e-7)

    out = tmp_path / "btf"
    assert main(["reconstruct", "--from-stats", str(stats_file), "--out", str(out),
                 "--workers", "1"]) == 0  # fmt: skip
    run_btf_job(
        top_images_only(measured), tmp_path / "ref", LIGHTS, VIEWS, executor=SerialExecutor()
    )
    a, b = open_btf(out), open_btf(tmp_path / "ref")
    assert len(a.pairs) == len(LIGHTS) * len(VIEWS) and sorted(a.pairs) == sorted(b.pairs)
    for p in a.pairs[::7]:
        # the same half-float files: the rebuild is the reconstruction of what it holds
        np.testing.assert_array_equal(a.read(*p), b.read(*p))
    assert a.meta["provenance"]["session_id"] == "abc123"


def test_cli_reconstruct_needs_a_session_or_a_stats_file(capsys):
    assert main(["reconstruct"]) == 2  # bad usage
    assert "--from-stats" in capsys.readouterr().err


def test_write_refuses_a_set_whose_top_view_has_no_images(measured, tmp_path):
    stripped = MeasuredSet(
        [MeasuredSlice(s.theta_i, s.phi_i, s.theta_v, s.phi_v, s.stats, None, s.view_id)
         for s in measured],
        measured.size,
    )  # fmt: skip
    with pytest.raises(InputError, match="top view"):
        write_stats_btf(stripped, tmp_path / "x.npz")
    assert not list(tmp_path.iterdir())


def test_bad_files_are_named_in_the_error(measured, stats_file, tmp_path):
    with pytest.raises(InputError, match="no stats BTF file") as e:
        read_stats_btf(tmp_path / "missing.npz")
    assert "missing.npz" in str(e.value)
    # a measured-slices npz is not a stats BTF
    other = save_measured(MeasuredSet(measured.slices[:3], SIZE), tmp_path / "m.npz")
    with pytest.raises(InputError, match="not a stats BTF"):
        read_stats_btf(other)
    cut = tmp_path / "cut.btfstats.npz"
    cut.write_bytes(stats_file.read_bytes()[:5000])
    with pytest.raises(InputError, match="damaged") as e:
        read_stats_btf(cut)
    assert "cut.btfstats.npz" in str(e.value)
    # a newer version is refused, not misread
    with np.load(stats_file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays["header"][()]))
    header["version"] = 99
    arrays["header"] = np.array(json.dumps(header))
    newer = tmp_path / "newer.npz"
    np.savez(newer, **arrays)
    with pytest.raises(InputError, match="newer btfcap"):
        read_stats_btf(newer)
    # a member of the wrong shape
    arrays["header"] = np.array(json.dumps({**header, "version": 1}))
    arrays["pixel"] = arrays["pixel"][:, :, :10]
    np.savez(tmp_path / "shape.npz", **arrays)
    with pytest.raises(InputError, match="pixel"):
        read_stats_btf(tmp_path / "shape.npz")
