"""The session folder: the hand-off between capture, processing and export.

A session is a folder (docs/design.md, "Session folder")::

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
* A malformed ``session.json`` (not JSON, wrong types, unknown ``schema_version``, an ``id``
  that is not one plain file-name component) raises
  :class:`~processing.core.errors.SessionError` naming the file; nothing in the folder is touched.
* ``session.json``, ``journal.jsonl`` and ``.lock`` are the session's own regular files, never
  read or written through a symbolic link: one that is a link (or a folder, a FIFO ...) raises
  :class:`~processing.core.errors.SessionError` naming it when the session is opened, before
  anything is written.

The journal's events and their replay are :mod:`processing.store.journal`'s, the reconciliation
with the files :mod:`processing.store.reconcile`'s; this module holds the folder, its lock and
its durable writes.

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
import fcntl
import hashlib
import json
import os
import threading
import types
import uuid
import weakref
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, BinaryIO

from processing.core.errors import SessionError
from processing.core.version import __version__
from processing.store.durable import TEMP_PREFIX, DurableFile, copy_durably, fsync_dir
from processing.store.journal import (
    EVENTS,
    JOURNAL_NAME,
    JournalState,
    Shot,
    cut_torn_tail,
    open_session_file,
    read_journal,
)
from processing.store.plain_json import (
    check_file_name,
    check_session_id,
    dumps_plain,
    is_number,
    loads_strict,
    now_iso,
)
from processing.store.reconcile import CHANGED_FLAG, ReconcileReport, hash_file, reconcile_files
from processing.store.records import check_setting, validate_calibration, validate_target

__all__ = [
    "CHANGED_FLAG",
    "EVENTS",
    "FLAT_FIELD_DIR",
    "JOURNAL_NAME",
    "LOCK_NAME",
    "MANIFEST_NAME",
    "SCHEMA_VERSION",
    "ReconcileReport",
    "Session",
    "Shot",
    "validate_target",
]

SCHEMA_VERSION = 1
MANIFEST_NAME = "session.json"
LOCK_NAME = ".lock"
FLAT_FIELD_DIR = "flatfield"  # calibration/flatfield/: the lens's flat-field photos


# --------------------------------------------------------------------------------------------
# Small helpers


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
        # the journal's shots, calibration photos and manifest, as replayed (shares manifest)
        self._state = JournalState(manifest, path / "shots")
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
            Camera URI or description (docs/design.md, "Camera URIs").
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
        dumps_plain(settings, where="settings", path=path)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "id": uuid.uuid4().hex,
            "created": now_iso(),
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
            what = "a file, not a folder" if path.exists() else "no such folder"
            raise SessionError(f"is not a session folder ({what})", path)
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
            with os.fdopen(open_session_file(mpath, os.O_RDONLY), "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            raise SessionError("no session.json: not a session folder", mpath) from None
        except OSError as exc:
            raise SessionError(f"cannot read: {exc.strerror}", mpath) from exc
        try:
            m = loads_strict(raw)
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
        check_session_id(m.get("id"), mpath)
        if not isinstance(m.get("created"), str) or not m["created"]:
            raise SessionError(
                f"created must be a non-empty string, got {m.get('created')!r}", mpath
            )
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
        m["calibration"] = validate_calibration(m["calibration"], mpath)
        if not isinstance(m["settings"], dict):
            raise SessionError("settings must be an object", mpath)
        for key, value in m["settings"].items():
            check_setting(key, value, mpath)
        return m

    def _acquire_lock(self) -> None:
        lock_path = self._path / LOCK_NAME
        try:
            fd = open_session_file(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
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
        jpath = self._path / JOURNAL_NAME
        try:
            fd = open_session_file(jpath, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        except OSError as exc:
            raise SessionError(f"cannot open for writing ({exc.strerror})", jpath) from None
        self._journal = os.fdopen(fd, "ab", buffering=0)
        if self._finalizer is not None:
            self._finalizer.detach()
        self._finalizer = weakref.finalize(self, _release, self._lock_fd, self._journal)

    # ---------------------------------------------------------------- loading

    def _load(self) -> None:
        report = self.reconcile_report
        jpath = self._path / JOURNAL_NAME
        text = read_journal(jpath)
        report.errors.extend(text.errors)
        report.torn_tail = text.torn_tail
        report.errors.extend(self._state.replay(text.lines, jpath))
        raw, good_end = text.raw, text.good_end

        shots_dir = self.shots_dir
        for sub in ("shots", "calibration", "derived", "export"):
            folder = self._path / sub
            if folder.exists() and not folder.is_dir():
                raise SessionError(f"is a file where the session keeps its {sub} folder", folder)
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
                cut_torn_tail(jpath, text, self._journal)  # type: ignore[arg-type]
            elif raw and not raw.endswith(b"\n"):
                self._write_raw(b"\n")
        reconcile_files(
            self._state,
            calibration_dir=self.calibration_dir,
            readonly=self._readonly,
            report=report,
            append=self._append,
        )
        if not self._readonly:
            # The snapshot may lag the journal after a crash between the two: catch it up.
            try:
                on_disk = loads_strict((self._path / MANIFEST_NAME).read_bytes())
            except (OSError, ValueError):
                on_disk = None
            if on_disk != self._manifest:
                self._write_manifest()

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
        ev = {**ev, "t": ev.get("t", now_iso())}
        line = dumps_plain(ev, where=f"journal event {ev.get('event')}", path=self._path) + "\n"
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
            return [_public(s) for s in sorted(self._state.shots.values(), key=lambda s: s.index)]

    @property
    def missing_shots(self) -> list[Shot]:
        """Journalled shots whose file was not found when the session was opened."""
        with self._state_lock:
            return [_public(s) for s in sorted(self._state.missing.values(), key=lambda s: s.index)]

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
                return _public(self._state.shots[shot_id])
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
            names = list(self._state.calibration_photos)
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
        check_file_name(name, "shot name", self._path)
        if meta is None:
            meta = {}
        if not isinstance(meta, dict):
            raise SessionError(f"meta must be a dict, got {type(meta).__name__}", self._path)
        dumps_plain(meta, where="shot meta", path=self._path)
        if camera_time is not None and not (isinstance(camera_time, str) or is_number(camera_time)):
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
                    existing = self._state.by_source.get(source_id)
                    if existing is not None:
                        held = self._state.shots.get(existing) or self._state.missing[existing]
                        return _public(held)
                adopted = self._adopt_recovered(data, source_id, meta, camera_time)
                if adopted is not None:
                    return adopted
            with self._state_lock:
                index = self._state.next_index
                self._state.next_index += 1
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
                "stored_at": now_iso(),
                "meta": meta,
                "source_id": source_id,
                "sha256": sha,
                "size": size,
                "recovered": False,
            }
            self._append(ev)
            with self._state_lock:
                self._state.apply_shot_stored(ev)
                return _public(self._state.shots[sid])

    def _adopt_recovered(
        self,
        data: bytes | Path,
        source_id: str,
        meta: dict[str, Any],
        camera_time: str | float | None,
    ) -> Shot | None:
        with self._state_lock:
            candidates = [
                s for s in self._state.shots.values() if s.recovered and s.source_id is None
            ]
        if not candidates:
            return None
        if isinstance(data, Path):
            sha, _ = hash_file(data)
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
                    self._state.apply(ev)
                    return _public(self._state.shots[shot.id])
        return None

    def _shot_event(self, ev: dict[str, Any]) -> None:
        self._check_writable()
        with self._write_lock:
            with self._state_lock:
                if ev["id"] not in self._state.shots and ev["id"] not in self._state.missing:
                    raise SessionError(f"no shot with id {ev['id']!r}", self._path)
            self._append(ev)
            with self._state_lock:
                self._state.apply(ev)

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
                self._state.apply(ev)
                self._write_manifest()

    def set_target(self, target: dict[str, Any]) -> None:
        """Replace the target (boards, spheres, gray cards, clicked marks); journalled."""
        target = validate_target(target)
        self._manifest_event({"event": "marks_edited", "target": target})

    def set_calibration(self, result: dict[str, Any] | None) -> None:
        """Store the camera calibration result (a JSON object); journalled."""
        result = validate_calibration(result, self._path)  # an object of plain, sound values
        self._manifest_event({"event": "calibration_set", "calibration": result})

    def set_setting(self, key: str, value: Any) -> None:
        """Set one setting (``value`` is plain JSON data); journalled."""
        if not isinstance(key, str) or not key:
            raise SessionError(f"setting key must be a non-empty string, got {key!r}")
        dumps_plain(value, where=f"setting {key!r}", path=self._path)
        check_setting(key, value, self._path)
        self._manifest_event({"event": "setting_set", "key": key, "value": value})

    def add_calibration_photo(self, data: bytes | Path, name: str) -> Path:
        """Store a checkerboard photo in ``calibration/`` (durably) and journal it.

        A name already used gets a numeric prefix (``1_name``) rather than overwriting.
        """
        self._check_writable()
        check_file_name(name, "calibration photo name", self._path)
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
                self._state.apply(ev)
        return self.calibration_dir / fname

    def add_flat_field_photo(self, data: bytes | Path, name: str) -> Path:
        """Store a flat-field photo (a uniform gray card filling the frame, for the lens's
        vignetting) in ``calibration/flatfield/`` durably, and make it the session's
        (setting ``flat_field_photo``, journalled). A name already used gets a numeric prefix.
        """
        self._check_writable()
        check_file_name(name, "flat-field photo name", self._path)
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
                sha, _ = hash_file(shot.path)
            except OSError:
                continue
            current[shot.id] = sha
            if shot.sha256 is not None and sha != shot.sha256:
                with self._state_lock:
                    held = self._state.shots.get(shot.id)
                    if held is not None:
                        reason = "the file's bytes differ from those stored (sha256); re-read"
                        self._state.shots[shot.id] = replace(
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
                sha, _ = hash_file(shot.path)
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
        return f"Session({str(self._path)!r}, {len(self._state.shots)} shots, {mode})"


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
