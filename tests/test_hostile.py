"""Hostile input: what a careless or hostile user does, and what must hold every time.

Every case asserts the exit status (1 a failed run, 2 bad usage), one error line naming the
file (or the option) and what is wrong, no traceback, and that nothing the session stores
(session.json, journal.jsonl, shots/, calibration/) changed: the session is hashed before and
after. Property-based cases (hypothesis) throw random manifests, journal lines, stats headers,
btf.json files and image headers at the readers: each either reads or refuses naming the file,
never anything else.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import shutil
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.cli import main
from processing.btf.measured import MeasuredSet, MeasuredSlice, save_measured
from processing.btf.stats_btf import read_stats_btf, write_stats_btf
from processing.core.directions import BONN81, PAPER13
from processing.core.errors import InputError, SessionError
from processing.formats.btf_io import ExrBtfWriter, encode_exr, open_btf
from processing.formats.photos import read_photo
from processing.store.records import Calibration, Settings, Target
from processing.store.session import Session
from processing.synth.materials import get_material
from processing.texture.statistics import analyze

SIZE = 16
LIGHTS = BONN81[[0, 2, 5, 8, 14, 27, 40, 60]]
VIEWS = PAPER13[[0, 1, 5]]
STORED = ("session.json", "journal.jsonl", "shots", "calibration")
FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------------------------ fixtures


def _measured() -> MeasuredSet:
    mat = get_material("knit")
    out = []
    for tv, pv in VIEWS:
        for k, ((ti, pi), img) in enumerate(
            zip(LIGHTS, mat.render_many(LIGHTS, (tv, pv), SIZE), strict=True)
        ):
            out.append(MeasuredSlice(ti, pi, tv, pv, analyze(img), img, f"v{tv:g}-{pv:g}", f"{k}"))
    return MeasuredSet(out, SIZE, {"source": "test"})


def _jpeg(k: int) -> bytes:
    img = np.full((24, 32, 3), 40 + 10 * k, np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A processed session (3 photos, measured slices) and its stats BTF."""
    root = tmp_path_factory.mktemp("hostile")
    measured = _measured()
    s = Session.create(root / "S", camera="sim://")
    for k in range(3):
        s.add_shot(_jpeg(k), f"IMG_{k:04d}.JPG")
    s.add_calibration_photo(_jpeg(9), "checker_01.jpg")
    save_measured(measured, Path(s.derived_dir) / "measured.npz")
    s.close()
    stats = write_stats_btf(measured, root / "m.btfstats.npz", {"session_id": "x"})
    return {"root": root, "session": root / "S", "stats": stats, "measured": measured}


def stored_hash(session: Path) -> dict[str, str]:
    """sha256 of everything a session stores (the lock file's pid aside)."""
    out = {}
    for name in STORED:
        p = session / name
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        for f in files:
            if f.is_file() or f.is_symlink():
                out[str(f.relative_to(session))] = hashlib.sha256(f.read_bytes()).hexdigest()
            elif f.exists():
                out[str(f.relative_to(session))] = "folder"
    return out


def btfcap(capsys, *argv: str) -> tuple[int, str]:
    """Run the command line in-process: (exit status, stderr)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's usage errors
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def assert_refused(code: int, err: str, status: int, *names: str | Path) -> None:
    """Exit ``status``, one error line naming each of ``names``, no traceback."""
    assert code == status, err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    for name in names:
        assert str(name) in errors[0], err
    assert "Traceback" not in err and "internal error" not in err, err


@pytest.fixture
def session(world, tmp_path):
    """A private copy of the processed session (for cases that damage it)."""
    dst = tmp_path / "S"
    shutil.copytree(world["session"], dst)
    (dst / ".lock").unlink(missing_ok=True)
    return dst


# ---------------------------------------------------------- 1. outputs destroy what they land on


@pytest.mark.parametrize(
    ("fmt", "target"),
    [
        ("stats", "session.json"),
        ("stats", "journal.jsonl"),
        ("stats", "shots/000000_IMG_0000.JPG"),
        ("exr", "shots"),
        ("exr", "calibration"),
        ("stats", "calibration/new.npz"),
        ("exr", "."),
        ("ubo2003", "shots/x.zip"),
    ],
)
def test_an_output_never_lands_on_what_a_session_stores(world, capsys, fmt, target):
    s = world["session"]
    before = stored_hash(s)
    out = s / target
    code, err = btfcap(capsys, "export", s, "--format", fmt, "--out", out, "--force")
    assert_refused(code, err, 1, s)
    assert stored_hash(s) == before


def test_an_output_inside_another_sessions_photos_is_refused(world, capsys, tmp_path):
    s = world["session"]
    before = stored_hash(s)
    # a path that reaches the photos through a parent's '..' and a symlinked folder
    link = tmp_path / "elsewhere"
    link.symlink_to(s / "derived")
    for out in (s / "derived" / ".." / "shots" / "x.npz", link / ".." / "journal.jsonl"):
        code, err = btfcap(capsys, "export", s, "--format", "stats", "--out", out)
        assert_refused(code, err, 1, out.name)
    for argv in (
        ("simulate", "--material", "flat", "--out", s / "shots" / "new", "--shots", "1"),
        ("demo", "--out", s / "calibration" / "demo"),
        ("validate", world["stats"], "--out", s / "shots" / "v"),
    ):
        code, err = btfcap(capsys, *argv)
        assert_refused(code, err, 1, "shots" if "shots" in str(argv[-3:]) else "calibration")
    assert stored_hash(s) == before
    assert not (s / "shots" / "new").exists() and not (s / "calibration" / "demo").exists()


def test_an_output_folder_holding_a_link_into_a_session_is_refused(world, capsys, tmp_path):
    s = world["session"]
    before = stored_hash(s)
    out = tmp_path / "bundle"
    with ExrBtfWriter(out / "btf", size=SIZE, lights=LIGHTS[:1], views=VIEWS[:1]) as w:
        w.write(*LIGHTS[0], *VIEWS[0], np.zeros((SIZE, SIZE, 3), np.float32))
    (out / "bundle.json").write_text(json.dumps({"format": "btfcap-export-bundle"}))
    (out / "previews").symlink_to(s / "shots")  # the renders would land among the photos
    code, err = btfcap(capsys, "export", s, "--out", out, "--force", "--sampling", "paper13")
    assert_refused(code, err, 1, out / "previews", "symbolic link")
    assert stored_hash(s) == before


def test_validate_never_writes_into_its_ground_truth(capsys, tmp_path):
    gt = tmp_path / "gt"
    with ExrBtfWriter(gt, size=SIZE, lights=LIGHTS[:1], views=VIEWS[:1]) as w:
        w.write(*LIGHTS[0], *VIEWS[0], np.zeros((SIZE, SIZE, 3), np.float32))
    files = sorted(p.name for p in gt.iterdir())
    for out in (gt, gt / "report"):
        code, err = btfcap(capsys, "validate", gt, "--out", out, "--force")
        assert_refused(code, err, 1, out, "ground truth")
    assert sorted(p.name for p in gt.iterdir()) == files


def test_a_device_or_fifo_is_never_replaced(world, capsys, tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    code, err = btfcap(capsys, "export", world["session"], "--format", "stats", "--out", fifo,
                       "--force")  # fmt: skip
    assert_refused(code, err, 1, fifo, "FIFO")
    assert fifo.is_fifo()
    code, err = btfcap(capsys, "export", world["session"], "--format", "stats", "--out",
                       "/dev/null", "--force")  # fmt: skip
    assert_refused(code, err, 1, "/dev/null")
    assert Path("/dev/null").is_char_device()


def test_a_symlink_is_replaced_never_written_through(world, capsys, tmp_path):
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    link = tmp_path / "slice.exr"
    link.symlink_to(victim)
    argv = ("reconstruct", "--from-stats", world["stats"], "--slice", "30", "0", "0", "0",
            "--out", link)  # fmt: skip
    code, err = btfcap(capsys, *argv)
    assert_refused(code, err, 1, link, "symbolic link")
    assert link.is_symlink() and victim.read_text() == "keep me"
    code, err = btfcap(capsys, *argv, "--force")
    assert code == 0, err
    assert not link.is_symlink() and link.read_bytes()[:4] == b"\x76\x2f\x31\x01"  # an EXR
    assert victim.read_text() == "keep me"


def test_an_existing_output_is_replaced_only_when_ours_and_forced(world, capsys, tmp_path):
    s = world["session"]
    foreign = tmp_path / "thesis.npz"
    foreign.write_bytes(b"my thesis, not a stats file")
    code, err = btfcap(capsys, "export", s, "--format", "stats", "--out", foreign, "--force")
    assert_refused(code, err, 1, foreign, "not a file btfcap wrote")
    assert foreign.read_bytes() == b"my thesis, not a stats file"
    folder = tmp_path / "photos"
    folder.mkdir()
    (folder / "holiday.jpg").write_bytes(b"x")
    code, err = btfcap(capsys, "export", s, "--format", "exr", "--out", folder, "--force")
    assert_refused(code, err, 1, folder, "did not write")
    ours = tmp_path / "ours.btfstats.npz"
    shutil.copy(world["stats"], ours)
    code, err = btfcap(capsys, "export", s, "--format", "stats", "--out", ours)
    assert_refused(code, err, 1, ours, "--force")
    code, err = btfcap(capsys, "export", s, "--format", "stats", "--out", ours, "--force")
    assert code == 0, err
    assert read_stats_btf(ours).size == SIZE


# ------------------------------------------------------------- 2. damaged inputs are never unsaid


def _damage(session: Path, how: str) -> str:
    """Damage a session copy; the text the report must say."""
    shots = sorted((session / "shots").iterdir())
    journal = session / "journal.jsonl"
    if how == "deleted photo":
        shots[0].unlink()
        return f"{shots[0]}: missing"
    if how == "photo replaced by a folder":
        shots[1].unlink()
        shots[1].mkdir()
        return f"{shots[1]}: unexpected"
    if how == "garbage journal line":
        with open(journal, "ab") as f:
            f.write(b"\x00\xffnot json at all\n")
        return "journal.jsonl: line 5: not valid JSON"  # after 3 shots and a checkerboard
    if how == "duplicate journal line":
        first = journal.read_bytes().splitlines(keepends=True)[0]
        with open(journal, "ab") as f:
            f.write(first)
        return "stored twice"
    if how == "deleted journal":
        journal.unlink()
        return "journal missing"
    if how == "truncated photo":
        shots[2].write_bytes(shots[2].read_bytes()[:100])
        return f"{shots[2]}: changed on disk"
    raise AssertionError(how)


@pytest.mark.parametrize(
    "how",
    ["deleted photo", "photo replaced by a folder", "garbage journal line",
     "duplicate journal line", "deleted journal", "truncated photo"],
)  # fmt: skip
def test_every_command_that_opens_a_session_says_what_reconcile_found(session, capsys, how):
    said = _damage(session, how)
    out = session.parent / "out.btfstats.npz"
    code, err = btfcap(capsys, "export", session, "--format", "stats", "--out", out)
    assert code == 0, err
    assert said in err, err
    assert "Traceback" not in err


def test_a_photo_changed_on_disk_is_flagged_and_never_trusted(session):
    photo = sorted((session / "shots").iterdir())[0]
    data = bytearray(photo.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, other bytes: only the hash tells
    photo.write_bytes(bytes(data))
    with Session.open(session, readonly=True) as s:
        assert s.reconcile_report.clean  # the size agrees ...
        current = s.check_files()  # ... the bytes do not
        sid = s.shots[0].id
        assert current[sid] == hashlib.sha256(bytes(data)).hexdigest() != s.shots[0].sha256
        assert "changed_on_disk" in s.shot(sid).flags
        assert any(f"{photo}: changed on disk (sha256" in line
                   for line in s.reconcile_report.details(s))  # fmt: skip


def _set_id(session: Path, value: str) -> None:
    m = json.loads((session / "session.json").read_text())
    m["id"] = value
    (session / "session.json").write_text(json.dumps(m))


def test_a_session_id_that_leads_out_of_export_is_refused(session, capsys, tmp_path):
    victim = tmp_path / "victim.btfstats.npz"
    victim.write_bytes(b"keep me")
    for bad_id, lands in (("../../evil", session.parent / "evil.btfstats.npz"),
                          (str(tmp_path / "victim"), victim)):  # fmt: skip
        _set_id(session, bad_id)
        before = stored_hash(session)
        code, err = btfcap(capsys, "export", session, "--format", "stats")
        assert_refused(code, err, 1, session / "session.json", "id")
        assert stored_hash(session) == before
        assert lands == victim or not lands.exists()
        assert not list((session / "export").iterdir())
    assert victim.read_bytes() == b"keep me"


def test_the_export_name_never_leaves_the_export_folder(session):
    from types import SimpleNamespace

    from processing.outputs.export import default_output

    for bad_id in ("../../evil", "/abs/victim", "a/b"):
        fake = SimpleNamespace(id=bad_id, path=session, export_dir=session / "export")
        with pytest.raises(SessionError, match="id") as err:
            default_output(fake, "stats")
        assert err.value.path == session / "session.json"
    with Session.open(session, readonly=True) as s:
        assert default_output(s, "stats").parent == session / "export"


@pytest.mark.parametrize("argv", [("process", "{s}"), ("calibrate", "{s}"),
                                  ("export", "{s}", "--format", "stats")])  # fmt: skip
def test_a_journal_that_is_a_symbolic_link_is_never_written_through(session, capsys, argv):
    victim = session.parent / "precious.txt"
    victim.write_bytes((session / "journal.jsonl").read_bytes())
    (session / "journal.jsonl").unlink()
    (session / "journal.jsonl").symlink_to(victim)
    before = stored_hash(session)
    code, err = btfcap(capsys, *(a.format(s=session) for a in argv))
    assert_refused(code, err, 1, session / "journal.jsonl", "symbolic link")
    assert hashlib.sha256(victim.read_bytes()).hexdigest() == before["journal.jsonl"]
    assert stored_hash(session) == before
    assert not list((session / "export").iterdir())


def test_an_invalid_calibration_in_the_journal_never_replaces_the_good_one(session, capsys):
    good = {"K": [[800.0, 0, 16], [0, 800.0, 12], [0, 0, 1]], "dist": [0.0] * 5,
            "image_size": [32, 24], "rms_px": 0.2}  # fmt: skip
    with Session.open(session) as s:
        s.set_calibration(good)
    lines = (session / "journal.jsonl").read_text().splitlines()
    lineno = len(lines)
    bad = json.loads(lines[-1])
    assert bad["event"] == "calibration_set"
    bad["calibration"]["K"] = "abc"
    lines[-1] = json.dumps(bad)
    (session / "journal.jsonl").write_text("\n".join(lines) + "\n")
    manifest = (session / "session.json").read_bytes()
    code, err = btfcap(capsys, "process", session)
    assert f"{session / 'journal.jsonl'}: line {lineno}: calibration_set: calibration.K" in err
    assert "Traceback" not in err and "internal error" not in err, err
    assert f"{session / 'session.json'}: calibration" not in err, err
    assert (session / "session.json").read_bytes() == manifest
    with Session.open(session, readonly=True) as s:
        assert s.calibration == good


# ---------------------------------------------------------------- 3. decompression bombs


def _jpeg_declaring(w: int, h: int) -> bytes:
    data = bytearray(_jpeg(0))
    i = data.index(b"\xff\xc0")
    data[i + 5 : i + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def _png_declaring(w: int, h: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    idat = zlib.compress(b"\x00" * (w + 1) * 64, 9)  # a little of a huge all-zero image
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))  # fmt: skip


def _tiff_declaring(w: int, h: int) -> bytes:
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 8), (277, 3, 1, 1), (279, 4, 1, 1)]  # fmt: skip
    ifd = (
        struct.pack("<H", len(entries))
        + b"".join(struct.pack("<HHII", *e) for e in entries)
        + struct.pack("<I", 0)
    )
    return b"II*\x00" + struct.pack("<I", 9) + b"\x00" + ifd


@pytest.mark.parametrize("make", [_jpeg_declaring, _png_declaring, _tiff_declaring])
def test_a_photo_declaring_gigapixels_is_refused_before_decoding(tmp_path, make):
    bomb = tmp_path / "bomb.img"
    bomb.write_bytes(make(65500, 65500))
    tracemalloc.start()
    with pytest.raises(InputError, match=r"65500x65500 px .* max_pixels") as e:
        read_photo(bomb)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(bomb) in str(e.value) and peak < 32 << 20
    # a smaller limit, and the calibrated size, refuse a photo before it is decoded too
    with pytest.raises(InputError, match="max_pixels"):
        read_photo(tmp_path / "bomb.img", max_pixels=1000)


def test_a_checkerboard_photo_declaring_gigapixels_is_left_out_not_decoded(tmp_path):
    from processing.acquire.calibration import calibrate_images

    bomb = tmp_path / "checker_bomb.jpg"
    bomb.write_bytes(_jpeg_declaring(65500, 65500))
    with pytest.raises(InputError, match="Fewer than 3|fewer than 3|at least 3") as e:
        calibrate_images([("checker_bomb.jpg", bomb)], (9, 6), 25.0)
    assert "checker_bomb.jpg" in str(e.value) and "max_pixels" in str(e.value)


def test_the_sessions_own_camera_size_passes_the_pixel_limit(tmp_path):
    """A photo of the camera's size (the calibration's) is read whatever the limit; the limit
    guards photos of unknown size."""
    big = tmp_path / "big.jpg"
    big.write_bytes(_jpeg_declaring(2000, 1000))
    with pytest.raises(InputError, match="max_pixels"):
        read_photo(big, max_pixels=1_000_000)
    photo = read_photo(big, max_pixels=1_000_000, expected_size=(2000, 1000))
    assert photo.pixels.shape == (1000, 2000, 3)


def _zip_with_declared_size(path: Path, member: str, declared: int) -> None:
    """A zip whose member's headers declare ``declared`` uncompressed bytes (the data is tiny)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(member, b"\xff\xd8tiny")
    data = bytearray(path.read_bytes())
    cd = data.rindex(b"PK\x01\x02")
    data[cd + 24 : cd + 28] = struct.pack("<I", declared)  # central directory: uncompressed
    data[22:26] = struct.pack("<I", declared)  # local header: uncompressed
    path.write_bytes(bytes(data))


def test_a_zip_member_declaring_gigabytes_is_refused_before_it_is_read(tmp_path, capsys):
    z = tmp_path / "gt.zip"
    _zip_with_declared_size(z, "tl000 pl000 tv000 pv000.jpg", 3 << 30)
    tracemalloc.start()
    code, err = btfcap(capsys, "validate", z, "--out", tmp_path / "v")
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert_refused(code, err, 1, z, "3072 MiB")
    assert peak < 64 << 20


def test_a_stats_member_declaring_a_huge_shape_is_refused_before_decompressing(world, tmp_path):
    bad = tmp_path / "bomb.btfstats.npz"
    with zipfile.ZipFile(world["stats"]) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            if info.filename == "bands.npy":
                hdr = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    hdr, {"descr": "<f4", "fortran_order": False, "shape": (10**6, 100, 3, 256)}
                )
                dst.writestr(info.filename, hdr.getvalue() + b"\x00" * 64)
            else:
                dst.writestr(info, src.read(info))
    tracemalloc.start()
    with pytest.raises(InputError, match=r"bands is \(1000000, 100, 3, 256\)") as e:
        read_stats_btf(bad)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert str(bad) in str(e.value) and peak < 64 << 20


# ------------------------------------------- 4. values read from files, numbers on the command line


@pytest.mark.parametrize(
    "argv",
    [
        ("process", "{S}", "--size", "100000"),
        ("process", "{S}", "--size", "7"),
        ("reconstruct",),
        ("reconstruct", "{S}", "--sampling", "bogus"),
        ("reconstruct", "{S}", "--workers", "0"),
        ("reconstruct", "--from-stats", "{F}", "--slice", "nan", "0", "0", "0"),
        ("reconstruct", "--from-stats", "{F}", "--slice", "95", "0", "0", "0"),
        ("reconstruct", "--from-stats", "{F}", "--device", "cuda"),
        ("reconstruct", "--from-stats", "{F}", "--scheduler", "tcp://x:1"),
        ("reconstruct", "{S}", "--slice", "30", "0", "0", "0"),
        ("export", "{S}", "--sampling", "bogus"),
        ("calibrate", "{S}", "--square-mm", "-1"),
        ("calibrate", "{S}", "--square-mm", "inf"),
        ("calibrate", "{S}", "--pattern", "1000x6"),
        ("validate", "{F}", "--views", "bogus", "--out", "{T}/v"),
        ("simulate", "--material", "flat", "--out", "{T}/n", "--shots", "1000000"),
        ("demo", "--out", "{T}/d", "--size", "100000"),
        ("shoot", "--camera", "sim://?material=velvet", "--session", "{T}/n"),
        ("shoot", "--camera", "sim://?junk=1", "--session", "{T}/n"),
        ("shoot", "--camera", "sim://?texture=99999", "--session", "{T}/n"),
        ("shoot", "--camera", "sim://", "--session", "{T}/n", "--interval", "nan"),
        ("devices", "--settings", ""),
        ("devices", "--settings", "sim://", "--connect-timeout", "0"),
    ],
)
def test_bad_usage_exits_2_naming_the_option(world, capsys, tmp_path, argv):
    s = world["session"]
    before = stored_hash(s)
    argv = [a.format(S=s, F=world["stats"], T=tmp_path) for a in argv]
    code, err = btfcap(capsys, *argv)
    assert code == 2, err
    assert err.count("error:") == 1 and "Traceback" not in err, err
    assert stored_hash(s) == before
    assert not (tmp_path / "n").exists() and not (tmp_path / "d").exists()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4)
    | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=12,
)  # fmt: skip
settings_dicts = st.dictionaries(
    st.sampled_from(["vignetting_strength", "card_thickness_mm", "calibration_pattern",
                     "calibration_model", "max_pixels", "reference_photo", "free"]),
    json_values | st.fixed_dictionaries({"inner_corners": json_values, "square_mm": json_values}),
)  # fmt: skip
points = st.lists(st.lists(st.floats(-1e7, 1e7) | json_values, min_size=2, max_size=2),
                  min_size=3, max_size=5)  # fmt: skip
targets = st.fixed_dictionaries(
    {
        "layout": st.just("pyramid13") | json_values,
        "boards": st.lists(st.fixed_dictionaries(
            {"id": st.sampled_from(["top", "n30", "e30"])},
            optional={"size_mm": st.lists(st.floats(-10, 200), min_size=2, max_size=2)
                      | json_values, "corners_px": points | st.none()}), max_size=3),
        "spheres": st.lists(st.fixed_dictionaries(
            {"id": st.sampled_from(["s1", "s2"])},
            optional={"diameter_mm": st.floats(-1, 100) | json_values,
                      "circle_px": st.lists(st.floats(-10, 1e7), min_size=3, max_size=3)
                      | json_values}), max_size=2),
    }
)  # fmt: skip
calibrations = st.fixed_dictionaries(
    {},
    optional={
        "K": st.just([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]]) | json_values,
        "dist": st.lists(st.floats(-1, 1), min_size=4, max_size=6) | json_values,
        "image_size": st.lists(st.integers(-5, 10**7), min_size=2, max_size=2) | json_values,
        "rms_px": st.floats(-1, 10) | json_values,
    },
)


@FUZZ
@given(settings_dicts, targets, calibrations)
def test_manifest_values_are_checked_where_they_are_read(tmp_path_factory, sets, target, cal):
    """A hand-edited session.json: opening and reading its records either works or says which
    field of session.json is wrong; nothing else escapes."""
    folder = tmp_path_factory.mktemp("m")
    manifest = {"schema_version": 1, "id": "abc", "created": "2026-01-01T00:00:00Z",
                "settings": sets, "target": target, "calibration": cal}  # fmt: skip
    (folder / "session.json").write_text(json.dumps(manifest))
    (folder / "journal.jsonl").write_text("")
    before = (folder / "session.json").read_bytes()
    try:
        with Session.open(folder, readonly=True) as s:
            for read, value in ((Settings.read, s.settings), (Target.read, s.target),
                                (Calibration.read, s.calibration)):  # fmt: skip
                try:
                    read(value, folder / "session.json")
                except SessionError as exc:
                    assert "session.json" in str(exc) and "." in str(exc).split(": ", 1)[1]
    except SessionError as exc:
        assert "session.json" in str(exc)
    assert (folder / "session.json").read_bytes() == before


journal_lines = st.one_of(
    st.binary(max_size=40),
    st.builds(
        lambda key, value: json.dumps(
            {"event": "setting_set", "key": key, "value": value}
        ).encode(),
        st.sampled_from(["vignetting_strength", "max_pixels", "calibration_model", "x"]),
        json_values,
    ),  # fmt: skip
    st.builds(
        lambda ev: json.dumps(ev).encode(),
        st.dictionaries(
            st.sampled_from(["event", "id", "index", "filename", "flag", "reason", "target"]),
            json_values | st.sampled_from(["shot_stored", "shot_flagged", "marks_edited"]),
        ),
    ),
)


@FUZZ
@given(st.lists(journal_lines, max_size=6))
def test_journal_lines_never_break_opening(tmp_path_factory, lines):
    folder = tmp_path_factory.mktemp("j")
    s = Session.create(folder / "S")
    s.close()
    journal = folder / "S" / "journal.jsonl"
    journal.write_bytes(b"\n".join(lines) + b"\n")
    with Session.open(folder / "S", readonly=True) as r:
        Settings.read(r.settings, folder / "S" / "session.json")  # replayed values were checked
        for err in r.reconcile_report.errors:
            assert "journal.jsonl: line" in err


@FUZZ
@given(st.dictionaries(
    st.sampled_from(["size", "n_quantiles", "n_bands", "stats_shape", "slices", "version",
                     "meta", "provenance"]),
    json_values))  # fmt: skip
def test_stats_headers_are_checked_field_by_field(world, tmp_path_factory, fields):
    bad = tmp_path_factory.mktemp("h") / "h.btfstats.npz"
    with zipfile.ZipFile(world["stats"]) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "header.npy":
                with np.load(world["stats"], allow_pickle=False) as z:
                    header = json.loads(str(z["header"][()]))
                header.update(fields)
                buf = io.BytesIO()
                np.save(buf, np.array(json.dumps(header)))
                data = buf.getvalue()
            dst.writestr(info.filename, data)
    try:
        read_stats_btf(bad)
    except InputError as exc:
        assert str(bad) in str(exc)


@FUZZ
@given(st.dictionaries(st.sampled_from(["size", "exposure", "pairs", "sampling", "complete",
                                        "provenance", "format"]), json_values))  # fmt: skip
def test_btf_json_is_checked_field_by_field(tmp_path_factory, meta):
    z = tmp_path_factory.mktemp("z") / "b.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("btf.json", json.dumps(meta))
        zf.writestr("tl000 pl000 tv000 pv000.jpg", _jpeg(1))
    try:
        with open_btf(z) as r:
            for p in r.pairs:
                r.read(*p)
    except (InputError, KeyError) as exc:  # KeyError: a listed pair the zip does not hold
        assert isinstance(exc, KeyError) or str(z) in str(exc)


@FUZZ
@given(st.sampled_from([b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*"]),
       st.binary(max_size=200))  # fmt: skip
def test_image_headers_never_escape_as_anything_but_input_errors(tmp_path_factory, magic, rest):
    p = tmp_path_factory.mktemp("i") / "x.img"
    p.write_bytes(magic + rest)
    try:
        read_photo(p)
    except InputError as exc:
        assert str(p) in str(exc)


# ---------------------------------------------------------------- 5. every wait has a bound


def test_a_camera_that_never_connects_ends_the_run_and_leaves_no_session(tmp_path, capsys):
    port = f"serial://{tmp_path}/ttyNONE?mode=command&ingest={tmp_path}"
    code, err = btfcap(capsys, "shoot", "--camera", port, "--session", tmp_path / "new",
                       "--count", "1", "--connect-timeout", "0.3")  # fmt: skip
    assert_refused(code, err, 1, tmp_path / "new", "did not connect within 0.3 s")
    assert not (tmp_path / "new").exists()


def test_a_port_where_nothing_answers_ends_devices_at_its_timeout(capsys):
    # a real serial port (a pseudo-terminal) with no firmware behind it
    master, slave = os.openpty()
    try:
        uri = f"serial://{os.ttyname(slave)}?mode=command"
        code, err = btfcap(capsys, "devices", "--settings", uri, "--connect-timeout", "0.5")
    finally:
        os.close(master)
        os.close(slave)
    assert_refused(code, err, 1, uri, "within 0.5 s")


# ---------------------------------------------------------------- 6. one lock per session


def test_every_writer_takes_the_sessions_one_lock(world, capsys, tmp_path):
    s = world["session"]
    before = stored_hash(s)
    with Session.open(s):  # the application (or a process run) has it open for writing
        for argv in (
            ("export", s, "--format", "stats", "--out", tmp_path / "x.npz"),
            ("reconstruct", s, "--sampling", "paper13", "--out", tmp_path / "btf"),
            ("process", s),
            ("calibrate", s),
        ):
            code, err = btfcap(capsys, *argv)
            assert_refused(code, err, 1, s, "open for writing by another process")
            assert "read-only" not in err  # no advice to use an option that does not exist
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "btf").exists()
    assert {k: v for k, v in stored_hash(s).items()} == before


# ------------------------------------------------------------- 7. derived files are checked


def test_a_damaged_derived_slice_is_recomputed_not_trusted(tmp_path):
    from processing.acquire.pipeline import _slice_file_ok

    image = np.full((SIZE, SIZE, 3), 0.25, np.float32)
    data = encode_exr(image)
    entry = {"sha256": hashlib.sha256(data).hexdigest()}
    good = tmp_path / "good.exr"
    good.write_bytes(data)
    assert _slice_file_ok(good, entry, SIZE)
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) // 2])
    other = tmp_path / "other.exr"
    other.write_bytes(encode_exr(np.zeros((SIZE // 2, SIZE, 3), np.float32)))
    for path in (cut, other, tmp_path / "gone.exr"):
        assert not _slice_file_ok(path, entry, SIZE)  # recomputed by the next run
        assert not _slice_file_ok(path, {}, SIZE)  # an index written before the sha256


def test_damaged_derived_records_are_recomputed_or_read_as_absent(tmp_path):
    from processing.acquire.derived_records import Lights, geometry_is_sound, read_qa

    board = {"id": "top", "ok": True, "size_mm": [100, 100], "t_mm": [0, 0, 900],
             "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}  # fmt: skip
    geo = {"settings": {}, "boards": [board], "gray_cards": [], "spheres": [],
           "table_normal": None}  # fmt: skip
    assert geometry_is_sound(geo)
    for broken in ({**board, "R": [[1, 0], [0, 1]]}, {**board, "t_mm": [0, 0, float("nan")]},
                   {**board, "size_mm": [0, 100]}, {k: v for k, v in board.items() if k != "ok"}):
        assert not geometry_is_sound({**geo, "boards": [broken]})  # fmt: skip
    assert not geometry_is_sound({**geo, "spheres": [{"id": "s0", "ok": True}]})
    lights = tmp_path / "lights.json"
    good = {"typical_power": 2.5, "shots": [{"shot_id": "000001", "file": "a.jpg",
            "flash_camera_mm": [1, 2, 3], "power": 2.4, "flags": {"misfire": "no"}}]}  # fmt: skip
    lights.write_text(json.dumps(good))
    read = Lights.read(lights)
    assert read is not None and read.typical_power == 2.5 and read.shots[0].power == 2.4
    for bad in ({"shots": [{"shot_id": 1}]}, {"shots": [{"shot_id": "1", "power": "high"}]},
                {"shots": "all"}, [1, 2]):  # fmt: skip
        lights.write_text(json.dumps(bad))
        assert Lights.read(lights) is None
    lights.write_text('{"shots": [')
    assert Lights.read(lights) is None and Lights.read(tmp_path / "none.json") is None
    qa = tmp_path / "qa.json"
    qa.write_text(json.dumps({"000001": {"misfire": "x", "bad": 3}, "000002": "junk"}))
    assert read_qa(qa) == {"000001": {"misfire": "x"}}


def test_a_derived_record_that_is_not_a_json_object_is_read_as_absent(tmp_path):
    from processing.acquire.derived_records import read_object

    record = tmp_path / "000003.json"
    for bad in (b"\xff\xfe", b'{"hash": ', b"[1, 2]", b'"text"', b""):
        record.write_bytes(bad)
        assert read_object(record) is None, bad  # the stage makes it again
    (tmp_path / "folder.json").mkdir()
    assert read_object(tmp_path / "folder.json") is None
    record.write_text('{"hash": "abc"}')
    assert read_object(record) == {"hash": "abc"}


@pytest.mark.parametrize(
    "kind, problem",
    [
        ("list", "a layout is a JSON object, not list"),
        ("numbers as boards", "boards[0] is a int, not an object"),
        ("not UTF-8", "not UTF-8"),
        ("folder", "not a layout file"),
        ("fifo", "not a layout file"),
        ("device", "not a layout file"),
    ],
)
def test_a_layout_file_that_is_not_a_layout_is_named_never_read_forever(tmp_path, kind, problem):
    # a session's target names its layout by path: a pipe or a device there would block or
    # never end, and a JSON of another shape must not escape as an internal error
    from processing.acquire.layout import load_layout

    path = tmp_path / "layout.json"
    if kind == "list":
        path.write_text("[]")
    elif kind == "numbers as boards":
        path.write_text('{"boards": [1, 2], "spheres": [], "gray_cards": []}')
    elif kind == "not UTF-8":
        path.write_bytes(b'{"boards": "\xff"}')
    elif kind == "folder":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    else:
        path = Path("/dev/zero")
    with pytest.raises(InputError, match=re.escape(problem)) as err:
        load_layout(path)
    assert str(path) in str(err.value)


def test_a_measured_set_with_a_wrong_shaped_slice_is_refused(world, tmp_path):
    from processing.btf.measured import load_measured_npz

    m = world["measured"]
    wrong = MeasuredSet([*m.slices[:-1], MeasuredSlice(*[getattr(m.slices[-1], f) for f in (
        "theta_i", "phi_i", "theta_v", "phi_v", "stats")],
        np.zeros((SIZE, SIZE // 2, 3), np.float32), "v", "s")], SIZE)  # fmt: skip
    path = save_measured(wrong, tmp_path / "measured.npz")
    with pytest.raises(InputError, match="not 16x16 RGB") as e:
        load_measured_npz(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize(
    "argv",
    [
        ("export", "{S}", "--format", "stats", "--out", "{T}/m.btfstats.npz"),
        ("reconstruct", "{S}", "--sampling", "paper13", "--workers", "2", "--out", "{T}/btf"),
    ],
)
def test_a_measured_image_with_nan_is_refused_naming_the_file(session, capsys, tmp_path, argv):
    measured = session / "derived" / "measured.npz"
    with np.load(measured) as z:
        arrays = dict(z)
    arrays["i0"] = arrays["i0"] * np.float32(np.nan)
    with open(measured, "wb") as f:
        np.savez(f, **arrays)
    args = [a.format(S=session, T=tmp_path) for a in argv]
    code, err = btfcap(capsys, *args)
    assert_refused(code, err, 1, measured, "slice 0's image", "NaN or infinite")
    assert not (tmp_path / "m.btfstats.npz").exists()


# ---------------------------------------------------------------- 8. exit codes and messages


def test_a_full_disk_names_the_file(world, capsys, tmp_path, monkeypatch):
    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savez_compressed", full)
    out = tmp_path / "x.btfstats.npz"
    code, err = btfcap(capsys, "export", world["session"], "--format", "stats", "--out", out)
    assert_refused(code, err, 1, out, "No space left on device")
    assert not list(tmp_path.iterdir())  # no temporary left behind


def test_a_full_disk_while_processing_names_the_derived_file(world, tmp_path, monkeypatch):
    from processing.acquire import pipeline
    from processing.core.errors import BtfcapError

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "write", full)
    target = tmp_path / "derived" / "lights.json"
    with pytest.raises(BtfcapError, match="disk is full") as e:
        pipeline._write_atomic(target, b"{}")
    assert str(target) in str(e.value) and not list(target.parent.iterdir())
    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(BtfcapError, match="disk is full") as e:
        save_measured(world["measured"], tmp_path / "measured.npz")
    assert str(tmp_path / "measured.npz") in str(e.value)
    assert [p.name for p in tmp_path.iterdir()] == ["derived"]  # no temporary left


def test_debug_still_shows_the_traceback_of_a_genuine_bug(world, capsys, monkeypatch, tmp_path):
    import processing.outputs.export as export

    def bug(*_a, **_k):
        return 1 // 0

    monkeypatch.setattr(export, "export_format", bug)
    argv = ("export", world["session"], "--format", "stats", "--out", tmp_path / "x.npz")
    code, err = btfcap(capsys, *argv)
    assert code == 1 and "internal error: ZeroDivisionError" in err and "Traceback" not in err
    code, err = btfcap(capsys, "--debug", *argv)
    assert code == 1 and "Traceback (most recent call last)" in err and "1 // 0" in err


def test_an_earlier_btf_folder_of_ours_is_replaced_with_force_or_resumed(tmp_path):
    """The checks refuse what they must and nothing more: a BTF folder btfcap wrote is
    replaced with --force, continued by a resumable job, and refused otherwise."""
    from processing.store.outputs import OutputRefused, check_output

    out = tmp_path / "btf"
    with ExrBtfWriter(out, size=SIZE, lights=LIGHTS[:1], views=VIEWS[:1]) as w:
        w.write(*LIGHTS[0], *VIEWS[0], np.zeros((SIZE, SIZE, 3), np.float32))
    with pytest.raises(OutputRefused, match="--force"):
        check_output(out, kind="folder")
    assert check_output(out, kind="folder", force=True) == out
    assert check_output(out, kind="folder", resumable=True) == out
    with pytest.raises(OutputRefused, match="is a folder, and this output is a file"):
        check_output(out, kind="file", force=True)
    assert check_output(tmp_path / "new" / "btf", kind="folder") == tmp_path / "new" / "btf"
