"""Reconciling a session's journal with its files, as opening the session does.

A file in ``shots/`` without a journal line is *recovered* (added with the flag
``"recovered"``, journalled when the session is open for writing); a journal line whose file is
gone is reported *missing* (and left out of the shots, never silently forgotten: it stays in
the journal); a file whose size differs from the one journalled is flagged ``changed_on_disk``;
an unfinished temporary file (never renamed, never acknowledged) is removed; what is neither is
left alone and reported. :class:`ReconcileReport` says what was found.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from processing.core.errors import SessionError
from processing.store.durable import TEMP_PREFIX
from processing.store.journal import JournalState, Shot
from processing.store.plain_json import now_iso

CHANGED_FLAG = "changed_on_disk"

_SHOT_FILE = re.compile(r"^(\d{6,})_(.+)$")
_COPY_CHUNK = 1 << 20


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

    def details(self, session: Any) -> list[str]:
        """One line per finding, each naming its file (for a terminal or a banner).

        ``session`` is the :class:`~processing.store.session.Session` it was made for.
        """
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


def hash_file(path: Path) -> tuple[str, int]:
    """A file's hex SHA-256 and size in bytes, read in chunks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(_COPY_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def reconcile_files(
    state: JournalState,
    *,
    calibration_dir: Path,
    readonly: bool,
    report: ReconcileReport,
    append: Callable[[dict[str, Any]], None],
) -> None:
    """Reconcile the replayed journal with ``shots/`` and ``calibration/``, into ``report``.

    Parameters
    ----------
    state : JournalState
        The replayed journal; its shots, missing shots and calibration photos are updated.
    calibration_dir : Path
        The session's ``calibration/``.
    readonly : bool
        Neither remove temporary files nor journal recovered shots.
    report : ReconcileReport
        Where the findings go.
    append : callable
        Journals one event (a recovered shot's ``shot_stored``) durably.
    """
    try:
        entries = sorted(os.scandir(state.shots_dir), key=lambda e: e.name)
    except OSError:
        entries = []
    on_disk: dict[str, os.DirEntry[str]] = {}
    for e in entries:
        if e.name.startswith(TEMP_PREFIX):
            # An unfinished copy: never renamed, never acknowledged.
            if not readonly:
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
    for sid, shot in list(state.shots.items()):
        entry = on_disk.pop(shot.filename, None)
        if entry is None:
            del state.shots[sid]
            state.missing[sid] = shot
            report.missing.append(shot)
        elif shot.size is not None and entry.stat().st_size != shot.size:
            report.size_mismatch.append(sid)
            state.shots[sid] = replace(
                shot,
                flags={
                    **shot.flags,
                    "size_mismatch": f"file is {entry.stat().st_size} bytes, "
                    f"{shot.size} were stored",
                    CHANGED_FLAG: "the file's size differs from the one stored; re-read",
                },
            )
    for i, fname in enumerate(state.calibration_photos):
        if not (calibration_dir / fname).is_file():
            report.errors.append(f"{calibration_dir / fname}: calibration photo missing")
            state.calibration_photos[i] = ""
    state.calibration_photos = [f for f in state.calibration_photos if f]
    # Files with no journal line: recovered.
    used = set(state.shots) | set(state.missing)
    for fname, entry in on_disk.items():
        m = _SHOT_FILE.match(fname)
        index = int(m.group(1)) if m else None
        if index is None or f"{index:06d}" in used:
            index = state.next_index
        name = m.group(2) if m else fname
        sha, size = hash_file(Path(entry.path))
        sid = f"{index:06d}"
        ev: dict[str, Any] = {
            "event": "shot_stored",
            "id": f"{index:06d}",
            "index": index,
            "filename": fname,
            "name": name,
            "camera_time": None,
            "stored_at": now_iso(),
            "meta": {},
            "source_id": None,
            "sha256": sha,
            "size": size,
            "recovered": True,
        }
        state.apply_shot_stored(ev)
        used.add(sid)
        if not readonly:
            append(ev)
        report.recovered.append(state.shots[sid])
