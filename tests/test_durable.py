"""The durable writer: a failure or a kill at any step leaves the old file or the new one, whole."""

from __future__ import annotations

import errno
import hashlib
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from processing.core.errors import BtfcapError
from processing.store import durable
from processing.store.durable import (
    TEMP_PREFIX,
    DurableFile,
    copy_durably,
    remove_stray_temporaries,
    write_bytes_durably,
)

OLD = b"old content\n" * 1000
NEW = b"new content, longer than the old one\n" * 3000

# Each step of a durable write, as the os-level call that performs it (in order), and whether
# the destination holds the new bytes once that step has failed.
STEPS = [
    ("mkstemp", "tempfile", "mkstemp", 1, False),
    ("write", "os", "write", 1, False),
    ("fsync of the file", "os", "fsync", 1, False),
    ("chmod", "os", "chmod", 1, False),
    ("rename", "os", "replace", 1, False),
    ("open of the folder", "os", "open", 2, True),  # the first os.open is mkstemp's
    ("fsync of the folder", "os", "fsync", 2, True),
]


def _temporaries(folder: Path) -> list[Path]:
    return sorted(folder.glob(f"{TEMP_PREFIX}*"))


def _fail_nth(monkeypatch, module_name, func_name, nth):
    module = getattr(durable, module_name)
    real = getattr(module, func_name)
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == nth:
            raise OSError(errno.EIO, f"injected failure in {func_name}")
        return real(*args, **kwargs)

    monkeypatch.setattr(module, func_name, failing)


@pytest.mark.parametrize(("step", "module", "func", "nth", "new_after"), STEPS)
def test_a_failure_at_any_step_leaves_the_old_file_or_the_new_one(
    tmp_path, monkeypatch, step, module, func, nth, new_after
):
    path = tmp_path / "session.json"
    path.write_bytes(OLD)
    _fail_nth(monkeypatch, module, func, nth)
    with pytest.raises(OSError, match="injected"):
        with DurableFile(path) as f:
            f.write(NEW)
    monkeypatch.undo()
    assert path.read_bytes() == (NEW if new_after else OLD), step
    assert _temporaries(tmp_path) == [], f"a temporary is left after a failed {step}"


@pytest.mark.parametrize(("step", "module", "func", "nth", "new_after"), STEPS)
def test_the_one_call_form_names_the_file(
    tmp_path, monkeypatch, step, module, func, nth, new_after
):
    path = tmp_path / "slice.exr"
    path.write_bytes(OLD)
    _fail_nth(monkeypatch, module, func, nth)
    with pytest.raises(BtfcapError) as info:
        write_bytes_durably(path, NEW)
    monkeypatch.undo()
    assert info.value.path == path and "slice.exr" in str(info.value)
    assert path.read_bytes() == (NEW if new_after else OLD), step
    assert _temporaries(tmp_path) == []


def test_an_error_in_the_body_discards_the_new_bytes(tmp_path):
    path = tmp_path / "stats.npz"
    path.write_bytes(OLD)
    with pytest.raises(KeyboardInterrupt):
        with DurableFile(path) as f:
            f.write(NEW[:100])
            raise KeyboardInterrupt
    assert path.read_bytes() == OLD and _temporaries(tmp_path) == []


def test_a_full_disk_is_said_as_such(tmp_path, monkeypatch):
    path = tmp_path / "out.exr"
    real = os.write

    def full(fd, data):
        if len(data) > 10:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(durable.os, "write", full)
    with pytest.raises(BtfcapError, match="disk is full"):
        write_bytes_durably(path, NEW)
    assert not path.exists() and _temporaries(tmp_path) == []


_KILLER = r"""
import os, sys
from processing.store import durable
module, func, nth = sys.argv[1], sys.argv[2], int(sys.argv[3])
target = getattr(durable, module)
real = getattr(target, func)
calls = {"n": 0}
def die(*a, **k):
    calls["n"] += 1
    if calls["n"] == nth:
        os._exit(9)  # killed right here: no cleanup, no exception handler runs
    return real(*a, **k)
setattr(target, func, die)
durable.write_bytes_durably(sys.argv[4], b"new content, longer than the old one\n" * 3000)
os._exit(0)
"""


@pytest.mark.parametrize(("step", "module", "func", "nth", "new_after"), STEPS[1:])
def test_a_kill_at_any_step_leaves_a_whole_file_and_only_a_hidden_temporary(
    tmp_path, step, module, func, nth, new_after
):
    path = tmp_path / "journal-target.bin"
    path.write_bytes(OLD)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run(
        [sys.executable, "-c", _KILLER, module, func, str(nth), str(path)], env=env, timeout=60
    )
    assert done.returncode == 9, step
    assert path.read_bytes() == (NEW if new_after else OLD), step
    others = [p for p in tmp_path.iterdir() if p != path]
    assert all(p.name.startswith(TEMP_PREFIX) for p in others), others
    remove_stray_temporaries(tmp_path)
    assert sorted(tmp_path.iterdir()) == [path]


def test_two_writers_of_one_file_never_collide(tmp_path):
    path = tmp_path / "btf.json"
    payloads = [bytes([65 + k]) * (200_000 + k) for k in range(8)]
    errors: list[BaseException] = []

    def writer(data: bytes) -> None:
        try:
            for _ in range(5):
                write_bytes_durably(path, data)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(p,)) for p in payloads]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert path.read_bytes() in payloads
    assert _temporaries(tmp_path) == []


def test_an_exclusive_write_never_replaces_a_raw_input(tmp_path):
    src = tmp_path / "camera.jpg"
    src.write_bytes(NEW)
    dest = tmp_path / "000001_camera.jpg"
    dest.write_bytes(OLD)
    with pytest.raises(FileExistsError):
        copy_durably(src, dest, exclusive=True)
    assert dest.read_bytes() == OLD and _temporaries(tmp_path) == []
    sha, size = copy_durably(src, tmp_path / "000002_camera.jpg", exclusive=True)
    assert size == len(NEW) and (tmp_path / "000002_camera.jpg").read_bytes() == NEW
    assert sha == hashlib.sha256(NEW).hexdigest()


def test_new_files_are_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        write_bytes_durably(tmp_path / "report.html", b"<html></html>")
    finally:
        os.umask(old)
    assert (tmp_path / "report.html").stat().st_mode & 0o777 == 0o644


def test_files_written_together_are_whole_and_a_failure_leaves_no_temporary(tmp_path, monkeypatch):
    from processing.store.durable import write_files_durably

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    files = [(a / "1.bin", NEW), (a / "2.bin", NEW[::-1]), (b / "3.bin", OLD)]
    fsynced_folders: list[Path] = []
    real_fsync_dir = durable.fsync_dir

    def counted(folder):
        fsynced_folders.append(Path(folder))
        real_fsync_dir(folder)

    monkeypatch.setattr(durable, "fsync_dir", counted)
    write_files_durably(files)
    for path, data in files:
        assert path.read_bytes() == data
    assert len(fsynced_folders) == 2  # once a folder, not once a file
    assert not _temporaries(a) and not _temporaries(b)
    # the second rename fails: the first file is new and whole, the second still the old one
    (a / "2.bin").write_bytes(OLD)
    _fail_nth(monkeypatch, "os", "replace", 2)
    with pytest.raises(BtfcapError, match="2.bin"):
        write_files_durably([(a / "1.bin", OLD), (a / "2.bin", NEW), (b / "3.bin", NEW)])
    assert (a / "1.bin").read_bytes() == OLD
    assert (a / "2.bin").read_bytes() == OLD and (b / "3.bin").read_bytes() == OLD
    assert not _temporaries(a) and not _temporaries(b)
