"""Export: each format read back equals what was written, the bundle and its report, the CLI."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from processing.btf.measured import save_measured
from processing.btf.reconstruct import Reconstructor
from processing.btf.stats_btf import read_stats_btf
from processing.core.color import linear_to_srgb8
from processing.core.errors import BtfcapError, Cancelled, SessionError
from processing.core.progress import CancelToken
from processing.formats.btf_io import open_btf
from processing.jobs.btf_job import run_btf_job
from processing.jobs.executors import SerialExecutor
from processing.outputs.export import export_bundle, export_format
from processing.store.session import Session
from tests.test_stats_btf import LIGHTS as MEASURED_LIGHTS
from tests.test_stats_btf import SIZE, measured_set, top_images_only
from tests.test_stats_btf import VIEWS as MEASURED_VIEWS

ROOT = Path(__file__).resolve().parents[1]
INTEROP_PY = ROOT / ".venv-interop" / "bin" / "python"
# the output sampling of these tests: few pairs, on and off the measured directions
LIGHTS = np.concatenate([MEASURED_LIGHTS[::3], [[22.0, 40.0], [50.0, 200.0]]])
VIEWS = np.concatenate([MEASURED_VIEWS[::3], [[45.0, 60.0]]])
HALF = dict(rtol=2.0**-10, atol=1e-6)  # half-float precision of the exr format


@pytest.fixture(scope="module")
def measured():
    return measured_set("knit")


@pytest.fixture(scope="module")
def reference(measured):
    """The reconstruction of every output pair, straight from the measured set."""
    rec = Reconstructor(measured)
    return {
        (float(lt), float(lp), float(vt), float(vp)): rec.slice((lt, lp), (vt, vp))
        for vt, vp in VIEWS
        for lt, lp in LIGHTS
    }


@pytest.fixture(scope="module")
def job(measured, tmp_path_factory):
    """The session's reconstruction of the output sampling as its job leaves derived/btf: run
    once, copied into the sessions of the tests that start from it (the folder's bytes do not
    depend on where it is)."""
    out = tmp_path_factory.mktemp("job") / "btf"
    run_btf_job(measured, out, LIGHTS, VIEWS, executor=SerialExecutor())
    return out


def _reconstructed(session, job) -> Path:
    derived = Path(session.derived_dir) / "btf"
    shutil.copytree(job, derived)
    return derived


@pytest.fixture
def session(measured, tmp_path):
    s = Session.create(tmp_path / "sess", camera="sim://")
    for k in range(3):
        s.add_shot(b"\xff\xd8 not a real photo %d" % k, f"shot{k}.jpg")
    ids = [x.id for x in s.shots]
    s.flag_shot(ids[1], "overexposed", "12% of the pixels clip")
    s.reject_shot(ids[2], "operator: flash in the frame")
    s.set_calibration(
        {"method": "zhang-opencv", "rms_px": 0.31, "n_used": 14, "coverage": 0.72,
         "image_size": [2400, 1600]}
    )  # fmt: skip
    save_measured(measured, Path(s.derived_dir) / "measured.npz")
    yield s
    s.close()


def _check_exr(path, reference):
    btf = open_btf(path)
    assert btf.format == "exr" and btf.size == SIZE and btf.meta["complete"] is True
    assert sorted(btf.pairs) == sorted(reference)
    for p in btf.pairs:
        np.testing.assert_allclose(btf.read(*p), reference[p], **HALF)
    return btf


def test_exr_export_reads_back_as_the_reconstruction(session, reference):
    res = export_format(session, "exr", lights=LIGHTS, views=VIEWS)
    assert Path(res["out"]) == Path(session.export_dir) / "btf" and res["bytes"] > 0
    btf = _check_exr(res["out"], reference)
    assert btf.meta["provenance"]["session_id"] == session.id
    assert btf.meta["provenance"]["calibration"]["rms_px"] == 0.31


def test_ubo2003_export_reads_back_within_8_bit_jpeg(session, reference, tmp_path):
    res = export_format(session, "ubo2003", tmp_path / "u.zip", lights=LIGHTS, views=VIEWS)
    btf = open_btf(res["out"])
    assert btf.format == "ubo2003" and sorted(btf.pairs) == sorted(reference)
    for p in btf.pairs:
        got, want = linear_to_srgb8(btf.read(*p)).astype(int), linear_to_srgb8(reference[p])
        assert np.abs(got - want.astype(int)).mean() < 3.5  # JPEG q95 of 16 px textures


@pytest.mark.skipif(not INTEROP_PY.exists(), reason=f"{INTEROP_PY} missing (make test installs it)")
def test_btf_extractor_opens_the_ubo2003_export(session, reference, tmp_path):
    zpath = Path(export_format(session, "ubo2003", tmp_path / "u.zip", lights=LIGHTS,
                               views=VIEWS)["out"])  # fmt: skip
    script = textwrap.dedent(
        """
        import json, sys
        from btf_extractor import Ubo2003
        btf = Ubo2003(sys.argv[1])
        a = sorted(btf.angles_set)
        img = btf.angles_to_image(*a[0])
        print(json.dumps({"n": len(a), "first": a[0], "shape": list(img.shape),
                          "mean": float(img.mean())}))
        """
    )
    r = subprocess.run([str(INTEROP_PY), "-c", script, str(zpath)], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["n"] == len(reference) and out["shape"] == [SIZE, SIZE, 3]
    key = tuple(float(x) for x in out["first"])
    want = linear_to_srgb8(reference[key]).mean()
    assert abs(out["mean"] - want) < 2.0  # the same 8-bit values, BGR or RGB alike


def test_stats_export_rebuilds_the_reconstruction_of_what_it_holds(session, measured, reference):
    res = export_format(session, "stats", lights=LIGHTS, views=VIEWS)
    assert res["out"].endswith(f"{session.id}.btfstats.npz")
    stats = read_stats_btf(res["out"])
    rec = Reconstructor(stats)
    # the stats BTF keeps the top view's images (and the relief's calibration): its rebuild is
    # the reconstruction of what it holds (the top view's base displaced), where the session's
    # blends every view's images
    held = Reconstructor(top_images_only(measured))
    for p in list(reference)[::5]:
        np.testing.assert_array_equal(rec.slice(p[:2], p[2:]), held.slice(p[:2], p[2:]))


def test_bundle_holds_every_file_and_a_report_that_links_them(session, measured, reference):
    seen = []
    res = export_bundle(session, progress=seen.append, lights=LIGHTS, views=VIEWS,
                        preview_size=64)  # fmt: skip
    out = Path(res["out"])
    assert out == Path(session.export_dir)
    assert {p.stage for p in seen} >= {"exr", "stats", "previews", "report"}
    _check_exr(out / "btf", reference)
    stats = read_stats_btf(res["files"]["stats"])
    assert len(stats) == len(measured)
    for name in ("sphere", "cloth"):
        img = cv2.imread(str(out / "previews" / f"{name}.png"))
        assert img.shape == (64, 64, 3) and img.max() > 50
    sizes = res["sizes"]
    assert sizes["exr_bytes"] == sum(f.stat().st_size for f in (out / "btf").iterdir())
    assert sizes["stats_bytes"] == Path(res["files"]["stats"]).stat().st_size
    manifest = json.loads((out / "bundle.json").read_text())
    assert manifest["sizes"]["exr_bytes"] == sizes["exr_bytes"]
    for entry in manifest["files"].values():
        assert (out / entry["path"]).exists()

    page = (out / "report.html").read_text()
    for heading in ("What was captured", "Calibration quality", "Target and flash geometry",
                    "Light coverage per view", "QA flags", "Preview renders", "Files"):  # fmt: skip
        assert f">{heading}<" in page
    assert "0.310 px" in page and "overexposed" in page and "12% of the pixels clip" in page
    assert "operator: flash in the frame" in page
    for src in re.findall(r"<img src='([^']+)'", page):
        assert src.startswith("data:image/png;base64,") or (out / src).is_file(), src
    for href in re.findall(r"<a href='([^']+)'", page):
        assert (out / href).exists(), href


def test_bundle_copies_a_complete_reconstruction_from_derived(session, job, tmp_path):
    derived = _reconstructed(session, job)
    res = export_format(session, "exr", tmp_path / "copy", lights=LIGHTS, views=VIEWS)
    assert res["out"] == str(tmp_path / "copy")
    for f in derived.iterdir():
        assert (tmp_path / "copy" / f.name).read_bytes() == f.read_bytes()
    # another sampling is reconstructed, not copied
    other = export_format(session, "exr", tmp_path / "other", lights=LIGHTS[:4], views=VIEWS[:2])
    assert len(open_btf(other["out"]).pairs) == 8


@pytest.mark.parametrize("damage", ["truncated", "deleted"])
@pytest.mark.parametrize("fmt", ["exr", "ubo2003"])
def test_a_slice_damaged_in_derived_is_recomputed_not_exported(damage, fmt, session, job, tmp_path):
    # derived/btf is copied (or transcoded) by the export: a slice damaged since the
    # reconstruction (a disk error, an edit) must not reach the export as it is; the job that
    # made it recomputes that slice, and the export is the one of an undamaged folder
    derived = _reconstructed(session, job)
    intact = {f.name: f.read_bytes() for f in derived.iterdir()}
    clean = export_format(session, fmt, tmp_path / f"clean.{fmt}", lights=LIGHTS, views=VIEWS)
    victim = sorted(n for n in intact if n.endswith(".exr"))[5]
    if damage == "truncated":
        (derived / victim).write_bytes(intact[victim][: len(intact[victim]) // 2])
    else:
        (derived / victim).unlink()
    res = export_format(session, fmt, tmp_path / f"out.{fmt}", lights=LIGHTS, views=VIEWS)
    assert (derived / victim).read_bytes() == intact[victim]  # repaired in place
    if fmt == "exr":
        for name, data in intact.items():
            if name != "job.jsonl":  # (the repair's lines are journalled too)
                assert (Path(res["out"]) / name).read_bytes() == data, name
    else:
        assert Path(res["out"]).read_bytes() == Path(clean["out"]).read_bytes()


def test_a_damaged_slice_under_a_manifest_that_cannot_redo_it_is_an_error_naming_it(
    session, job, tmp_path
):
    derived = _reconstructed(session, job)
    lines = (derived / "job.jsonl").read_text().splitlines()
    head = json.loads(lines[0])
    head["lights"] = "every one"  # a hand-edited manifest
    (derived / "job.jsonl").write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    victim = sorted(derived.glob("*.exr"))[0]
    victim.write_bytes(victim.read_bytes()[:100])
    with pytest.raises(BtfcapError, match=f"{re.escape(victim.name)} does not match its checksum"):
        export_format(session, "exr", tmp_path / "out", lights=LIGHTS, views=VIEWS)


@pytest.mark.parametrize("stale", ["another measured set", "another method"])
def test_a_reconstruction_of_something_else_in_derived_is_not_copied(
    stale, session, measured, reference, tmp_path
):
    # what the session's derived/btf was made from is named by its job manifest: a session
    # processed again since, or a BTF of another method, must not stand in for this export
    derived = Path(session.derived_dir) / "btf"
    if stale == "another measured set":
        run_btf_job(measured_set("carpet"), derived, LIGHTS, VIEWS, executor=SerialExecutor())
    else:
        run_btf_job(measured, derived, LIGHTS, VIEWS, method="paper", executor=SerialExecutor())
    res = export_format(session, "exr", tmp_path / "fresh", lights=LIGHTS, views=VIEWS)
    _check_exr(res["out"], reference)


def test_unprocessed_session_and_cancel(tmp_path, session):
    bare = Session.create(tmp_path / "bare")
    with pytest.raises(SessionError, match="not been processed"):
        export_bundle(bare, lights=LIGHTS, views=VIEWS)
    bare.close()
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled):
        export_bundle(session, cancel=token, lights=LIGHTS, views=VIEWS)
    with pytest.raises(ValueError, match="unknown export format"):
        export_format(session, "tiff")


def test_cli_export(session, tmp_path, capsys):
    session.close()
    path = str(session.path)
    assert main(["export", path, "--format", "stats", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert Path(res["out"]).is_file() and res["bytes"] > 0
    assert main(["export", str(tmp_path / "nowhere")]) == 1
    assert "no session folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["export", path, "--format", "png"])
    assert e.value.code == 2


@pytest.mark.slow
def test_cli_export_bundle_with_a_named_sampling(session, tmp_path, capsys):
    session.close()
    out = tmp_path / "bundle"
    assert main(["export", str(session.path), "--sampling", "paper13", "--workers", "1",
                 "--out", str(out)]) == 0  # fmt: skip
    assert "stats BTF" in capsys.readouterr().out
    assert len(open_btf(out / "btf").pairs) == 13 * 13
    assert (out / "report.html").is_file() and (out / "previews" / "cloth.png").is_file()
