"""Durable writes: a file is replaced whole or not at all, even across a crash."""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path

from processing.core.errors import BtfcapError


def write_error(exc: OSError, path: Path) -> BtfcapError:
    if exc.errno == errno.ENOSPC:
        why = "the disk is full (ENOSPC); free space and run the same command again to resume"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        why = f"the folder is not writable ({exc.strerror})"
    else:
        why = f"cannot write ({exc.strerror or exc})"
    return BtfcapError(why, path)


def temporary_path(path: Path) -> Path:
    """The temporary name :func:`write_bytes_durably` writes ``path`` under (same folder)."""
    return path.with_name(f".{path.name}.tmp")


def write_bytes_durably(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path``: temporary name in the same folder, fsync, rename.

    Raises
    ------
    BtfcapError
        Naming ``path`` on a full disk, an unwritable folder or any other write failure; the
        temporary file is removed and an older file of that name is left as it was.
    """
    tmp = temporary_path(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise write_error(exc, path) from exc


def sha256_file(path: Path) -> str | None:
    """Hex sha256 of a file's bytes, or None when it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()
