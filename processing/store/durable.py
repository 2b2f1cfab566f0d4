"""Durable writes: a file is replaced whole or not at all, even across a crash.

Every write that must survive a crash goes through :class:`DurableFile` (or its one-call form
:func:`write_bytes_durably`):

1. the bytes go to a temporary file in the destination's own folder, under a name no other
   writer uses (``.tmp-<name>.<random>``), so two writers never collide and a rename never
   crosses a filesystem;
2. the file is flushed and fsync'd;
3. it is renamed over the destination (``os.replace``, atomic on POSIX);
4. the folder is fsync'd, so the rename itself is on disk.

On any error before the rename, the temporary file is removed and the destination is left as it
was; a reader sees the old file or the new one, never a mix. A process killed mid-write can
leave a temporary behind: it is hidden (a leading dot), :func:`is_temporary` recognises it and
:func:`remove_stray_temporaries` clears a folder of them when a job resumes.
"""

from __future__ import annotations

import errno
import hashlib
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from processing.core.errors import BtfcapError

TEMP_PREFIX = ".tmp-"
"""Every temporary file a durable write makes starts with this (hidden, never a real output)."""

_CHUNK = 1 << 20


def write_error(exc: OSError, path: Path) -> BtfcapError:
    """A :class:`BtfcapError` naming ``path`` that says why ``exc`` stopped a write."""
    if exc.errno == errno.ENOSPC:
        why = "the disk is full (ENOSPC); free space and run the same command again to resume"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        why = f"the folder is not writable ({exc.strerror})"
    else:
        why = f"cannot write ({exc.strerror or exc})"
    return BtfcapError(why, path)


def is_temporary(name: str) -> bool:
    """Whether a file name is one of a durable write's temporaries."""
    return name.startswith(TEMP_PREFIX)


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder, so that the renames and creations in it are on disk."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask_mode(mode: int) -> int:
    current = os.umask(0)
    os.umask(current)
    return mode & ~current


class DurableFile:
    """A file written under a temporary name and moved over ``path`` only when complete.

    Use as a context manager: the body writes to :attr:`file` (or :meth:`write`); a clean exit
    commits (fsync, rename, fsync of the folder), an exception discards (the temporary is
    removed, ``path`` untouched). :meth:`commit` and :meth:`discard` may also be called directly.

    Parameters
    ----------
    path : str or Path
        The destination; its folder must exist.
    mode : int
        Permission bits of the new file, less the umask (mkstemp's 0600 would hide an export
        from other users).
    exclusive : bool
        Refuse (``FileExistsError``) to replace an existing ``path``: for raw inputs, which are
        never overwritten.
    """

    def __init__(self, path: str | Path, *, mode: int = 0o666, exclusive: bool = False) -> None:
        self.path = Path(path)
        self.exclusive = exclusive
        self._mode = _umask_mode(mode)
        fd, tmp = tempfile.mkstemp(
            prefix=f"{TEMP_PREFIX}{self.path.name}.", suffix="", dir=self.path.parent
        )
        self.temporary = Path(tmp)
        self.file: BinaryIO = os.fdopen(fd, "wb")
        self._done = False

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write all of ``data`` to the temporary file (after what :attr:`file` holds)."""
        self.file.flush()
        view = memoryview(data)
        fd = self.file.fileno()
        while view:
            n = os.write(fd, view)
            view = view[n:]
        self.file.seek(0, os.SEEK_END)
        return len(data)

    def commit(self) -> None:
        """Make the written bytes the content of :attr:`path` (fsync, rename, fsync folder)."""
        if self._done:
            return
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            os.chmod(self.temporary, self._mode)
            if self.exclusive and self.path.exists():
                raise FileExistsError(errno.EEXIST, "refusing to overwrite", str(self.path))
            os.replace(self.temporary, self.path)
        except BaseException:
            self.discard()
            raise
        self._done = True
        fsync_dir(self.path.parent)

    def discard(self) -> None:
        """Drop the temporary file; :attr:`path` stays as it was."""
        if self._done:
            return
        self._done = True
        try:
            self.file.close()
        except OSError:
            pass
        try:
            self.temporary.unlink(missing_ok=True)
        except OSError:
            pass

    def __enter__(self) -> DurableFile:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def write_bytes_durably(path: str | Path, data: bytes | bytearray | memoryview) -> None:
    """Replace ``path`` with ``data`` durably (see :class:`DurableFile`).

    Raises
    ------
    BtfcapError
        Naming ``path`` on a full disk, an unwritable folder or any other write failure; no
        temporary file is left and an older file of that name is left as it was.
    """
    path = Path(path)
    try:
        with DurableFile(path) as f:
            f.write(data)
    except OSError as exc:
        raise write_error(exc, path) from exc


def write_files_durably(files: Sequence[tuple[str | Path, bytes | bytearray | memoryview]]) -> None:
    """Replace several files durably, with one fsync of each folder for all of them.

    Each file is what :func:`write_bytes_durably` makes of it (a temporary, fsync'd, renamed
    into place), but every folder is fsync'd once, after the last rename: a folder's fsync costs
    more than a small file's (5 to 12 ms against 3 to 5 ms on ext4 here), so a batch of a
    light's slices or of a shot's boards pays it once. When this returns every file is on
    disk; when it raises, the files renamed before the failure are whole (and the others as
    they were), as after as many single durable writes.

    Raises
    ------
    BtfcapError
        Naming the file whose write failed (a full disk, an unwritable folder); no temporary
        file is left behind.
    """
    pending: list[DurableFile] = []
    folders: dict[Path, None] = {}
    current = Path()
    try:
        try:
            for path, data in files:
                current = Path(path)
                f = DurableFile(current)
                pending.append(f)
                f.write(data)
                f.file.flush()
                os.fsync(f.file.fileno())
            for f in pending:
                current = f.path
                f.file.close()
                os.chmod(f.temporary, f._mode)
                os.replace(f.temporary, f.path)
                f._done = True
                folders[f.path.parent] = None
            for folder in folders:
                current = folder
                fsync_dir(folder)
        except OSError as exc:
            raise write_error(exc, current) from exc
    finally:
        for f in pending:
            f.discard()


def copy_durably(src: str | Path, dest: str | Path, *, exclusive: bool = False) -> tuple[str, int]:
    """Copy a file to ``dest`` durably; its (sha256, size) as read while copying.

    Raises the ``OSError`` of the failed step (``FileExistsError`` when ``exclusive`` and
    ``dest`` exists); ``dest`` is then as it was.
    """
    h = hashlib.sha256()
    size = 0
    with DurableFile(dest, exclusive=exclusive) as out, open(src, "rb") as inp:
        while chunk := inp.read(_CHUNK):
            h.update(chunk)
            size += len(chunk)
            out.write(chunk)
    return h.hexdigest(), size


def remove_stray_temporaries(folder: str | Path) -> int:
    """Remove the temporaries that killed durable writes left in ``folder``; how many.

    Only for folders that a single writer owns (a job's output folder under its lock): another
    writer's temporary in progress would go too.

    Raises
    ------
    BtfcapError
        Naming the file that cannot be removed.
    """
    removed = 0
    for stray in Path(folder).glob(f"{TEMP_PREFIX}*"):
        try:
            stray.unlink()
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise write_error(exc, stray) from exc
        removed += 1
    return removed


def sha256_file(path: str | Path) -> str | None:
    """Hex sha256 of a file's bytes, or None when it cannot be read."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(_CHUNK), b""):
                h.update(chunk)
    except OSError:
        return None
    return h.hexdigest()
