"""The session folder: the hand-off between capture, processing and export.

A session is a folder (DESIGN.md, "Session folder")::

    SESSION/
      session.json    manifest snapshot (schema_version 1), rewritten atomically
      journal.jsonl   append-only event log, one JSON object a line, fsync'd per line
      shots/          the photos exactly as the camera delivered them, never modified
      calibration/    checkerboard photos
      derived/        everything recomputable
      export/         what export writes by default
      .lock           flock'd by the one process that has the session open for writing

Durability rules
----------------
* A shot is stored as ``shots/<NNNNNN>_<name>``: written to a hidden temporary file in
  ``shots/``, fsync'd, renamed into place, the folder fsync'd, and only then a ``shot_stored``
  line is appended to the journal and fsync'd.  :meth:`Session.add_shot` returns after both: a
  shot counts as taken only then.
* The journal is the truth for shots, flags, rejections, marks, calibration and settings.
  ``session.json`` is a snapshot of the manifest (``schema_version``, ``id``, ``created``,
  ``camera``, ``target``, ``calibration``, ``settings``) rewritten atomically (temporary file,
  fsync, rename, fsync of the folder) after each manifest change; on open the journal is replayed
  on top of it, so a crash between the journal line and the snapshot loses nothing.  Shots are
  not listed in ``session.json``; they come from the journal and the files.
* Opening reconciles the journal with ``shots/``: a file without a journal line is *recovered*
  (added with the flag ``"recovered"``, journalled when opened for writing); a journal line whose
  file is gone is reported *missing* in :attr:`Session.reconcile_report` (and left out of
  :attr:`Session.shots`, never silently forgotten: it stays in the journal).  A torn last journal
  line (a crash in the middle of a write; such an event was never acknowledged) is tolerated,
  reported, and cut off when the session is opened for writing so that the next line starts
  clean (its bytes are kept in ``journal.jsonl.torn``).  Any other malformed journal line is
  skipped and reported in ``reconcile_report.errors``; the rest of the session stays usable.
* A malformed ``session.json`` (not JSON, wrong types, unknown ``schema_version``) raises
  :class:`~processing.core.errors.SessionError` naming the file; nothing in the folder is touched.

Journal events (field ``"event"``): ``shot_stored``, ``shot_flagged``, ``shot_rejected``,
``shot_restored``, ``shot_adopted`` (a redelivered file matched a recovered shot by content: the
delivery's ``source_id``, ``camera_time`` and ``meta``, lost in the crash, are recorded),
``marks_edited``, ``calibration_set``, ``setting_set``,
``calibration_photo_stored``.  Every line also has ``"t"`` (UTC ISO time of the event).

Concurrency
-----------
Within a process a :class:`Session` is thread-safe: the capture runner stores shots from a worker
thread while the GUI reads.  Between processes, opening for writing takes an exclusive
``fcntl.flock`` on ``SESSION/.lock`` (released by :meth:`Session.close`, or by the kernel when the
process dies); a second writer gets a :class:`SessionError` saying the session is open for writing
elsewhere.  ``Session.open(path, readonly=True)`` takes no lock, never writes, and raises
:class:`SessionError` on any attempt to change the session.
"""

from __future__ import annotations

import copy
import datetime as _dt
import fcntl
import hashlib
import json
import math
import os
import re
import threading
import types
import uuid
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO

from processing.core.errors import SessionError
from processing.core.version import __version__
from processing.store.durable import TEMP_PREFIX, DurableFile, copy_durably, fsync_dir
from processing.store.records import Target, check_setting

SCHEMA_VERSION = 1
MANIFEST_NAME = "session.json"
JOURNAL_NAME = "journal.jsonl"
LOCK_NAME = ".lock"
CHANGED_FLAG = "changed_on_disk"
FLAT_FIELD_DIR = "flatfield"  # calibration/flatfield/: the lens's flat-field photos

EVENTS = (
    "shot_stored",
    "shot_flagged",
    "shot_rejected",
    "shot_restored",
    "shot_adopted",
    "marks_edited",
    "calibration_set",
    "setting_set",
    "calibration_photo_stored",
)

_SHOT_FILE = re.compile(r"^(\d{6,})_(.+)$")
_MAX_NAME = 200
_COPY_CHUNK = 1 << 20


# --------------------------------------------------------------------------------------------
# Public records


@dataclass(frozen=True)
class Shot:
    """One stored photo, as the journal describes it (an immutable snapshot).

    Attributes
    ----------
    id : str
        Stable id, the zero-padded index (``"000007"``).
    index : int
        Running number of the shot in the session, from 0.
    filename : str
        Name of the file in ``shots/`` (``"000007_IMG_0042.JPG"``).
    path : Path
        Absolute path of the file.
    name : str
        The name the camera gave the file.
    camera_time : str | float | None
        The camera's time stamp, as delivered (EXIF string or seconds), if known.
    stored_at : str
        UTC ISO time at which the file was stored (for a recovered shot: when it was found).
    meta : dict
        Free JSON metadata given by the capture side (e.g. the simulator's truth key).
    flags : dict[str, str]
        Flag name -> reason (``"recovered"``, QA flags ...).
    rejected : bool
        Rejected by the user or QA; kept on disk, left out of processing.
    recovered : bool
        Found in ``shots/`` without a journal line when the session was opened.
    source_id : str | None
        Camera-side identity of the delivery (dedupes a file delivered twice).
    sha256 : str | None
        Hex SHA-256 of the file's bytes, recorded when it was stored.
    size : int | None
        File size in bytes, recorded when it was stored.
    """

    id: str
    index: int
    filename: str
    path: Path
    name: str
    camera_time: str | float | None
    stored_at: str
    meta: dict[str, Any]
    flags: dict[str, str]
    rejected: bool = False
    recovered: bool = False
    source_id: str | None = None
    sha256: str | None = None
    size: int | None = None
    reject_reason: str | None = None


@dataclass
class ReconcileReport:
    """What :meth:`Session.open` found while reconciling the journal with the files.

    Attributes
    ----------
    recovered : list[Shot]
        Files in ``shots/`` that had no journal line; added with the flag ``"recovered"``.
    missing : list[Shot]
        Journalled shots whose file is gone; not in :attr:`Session.shots`.
    torn_tail : str | None
        Description of a torn last journal line (a crash mid-write), if there was one.
    errors : list[str]
        Messages about journal lines that were skipped (malformed, unknown event, bad path ...).
    size_mismatch : list[str]
        Ids of shots whose file size differs from the one journalled.
    removed_temp : list[str]
        Names of unfinished temporary files that were deleted (never acknowledged).
    changed : list[str]
        Ids of shots whose bytes no longer match the journalled sha256 (found by
        :meth:`Session.check_files`; a size change is in ``size_mismatch`` as well).
    unexpected : list[str]
        Entries of ``shots/`` that are not photo files (a folder, a link, a device): left alone.
    """

    recovered: list[Shot] = field(default_factory=list)
    missing: list[Shot] = field(default_factory=list)
    torn_tail: str | None = None
    errors: list[str] = field(default_factory=list)
    size_mismatch: list[str] = field(default_factory=list)
    removed_temp: list[str] = field(default_factory=list)
    changed: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        """True when the journal and the files agreed completely."""
        return not (
            self.recovered
            or self.missing
            or self.torn_tail
            or self.errors
            or self.size_mismatch
            or self.removed_temp
            or self.changed
            or self.unexpected
        )

    def summary(self) -> str:
        """One human-readable line, e.g. for a status bar."""
        if self.clean:
            return "session consistent"
        parts = []
        if self.recovered:
            parts.append(f"{len(self.recovered)} shot(s) recovered")
        if self.missing:
            parts.append(f"{len(self.missing)} shot file(s) missing")
        changed = set(self.size_mismatch) | set(self.changed)
        if changed:
            parts.append(f"{len(changed)} shot file(s) changed on disk")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected entr(ies) in shots/")
        if self.torn_tail:
            parts.append("torn last journal line ignored")
        if self.errors:
            parts.append(f"{len(self.errors)} journal line(s) skipped")
        if self.removed_temp:
            parts.append(f"{len(self.removed_temp)} unfinished temporary file(s) removed")
        return "; ".join(parts)

    def details(self, session: Session) -> list[str]:
        """One line per finding, each naming its file (for a terminal or a banner)."""
        shots_dir = session.shots_dir
        lines = [f"{shot.path}: missing (journalled, the file is gone); left out"
                 for shot in self.missing]  # fmt: skip
        for sid in dict.fromkeys([*self.size_mismatch, *self.changed]):
            what = "size" if sid in self.size_mismatch else "sha256"
            try:
                where = str(session.shot(sid).path)
            except SessionError:
                where = f"shot {sid}"
            lines.append(f"{where}: changed on disk ({what} differs from the one stored); re-read")
        lines += [f"{shot.path}: unexpected (no journal line); recovered and flagged"
                  for shot in self.recovered]  # fmt: skip
        lines += [f"{e}: unexpected (not a photo file); left alone" for e in self.unexpected]
        if self.torn_tail:
            lines.append(self.torn_tail)
        lines += self.errors
        lines += [f"{shots_dir / name}: unfinished temporary file removed"
                  for name in self.removed_temp]  # fmt: skip
        return lines


# --------------------------------------------------------------------------------------------
# Small helpers


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-standard JSON constant {name}")


def _loads(text: str | bytes) -> Any:
    """json.loads that refuses NaN/Infinity; every failure becomes ValueError."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except RecursionError as exc:
        raise ValueError("JSON nested too deeply") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(str(exc)) from exc


def _dumps(obj: Any, *, where: str, path: Path | None = None) -> str:
    try:
        return json.dumps(obj, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
    except (TypeError, ValueError, RecursionError) as exc:
        raise SessionError(f"{where} is not plain JSON data: {exc}", path) from exc


def _check_name(name: Any, what: str, path: Path | None = None) -> str:
    """A plain file name: no separators, not hidden, not '.'/'..', no NUL, not too long."""
    if not isinstance(name, str) or not name:
        raise SessionError(f"{what} must be a non-empty string, got {name!r}", path)
    if "/" in name or "\\" in name or "\x00" in name:
        raise SessionError(f"{what} {name!r} contains a path separator or NUL", path)
    if name in (".", "..") or name.startswith("."):
        raise SessionError(f"{what} {name!r} is hidden or escapes the session folder", path)
    if os.path.isabs(name):
        raise SessionError(f"{what} {name!r} is an absolute path", path)
    if len(name.encode("utf-8", "surrogatepass")) > _MAX_NAME:
        raise SessionError(f"{what} {name[:40]!r}... is longer than {_MAX_NAME} bytes", path)
    return name


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def validate_target(target: Any, path: Path | None = None) -> dict[str, Any]:
    """Check a target as the session stores it (:meth:`Target.read` with ``partial``).

    Known keys must have the documented types; extra keys are kept (nominal poses, notes ...).

    Parameters
    ----------
    target : dict
        ``{"layout": str, "boards": [...], "spheres": [...], "gray_cards": [...]}``.
    path : Path, optional
        The file the target came from, for the error message.

    Returns
    -------
    dict
        A deep copy of ``target``.

    Raises
    ------
    SessionError
        On the first wrong type or value, naming it.
    """
    Target.read(target, path, partial=True)
    _dumps(target, where="target", path=path)
    return copy.deepcopy(target)


def _store_file(src: bytes | Path, dest: Path) -> tuple[str, int]:
    """Copy ``src`` to ``dest`` durably, never over an existing file; (sha256, size)."""
    if not isinstance(src, bytes | bytearray | memoryview):
        try:
            return copy_durably(src, dest, exclusive=True)
        except FileExistsError:
            raise SessionError("refusing to overwrite an existing file", dest) from None
    buf = bytes(src)
    try:
        with DurableFile(dest, exclusive=True) as out:
            out.write(buf)
    except FileExistsError:
        raise SessionError("refusing to overwrite an existing file", dest) from None
    return hashlib.sha256(buf).hexdigest(), len(buf)


def _hash_file(path: Path) -> tuple[str, int]:
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(_COPY_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def _read_only_view(obj: Any) -> Any:
    if isinstance(obj, dict):
        return types.MappingProxyType({k: _read_only_view(v) for k, v in obj.items()})
    if isinstance(obj, list):
        return tuple(_read_only_view(v) for v in obj)
    return obj


# --------------------------------------------------------------------------------------------
# The session


class Session:
    """A capture session folder; create with :meth:`create`, open with :meth:`open`.

    Use as a context manager, or call :meth:`close` to release the write lock.
    """

    def __init__(self, path: Path, manifest: dict[str, Any], *, readonly: bool) -> None:
        # Use Session.create / Session.open.
        self._path = path
        self._manifest = manifest
        self._readonly = readonly
        self._shots: dict[str, Shot] = {}
        self._missing: dict[str, Shot] = {}
        self._by_source: dict[str, str] = {}
        self._filenames: set[str] = set()
        self._next_index = 0
        self._calibration_photos: list[str] = []
        self._state_lock = threading.RLock()  # guards in-memory state; readers take only this
        self._write_lock = threading.RLock()  # serialises writers (file + journal)
        self._journal: BinaryIO | None = None
        self._lock_fd: int | None = None
        self._finalizer: weakref.finalize | None = None
        self._closed = False
        self.reconcile_report = ReconcileReport()

    # ---------------------------------------------------------------- construction

    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        camera: str = "",
        target: dict[str, Any] | None = None,
        settings: dict[str, Any] | None = None,
    ) -> Session:
        """Create a new session folder and open it for writing.

        Parameters
        ----------
        path : str or Path
            The folder to create; an existing empty folder is accepted.
        camera : str
            Camera URI or description (DESIGN.md, "Camera URIs").
        target : dict, optional
            Target with boards, spheres and gray cards (schema in docs/INTERFACES.md).
        settings : dict, optional
            Free JSON settings (key -> value).

        Raises
        ------
        SessionError
            If the folder exists and is not empty, or an argument is not plain JSON.
        """
        path = Path(path).absolute()
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise SessionError("already exists (a new session needs a new or empty folder)", path)
        if not isinstance(camera, str):
            raise SessionError(f"camera must be a string, got {camera!r}", path)
        if target is not None:
            target = validate_target(target)
        if settings is None:
            settings = {}
        if not isinstance(settings, dict) or not all(isinstance(k, str) for k in settings):
            raise SessionError("settings must be an object with string keys", path)
        for key, value in settings.items():
            check_setting(key, value, path)
        _dumps(settings, where="settings", path=path)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "id": uuid.uuid4().hex,
            "created": _now(),
            "software": f"btfcap {__version__}",
            "camera": camera,
            "target": target,
            "calibration": None,
            "settings": copy.deepcopy(settings),
        }
        path.mkdir(parents=True, exist_ok=True)
        for sub in ("shots", "calibration", "derived", "export"):
            (path / sub).mkdir(exist_ok=True)
        session = cls(path, manifest, readonly=False)
        session._acquire_lock()
        try:
            (path / JOURNAL_NAME).touch()
            session._open_journal()
            session._write_manifest()
            fsync_dir(path)
        except BaseException:
            session.close()
            raise
        return session

    @classmethod
    def open(cls, path: str | Path, *, readonly: bool = False) -> Session:
        """Open a session folder, replay its journal and reconcile it with the files.

        Parameters
        ----------
        path : str or Path
            The session folder (the one holding ``session.json``).
        readonly : bool
            Take no lock and never write (recovered shots are then reported and listed, but not
            journalled; a torn journal tail is not cut off).

        Returns
        -------
        Session
            With :attr:`reconcile_report` describing recovered / missing shots and skipped lines.

        Raises
        ------
        SessionError
            Naming the file: no session there, a malformed ``session.json``, an unknown schema
            version, or (``readonly=False``) another process has it open for writing.
        """
        path = Path(path).absolute()
        if not path.is_dir():
            raise SessionError("is not a session folder (no such folder)", path)
        try:
            manifest = cls._read_manifest(path / MANIFEST_NAME)
        except RecursionError:
            raise SessionError("nested too deeply", path / MANIFEST_NAME) from None
        session = cls(path, manifest, readonly=readonly)
        if not readonly:
            session._acquire_lock()
        try:
            session._load()
        except BaseException:
            session.close()
            raise
        return session

    @staticmethod
    def _read_manifest(mpath: Path) -> dict[str, Any]:
        try:
            raw = mpath.read_bytes()
        except FileNotFoundError:
            raise SessionError("no session.json: not a session folder", mpath) from None
        except OSError as exc:
            raise SessionError(f"cannot read: {exc.strerror}", mpath) from exc
        try:
            m = _loads(raw)
        except ValueError as exc:
            raise SessionError(f"not valid JSON ({exc})", mpath) from None
        if not isinstance(m, dict):
            raise SessionError("must hold a JSON object", mpath)
        version = m.get("schema_version")
        if not isinstance(version, int) or isinstance(version, bool):
            raise SessionError(f"schema_version must be an integer, got {version!r}", mpath)
        if version != SCHEMA_VERSION:
            raise SessionError(
                f"unknown schema_version {version} (this btfcap reads {SCHEMA_VERSION})", mpath
            )
        for key in ("id", "created"):
            if not isinstance(m.get(key), str) or not m[key]:
                raise SessionError(f"{key} must be a non-empty string, got {m.get(key)!r}", mpath)
        m.setdefault("camera", "")
        m.setdefault("software", "")
        m.setdefault("target", None)
        m.setdefault("calibration", None)
        m.setdefault("settings", {})
        for key in ("camera", "software"):
            if not isinstance(m[key], str):
                raise SessionError(f"{key} must be a string, got {m[key]!r}", mpath)
        if m["target"] is not None:
            m["target"] = validate_target(m["target"], mpath)
        if m["calibration"] is not None and not isinstance(m["calibration"], dict):
            raise SessionError("calibration must be null or an object", mpath)
        if not isinstance(m["settings"], dict):
            raise SessionError("settings must be an object", mpath)
        for key, value in m["settings"].items():
            check_setting(key, value, mpath)
        return m

    def _acquire_lock(self) -> None:
        lock_path = self._path / LOCK_NAME
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise SessionError(
                f"cannot open for writing ({exc.strerror}): the session folder must be writable",
                self._path,
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 64).decode("ascii", "replace").strip()
            finally:
                os.close(fd)
            who = f" (pid {holder})" if holder.isdigit() else ""
            raise SessionError(
                f"is open for writing by another process{who} (btfcap or the application); "
                "let it finish or close it there first",
                self._path,
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode("ascii"))
        self._lock_fd = fd
        self._finalizer = weakref.finalize(self, _release, fd, None)

    def _open_journal(self) -> None:
        self._journal = open(self._path / JOURNAL_NAME, "ab", buffering=0)  # noqa: SIM115
        if self._finalizer is not None:
            self._finalizer.detach()
        self._finalizer = weakref.finalize(self, _release, self._lock_fd, self._journal)

    # ---------------------------------------------------------------- loading

    def _load(self) -> None:
        report = self.reconcile_report
        jpath = self._path / JOURNAL_NAME
        try:
            raw = jpath.read_bytes()
        except FileNotFoundError:
            raw = b""
            report.errors.append(f"{jpath}: journal missing; starting an empty one")
        except OSError as exc:
            raise SessionError(f"cannot read: {exc.strerror}", jpath) from exc

        good_end = len(raw)
        lines = raw.split(b"\n")
        if raw and not raw.endswith(b"\n"):
            tail = lines.pop()
            good_end = len(raw) - len(tail)
            try:
                ev = _loads(tail)
                complete = isinstance(ev, dict)
            except ValueError:
                complete = False
            if complete:
                # The line is whole, only its newline is missing (killed between the two):
                # keep it, and give it its newline before appending more.
                lines.append(tail)
                good_end = len(raw)
            else:
                report.torn_tail = (
                    f"{jpath}: last line ({len(tail)} bytes) is incomplete, "
                    "a crash while it was written; ignored"
                )
        for lineno, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                ev = _loads(line)
                if not isinstance(ev, dict):
                    raise SessionError("journal line is not a JSON object")
                self._apply(ev)
            except RecursionError:
                report.errors.append(f"{jpath}: line {lineno}: nested too deeply; skipped")
            except (ValueError, SessionError) as exc:
                msg = exc.args[0] if isinstance(exc, SessionError) else f"not valid JSON ({exc})"
                report.errors.append(f"{jpath}: line {lineno}: {msg}; skipped")

        shots_dir = self.shots_dir
        if not shots_dir.is_dir():
            if self._readonly:
                report.errors.append(f"{shots_dir}: folder missing")
            else:
                shots_dir.mkdir()
        for sub in ("calibration", "derived", "export"):
            if not self._readonly:
                (self._path / sub).mkdir(exist_ok=True)

        if not self._readonly:
            for stale in self._path.glob(f"{TEMP_PREFIX}{MANIFEST_NAME}.*"):
                stale.unlink(missing_ok=True)
            self._open_journal()
            if good_end != len(raw):
                # Cut the torn tail (that event was never acknowledged) so the next line starts
                # clean; its bytes are kept aside in journal.jsonl.torn for the curious.
                with open(self._path / (JOURNAL_NAME + ".torn"), "ab") as aside:
                    aside.write(raw[good_end:] + b"\n")
                    aside.flush()
                    os.fsync(aside.fileno())
                os.truncate(jpath, good_end)
                os.fsync(self._journal.fileno())  # type: ignore[union-attr]
            elif raw and not raw.endswith(b"\n"):
                self._write_raw(b"\n")
        self._reconcile_files()
        if not self._readonly:
            # The snapshot may lag the journal after a crash between the two: catch it up.
            try:
                on_disk = _loads((self._path / MANIFEST_NAME).read_bytes())
            except (OSError, ValueError):
                on_disk = None
            if on_disk != self._manifest:
                self._write_manifest()

    def _apply(self, ev: dict[str, Any]) -> None:
        """Replay one journal event into the in-memory state (raises SessionError if bad)."""
        kind = ev.get("event")
        if kind not in EVENTS:
            raise SessionError(f"unknown event {kind!r}")
        if kind == "shot_stored":
            self._apply_shot_stored(ev)
            return
        if kind in ("shot_flagged", "shot_rejected", "shot_restored", "shot_adopted"):
            sid = ev.get("id")
            if not isinstance(sid, str):
                raise SessionError(f"{kind}: id must be a string, got {sid!r}")
            table = self._shots if sid in self._shots else self._missing
            shot = table.get(sid)
            if shot is None:
                raise SessionError(f"{kind}: no shot with id {sid!r}")
            if kind == "shot_flagged":
                flag, reason = ev.get("flag"), ev.get("reason", "")
                if not isinstance(flag, str) or not flag or not isinstance(reason, str):
                    raise SessionError(f"{kind}: flag and reason must be strings")
                table[sid] = replace(shot, flags={**shot.flags, flag: reason})
            elif kind == "shot_rejected":
                reason = ev.get("reason", "")
                if not isinstance(reason, str):
                    raise SessionError(f"{kind}: reason must be a string")
                table[sid] = replace(shot, rejected=True, reject_reason=reason)
            elif kind == "shot_restored":
                table[sid] = replace(shot, rejected=False, reject_reason=None)
            else:
                src = ev.get("source_id")
                meta = ev.get("meta") or {}
                camera_time = ev.get("camera_time")
                if not isinstance(src, str):
                    raise SessionError(f"{kind}: source_id must be a string")
                if not isinstance(meta, dict):
                    raise SessionError(f"{kind}: meta must be an object")
                if camera_time is not None and not (
                    isinstance(camera_time, str) or _is_number(camera_time)
                ):
                    raise SessionError(f"{kind}: camera_time must be a string, a number or null")
                table[sid] = replace(
                    shot,
                    source_id=src,
                    meta={**shot.meta, **copy.deepcopy(meta)},
                    camera_time=camera_time if camera_time is not None else shot.camera_time,
                )
                self._by_source[src] = sid
            return
        if kind == "marks_edited":
            self._manifest["target"] = validate_target(ev.get("target"))
        elif kind == "calibration_set":
            cal = ev.get("calibration")
            if cal is not None and not isinstance(cal, dict):
                raise SessionError("calibration_set: calibration must be null or an object")
            self._manifest["calibration"] = copy.deepcopy(cal)
        elif kind == "setting_set":
            key = ev.get("key")
            if not isinstance(key, str) or not key or "value" not in ev:
                raise SessionError("setting_set: needs a string key and a value")
            check_setting(key, ev["value"])
            self._manifest["settings"][key] = copy.deepcopy(ev["value"])
        elif kind == "calibration_photo_stored":
            fname = _check_name(ev.get("filename"), "calibration_photo_stored: filename")
            if fname not in self._calibration_photos:
                self._calibration_photos.append(fname)

    def _apply_shot_stored(self, ev: dict[str, Any]) -> None:
        index = ev.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            raise SessionError(f"shot_stored: index must be an integer >= 0, got {index!r}")
        sid = ev.get("id")
        if sid != f"{index:06d}":
            raise SessionError(f"shot_stored: id {sid!r} does not match index {index}")
        assert isinstance(sid, str)
        if sid in self._shots or sid in self._missing:
            raise SessionError(f"shot_stored: id {sid} is stored twice")
        filename = _check_name(ev.get("filename"), "shot_stored: filename")
        name = ev.get("name", filename)
        if not isinstance(name, str):
            raise SessionError("shot_stored: name must be a string")
        camera_time = ev.get("camera_time")
        if camera_time is not None and not (
            isinstance(camera_time, str) or _is_number(camera_time)
        ):
            raise SessionError("shot_stored: camera_time must be a string, a number or null")
        stored_at = ev.get("stored_at", ev.get("t", ""))
        meta = ev.get("meta") or {}
        source_id = ev.get("source_id")
        sha = ev.get("sha256")
        size = ev.get("size")
        recovered = ev.get("recovered", False)
        if not isinstance(stored_at, str):
            raise SessionError("shot_stored: stored_at must be a string")
        if not isinstance(meta, dict):
            raise SessionError("shot_stored: meta must be an object")
        if source_id is not None and not isinstance(source_id, str):
            raise SessionError("shot_stored: source_id must be a string or null")
        if sha is not None and not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
            raise SessionError("shot_stored: sha256 must be 64 hex digits")
        if size is not None and not (isinstance(size, int) and not isinstance(size, bool)):
            raise SessionError("shot_stored: size must be an integer")
        if not isinstance(recovered, bool):
            raise SessionError("shot_stored: recovered must be true or false")
        if filename in self._filenames:
            raise SessionError(f"shot_stored: file {filename!r} is journalled twice")
        shot = Shot(
            id=sid,
            index=index,
            filename=filename,
            path=self.shots_dir / filename,
            name=name,
            camera_time=camera_time,
            stored_at=stored_at,
            meta=copy.deepcopy(meta),
            flags={"recovered": "file found in shots/ without a journal line"} if recovered else {},
            recovered=recovered,
            source_id=source_id,
            sha256=sha,
            size=size,
        )
        self._shots[sid] = shot
        self._filenames.add(filename)
        if source_id is not None:
            self._by_source.setdefault(source_id, sid)
        self._next_index = max(self._next_index, index + 1)

    def _reconcile_files(self) -> None:
        report = self.reconcile_report
        try:
            entries = sorted(os.scandir(self.shots_dir), key=lambda e: e.name)
        except OSError:
            entries = []
        on_disk: dict[str, os.DirEntry[str]] = {}
        for e in entries:
            if e.name.startswith(TEMP_PREFIX):
                # An unfinished copy: never renamed, never acknowledged.
                if not self._readonly:
                    try:
                        os.unlink(e.path)
                        report.removed_temp.append(e.name)
                    except OSError:
                        pass
                continue
            if e.name.startswith("."):
                continue
            if not e.is_file(follow_symlinks=False):
                report.unexpected.append(e.path)
                continue
            on_disk[e.name] = e
        # Journalled shots whose file is gone.
        for sid, shot in list(self._shots.items()):
            entry = on_disk.pop(shot.filename, None)
            if entry is None:
                del self._shots[sid]
                self._missing[sid] = shot
                report.missing.append(shot)
            elif shot.size is not None and entry.stat().st_size != shot.size:
                report.size_mismatch.append(sid)
                self._shots[sid] = replace(
                    shot,
                    flags={
                        **shot.flags,
                        "size_mismatch": f"file is {entry.stat().st_size} bytes, "
                        f"{shot.size} were stored",
                        CHANGED_FLAG: "the file's size differs from the one stored; re-read",
                    },
                )
        for i, fname in enumerate(self._calibration_photos):
            if not (self.calibration_dir / fname).is_file():
                report.errors.append(f"{self.calibration_dir / fname}: calibration photo missing")
                self._calibration_photos[i] = ""
        self._calibration_photos = [f for f in self._calibration_photos if f]
        # Files with no journal line: recovered.
        used = set(self._shots) | set(self._missing)
        for fname, entry in on_disk.items():
            m = _SHOT_FILE.match(fname)
            index = int(m.group(1)) if m else None
            if index is None or f"{index:06d}" in used:
                index = self._next_index
            name = m.group(2) if m else fname
            sha, size = _hash_file(Path(entry.path))
            sid = f"{index:06d}"
            ev: dict[str, Any] = {
                "event": "shot_stored",
                "id": f"{index:06d}",
                "index": index,
                "filename": fname,
                "name": name,
                "camera_time": None,
                "stored_at": _now(),
                "meta": {},
                "source_id": None,
                "sha256": sha,
                "size": size,
                "recovered": True,
            }
            self._apply_shot_stored(ev)
            used.add(sid)
            if not self._readonly:
                self._append(ev)
            report.recovered.append(self._shots[sid])

    # ---------------------------------------------------------------- writing primitives

    def _check_writable(self) -> None:
        if self._closed:
            raise SessionError("session is closed", self._path)
        if self._readonly:
            raise SessionError("session is open read-only", self._path)

    def _write_raw(self, data: bytes) -> None:
        assert self._journal is not None
        view = memoryview(data)
        while view:
            n = self._journal.write(view)
            if n is None:  # pragma: no cover - raw files never return None when blocking
                continue
            view = view[n:]
        os.fsync(self._journal.fileno())

    def _append(self, ev: dict[str, Any]) -> None:
        """Append one event as one line and fsync it (the event is durable on return)."""
        ev = {**ev, "t": ev.get("t", _now())}
        line = _dumps(ev, where=f"journal event {ev.get('event')}", path=self._path) + "\n"
        self._write_raw(line.encode("utf-8"))

    def _write_manifest(self) -> None:
        data = json.dumps(self._manifest, indent=2, allow_nan=False, ensure_ascii=False)
        with DurableFile(self._path / MANIFEST_NAME) as f:
            f.write((data + "\n").encode("utf-8"))

    # ---------------------------------------------------------------- properties

    @property
    def path(self) -> Path:
        """The session folder (absolute)."""
        return self._path

    @property
    def id(self) -> str:
        """The session's unique id (hex)."""
        return str(self._manifest["id"])

    @property
    def readonly(self) -> bool:
        return self._readonly

    @property
    def manifest(self) -> Mapping[str, Any]:
        """A read-only view of the manifest (lists become tuples)."""
        with self._state_lock:
            return _read_only_view(copy.deepcopy(self._manifest))

    @property
    def shots_dir(self) -> Path:
        return self._path / "shots"

    @property
    def calibration_dir(self) -> Path:
        return self._path / "calibration"

    @property
    def derived_dir(self) -> Path:
        return self._path / "derived"

    @property
    def export_dir(self) -> Path:
        return self._path / "export"

    @property
    def shots(self) -> list[Shot]:
        """Every shot whose file is present, in index order (rejected ones included)."""
        with self._state_lock:
            return [_public(s) for s in sorted(self._shots.values(), key=lambda s: s.index)]

    @property
    def missing_shots(self) -> list[Shot]:
        """Journalled shots whose file was not found when the session was opened."""
        with self._state_lock:
            return [_public(s) for s in sorted(self._missing.values(), key=lambda s: s.index)]

    def resolve_path(self, relative: str | Path) -> Path:
        """The absolute path of a session-relative path kept in the manifest (e.g. a setting).

        Raises
        ------
        SessionError
            If ``relative`` is absolute, empty, or leads outside the session folder (``..``,
            a symbolic link pointing out).
        """
        rel = str(relative)
        if not rel or "\x00" in rel:
            raise SessionError(f"bad session-relative path {rel!r}", self._path)
        if os.path.isabs(rel) or rel.startswith("\\"):
            raise SessionError(
                f"path {rel!r} is absolute; expected one inside the session", self._path
            )
        full = (self._path / rel).resolve()
        if not full.is_relative_to(self._path.resolve()):
            raise SessionError(f"path {rel!r} escapes the session folder", self._path)
        return full

    def shot(self, shot_id: str) -> Shot:
        """The shot with id ``shot_id``; SessionError if there is none."""
        with self._state_lock:
            try:
                return _public(self._shots[shot_id])
            except KeyError:
                raise SessionError(f"no shot with id {shot_id!r}", self._path) from None

    @property
    def target(self) -> dict[str, Any] | None:
        """A copy of the target (boards, spheres, gray cards and their marks), or None."""
        with self._state_lock:
            return copy.deepcopy(self._manifest["target"])

    @property
    def calibration(self) -> dict[str, Any] | None:
        """A copy of the camera calibration result, or None before calibration."""
        with self._state_lock:
            return copy.deepcopy(self._manifest["calibration"])

    @property
    def settings(self) -> dict[str, Any]:
        """A copy of the settings."""
        with self._state_lock:
            return copy.deepcopy(self._manifest["settings"])

    @property
    def calibration_photos(self) -> list[Path]:
        """Checkerboard photos in ``calibration/``, in the order they were stored."""
        with self._state_lock:
            names = list(self._calibration_photos)
        known = set(names)
        try:
            extra = sorted(
                p.name
                for p in self.calibration_dir.iterdir()
                if p.is_file() and not p.name.startswith(".") and p.name not in known
            )
        except OSError:
            extra = []
        return [self.calibration_dir / n for n in names + extra]

    # ---------------------------------------------------------------- mutations

    def add_shot(
        self,
        data: bytes | Path,
        name: str,
        *,
        camera_time: str | float | None = None,
        meta: dict[str, Any] | None = None,
        source_id: str | None = None,
    ) -> Shot:
        """Store a photo in ``shots/`` and journal it; return once both are durable.

        Parameters
        ----------
        data : bytes or Path
            The file's bytes, or a file to copy (byte for byte).
        name : str
            The name the camera gave it (a plain file name: no path separators).
        camera_time : str or float, optional
            The camera's time stamp.
        meta : dict, optional
            Free JSON metadata kept with the shot.
        source_id : str, optional
            Identity of the delivery on the camera side (path on the card, PTP handle ...).
            If a shot with this ``source_id`` is already stored, that shot is returned and
            nothing is written.  A recovered shot (no source id) whose bytes are identical is
            adopted the same way.

        Returns
        -------
        Shot
            The stored (or already stored) shot.

        Raises
        ------
        SessionError
            Bad name, metadata that is not JSON, a read-only or closed session.
        OSError
            The disk failed; nothing is acknowledged then.
        """
        self._check_writable()
        _check_name(name, "shot name", self._path)
        if meta is None:
            meta = {}
        if not isinstance(meta, dict):
            raise SessionError(f"meta must be a dict, got {type(meta).__name__}", self._path)
        _dumps(meta, where="shot meta", path=self._path)
        if camera_time is not None and not (
            isinstance(camera_time, str) or _is_number(camera_time)
        ):
            raise SessionError(f"camera_time must be a string or a number: {camera_time!r}")
        if source_id is not None and not isinstance(source_id, str):
            raise SessionError(f"source_id must be a string, got {source_id!r}", self._path)
        if not isinstance(data, bytes | bytearray | memoryview):
            data = Path(data)
            if not data.is_file():
                raise SessionError("shot file not found", data)
        with self._write_lock:
            self._check_writable()
            if source_id is not None:
                with self._state_lock:
                    existing = self._by_source.get(source_id)
                    if existing is not None:
                        return _public(self._shots.get(existing) or self._missing[existing])
                adopted = self._adopt_recovered(data, source_id, meta, camera_time)
                if adopted is not None:
                    return adopted
            with self._state_lock:
                index = self._next_index
                self._next_index += 1
            sid = f"{index:06d}"
            filename = f"{sid}_{name}"
            dest = self.shots_dir / filename
            sha, size = _store_file(data, dest)
            ev = {
                "event": "shot_stored",
                "id": f"{index:06d}",
                "index": index,
                "filename": filename,
                "name": name,
                "camera_time": camera_time,
                "stored_at": _now(),
                "meta": meta,
                "source_id": source_id,
                "sha256": sha,
                "size": size,
                "recovered": False,
            }
            self._append(ev)
            with self._state_lock:
                self._apply_shot_stored(ev)
                return _public(self._shots[sid])

    def _adopt_recovered(
        self,
        data: bytes | Path,
        source_id: str,
        meta: dict[str, Any],
        camera_time: str | float | None,
    ) -> Shot | None:
        with self._state_lock:
            candidates = [s for s in self._shots.values() if s.recovered and s.source_id is None]
        if not candidates:
            return None
        if isinstance(data, Path):
            sha, _ = _hash_file(data)
        else:
            sha = hashlib.sha256(bytes(data)).hexdigest()
        for shot in candidates:
            if shot.sha256 == sha:
                ev = {
                    "event": "shot_adopted",
                    "id": shot.id,
                    "source_id": source_id,
                    "camera_time": camera_time,
                    "meta": meta,
                }
                self._append(ev)
                with self._state_lock:
                    self._apply(ev)
                    return _public(self._shots[shot.id])
        return None

    def _shot_event(self, ev: dict[str, Any]) -> None:
        self._check_writable()
        with self._write_lock:
            with self._state_lock:
                if ev["id"] not in self._shots and ev["id"] not in self._missing:
                    raise SessionError(f"no shot with id {ev['id']!r}", self._path)
            self._append(ev)
            with self._state_lock:
                self._apply(ev)

    def flag_shot(self, shot_id: str, flag: str, reason: str) -> None:
        """Set flag ``flag`` (a short name such as ``"misfire"``) on a shot, with a reason."""
        if not isinstance(flag, str) or not flag or not isinstance(reason, str):
            raise SessionError(f"flag and reason must be strings: {flag!r}, {reason!r}")
        self._shot_event({"event": "shot_flagged", "id": shot_id, "flag": flag, "reason": reason})

    def reject_shot(self, shot_id: str, reason: str) -> None:
        """Mark a shot rejected (it stays on disk and in the journal; processing skips it)."""
        if not isinstance(reason, str):
            raise SessionError(f"reason must be a string: {reason!r}")
        self._shot_event({"event": "shot_rejected", "id": shot_id, "reason": reason})

    def restore_shot(self, shot_id: str) -> None:
        """Undo :meth:`reject_shot`."""
        self._shot_event({"event": "shot_restored", "id": shot_id})

    def _manifest_event(self, ev: dict[str, Any]) -> None:
        self._check_writable()
        with self._write_lock:
            self._append(ev)
            with self._state_lock:
                self._apply(ev)
                self._write_manifest()

    def set_target(self, target: dict[str, Any]) -> None:
        """Replace the target (boards, spheres, gray cards, clicked marks); journalled."""
        target = validate_target(target)
        self._manifest_event({"event": "marks_edited", "target": target})

    def set_calibration(self, result: dict[str, Any] | None) -> None:
        """Store the camera calibration result (a JSON object); journalled."""
        if result is not None and not isinstance(result, dict):
            raise SessionError(f"calibration must be a dict, got {type(result).__name__}")
        _dumps(result, where="calibration", path=self._path)
        self._manifest_event({"event": "calibration_set", "calibration": result})

    def set_setting(self, key: str, value: Any) -> None:
        """Set one setting (``value`` is plain JSON data); journalled."""
        if not isinstance(key, str) or not key:
            raise SessionError(f"setting key must be a non-empty string, got {key!r}")
        _dumps(value, where=f"setting {key!r}", path=self._path)
        check_setting(key, value, self._path)
        self._manifest_event({"event": "setting_set", "key": key, "value": value})

    def add_calibration_photo(self, data: bytes | Path, name: str) -> Path:
        """Store a checkerboard photo in ``calibration/`` (durably) and journal it.

        A name already used gets a numeric prefix (``1_name``) rather than overwriting.
        """
        self._check_writable()
        _check_name(name, "calibration photo name", self._path)
        if not isinstance(data, bytes | bytearray | memoryview):
            data = Path(data)
            if not data.is_file():
                raise SessionError("calibration photo not found", data)
        with self._write_lock:
            self._check_writable()
            self.calibration_dir.mkdir(exist_ok=True)
            fname, k = name, 0
            while (self.calibration_dir / fname).exists():
                k += 1
                fname = f"{k}_{name}"
            sha, size = _store_file(data, self.calibration_dir / fname)
            ev = {
                "event": "calibration_photo_stored",
                "filename": fname,
                "name": name,
                "sha256": sha,
                "size": size,
            }
            self._append(ev)
            with self._state_lock:
                self._apply(ev)
        return self.calibration_dir / fname

    def add_flat_field_photo(self, data: bytes | Path, name: str) -> Path:
        """Store a flat-field photo (a uniform gray card filling the frame, for the lens's
        vignetting) in ``calibration/flatfield/`` durably, and make it the session's
        (setting ``flat_field_photo``, journalled). A name already used gets a numeric prefix.
        """
        self._check_writable()
        _check_name(name, "flat-field photo name", self._path)
        if not isinstance(data, bytes | bytearray | memoryview):
            data = Path(data)
            if not data.is_file():
                raise SessionError("flat-field photo not found", data)
        with self._write_lock:
            self._check_writable()
            folder = self.calibration_dir / FLAT_FIELD_DIR
            folder.mkdir(parents=True, exist_ok=True)
            fname, k = name, 0
            while (folder / fname).exists():
                k += 1
                fname = f"{k}_{name}"
            _store_file(data, folder / fname)
        self.set_setting("flat_field_photo", f"calibration/{FLAT_FIELD_DIR}/{fname}")
        return folder / fname

    def check_files(self) -> dict[str, str]:
        """Re-hash every shot file against the sha256 journalled when it was stored.

        A shot whose bytes differ gets the flag ``"changed_on_disk"`` (in memory; the caller
        journals it through :meth:`flag_shot` when the session is writable) and its id is added
        to :attr:`reconcile_report` ``.changed``: it is never silently trusted.

        Returns
        -------
        dict[str, str]
            Shot id -> the hex sha256 of the file as it is now (for every readable shot), so a
            cache keyed on the photo's bytes is keyed on what will really be read.
        """
        current: dict[str, str] = {}
        for shot in self.shots:
            try:
                sha, _ = _hash_file(shot.path)
            except OSError:
                continue
            current[shot.id] = sha
            if shot.sha256 is not None and sha != shot.sha256:
                with self._state_lock:
                    held = self._shots.get(shot.id)
                    if held is not None:
                        reason = "the file's bytes differ from those stored (sha256); re-read"
                        self._shots[shot.id] = replace(
                            held, flags={**held.flags, CHANGED_FLAG: reason}
                        )
                    if shot.id not in self.reconcile_report.changed:
                        self.reconcile_report.changed.append(shot.id)
        return current

    def verify(self) -> list[str]:
        """Re-hash every shot file; return the ids whose bytes differ from those stored."""
        bad = []
        for shot in self.shots:
            if shot.sha256 is None:
                continue
            try:
                sha, _ = _hash_file(shot.path)
            except OSError:
                bad.append(shot.id)
                continue
            if sha != shot.sha256:
                bad.append(shot.id)
        return bad

    # ---------------------------------------------------------------- closing

    def close(self) -> None:
        """Release the write lock and close the journal; further writes raise SessionError."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
            if self._finalizer is not None:
                self._finalizer()
            self._journal = None
            self._lock_fd = None

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        mode = "read-only" if self._readonly else "writable"
        return f"Session({str(self._path)!r}, {len(self._shots)} shots, {mode})"


def _public(shot: Shot) -> Shot:
    """A copy whose dicts the caller may change without touching the session's state."""
    return replace(shot, meta=copy.deepcopy(shot.meta), flags=dict(shot.flags))


def _release(lock_fd: int | None, journal: BinaryIO | None) -> None:
    if journal is not None:
        try:
            journal.close()
        except OSError:
            pass
    if lock_fd is not None:
        try:
            os.close(lock_fd)  # closing the descriptor drops the flock
        except OSError:
            pass
