"""Test helpers for the rig tests: a tiny photo renderer and a session stand-in.

``StandInSession`` stands in for :class:`processing.store.session.Session` (API in
docs/INTERFACES.md) only until that module lands; :func:`make_session` uses the real one as soon
as it is importable.
"""

from __future__ import annotations

import json
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np


def tiny_jpeg(k: int, size: tuple[int, int] = (48, 32)) -> bytes:
    """A small JPEG whose content depends on ``k`` (so each shot's bytes differ)."""
    w, h = size
    rng = np.random.default_rng(k)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.putText(img, str(k % 1000), (2, h - 4), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255))
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def tiny_renderer(k: int) -> tuple[bytes, dict[str, Any]]:
    """A stand-in for VirtualRig.capture in fast tests: (jpeg bytes, truth)."""
    return tiny_jpeg(k), {"k": k, "misfire": False}


# the JPEGs libgphoto2's virtual camera serves in the tests (conftest.gphoto2_virtual_camera)
VCAMERA_JPEGS: list[bytes] = [tiny_jpeg(1000 + i, (64, 48)) for i in range(3)]


@dataclass
class StandInShot:
    id: str
    index: int
    filename: str
    path: Path
    name: str
    camera_time: float | None
    stored_at: float
    meta: dict[str, Any]
    source_id: str | None
    flags: dict[str, str] = field(default_factory=dict)
    rejected: bool = False
    recovered: bool = False


class StandInSession:
    """Minimal add_shot/flag_shot/shots with fsync + journal + source_id dedupe."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.shots_dir = self.path / "shots"
        self.shots_dir.mkdir(parents=True, exist_ok=True)
        self._journal = self.path / "journal.jsonl"
        self._lock = threading.Lock()
        self._shots: list[StandInShot] = []
        if self._journal.exists():
            for line in self._journal.read_text().splitlines():
                rec = json.loads(line)
                if rec["event"] == "shot taken":
                    self._shots.append(
                        StandInShot(
                            rec["id"], rec["index"], rec["filename"],
                            self.shots_dir / rec["filename"], rec["name"], rec["camera_time"],
                            rec["stored_at"], rec["meta"], rec["source_id"],
                        )
                    )  # fmt: skip

    @classmethod
    def create(cls, path: Path, **_: Any) -> StandInSession:
        return cls(path)

    @classmethod
    def open(cls, path: Path) -> StandInSession:
        return cls(path)

    @property
    def shots(self) -> list[StandInShot]:
        with self._lock:
            return list(self._shots)

    def add_shot(self, data, name, *, camera_time=None, meta=None, source_id=None):
        with self._lock:
            if source_id is not None:
                for s in self._shots:
                    if s.source_id == source_id:
                        return s
            index = len(self._shots)
            filename = f"{index:06d}_{name}"
            target = self.shots_dir / filename
            blob = data if isinstance(data, bytes) else Path(data).read_bytes()
            with open(target, "wb") as f:
                f.write(blob)
                f.flush()
                os.fsync(f.fileno())
            shot = StandInShot(
                uuid.uuid4().hex[:12], index, filename, target, name, camera_time, time.time(),
                dict(meta or {}), source_id,
            )  # fmt: skip
            rec = {"event": "shot taken", "id": shot.id, "index": index, "filename": filename,
                   "name": name, "camera_time": camera_time, "stored_at": shot.stored_at,
                   "meta": shot.meta, "source_id": source_id}  # fmt: skip
            with open(self._journal, "a") as f:
                f.write(json.dumps(rec) + "\n")
                f.flush()
                os.fsync(f.fileno())
            self._shots.append(shot)
            return shot

    def flag_shot(self, shot_id, flag, reason):
        with self._lock:
            for s in self._shots:
                if s.id == shot_id:
                    s.flags[flag] = reason
                    return
        raise KeyError(shot_id)


def session_class():
    try:
        from processing.store.session import Session
    except ImportError:
        return StandInSession
    return Session


def make_session(path: Path):
    return session_class().create(path, camera="test")


def open_session(path: Path):
    return session_class().open(path)


def shot_source_ids(session) -> list[str | None]:
    """source_id of every stored shot (the real Session keeps it in the journal/meta)."""
    out = []
    for s in session.shots:
        sid = getattr(s, "source_id", None)
        if sid is None:
            sid = (getattr(s, "meta", None) or {}).get("source_id")
        out.append(sid)
    return out


def run_capture(camera, session, **kw):
    """A capture run of ``camera`` into ``session`` (quick defaults; ``kw`` for the runner):
    the runner, its report and the events it sent. The camera is closed after."""
    from app.runner import CaptureRunner

    kw.setdefault("drain_s", 0.05)
    kw.setdefault("press_s", 0.005)
    kw.setdefault("receive_timeout_s", 1.0)
    kw.setdefault("reconnect_interval_s", 0.02)
    events: list[Any] = []
    runner = CaptureRunner(camera, session, **kw)
    runner.subscribe(events.append)
    try:
        report = runner.run()
    finally:
        camera.close()  # the runner leaves the camera connected: it is the caller's
    return runner, report, events
