"""BTF files: exr folder and ubo2003 zip round trips, interoperability, bad files, full disks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from processing.core.color import linear_to_srgb8
from processing.core.directions import BONN81, slice_name
from processing.core.errors import BtfcapError, InputError
from processing.formats import btf_io
from processing.formats.btf_io import ExrBtfWriter, Ubo2003Writer, open_btf, writer_for
from processing.store.durable import TEMP_PREFIX
from processing.synth.materials import get_material, write_dense_btf
from tests._btf_files import edit_btf_json, write_raw_exr

ROOT = Path(__file__).resolve().parents[1]
INTEROP_PY = ROOT / ".venv-interop" / "bin" / "python"

LIGHTS = [(0.0, 0.0), (45.0, 120.0), (75.0, 345.0)]
VIEWS = [(0.0, 0.0), (60.0, 18.0)]


def _slices(size=32):
    """Material slices (a realistic texture) for every LIGHTS × VIEWS pair."""
    m = get_material("knit")
    out = {}
    for tv, pv in VIEWS:
        for (ti, pi), img in zip(LIGHTS, m.render_many(LIGHTS, (tv, pv), size), strict=True):
            out[(ti, pi, tv, pv)] = img
    return out


def _write(writer, slices):
    with writer as w:
        for (ti, pi, tv, pv), img in slices.items():
            w.write(ti, pi, tv, pv, img)


def test_exr_round_trip_is_within_half_precision(tmp_path):
    rng = np.random.default_rng(0)
    slices = _slices()
    # also values a JPEG could not hold: highlights above 1 and tiny shadows
    slices[(30.0, 0.0, 0.0, 0.0)] = (rng.uniform(0, 1, (32, 32, 3)) ** 4 * 40).astype(np.float32)
    prov = {"session_id": "abc123", "calibration": {"rms_px": 0.21}}
    _write(
        ExrBtfWriter(tmp_path / "btf", size=32, lights=LIGHTS, views=VIEWS, provenance=prov), slices
    )
    btf = open_btf(tmp_path / "btf")
    assert btf.format == "exr" and btf.size == 32
    assert sorted(btf.pairs) == sorted(slices)
    for key, img in slices.items():
        back = btf.read(*key)
        assert back.dtype == np.float32 and back.shape == (32, 32, 3)
        # half floats: 11 significant bits, relative error ≤ 2^-11 (plus subnormals near 0)
        np.testing.assert_allclose(back, img, rtol=2.0**-11, atol=2.0**-24)
    assert (tmp_path / "btf" / f"{slice_name(45, 120, 60, 18)}.exr").is_file()
    meta = json.loads((tmp_path / "btf" / "btf.json").read_text())
    assert meta["colour_space"] == "linear Rec.709" and meta["size"] == 32
    assert meta["sampling"]["lights"] == [list(x) for x in LIGHTS]
    assert meta["provenance"]["session_id"] == "abc123"
    assert meta["provenance"]["calibration"] == {"rms_px": 0.21}
    assert meta["provenance"]["software"]["name"] == "btfcap"
    assert "reflectance factor" in meta["units"]


def test_ubo2003_round_trip_is_within_jpeg_quality(tmp_path):
    slices = _slices()
    _write(Ubo2003Writer(tmp_path / "b.zip", size=32, lights=LIGHTS, views=VIEWS), slices)
    btf = open_btf(tmp_path / "b.zip")
    assert btf.format == "ubo2003" and btf.size == 32 and sorted(btf.pairs) == sorted(slices)
    for key, img in slices.items():
        back = btf.read(*key)
        # Compared in 8-bit sRGB code values: JPEG q95 4:4:4 on a busy knit texture keeps the
        # mean error under 3.5 codes and 99 % of the values within 12 codes.
        d = np.abs(linear_to_srgb8(back).astype(int) - linear_to_srgb8(img).astype(int))
        assert d.mean() < 3.5, (key, d.mean())
        assert np.percentile(d, 99) <= 12, (key, np.percentile(d, 99))
        # and the mean level (what the average BRDF sees) within 2 %
        np.testing.assert_allclose(
            back.mean(axis=(0, 1)), np.clip(img, 0, 1).mean(axis=(0, 1)), rtol=0.02
        )


def test_ubo2003_exposure_keeps_highlights_above_one(tmp_path):
    img = np.full((16, 16, 3), 2.5, np.float32)
    with Ubo2003Writer(
        tmp_path / "e.zip", size=16, lights=[(0, 0)], views=[(0, 0)], exposure=0.25
    ) as w:
        w.write(0, 0, 0, 0, img)
    back = open_btf(tmp_path / "e.zip").read(0, 0, 0, 0)
    np.testing.assert_allclose(back, 2.5, rtol=0.01)


def test_writers_stream_and_appear_atomically(tmp_path):
    img = np.full((8, 8, 3), 0.5, np.float32)
    w = ExrBtfWriter(tmp_path / "f", size=8, lights=[(0, 0), (15, 60)], views=[(0, 0)])
    w.write(0, 0, 0, 0, img)
    # slices are written in groups (one fsync of the folder a group), each whole under its
    # final name, with no temporary left behind
    assert os.listdir(tmp_path / "f") == []
    w.flush()
    assert sorted(os.listdir(tmp_path / "f")) == [f"{slice_name(0, 0, 0, 0)}.exr"]
    w.close()
    meta = json.loads((tmp_path / "f" / "btf.json").read_text())
    assert meta["complete"] is False and meta["pairs"] == [[0.0, 0.0, 0.0, 0.0]]

    z = Ubo2003Writer(tmp_path / "z.zip", size=8, lights=[(0, 0)], views=[(0, 0)])
    z.write(0, 0, 0, 0, img)
    assert not (tmp_path / "z.zip").exists()  # only a temporary until close
    assert len(list(tmp_path.glob(f"{TEMP_PREFIX}z.zip.*"))) == 1
    z.close()
    assert (tmp_path / "z.zip").is_file() and not list(tmp_path.glob(f"{TEMP_PREFIX}*"))


def test_writers_reject_duplicates_bad_shapes_and_formats(tmp_path):
    w = writer_for("exr", tmp_path / "d", size=8, lights=[(0, 0)], views=[(0, 0)])
    w.write(0, 0, 0, 0, np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="already written"):
        w.write(0, 360, 0, 0, np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(8, 8, 3\)"):
        w.write(15, 0, 0, 0, np.zeros((8, 9, 3), np.float32))
    with pytest.raises(ValueError, match="NaN"):
        w.write(15, 0, 0, 0, np.full((8, 8, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match="exr, ubo2003"):
        writer_for("png", tmp_path / "x", size=8, lights=[(0, 0)], views=[(0, 0)])


def test_unwritable_folder_names_the_path(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(BtfcapError, match="a_file"):
        ExrBtfWriter(blocker / "btf", size=8, lights=[(0, 0)], views=[(0, 0)])
    with pytest.raises(BtfcapError, match="a_file"):
        Ubo2003Writer(blocker / "b.zip", size=8, lights=[(0, 0)], views=[(0, 0)])


@pytest.mark.parametrize("fmt", ["exr", "ubo2003"])
def test_a_full_disk_raises_an_error_naming_the_file(tmp_path, fmt):
    # A real write failure: the child may not grow any file past 40 kB (RLIMIT_FSIZE, EFBIG),
    # as a full disk would refuse it (ENOSPC).
    target = tmp_path / ("btf" if fmt == "exr" else "b.zip")
    code = textwrap.dedent(
        f"""
        import resource, signal, sys
        import numpy as np
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))
        from processing.formats.btf_io import writer_for
        from processing.core.errors import BtfcapError
        rng = np.random.default_rng(0)
        try:
            lights = [(15, p) for p in range(0, 360, 10)]
            with writer_for({fmt!r}, {str(target)!r}, size=96, lights=lights, views=[(0, 0)]) as w:
                for p in range(0, 360, 10):
                    w.write(15, p, 0, 0, rng.uniform(0, 1, (96, 96, 3)).astype(np.float32))
        except BtfcapError as e:
            print("BTFCAPERROR", e)
            sys.exit(3)
        """
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 3, r.stdout + r.stderr
    assert str(target) in r.stdout and ("too large" in r.stdout or "space" in r.stdout), r.stdout


def test_truncated_exr_gives_an_input_error_naming_the_file(tmp_path):
    slices = _slices(16)
    _write(ExrBtfWriter(tmp_path / "t", size=16, lights=LIGHTS, views=VIEWS), slices)
    victim = tmp_path / "t" / f"{slice_name(45, 120, 60, 18)}.exr"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    btf = open_btf(tmp_path / "t")
    with pytest.raises(InputError, match=r"tl045 pl120 tv060 pv018\.exr"):
        btf.read(45, 120, 60, 18)
    np.testing.assert_allclose(btf.read(0, 0, 0, 0), slices[(0, 0, 0, 0)], rtol=1e-3)


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        (np.nan, "NaN or infinite"),
        (np.inf, "NaN or infinite"),
        (-np.inf, "NaN or infinite"),
        (-1e4, "down to -10000"),
        (-0.5, "down to -0.5"),
    ],
)
def test_a_slice_with_nan_infinite_or_negative_values_is_an_input_error_naming_it(
    tmp_path, value, problem
):
    slices = _slices(16)
    _write(ExrBtfWriter(tmp_path / "t", size=16, lights=LIGHTS, views=VIEWS), slices)
    victim = tmp_path / "t" / f"{slice_name(45, 120, 60, 18)}.exr"
    image = np.full((16, 16, 3), 0.3, np.float32)
    image[0, 5, 2] = value
    write_raw_exr(victim, image)
    btf = open_btf(tmp_path / "t")
    with pytest.raises(InputError, match=problem) as e:
        btf.read(45, 120, 60, 18)
    assert str(victim) in str(e.value)
    np.testing.assert_allclose(btf.read(0, 0, 0, 0), slices[(0, 0, 0, 0)], rtol=1e-3)


@pytest.mark.parametrize("kind", ["noise around black", "ringing beside a highlight"])
def test_a_slice_with_slightly_negative_noise_reads_as_written(tmp_path, kind):
    slices = _slices(16)
    _write(ExrBtfWriter(tmp_path / "t", size=16, lights=LIGHTS, views=VIEWS), slices)
    image = np.full((16, 16, 3), 0.3, np.float32)
    if kind == "noise around black":  # measurement noise, from a BTF made elsewhere
        image[0, 5, 2] = -0.004
    else:  # a resampled or filtered BTF rings below 0 beside a bright specular texel
        image[4, 4] = 6.0
        image[4, 5] = -0.4
    write_raw_exr(tmp_path / "t" / f"{slice_name(45, 120, 60, 18)}.exr", image)
    back = open_btf(tmp_path / "t").read(45, 120, 60, 18)
    np.testing.assert_allclose(back, image, rtol=2.0**-11)


def test_writers_refuse_a_slice_a_reader_would_refuse(tmp_path):
    w = ExrBtfWriter(tmp_path / "w", size=8, lights=[(0, 0)], views=[(0, 0)])
    with pytest.raises(ValueError, match="BTF values are >= 0"):
        w.write(0, 0, 0, 0, np.full((8, 8, 3), -1.0, np.float32))
    with pytest.raises(ValueError, match="NaN or infinite"):
        w.write(0, 0, 0, 0, np.full((8, 8, 3), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"θ must be within \[0, 90\]"):
        ExrBtfWriter(tmp_path / "x", size=8, lights=[(95, 0)], views=[(0, 0)])


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda m: m["provenance"].update(footprint_texels=-5), r"footprint_texels.*got -5"),
        (lambda m: m["provenance"].update(footprint_texels="abc"), r"footprint_texels.*'abc'"),
        (lambda m: m["provenance"].update(footprint_texels=True), r"footprint_texels.*True"),
        (lambda m: m["sampling"]["lights"].__setitem__(0, [1e308, 0]), r"sampling\.lights\[0\]"),
        (lambda m: m["sampling"]["lights"].__setitem__(1, [-1, 0]), r"sampling\.lights\[1\]"),
        (lambda m: m["sampling"]["views"].__setitem__(1, [90.5, 0]), r"sampling\.views\[1\]"),
        (lambda m: m["sampling"]["views"].__setitem__(0, [0, "x"]), r"sampling\.views\[0\]"),
    ],
    ids=[
        "footprint<0",
        "footprint-text",
        "footprint-bool",
        "light-1e308",
        "light-below-0",
        "view-past-90",
        "view-text",
    ],
)
def test_btf_json_footprint_and_sampling_are_checked_naming_the_file(tmp_path, edit, problem):
    _write(ExrBtfWriter(tmp_path / "t", size=16, lights=LIGHTS, views=VIEWS), _slices(16))
    meta = edit_btf_json(tmp_path / "t", edit)
    with pytest.raises(InputError, match=problem) as e:
        open_btf(tmp_path / "t")
    assert str(meta) in str(e.value)


def test_btf_json_footprint_of_ours_is_read(tmp_path):
    from processing.btf.footprint import FOOTPRINT_META_KEY

    assert btf_io.FOOTPRINT_KEY == FOOTPRINT_META_KEY  # the two layers name one record
    prov = {FOOTPRINT_META_KEY: 1.5}
    _write(
        ExrBtfWriter(tmp_path / "t", size=16, lights=LIGHTS, views=VIEWS, provenance=prov),
        _slices(16),
    )
    assert open_btf(tmp_path / "t").meta["provenance"][FOOTPRINT_META_KEY] == 1.5
    edit_btf_json(tmp_path / "t", lambda m: m["provenance"].update(footprint_texels=None))
    assert open_btf(tmp_path / "t").meta["provenance"][FOOTPRINT_META_KEY] is None


def test_zip_with_a_bad_member_name_gives_an_input_error(tmp_path):
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("tl000 pl000 tv000 pv000.jpg", btf_io.encode_jpeg(np.zeros((8, 8, 3))))
        z.writestr("holiday photo.jpg", b"...")
    with pytest.raises(InputError, match=r"bad\.zip.*holiday photo\.jpg"):
        open_btf(bad)


def test_other_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(InputError, match="nothing_here"):
        open_btf(tmp_path / "nothing_here")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"PK\x03\x04 this is not really a zip")
    with pytest.raises(InputError, match="junk.zip"):
        open_btf(junk)
    corrupt = tmp_path / "corrupt.zip"
    with zipfile.ZipFile(corrupt, "w") as z:
        z.writestr("tl000 pl000 tv000 pv000.jpg", b"\xff\xd8 not a jpeg")
    with pytest.raises(InputError, match=r"corrupt\.zip.*tl000 pl000 tv000 pv000\.jpg"):
        open_btf(corrupt)  # the size is read from the first slice
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty"):
        open_btf(tmp_path / "empty")
    with pytest.raises(KeyError, match="tl015"):
        _write(
            ExrBtfWriter(tmp_path / "one", size=8, lights=[(0, 0)], views=[(0, 0)]),
            {(0, 0, 0, 0): np.zeros((8, 8, 3), np.float32)},
        )
        open_btf(tmp_path / "one").read(15, 0, 0, 0)


def test_reads_a_bonn_ubo2003_zip_as_published(tmp_path):
    # The published archives hold only JPEGs named by the four angles, in a folder of the zip,
    # beside the odd text file; the images are 8-bit sRGB.
    rng = np.random.default_rng(1)
    pub = tmp_path / "UBO_TEST256.zip"
    expected = {}
    with zipfile.ZipFile(pub, "w") as z:
        z.writestr("test256/readme.txt", "Bonn BTF database")
        for tl, pl, tv, pv in [(0, 0, 0, 0), (15, 60, 0, 0), (75, 345, 60, 288)]:
            bgr = rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)
            bgr = cv2.GaussianBlur(bgr, (5, 5), 0)
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 100])
            z.writestr(f"test256/tl{tl:03} pl{pl:03} tv{tv:03} pv{pv:03}.jpg", buf.tobytes())
            expected[(float(tl), float(pl), float(tv), float(pv))] = cv2.imdecode(
                buf, cv2.IMREAD_COLOR
            )
    btf = open_btf(pub)
    assert btf.format == "bonn-ubo2003" and btf.size == 24
    assert sorted(btf.pairs) == sorted(expected)
    np.testing.assert_array_equal(btf.views, [[0, 0], [60, 288]])
    for key, bgr in expected.items():
        np.testing.assert_array_equal(linear_to_srgb8(btf.read(*key)), bgr[..., ::-1])


@pytest.mark.skipif(not INTEROP_PY.exists(), reason=f"{INTEROP_PY} missing (make test installs it)")
def test_btf_extractor_reads_our_ubo2003_export(tmp_path):
    slices = _slices()
    zpath = tmp_path / "ours.zip"
    _write(Ubo2003Writer(zpath, size=32, lights=LIGHTS, views=VIEWS), slices)
    out = tmp_path / "extracted"
    out.mkdir()
    script = textwrap.dedent(
        """
        import json, sys
        import numpy as np
        from btf_extractor import Ubo2003
        btf = Ubo2003(sys.argv[1])
        angles = sorted(btf.angles_set)
        for k, a in enumerate(angles):
            np.save(f"{sys.argv[2]}/{k}.npy", btf.angles_to_image(*a))
        print(json.dumps(angles))
        """
    )
    r = subprocess.run(
        [str(INTEROP_PY), "-c", script, str(zpath), str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    angles = [tuple(a) for a in json.loads(r.stdout.strip().splitlines()[-1])]
    assert sorted(angles) == sorted(tuple(round(x) for x in k) for k in slices)
    ours = open_btf(zpath)
    for k, a in enumerate(angles):
        bgr = np.load(out / f"{k}.npy", allow_pickle=False)
        assert bgr.dtype == np.uint8 and bgr.shape == (32, 32, 3)
        # btf-extractor decodes the very JPEG we read: the same 8-bit values (±1 for IDCTs)
        ref = linear_to_srgb8(ours.read(*a))
        assert np.abs(bgr[..., ::-1].astype(int) - ref.astype(int)).max() <= 1
        # and they are the images we wrote, within JPEG quality
        written = linear_to_srgb8(slices[tuple(float(x) for x in a)])
        assert np.abs(bgr[..., ::-1].astype(int) - written.astype(int)).mean() < 3.5


def test_write_dense_btf_round_trips_through_an_exr_folder(tmp_path):
    m = get_material("corduroy")
    lights, views = BONN81[[0, 7, 40]], BONN81[[0, 50]]
    with ExrBtfWriter(tmp_path / "gt", size=16, lights=lights, views=views) as w:
        n = write_dense_btf(m, lights, views, 16, w)
    assert n == 6
    btf = open_btf(tmp_path / "gt")
    assert len(btf.pairs) == 6 and btf.meta["complete"] is True
    ref = m.render(tuple(lights[1]), tuple(views[1]), 16)
    np.testing.assert_allclose(btf.read(*lights[1], *views[1]), ref, rtol=2.0**-11, atol=1e-6)
