"""Where an output may land: checked before anything is written.

Every face that writes a file or a folder the user named (export, reconstruct, validate,
simulate, demo, the application's Export page) asks :func:`check_output` first. The rules:

* Nothing a session stores is ever written over: not its ``session.json``, ``journal.jsonl``
  (nor the journal's torn-line keeper or the lock file), nor anything inside its ``shots/`` or
  ``calibration/`` folders, nor the session folder itself. The session is found by walking up
  from the output, so a session nested anywhere above counts.
* Only a regular file or a folder is ever replaced or written into; a device, a FIFO or a
  socket is refused (an atomic rename would put a regular file in its place).
* A symbolic link is never written through: with ``force`` the link itself is removed and the
  output written in its place (its target is left alone); without, it is refused.
* An existing output folder that holds a symbolic link, a device or a FIFO (a few levels down)
  is refused: a write into it could be led elsewhere.
* An existing output is replaced only when it is ours (a BTF folder or zip, a stats file, an EXR
  slice, a bundle or a validation report that btfcap wrote) and the user asked for it
  (``force``). The default places of a session's outputs (``SESSION/export/...``,
  ``SESSION/derived/btf``) are ours by construction and are replaced without ``force``, as
  re-running an export there always did. A resumable output (the reconstruction job's folder)
  may be continued without ``force``.
"""

from __future__ import annotations

import json
import os
import stat
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from processing.core.errors import BtfcapError

MANIFEST_NAME = "session.json"
PROTECTED_FILES = ("session.json", "journal.jsonl", "journal.jsonl.torn", ".lock")
PROTECTED_FOLDERS = ("shots", "calibration")
EXR_MAGIC = b"\x76\x2f\x31\x01"
BTF_META_NAME = "btf.json"
JOB_MANIFEST_NAME = "job.jsonl"

Kind = Literal["file", "folder"]


class OutputRefused(BtfcapError):
    """An output path that must not be written (naming the path and why)."""


def session_root_of(path: str | Path) -> Path | None:
    """The nearest folder at or above ``path`` that holds a ``session.json``, or None.

    ``path`` need not exist; its parent folders are resolved (symbolic links followed), so the
    answer is the session the output would really land in.
    """
    p = Path(path).absolute()
    real = p.parent.resolve() / p.name
    for folder in (real, *real.parents):
        if (folder / MANIFEST_NAME).is_file():
            return folder
    return None


def _protected_reason(real: Path) -> str | None:
    """Why ``real`` (parents resolved) is something a session stores, or None."""
    for folder in (real, *real.parents):
        if not (folder / MANIFEST_NAME).is_file():
            continue
        rel = real.relative_to(folder).parts
        if not rel:
            return "is a session folder (not empty); outputs never replace or fill a session"
        if rel[0] in PROTECTED_FOLDERS:
            return (
                f"is inside the session {folder}'s {rel[0]}/ folder, which holds the photos as "
                "they were taken; outputs are never written there"
            )
        if len(rel) == 1 and rel[0] in PROTECTED_FILES:
            return f"is the session {folder}'s {rel[0]}; outputs never replace it"
    return None


def _read_json_head(path: Path, limit: int = 1 << 24) -> object:
    try:
        if path.stat().st_size > limit:
            return None
        return json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None


def is_our_btf_folder(path: Path) -> bool:
    """A folder btfcap wrote: an exr BTF (``btf.json``), a reconstruction job (``job.jsonl``),
    an export bundle (``bundle.json``) or a validation run (``report.json``)."""
    meta = _read_json_head(path / BTF_META_NAME)
    if isinstance(meta, dict) and str(meta.get("format", "")).startswith("btfcap-"):
        return True
    if (path / JOB_MANIFEST_NAME).is_file():
        return True
    bundle = _read_json_head(path / "bundle.json")
    if isinstance(bundle, dict) and bundle.get("format") == "btfcap-export-bundle":
        return True
    report = _read_json_head(path / "report.json")
    return isinstance(report, dict) and "methods" in report and "evaluated_views" in report


def is_our_file(path: Path) -> bool:
    """A file btfcap wrote: a stats BTF (npz with a ``header``), a ubo2003 zip (with
    ``btf.json``) or an OpenEXR slice."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return False
    if head == EXR_MAGIC:
        return True
    if head[:2] != b"PK":
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return False
    return "header.npy" in names or BTF_META_NAME in names


def _odd_entry(folder: Path, depth: int = 3) -> Path | None:
    """The first entry under ``folder`` (``depth`` levels, links not followed) that is neither
    a regular file nor a folder: what a write into the folder could be led through."""
    try:
        with os.scandir(folder) as entries:
            for e in entries:
                if e.is_symlink() or not (e.is_file() or e.is_dir()):
                    return Path(e.path)
                if e.is_dir() and depth > 1:
                    found = _odd_entry(Path(e.path), depth - 1)
                    if found is not None:
                        return found
    except OSError:
        return None
    return None


def check_output(
    path: str | Path,
    *,
    kind: Kind,
    force: bool = False,
    default_place: bool = False,
    resumable: bool = False,
    ours: Callable[[Path], bool] | None = None,
) -> Path:
    """Check that an output may be written at ``path``; return the absolute path to write.

    Parameters
    ----------
    path : path
        Where the output goes (need not exist).
    kind : {"file", "folder"}
        What the output is.
    force : bool
        The user asked to replace an existing output (``--force``).
    default_place : bool
        ``path`` is the command's own default inside a session (``export/``, ``derived/``):
        an existing output of ours there is replaced without ``force``.
    resumable : bool
        An existing output of ours is continued rather than replaced (the job engine checks
        that it is the same job), so it needs no ``force``.
    ours : callable, optional
        Tells whether an existing entry is an output of this kind that btfcap wrote (default:
        :func:`is_our_file` / :func:`is_our_btf_folder`).

    Returns
    -------
    Path
        ``path`` made absolute. A symbolic link there has been removed (with ``force``), so
        what is written lands in its place and never on its target.

    Raises
    ------
    OutputRefused
        Naming the path: inside a session's photos, onto its manifest or journal, onto a device
        or FIFO, onto something btfcap did not write, or onto an output without ``force``.
    """
    p = Path(path).absolute()
    try:
        parent = p.parent.resolve()
    except (OSError, RuntimeError) as exc:  # a loop of links
        raise OutputRefused(f"its folder cannot be resolved ({exc})", p) from None
    real = parent / p.name
    why = _protected_reason(real)
    if why:
        raise OutputRefused(why, p)
    if parent.exists() and not parent.is_dir():
        raise OutputRefused(f"its parent {parent} is not a folder", p)
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        return p
    except OSError as exc:
        raise OutputRefused(f"cannot be inspected ({exc.strerror})", p) from None
    if stat.S_ISLNK(st.st_mode):
        if not force:
            raise OutputRefused(
                "is a symbolic link; btfcap never writes through one. Give --force to replace "
                "the link itself (its target is left alone), or choose another path",
                p,
            )
        try:
            p.unlink()
        except OSError as exc:
            raise OutputRefused(f"cannot remove the link ({exc.strerror})", p) from None
        return p
    if default_place:  # the command's own place in a session: what is there, it wrote
        ours = ours or (lambda _: True)
    is_ours = ours or (is_our_file if kind == "file" else is_our_btf_folder)
    if stat.S_ISREG(st.st_mode):
        if kind == "folder":
            raise OutputRefused("is a file, and this output is a folder; choose another path", p)
        if not is_ours(p):
            raise OutputRefused(
                "exists and is not a file btfcap wrote; it is never replaced. Choose another path",
                p,
            )
    elif stat.S_ISDIR(st.st_mode):
        if kind == "file":
            raise OutputRefused("is a folder, and this output is a file; choose another path", p)
        try:
            with os.scandir(p) as entries:
                empty = next(entries, None) is None
        except OSError as exc:
            raise OutputRefused(f"cannot be listed ({exc.strerror})", p) from None
        if empty:
            return p
        if not is_ours(p):
            raise OutputRefused(
                "is a folder btfcap did not write (not empty); nothing in it is replaced. "
                "Choose another path, or an empty folder",
                p,
            )
        odd = _odd_entry(p)
        if odd is not None:
            raise OutputRefused(
                f"holds {odd}, which is not a plain file or folder (a symbolic link, a device "
                "or a FIFO); btfcap writes only where it cannot be led elsewhere. Remove it",
                p,
            )
    else:
        raise OutputRefused(
            "is not a regular file or folder (a device, FIFO or socket); never written", p
        )
    if not (force or default_place or resumable):
        raise OutputRefused(
            f"an earlier output is there; give --force to replace it (a {kind} btfcap wrote)", p
        )
    return p
