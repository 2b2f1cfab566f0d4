"""One "bench" per backend: the camera plus whatever plays the hardware on the other end.

Every bench offers ``camera`` (not connected), ``produced`` (the bytes the camera side made, in
order), ``unplug()`` / ``replug()`` (pull and restore the cable, whatever that means for the
backend) and ``close()``. The contract suite and the fault-injection tests run on all of them.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

from rig_helpers import VCAMERA_JPEGS, tiny_jpeg, tiny_renderer

from rig.camera import Camera

FAST_SIM = "trigger_ms=2&download_ms=5"


def write_atomically(folder: Path, name: str, data: bytes) -> None:
    """What careful tethering software does: write a hidden temp file, then rename."""
    tmp = folder / f".{name}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, folder / name)


class Bench:
    camera: Camera
    produced: list[bytes]

    def unplug(self) -> None:
        raise NotImplementedError

    def replug(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        try:
            self.camera.close()
        except Exception:  # noqa: BLE001 - best effort in teardown
            pass


class SimBench(Bench):
    def __init__(self, tmp: Path, query: str = "") -> None:
        from rig.sim import SimCamera

        self.produced = []

        def render(k: int):
            data, truth = tiny_renderer(k)
            self.produced.append(data)
            return data, truth

        self.camera = SimCamera(f"sim://?{FAST_SIM}&{query}", renderer=render)

    def unplug(self) -> None:
        self.camera.unplug(for_s=1e9)  # type: ignore[attr-defined]

    def replug(self) -> None:
        self.camera.replug()  # type: ignore[attr-defined]


class SerialCommandBench(Bench):
    def __init__(self, tmp: Path, query: str = "") -> None:
        from rig.firmware_emulator import FirmwareEmulator
        from rig.serial import open_serial_camera

        self.ingest = tmp / "tether"
        self.ingest.mkdir()
        self.produced = []

        def on_fire(seq: int, press_s: float) -> None:
            data = tiny_jpeg(seq)
            self.produced.append(data)
            write_atomically(self.ingest, f"IMG_{seq:04d}.JPG", data)

        self.emulator = FirmwareEmulator(link=tmp / "ttyBTF", focus_lead_s=0.002, on_fire=on_fire)
        self.emulator.start()
        self.camera = open_serial_camera(
            f"serial://{self.emulator.path}?mode=command&ingest={self.ingest}"
            f"&poll_ms=10&heartbeat_ms=200&{query}"
        )

    def unplug(self) -> None:
        self.emulator.unplug()

    def replug(self) -> None:
        self.emulator.replug()

    def close(self) -> None:
        super().close()
        self.emulator.stop()


class SerialRtsBench(Bench):
    _count = 0

    def __init__(self, tmp: Path, query: str = "") -> None:
        from rig.serial import open_serial_camera
        from rig.testing import protocol_linerecorder as lr

        lr.register()
        SerialRtsBench._count += 1
        name = f"bench{SerialRtsBench._count}_{os.getpid()}"
        self.recorder = lr.recorder(name)
        self.ingest = tmp / "tether"
        self.ingest.mkdir()
        self.produced = []
        self.shots = 0

        def on_change(line: str, state: bool) -> None:
            if line == "rts" and state:  # the camera takes a photo as the shutter closes
                self.shots += 1
                data = tiny_jpeg(self.shots)
                self.produced.append(data)
                write_atomically(self.ingest, f"CAP_{self.shots:04d}.JPG", data)

        self.recorder.on_change = on_change
        self.camera = open_serial_camera(
            f"serial://linerecorder://{name}?mode=rts&ingest={self.ingest}"
            f"&poll_ms=10&focus_ms=2&heartbeat_ms=50&{query}"
        )

    def unplug(self) -> None:
        self.recorder.unplug()

    def replug(self) -> None:
        self.recorder.replug()


class _FlakyGp:
    """Wraps a libgphoto2 camera; while ``bench.unplugged`` every call fails as USB does."""

    def __init__(self, inner: Any, bench: Gphoto2Bench, gp: Any) -> None:
        self._inner, self._bench, self._gp = inner, bench, gp

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._inner, name)
        if not callable(attr) or name == "exit":
            return attr

        def call(*a: Any, **kw: Any) -> Any:
            if self._bench.unplugged:
                raise self._gp.GPhoto2Error(self._gp.GP_ERROR_IO_USB_FIND)
            if name == "file_get" and self._bench.refuse_downloads > 0:
                self._bench.refuse_downloads -= 1  # a card that cannot be read there
                raise self._gp.GPhoto2Error(self._gp.GP_ERROR_CORRUPTED_DATA)
            return attr(*a, **kw)

        return call


class Gphoto2Bench(Bench):
    def __init__(self, tmp: Path, query: str = "") -> None:
        from rig.gphoto2_camera import Gphoto2Camera

        bench = self
        self.unplugged = False
        self.refuse_downloads = 0  # downloads that fail, as a damaged card's do
        self.produced = list(VCAMERA_JPEGS)

        class Flaky(Gphoto2Camera):
            def _make_camera(self, gp: Any) -> Any:
                if bench.unplugged:
                    raise gp.GPhoto2Error(gp.GP_ERROR_MODEL_NOT_FOUND)
                return _FlakyGp(gp.Camera(), bench, gp)

        self.camera = Flaky(f"gphoto2://?{query}")

    def unplug(self) -> None:
        self.unplugged = True

    def replug(self) -> None:
        self.unplugged = False


class PtpBench(Bench):
    def __init__(self, tmp: Path, query: str = "", personality: str = "generic", **kw: Any):
        from rig.ptp.camera import PtpCamera
        from rig.testing.ptp_responder import PtpResponder

        self.produced = []
        lock = threading.Lock()

        def photo(n: int) -> bytes:
            data = tiny_jpeg(n, (160, 120))
            with lock:
                self.produced.append(data)
            return data

        kw.setdefault("replug_after_s", 1e9)  # replugged by the test
        self.responder = PtpResponder(personality, photo=photo, preload=2, **kw)
        self.camera = PtpCamera(f"ptp://?event_ms=20&{query}", backend=self.responder)

    def unplug(self) -> None:
        self.responder.unplug()

    def replug(self) -> None:
        self.responder.replug()


class FolderBench(Bench):
    """Tethering software that writes each photo slowly, in chunks, keeping the file open."""

    def __init__(self, tmp: Path, query: str = "") -> None:
        from rig.folder import FolderCamera

        self.folder = tmp / "tethered"
        self.folder.mkdir()
        (self.folder / "OLD_0001.JPG").write_bytes(tiny_jpeg(999))  # there before: skipped
        self.produced = []
        self.shots = 0
        self.writers: list[threading.Thread] = []

        def on_fire(press_s: float) -> None:
            self.shots += 1
            data = tiny_jpeg(self.shots)
            self.produced.append(data)
            t = threading.Thread(target=self._slow_write, args=(self.shots, data), daemon=True)
            self.writers.append(t)
            t.start()

        self.camera = FolderCamera(
            f"folder://{self.folder}?poll_ms=5&stable=2&{query}", on_fire=on_fire
        )

    def _slow_write(self, n: int, data: bytes) -> None:
        stop = threading.Event()
        with open(self.folder / f"TETH_{n:04d}.JPG", "wb") as f:
            for i in range(0, len(data), max(1, len(data) // 4)):
                f.write(data[i : i + max(1, len(data) // 4)])
                f.flush()
                stop.wait(0.03)  # much longer than stable * poll: only the open file guards it

    def unplug(self) -> None:
        self.hidden = self.folder.with_name("unmounted")
        self.folder.rename(self.hidden)

    def replug(self) -> None:
        self.hidden.rename(self.folder)


BENCHES = {
    "sim": SimBench,
    "serial-command": SerialCommandBench,
    "serial-rts": SerialRtsBench,
    "gphoto2": Gphoto2Bench,
    "ptp-generic": lambda tmp, query="": PtpBench(tmp, query, "generic"),
    "ptp-nikon": lambda tmp, query="": PtpBench(tmp, query, "nikon"),
    "ptp-canon": lambda tmp, query="": PtpBench(tmp, query, "canon"),
    "folder": FolderBench,
}
