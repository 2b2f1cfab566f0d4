"""``folder:///path``: ingest the photos that vendor tethering software writes into a folder.

:class:`IngestFolder` watches a folder and hands out each new file once it is *complete*:

1. its size and modification time have not changed over ``stable`` consecutive polls
   (``poll_ms`` apart), and it is not empty;
2. no process holds it open for writing. On Linux this is asked of the kernel with a read
   lease (``fcntl(F_SETLEASE, F_RDLCK)`` fails with EAGAIN while any writer has the file open);
   where leases are unavailable (another OS, a network share) only rule 1 applies;
3. a JPEG ends with its end-of-image marker (``FF D9``): a writer that closes the file between
   chunks still does not yield half a photo.

Hidden files and the temporary names tethering tools write first (``.tmp``, ``.part``,
``.crdownload``, ``~`` suffixes, leading ``.``) are ignored until renamed. Files already in the
folder when watching starts are skipped (``existing=skip``, the default) or delivered
(``existing=include``, to pick up what arrived while btfcap was not running: the session's
``source_id`` dedupe keeps a file that was already stored from being stored twice).

Query parameters: ``poll_ms`` (100), ``stable`` (2), ``existing`` (``skip``|``include``).

The serial triggers (``serial://...&ingest=/path``) use the same watcher to receive: each fire is
answered by the next complete file to appear in the ingest folder; the runner's receive timeout
bounds the wait, and a file that comes later (or with no fire: the operator pressed the camera's
own button) is still delivered, in the order files became complete.
"""

from __future__ import annotations

import errno
import fcntl
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig.camera import CameraDisconnected, Delivery, DeliveryQueue, Status
from rig.controls import NoControls
from rig.uri import CameraUri, parse_camera_uri

TEMP_SUFFIXES = (".tmp", ".part", ".crdownload", ".partial", ".download", "~")
JPEG_SUFFIXES = (".jpg", ".jpeg")
_F_SETLEASE = getattr(fcntl, "F_SETLEASE", 1024)
_F_RDLCK = getattr(fcntl, "F_RDLCK", 0)
_F_UNLCK = getattr(fcntl, "F_UNLCK", 2)


def open_for_writing(path: Path) -> bool | None:
    """True if some process has ``path`` open for writing, False if none, None if unknown.

    Uses a Linux read lease, which the kernel refuses while a writer holds the file open.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        try:
            fcntl.fcntl(fd, _F_SETLEASE, _F_RDLCK)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EBUSY):
                return True
            return None  # EACCES (not our file), EINVAL (fs without leases): cannot tell
        fcntl.fcntl(fd, _F_SETLEASE, _F_UNLCK)
        return False
    finally:
        os.close(fd)


def jpeg_complete(path: Path) -> bool:
    """True if the file ends with a JPEG end-of-image marker (within its last 32 bytes)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < 4:
                return False
            f.seek(max(0, size - 32))
            tail = f.read()
    except OSError:
        return False
    return b"\xff\xd9" in tail


def _ignored(name: str) -> bool:
    low = name.lower()
    return name.startswith(".") or low.endswith(TEMP_SUFFIXES)


class IngestFolder:
    """Watch ``folder`` on a daemon thread; :meth:`get` returns complete new files in order.

    Parameters
    ----------
    folder : Path
        The folder the tethering software writes into.
    poll_s : float
        Time between scans, seconds.
    stable : int
        Consecutive scans with an unchanged size and mtime before a file counts as complete.
    existing : {"skip", "include"}
        What to do with files already there when watching starts.
    """

    def __init__(
        self, folder: Path, *, poll_s: float = 0.1, stable: int = 2, existing: str = "skip"
    ):
        if existing not in ("skip", "include"):
            raise ValueError(f"existing must be 'skip' or 'include', got {existing!r}")
        if poll_s <= 0 or stable < 1:
            raise ValueError(f"poll_s must be > 0 and stable >= 1, got {poll_s}, {stable}")
        self.folder = Path(folder)
        self.poll_s = poll_s
        self.stable = stable
        self.existing = existing
        self.queue = DeliveryQueue(f"ingest folder {self.folder}")
        self._seen: dict[str, tuple[int, int]] = {}  # delivered: name -> (size, mtime_ns)
        self._watch: dict[str, tuple[tuple[int, int], int]] = {}  # name -> (stat key, streak)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._first_scan = True

    def start(self) -> None:
        """Start (or restart after a disconnect) watching. Raises CameraDisconnected if the
        folder is not there."""
        if not self.folder.is_dir():
            what = "is not a folder" if self.folder.exists() else "does not exist"
            raise CameraDisconnected(f"ingest folder {self.folder} {what}")
        self.stop()
        self._stop = threading.Event()
        self.queue.reconnect()
        if self._first_scan and self.existing == "skip":
            for entry in os.scandir(self.folder):
                if entry.is_file():
                    st = entry.stat()
                    self._seen[entry.name] = (st.st_size, st.st_mtime_ns)
        self._first_scan = False
        self._thread = threading.Thread(target=self._loop, name="ingest-folder", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    def get(self, timeout_s: float) -> Delivery:
        return self.queue.get(timeout_s)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.scan()
            except OSError as exc:
                self.queue.disconnect(f"cannot read ingest folder {self.folder}: {exc}")
                return
            self._stop.wait(self.poll_s)

    def scan(self) -> None:
        """One poll: advance each candidate's stability streak, deliver the complete ones."""
        if not self.folder.is_dir():
            raise FileNotFoundError(errno.ENOENT, "the folder is gone", str(self.folder))
        present = set()
        ready: list[tuple[int, str, tuple[int, int]]] = []
        for entry in os.scandir(self.folder):
            if not entry.is_file(follow_symlinks=False) or _ignored(entry.name):
                continue
            try:
                st = entry.stat()
            except FileNotFoundError:
                continue
            key = (st.st_size, st.st_mtime_ns)
            present.add(entry.name)
            if self._seen.get(entry.name) == key:
                continue
            previous = self._watch.get(entry.name)
            streak = previous[1] + 1 if previous and previous[0] == key else 0
            self._watch[entry.name] = (key, streak)
            if streak >= self.stable and st.st_size > 0:
                ready.append((st.st_mtime_ns, entry.name, key))
        for name in list(self._watch):
            if name not in present:
                del self._watch[name]
        for _, name, key in sorted(ready):
            path = self.folder / name
            if open_for_writing(path):
                continue
            if name.lower().endswith(JPEG_SUFFIXES) and not jpeg_complete(path):
                continue
            self._seen[name] = key
            del self._watch[name]
            self.queue.put(
                Delivery(
                    data=path,
                    name=name,
                    camera_time=key[1] / 1e9,
                    source_id=f"file:{path.resolve()}:{key[0]}:{key[1]}",
                    meta={"ingest_folder": str(self.folder)},
                )
            )


class FolderCamera(NoControls):
    """``folder:///path``: the tethering software (or the operator) releases the shutter; btfcap
    ingests what lands in the folder.

    ``fire`` cannot press anything here: it calls ``on_fire`` if one was given (a demo, a test,
    an integration that asks the tethering software to shoot) and finishes at once.
    """

    controls_reason = (
        "photos come from a folder that tethering software fills; set the camera there"
    )

    def __init__(
        self,
        uri: CameraUri | str,
        *,
        on_fire: Callable[[float], None] | None = None,
    ) -> None:
        self._uri = parse_camera_uri(uri) if isinstance(uri, str) else uri
        self.uri = self._uri.text
        if not self._uri.location:
            raise CameraDisconnected(f"{self.uri}: no folder given (folder:///path)")
        self.on_fire = on_fire
        self.ingest = IngestFolder(
            Path(self._uri.location),
            poll_s=self._uri.get_float("poll_ms", 100.0) / 1000.0,
            stable=self._uri.get_int("stable", 2),
            existing=self._uri.params.get("existing", "skip"),
        )
        self._connected = False

    def connect(self, timeout_s: float = 5.0) -> None:
        self.ingest.start()
        self._connected = True

    def close(self) -> None:
        self._connected = False
        self.ingest.stop()
        self.ingest.queue.disconnect("closed")

    def fire(self, press_s: float = 0.1) -> Status:
        if press_s < 0:
            raise ValueError(f"press_s must be >= 0, got {press_s}")
        if not self._connected:
            return Status.failed(CameraDisconnected(f"{self.uri}: not connected"), "fire")
        gone = self.ingest.queue.disconnected
        if gone is not None:
            return Status.failed(CameraDisconnected(f"{self.uri}: {gone}"), "fire")
        if self.on_fire is not None:
            self.on_fire(press_s)
        return Status.finished("fire (by the tethering software)")

    def receive(self, timeout_s: float) -> Delivery:
        return self.ingest.get(timeout_s)

    def describe(self) -> dict[str, Any]:
        return {
            "backend": "folder",
            "uri": self.uri,
            "model": "tethering software folder",
            "connected": self._connected,
            "folder": str(self.ingest.folder),
            "fires": "the tethering software releases the shutter",
            "complete_when": {
                "stable_polls": self.ingest.stable,
                "poll_s": self.ingest.poll_s,
                "no_writer": "Linux read lease",
                "jpeg_eoi": True,
            },
        }
