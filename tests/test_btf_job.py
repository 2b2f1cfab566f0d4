"""The resumable BTF job (processing.jobs.btf_job): manifest, checksums, resume, disk faults."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from processing.btf.reconstruct import Reconstructor
from processing.core.errors import BtfcapError
from processing.formats.btf_io import open_btf
from processing.jobs import btf_job
from processing.jobs.btf_job import MANIFEST_NAME, run_btf_job
from processing.jobs.executors import SerialExecutor
from processing.store.durable import TEMP_PREFIX
from tests._btf_job_helpers import (
    OUT_LIGHTS,
    OUT_VIEWS,
    CancelledDuring,
    folder_bytes,
    measured_set,
)

ROOT = Path(__file__).resolve().parents[1]
N_PAIRS = len(OUT_LIGHTS) * len(OUT_VIEWS)


@pytest.fixture(scope="module")
def measured():
    return measured_set(16)


@pytest.fixture(scope="module")
def reference(measured, tmp_path_factory):
    """An uninterrupted serial run: the bytes every other run must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "btf"
    rep = run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=SerialExecutor())
    assert rep.computed == N_PAIRS and rep.reused == 0
    return out, folder_bytes(out)


def _run(measured, out, **kw):
    return run_btf_job(measured, out, OUT_LIGHTS, OUT_VIEWS, executor=SerialExecutor(), **kw)


def test_slices_are_the_reconstruction_and_the_manifest_holds_their_checksums(measured, reference):
    out, files = reference
    assert len([n for n in files if n.endswith(".exr")]) == N_PAIRS
    rec = Reconstructor(measured)
    btf = open_btf(out)
    assert len(btf.pairs) == N_PAIRS
    for tl, pl, tv, pv in btf.pairs[::5]:
        want = rec.slice((tl, pl), (tv, pv)).astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(btf.read(tl, pl, tv, pv), want)
    lines = [json.loads(x) for x in (out / MANIFEST_NAME).read_text().splitlines()]
    assert lines[0]["kind"] == "job" and lines[0]["slices"] == N_PAIRS
    recorded = {r["name"]: r["sha256"] for r in lines[1:]}
    assert len(recorded) == N_PAIRS
    for name, digest in recorded.items():
        assert hashlib.sha256(files[f"{name}.exr"]).hexdigest() == digest
    meta = json.loads(files["btf.json"])
    assert meta["complete"] and len(meta["pairs"]) == N_PAIRS


def test_rerun_of_a_complete_job_reuses_everything(measured, reference, tmp_path):
    out = tmp_path / "btf"
    _run(measured, out)
    rep = _run(measured, out)
    assert (rep.computed, rep.reused, rep.redone_corrupt) == (0, N_PAIRS, 0)
    assert folder_bytes(out) == reference[1]


def test_corrupt_and_missing_slices_are_detected_and_redone(measured, reference, tmp_path):
    out = tmp_path / "btf"
    _run(measured, out)
    names = sorted(n for n in reference[1] if n.endswith(".exr"))
    bad = out / names[3]
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: same size, same name
    bad.write_bytes(bytes(data))
    (out / names[7]).unlink()
    (out / names[9]).write_bytes(b"")  # truncated
    rep = _run(measured, out)
    # journalled slices whose file is missing, truncated or altered all count as corrupt
    assert rep.computed == 3 and rep.redone_corrupt == 3 and rep.reused == N_PAIRS - 3
    assert folder_bytes(out) == reference[1]


def test_an_interrupted_run_resumes_and_redoes_only_what_is_missing(measured, reference, tmp_path):
    from processing.btf.measured import save_measured

    npz = save_measured(measured, tmp_path / "m.npz")
    out = tmp_path / "btf"
    script = textwrap.dedent(
        f"""
        import sys, numpy as np
        sys.path.insert(0, {str(ROOT)!r})
        from processing.btf.measured import load_measured_npz
        from processing.jobs.btf_job import run_btf_job
        from processing.jobs.executors import SerialExecutor
        from tests._btf_job_helpers import OUT_LIGHTS, OUT_VIEWS
        m = load_measured_npz({str(npz)!r})
        def stored(index, result):
            print(index, flush=True)
        run_btf_job(m, {str(out)!r}, OUT_LIGHTS, OUT_VIEWS, executor=SerialExecutor(),
                    on_stored=stored)
        print("finished", flush=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        seen = [proc.stdout.readline() for _ in range(5)]  # blocks until 5 slices are journalled
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert all(s.strip().isdigit() for s in seen)
    assert not (out / "btf.json").exists(), "killed before the end: no btf.json yet"
    journalled = len((out / MANIFEST_NAME).read_text().splitlines()) - 1
    assert 5 <= journalled < N_PAIRS
    rep = _run(measured, out)
    assert rep.reused == journalled and rep.computed == N_PAIRS - journalled
    assert folder_bytes(out) == reference[1]


@pytest.mark.parametrize("fail_after", [0, 3, 8])
def test_a_full_disk_stops_with_a_clear_error_and_what_was_written_stays_valid(
    measured, reference, tmp_path, monkeypatch, fail_after
):
    out = tmp_path / "btf"
    real_write = os.write
    calls = {"n": 0}

    def full_disk(fd, data):
        calls["n"] += 1
        if calls["n"] > fail_after:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(btf_job.os, "write", full_disk)
    with pytest.raises(BtfcapError, match="disk is full") as info:
        _run(measured, out)
    assert info.value.path is not None and out in (info.value.path, info.value.path.parent)
    monkeypatch.setattr(btf_job.os, "write", real_write)
    assert not list(out.glob(f"{TEMP_PREFIX}*")), "no temporary file is left behind"
    rep = _run(measured, out)
    assert rep.computed + rep.reused == N_PAIRS
    assert folder_bytes(out) == reference[1]


def test_an_unwritable_output_stops_with_an_error_naming_it(measured, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(BtfcapError, match="a_file"):
        _run(measured, blocker / "btf")


def test_another_job_in_the_folder_is_refused(measured, reference, tmp_path):
    out = tmp_path / "btf"
    _run(measured, out)
    with pytest.raises(BtfcapError, match="another reconstruction job.*--force"):
        _run(measured, out, method="top_view")


def test_another_job_in_the_folder_is_replaced_when_asked(measured, reference, tmp_path):
    # --force: another job's output (here another sampling) gives way to this one, and the
    # folder ends as a fresh run's, but a file that is not the job's stays
    out = tmp_path / "btf"
    run_btf_job(measured, out, OUT_LIGHTS[:2], OUT_VIEWS[:3], executor=SerialExecutor())
    (out / "notes.txt").write_text("the operator's")
    rep = _run(measured, out, replace=True)
    assert (rep.reused, rep.computed) == (0, N_PAIRS)
    (out / "notes.txt").unlink()
    assert folder_bytes(out) == reference[1]
    rep = _run(measured, out, replace=True)  # the same job is resumed, not redone
    assert (rep.reused, rep.computed) == (N_PAIRS, 0)


def test_the_parallax_setting_is_part_of_the_job(measured, reference, tmp_path):
    oblique = [(tl, pl, tv, pv) for tl, pl, tv, pv in open_btf(reference[0]).pairs if tv >= 45]
    flat = Reconstructor(measured, parallax=False)
    assert Reconstructor(measured).height is not None  # there is relief to displace
    out = tmp_path / "btf"
    _run(measured, out, parallax=False)
    head = json.loads((out / MANIFEST_NAME).read_text().splitlines()[0])
    assert head["parallax"] is False
    btf = open_btf(out)
    assert btf.meta["provenance"]["parallax"] is False
    differ = 0
    for tl, pl, tv, pv in oblique:
        want = flat.slice((tl, pl), (tv, pv)).astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(btf.read(tl, pl, tv, pv), want)
        differ += not np.array_equal(want, open_btf(reference[0]).read(tl, pl, tv, pv))
    assert differ == len(oblique)  # the setting reached the workers' engines
    # a rerun with parallax on in the same folder is another job: refused, never mixed
    with pytest.raises(BtfcapError, match="another reconstruction job"):
        _run(measured, out)
    # a manifest written before the setting was recorded is a job with parallax on
    old = tmp_path / "old"
    _run(measured, old)
    lines = (old / MANIFEST_NAME).read_text().splitlines()
    first = json.loads(lines[0])
    assert first.pop("parallax") is True
    (old / MANIFEST_NAME).write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    assert _run(measured, old).reused == N_PAIRS


def test_the_sessions_parallax_setting_reaches_the_reconstruction(measured, tmp_path):
    from processing.core.errors import SessionError
    from processing.jobs.reconstruction import reconstruct
    from processing.store.records import Settings

    class _Session:
        id = "s-flat"
        calibration = None
        derived_dir = tmp_path
        path = tmp_path
        settings = {"parallax": False}

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(
            "processing.jobs.reconstruction.load_measured", lambda session, images=True: measured
        )
        sampling = np.array([(0.0, 0.0), (60.0, 270.0)])
        _, out, _ = reconstruct(_Session(), tmp_path / "a", sampling=sampling, workers=1)
        assert open_btf(out).meta["provenance"]["parallax"] is False
        _, out, _ = reconstruct(
            _Session(), tmp_path / "b", sampling=sampling, workers=1, parallax=True
        )
        assert open_btf(out).meta["provenance"]["parallax"] is True
    with pytest.raises(SessionError, match="settings.parallax must be true or false"):
        Settings.read({"parallax": "no"}, tmp_path / "session.json")


def test_reconstruct_command_runs_the_job_and_resumes(measured, tmp_path, monkeypatch, capsys):
    import argparse

    from app.commands import reconstruct as cmd

    class _Session:
        id = "s-test"
        calibration = None
        derived_dir = tmp_path
        path = tmp_path
        settings: dict = {}

        def close(self):
            pass

    monkeypatch.setattr(cmd._checks, "open_session", lambda path, command: _Session())
    monkeypatch.setattr(
        "processing.jobs.reconstruction.load_measured", lambda session, images=True: measured
    )
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "btf"
    argv = [str(tmp_path), "--sampling", "paper13", "--workers", "1", "--out", str(out), "--json"]
    assert cmd.run(parser.parse_args(argv)) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["computed"] == 169 and first["reused"] == 0
    assert open_btf(out).meta["provenance"]["session_id"] == "s-test"
    assert cmd.run(parser.parse_args(argv)) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["computed"] == 0 and again["reused"] == 169
    zipped = tmp_path / "btf.zip"
    zip_argv = [str(tmp_path), "--sampling", "paper13", "--format", "ubo2003", "--workers", "1",
                "--out", str(zipped), "--json"]  # fmt: skip
    assert cmd.run(parser.parse_args(zip_argv)) == 0
    assert json.loads(capsys.readouterr().out)["computed"] == 169
    with open_btf(zipped) as r:
        assert len(r.pairs) == 169 and r.meta["provenance"]["session_id"] == "s-test"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_a_ubo2003_job_resumes_and_packs_the_same_zip(measured, tmp_path):
    from processing.core.errors import Cancelled
    from processing.jobs.btf_job import parts_folder

    whole = tmp_path / "whole.zip"
    _run(measured, whole, fmt="ubo2003")

    out = tmp_path / "resumed.zip"
    with pytest.raises(Cancelled):
        _run(measured, out, fmt="ubo2003", cancel=CancelledDuring(7))
    # the seven slices computed before the cancel are kept, written and journalled
    assert not out.exists() and len(list(parts_folder(out).glob("*.jpg"))) == 7
    rep = _run(measured, out, fmt="ubo2003")
    assert (rep.reused, rep.computed) == (7, N_PAIRS - 7)
    assert out.read_bytes() == whole.read_bytes()
    assert not parts_folder(out).exists()
    with open_btf(out) as a, open_btf(whole) as b:
        assert a.pairs == b.pairs and len(a.pairs) == N_PAIRS
        p = a.pairs[3]
        np.testing.assert_array_equal(a.read(*p), b.read(*p))
