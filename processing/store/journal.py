"""The session's journal: its events, reading its lines, and replaying them into the state.

``journal.jsonl`` is an append-only log, one JSON object a line, fsync'd per line
(:mod:`processing.store.session` writes it). Opening a session reads it
(:func:`read_journal`: a torn last line, a crash while it was written, is set apart) and replays
every line into a :class:`JournalState` (the shots, their flags, the calibration photos and the
manifest's target, calibration and settings); a malformed line is skipped with a message naming
its line number, and the rest stays usable.

Journal events (field ``"event"``): ``shot_stored``, ``shot_flagged``, ``shot_rejected``,
``shot_restored``, ``shot_adopted`` (a redelivered file matched a recovered shot by content: the
delivery's ``source_id``, ``camera_time`` and ``meta``, lost in the crash, are recorded),
``marks_edited``, ``calibration_set``, ``setting_set``, ``calibration_photo_stored``. Every line
also has ``"t"`` (UTC ISO time of the event).
"""

from __future__ import annotations

import copy
import errno
import os
import re
import stat
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO

from processing.core.errors import SessionError
from processing.store.plain_json import check_file_name, is_number, loads_strict
from processing.store.records import check_setting, validate_calibration, validate_target

JOURNAL_NAME = "journal.jsonl"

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


# --------------------------------------------------------------------------------------------
# Opening the session's own files


def open_session_file(path: Path, flags: int, mode: int = 0o666) -> int:
    """``os.open`` one of the session's own files (its journal, manifest or lock), never
    through a symbolic link; the descriptor of a regular file.

    Parameters
    ----------
    path : Path
        The file.
    flags : int
        ``os.O_*`` flags (``O_NOFOLLOW`` is added).
    mode : int
        Permission bits of a file ``O_CREAT`` makes, less the umask.

    Raises
    ------
    SessionError
        Naming ``path`` when it is a symbolic link or not a regular file (a folder, a FIFO, a
        device): nothing is read from or written to what stands in the session file's place.
    OSError
        Any other failure to open it (``FileNotFoundError`` without ``O_CREAT`` ...).
    """
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise SessionError(
                "is a symbolic link; a session's own files are never read or written through "
                "a link (put the file itself in its place)",
                path,
            ) from None
        if exc.errno in (errno.EISDIR, errno.ENXIO):
            raise SessionError("is not a regular file", path) from None
        raise
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise SessionError("is not a regular file", path)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


# --------------------------------------------------------------------------------------------
# Reading the lines


@dataclass
class JournalText:
    """A journal as read from disk, before replay.

    Attributes
    ----------
    raw : bytes
        The file's bytes.
    lines : list of bytes
        Its whole lines (a last line that is whole but lacks its newline included).
    good_end : int
        Where the whole lines end in ``raw``; a torn tail follows when it is not ``len(raw)``.
    torn_tail : str or None
        What was torn off the end, if anything (a message naming the file).
    errors : list of str
        What was wrong with the file as a whole (it was missing).
    """

    raw: bytes
    lines: list[bytes]
    good_end: int
    torn_tail: str | None = None
    errors: list[str] = field(default_factory=list)


def read_journal(jpath: Path) -> JournalText:
    """Read a journal's lines, setting a torn last line apart.

    Raises
    ------
    SessionError
        The file exists but cannot be read, or is a symbolic link or not a regular file.
    """
    errors = []
    try:
        with os.fdopen(open_session_file(jpath, os.O_RDONLY), "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raw = b""
        errors.append(f"{jpath}: journal missing; starting an empty one")
    except OSError as exc:
        raise SessionError(f"cannot read: {exc.strerror}", jpath) from exc

    good_end = len(raw)
    torn_tail = None
    lines = raw.split(b"\n")
    if raw and not raw.endswith(b"\n"):
        tail = lines.pop()
        good_end = len(raw) - len(tail)
        try:
            ev = loads_strict(tail)
            complete = isinstance(ev, dict)
        except ValueError:
            complete = False
        if complete:
            # The line is whole, only its newline is missing (killed between the two):
            # keep it, and give it its newline before appending more.
            lines.append(tail)
            good_end = len(raw)
        else:
            torn_tail = (
                f"{jpath}: last line ({len(tail)} bytes) is incomplete, "
                "a crash while it was written; ignored"
            )
    return JournalText(raw, lines, good_end, torn_tail, errors)


def cut_torn_tail(jpath: Path, text: JournalText, journal: BinaryIO) -> None:
    """Cut a torn tail off the journal (that event was never acknowledged) so the next line
    starts clean; its bytes are kept aside in ``journal.jsonl.torn`` for the curious."""
    aside_path = jpath.with_name(JOURNAL_NAME + ".torn")
    aside_fd = open_session_file(aside_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    with os.fdopen(aside_fd, "ab") as aside:
        aside.write(text.raw[text.good_end :] + b"\n")
        aside.flush()
        os.fsync(aside.fileno())
    os.ftruncate(journal.fileno(), text.good_end)
    os.fsync(journal.fileno())


# --------------------------------------------------------------------------------------------
# Replaying them


@dataclass
class JournalState:
    """What the journal's events say: the shots, the calibration photos and the manifest.

    Attributes
    ----------
    manifest : dict
        The manifest, whose ``target``, ``calibration`` and ``settings`` the events replace.
    shots_dir : Path
        The session's ``shots/`` (a shot's path).
    shots : dict
        Id -> :class:`Shot`, for the shots whose file is present.
    missing : dict
        Id -> :class:`Shot`, journalled but whose file is gone.
    by_source : dict
        A delivery's ``source_id`` -> the id of the shot it gave.
    filenames : set of str
        The files in ``shots/`` that are journalled.
    next_index : int
        The index the next stored shot gets.
    calibration_photos : list of str
        The checkerboard photos' file names in ``calibration/``, in the order stored.
    """

    manifest: dict[str, Any]
    shots_dir: Path
    shots: dict[str, Shot] = field(default_factory=dict)
    missing: dict[str, Shot] = field(default_factory=dict)
    by_source: dict[str, str] = field(default_factory=dict)
    filenames: set[str] = field(default_factory=set)
    next_index: int = 0
    calibration_photos: list[str] = field(default_factory=list)

    def replay(self, lines: list[bytes], jpath: Path) -> list[str]:
        """Apply every line in order; a message for each line that was skipped."""
        errors = []
        for lineno, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                ev = loads_strict(line)
                if not isinstance(ev, dict):
                    raise SessionError("journal line is not a JSON object")
                self.apply(ev)
            except RecursionError:
                errors.append(f"{jpath}: line {lineno}: nested too deeply; skipped")
            except (ValueError, SessionError) as exc:
                msg = exc.args[0] if isinstance(exc, SessionError) else f"not valid JSON ({exc})"
                errors.append(f"{jpath}: line {lineno}: {msg}; skipped")
        return errors

    def apply(self, ev: dict[str, Any]) -> None:
        """Replay one journal event into the in-memory state (raises SessionError if bad)."""
        kind = ev.get("event")
        if kind not in EVENTS:
            raise SessionError(f"unknown event {kind!r}")
        if kind == "shot_stored":
            self.apply_shot_stored(ev)
            return
        if kind in ("shot_flagged", "shot_rejected", "shot_restored", "shot_adopted"):
            sid = ev.get("id")
            if not isinstance(sid, str):
                raise SessionError(f"{kind}: id must be a string, got {sid!r}")
            table = self.shots if sid in self.shots else self.missing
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
                    isinstance(camera_time, str) or is_number(camera_time)
                ):
                    raise SessionError(f"{kind}: camera_time must be a string, a number or null")
                table[sid] = replace(
                    shot,
                    source_id=src,
                    meta={**shot.meta, **copy.deepcopy(meta)},
                    camera_time=camera_time if camera_time is not None else shot.camera_time,
                )
                self.by_source[src] = sid
            return
        if kind == "marks_edited":
            self.manifest["target"] = validate_target(ev.get("target"))
        elif kind == "calibration_set":
            try:
                self.manifest["calibration"] = validate_calibration(ev.get("calibration"))
            except SessionError as exc:
                raise SessionError(f"calibration_set: {exc.args[0]}") from None
        elif kind == "setting_set":
            key = ev.get("key")
            if not isinstance(key, str) or not key or "value" not in ev:
                raise SessionError("setting_set: needs a string key and a value")
            check_setting(key, ev["value"])
            self.manifest["settings"][key] = copy.deepcopy(ev["value"])
        elif kind == "calibration_photo_stored":
            fname = check_file_name(ev.get("filename"), "calibration_photo_stored: filename")
            if fname not in self.calibration_photos:
                self.calibration_photos.append(fname)

    def apply_shot_stored(self, ev: dict[str, Any]) -> None:
        index = ev.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            raise SessionError(f"shot_stored: index must be an integer >= 0, got {index!r}")
        sid = ev.get("id")
        if sid != f"{index:06d}":
            raise SessionError(f"shot_stored: id {sid!r} does not match index {index}")
        assert isinstance(sid, str)
        if sid in self.shots or sid in self.missing:
            raise SessionError(f"shot_stored: id {sid} is stored twice")
        filename = check_file_name(ev.get("filename"), "shot_stored: filename")
        name = ev.get("name", filename)
        if not isinstance(name, str):
            raise SessionError("shot_stored: name must be a string")
        camera_time = ev.get("camera_time")
        if camera_time is not None and not (isinstance(camera_time, str) or is_number(camera_time)):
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
        if filename in self.filenames:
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
        self.shots[sid] = shot
        self.filenames.add(filename)
        if source_id is not None:
            self.by_source.setdefault(source_id, sid)
        self.next_index = max(self.next_index, index + 1)
