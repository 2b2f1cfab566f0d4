"""A Python emulator of resources/firmware/btfcap_shutter, served over a real pseudo-terminal.

The emulator runs the firmware's state machine (READY -> FOCUSING -> PRESSING -> READY, never
blocking) on the master side of a pty; the host opens the slave side with pyserial exactly as it
would open ``/dev/ttyACM0``. Tests use it to drive :mod:`rig.serial.command` through the real
tty layer; it can also stand in for a board by hand::

    python -m rig.firmware_emulator --link /tmp/ttyBTF --ingest /tmp/tether
    btfcap shoot --camera "serial:///tmp/ttyBTF?mode=command&ingest=/tmp/tether" ...

``--link`` is a stable path (a symlink) that follows the emulator across :meth:`replug`, as a
udev rule keeps ``/dev/ttyACM0`` across a real re-plug. Faults for tests: :meth:`hang` (the
board stops answering), :meth:`unplug` (the port disappears), ``fail_next`` (the next FIRE
answers ``ERR <seq> <reason>``), ``version`` (what its PONG says: another firmware's).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

VERSION = "1.0"  # the sketch's BTFCAP_VERSION
FOCUS_LEAD_S = 0.05  # the firmware's FOCUS_LEAD_MS
MAX_PRESS_MS = 30000
LINE_MAX = 48


@dataclass
class Press:
    """One shutter press the emulated board made."""

    seq: int
    press_s: float
    focus_at: float
    shutter_at: float
    released_at: float | None = None


class FirmwareEmulator:
    """The firmware on a pty. ``on_fire(seq, press_s)`` runs when the shutter releases
    (e.g. to write the photo the camera would take into an ingest folder); ``version`` is the
    protocol version its PONG reports."""

    def __init__(
        self,
        *,
        link: Path | None = None,
        focus_lead_s: float = FOCUS_LEAD_S,
        on_fire: Callable[[int, float], None] | None = None,
        version: str = VERSION,
    ) -> None:
        self.link = Path(link) if link is not None else None
        self.version = version
        self.focus_lead_s = focus_lead_s
        self.on_fire = on_fire
        self.presses: list[Press] = []
        self.lines_received: list[str] = []
        self.fail_next: str | None = None
        self._hung = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.slave_path = ""
        self._plug()

    # -- the port -------------------------------------------------------------------------
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # pyserial reconfigures it anyway; raw from the start means no echo
        self._master, self._slave = master, slave
        self.slave_path = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.slave_path)
            os.replace(tmp, self.link)
        self._state = "READY"
        self._buf = b""
        self._overflow = False

    @property
    def path(self) -> str:
        """The path the host opens: the stable link if there is one, else the pty slave."""
        return str(self.link) if self.link is not None else self.slave_path

    def start(self) -> FirmwareEmulator:
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="firmware-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_fds()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def __enter__(self) -> FirmwareEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _close_fds(self) -> None:
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._master = self._slave = None

    # -- faults -----------------------------------------------------------------------------
    def hang(self, hung: bool = True) -> None:
        """Stop (or resume) answering, with the port still open (a crashed board)."""
        if hung:
            self._hung.set()
        else:
            self._hung.clear()

    def unplug(self) -> None:
        """The port disappears: the host's reads fail (EIO), the link dangles."""
        self._close_fds()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def replug(self) -> None:
        """A fresh port (a new pty) behind the same link; the board has rebooted."""
        self._close_fds()
        with self._lock:
            self._plug()

    # -- the firmware ---------------------------------------------------------------------
    def _write(self, text: str) -> None:
        fd = self._master
        if fd is None:
            return
        with contextlib.suppress(OSError):
            os.write(fd, (text + "\r\n").encode("ascii"))  # Serial.println ends with CR LF

    def _handle_line(self, line: str) -> None:
        self.lines_received.append(line)
        if line == "PING":
            self._write(f"PONG btfcap-shutter {self.version}")
        elif line == "STATUS":
            self._write("READY" if self._state == "READY" else "BUSY")
        elif line.startswith("FIRE "):
            parts = line[5:].split(" ")
            try:
                if len(parts) != 2:
                    raise ValueError
                seq, ms = int(parts[0]), int(parts[1])
            except ValueError:
                head = parts[0] if parts and parts[0].lstrip("-").isdigit() else "-"
                self._write(f"ERR {head} bad-arguments")
                return
            if self._state != "READY":
                self._write(f"ERR {seq} busy")
            elif not 1 <= ms <= MAX_PRESS_MS:
                self._write(f"ERR {seq} press-out-of-range")
            elif self.fail_next is not None:
                reason, self.fail_next = self.fail_next, None
                self._write(f"ERR {seq} {reason}")
            else:
                now = time.monotonic()
                self._press = Press(seq, ms / 1000.0, now, now + self.focus_lead_s)
                self.presses.append(self._press)
                self._state = "FOCUSING"
        else:
            self._write("ERR - unknown")

    def _run_press(self) -> None:
        now = time.monotonic()
        if self._state == "FOCUSING" and now >= self._press.shutter_at:
            self._state = "PRESSING"
        elif self._state == "PRESSING" and now >= self._press.shutter_at + self._press.press_s:
            self._press.released_at = now
            self._state = "READY"
            self._write(f"FIRED {self._press.seq}")
            if self.on_fire is not None:
                self.on_fire(self._press.seq, self._press.press_s)

    def _loop(self) -> None:
        while not self._stop.is_set():
            fd = self._master
            if fd is None or self._hung.is_set():
                self._stop.wait(0.01)
                continue
            try:
                readable, _, _ = select.select([fd], [], [], 0.005)
            except (OSError, ValueError):
                self._stop.wait(0.01)
                continue
            if readable:
                try:
                    data = os.read(fd, 1024)
                except OSError as exc:
                    # the port unplugged under the read: EIO, or the fd closed (EBADF) or closed
                    # and reused by another file before the read ran (EINVAL)
                    if exc.errno in (errno.EIO, errno.EBADF, errno.EINVAL):
                        self._stop.wait(0.01)
                        continue
                    raise
                for byte in data:
                    c = bytes([byte])
                    if c == b"\r":
                        continue
                    if c == b"\n":
                        if self._overflow:
                            self._write("ERR - unknown")
                        elif self._buf:
                            self._handle_line(self._buf.decode("ascii", "replace"))
                        self._buf, self._overflow = b"", False
                    elif len(self._buf) < LINE_MAX:
                        self._buf += c
                    else:
                        self._overflow = True
            self._run_press()


def main() -> None:  # pragma: no cover - a manual tool
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--link", type=Path, help="stable symlink to the emulated port")
    parser.add_argument("--ingest", type=Path, help="write a tiny JPEG here per fire")
    args = parser.parse_args()

    def on_fire(seq: int, press_s: float) -> None:
        if args.ingest is not None:
            import cv2
            import numpy as np

            img = np.full((120, 160, 3), (seq * 37) % 255, np.uint8)
            ok, buf = cv2.imencode(".jpg", img)
            tmp = args.ingest / f".EMU_{seq:04d}.JPG"
            tmp.write_bytes(buf.tobytes())
            os.replace(tmp, args.ingest / f"EMU_{seq:04d}.JPG")

    emu = FirmwareEmulator(link=args.link, on_fire=on_fire).start()
    print(emu.path, flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        emu.stop()


if __name__ == "__main__":  # pragma: no cover
    main()
